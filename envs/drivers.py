"""Scripted drivers: fixed policies for any env that exposes ``safety_state()``.

A safety filter is judged by what it does to every policy, not only to the ones
trained behind it. These drivers are the simple policies the project checks it
on (``benchmarks/filter_safety.py``, the filter tests): each asks for an
acceleration along the ego's path (or heading) and turns it into an action with
:func:`pcbf_filter.lookahead.tangential_action`, so the same driver works with a
1-D (throttle/brake) and a 2-D action.

>>> import gymnasium as gym, envs
>>> from envs.drivers import make_driver
>>> env = gym.make("RampMerge-v0")
>>> driver = make_driver("slow_creep")
>>> obs, info = env.reset(seed=0); driver.reset(seed=0)
>>> action = driver(env.unwrapped.safety_state())
>>> action.shape, action.dtype
((1,), dtype('float32'))
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from pcbf_filter.lookahead import tangential_action, tangential_range
from pcbf_filter.state import SafetyState
from pcbf_filter.validation import choice

__all__ = ["DRIVERS", "Driver", "make_driver"]


class Driver:
    """A scripted policy: ``driver(state) -> action`` (float32, shape (n_a,)).

    Parameters
    ----------
    name : str
        Registry name (see :data:`DRIVERS`).
    command : callable
        ``command(driver, state) -> u_t``: the wanted acceleration along the
        path [m/s^2], or ``None`` to return :attr:`raw` (an action) instead.
    """

    def __init__(
        self, name: str, command: Callable[[Driver, SafetyState], float | None]
    ) -> None:
        self.name = name
        self._command = command
        self.rng = np.random.default_rng(0)
        self.t = 0.0  # [s] since reset
        self.raw: np.ndarray | None = None

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (seeds the random drivers)."""
        self.rng = np.random.default_rng(seed)
        self.t = 0.0

    def __call__(self, state: SafetyState) -> np.ndarray:
        self.raw = None
        u_t = self._command(self, state)
        self.t += state.dt
        if u_t is None:
            if self.raw is None:
                raise RuntimeError(f"driver {self.name!r} returned no action")
            return np.asarray(self.raw, dtype=np.float32)
        return tangential_action(state, u_t).astype(np.float32)


def _level(c: float) -> Callable[[Driver, SafetyState], float]:
    """Constant command ``c`` in [-1, 1] of the tangential range (``-1`` the
    hardest brake, ``+1`` full throttle, linear in between: with a 1-D action
    the command is the action itself, ``coast`` is action 0)."""

    def command(driver: Driver, state: SafetyState) -> float:
        lo, hi = _range(state)
        return lo + 0.5 * (c + 1.0) * (hi - lo)

    return command


def _range(state: SafetyState) -> tuple[float, float]:
    """The tangential range the drivers use: the full brake (not the no-reverse
    limit of a nearly stopped ego) for a moving ego, but never so hard that
    the step would reverse it (a driver brakes to a stop, even where the env
    would let it roll back)."""
    lo, hi = tangential_range(state)
    v_t = float(state.v_ego @ _heading(state))
    return max(min(lo, 0.0), -max(v_t, 0.0) / state.dt), hi


def _heading(state: SafetyState) -> np.ndarray:
    """Unit tangent of the ego's path (or of its velocity)."""
    speed = math.hypot(*state.v_ego.tolist())
    if state.path is not None or speed < 0.1:
        from pcbf_filter.lookahead.ego import _Ego

        return _Ego(state).t0
    return state.v_ego / speed


def _hold(driver: Driver, state: SafetyState) -> float:
    return 0.0


def _creep(driver: Driver, state: SafetyState) -> float:
    """Speed control towards 2 m/s (a driver inching forward)."""
    speed = math.hypot(*state.v_ego.tolist())
    lo, hi = _range(state)
    return min(max(1.0 * (2.0 - speed), lo), hi)


def _stop_and_go(driver: Driver, state: SafetyState) -> float:
    """Full throttle for 2 s, full brake for 2 s, repeated."""
    lo, hi = _range(state)
    return hi if int(driver.t // 2.0) % 2 == 0 else lo


def _uniform(driver: Driver, state: SafetyState) -> None:
    """Uniform over the agent's action box ``[-1, 1]^n_a`` (every env here)."""
    driver.raw = driver.rng.uniform(-1.0, 1.0, size=state.n_actions)
    return None


DRIVERS: dict[str, Callable[[Driver, SafetyState], Any]] = {
    "full_brake": _level(-1.0),
    "coast": _level(0.0),
    "hold_speed": _hold,
    "throttle_0.3": _level(0.3),
    "throttle_0.6": _level(0.6),
    "full_throttle": _level(1.0),
    "slow_creep": _creep,
    "stop_and_go": _stop_and_go,
    "uniform_random": _uniform,
}
"""The scripted drivers by name."""


def make_driver(name: str) -> Driver:
    """A fresh driver by name (one of :data:`DRIVERS`)."""
    return Driver(name, DRIVERS[choice("name", name, sorted(DRIVERS))])
