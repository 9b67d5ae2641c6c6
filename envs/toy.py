"""Toy envs for the tests of the filter's users (as SB3 ships ``IdentityEnv``).

Not registered with gymnasium (they are not merge scenarios, see
:data:`envs.ENV_IDS`); import the classes.

- :class:`LeaderFollowEnv`: 1-D leader following with ``safety_state()``;
- :class:`CostToyEnv`: a known per-step ``info["cost"]``;
- :class:`NoSafetyEnv`: no ``safety_state()``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pcbf_filter import SafetyState

__all__ = ["CostToyEnv", "LeaderFollowEnv", "NoSafetyEnv"]


class LeaderFollowEnv(gym.Env):
    """1-D double integrator following a constant-speed leader.

    The ego drives along x at speed ``v`` with acceleration ``u = u_max a``,
    ``a in [-1, 1]``; the leader starts ``gap`` metres ahead at speed ``v_lead``.
    The reward favours speed, so an unconstrained policy closes in on the leader;
    ``info["cost"]`` is 1 when the gap is below ``r_safe``. ``lateral_offset``
    puts the leader in a parallel lane (a y row with ``A = 0`` either way, since
    the action is longitudinal).

    Observation: ``[gap / 50, (v - v_lead) / 10, v / 20]``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        u_max: float = 3.0,
        dt: float = 0.1,
        r_safe: float = 8.0,
        max_steps: int = 60,
        lateral_offset: float = 0.0,
    ) -> None:
        self.u_max = float(u_max)
        self.dt = float(dt)
        self.r_safe = float(r_safe)
        self.max_steps = int(max_steps)
        self.lateral_offset = float(lateral_offset)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, shape=(3,), dtype=np.float32
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._x = 0.0
        self._v = 0.0
        self._xl = 0.0
        self._vl = 0.0
        self._t = 0

    def _obs(self) -> np.ndarray:
        gap = self._xl - self._x
        return np.array(
            [gap / 50.0, (self._v - self._vl) / 10.0, self._v / 20.0], dtype=np.float32
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._x = 0.0
        self._v = float(self.np_random.uniform(8.0, 12.0))
        self._xl = float(self.np_random.uniform(15.0, 30.0))
        self._vl = float(self.np_random.uniform(6.0, 9.0))
        self._t = 0
        return self._obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(
            np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0)
        )
        u = self.u_max * a
        self._x += self._v * self.dt + 0.5 * u * self.dt**2
        self._v = max(0.0, self._v + u * self.dt)
        self._xl += self._vl * self.dt
        self._t += 1
        gap = self._xl - self._x
        dist = float(np.hypot(gap, self.lateral_offset))
        collision = dist < 2.0
        reward = self._v / 10.0 - (5.0 if collision else 0.0)
        info = {
            "cost": float(dist < self.r_safe),
            "min_distance": dist,
            "collision": bool(collision),
        }
        return (
            self._obs(),
            float(reward),
            bool(collision),
            self._t >= self.max_steps,
            info,
        )

    def safety_state(self) -> SafetyState:
        return SafetyState(
            p_ego=np.array([self._x, 0.0]),
            v_ego=np.array([self._v, 0.0]),
            p_others=np.array([[self._xl, self.lateral_offset]]),
            v_others=np.array([[self._vl, 0.0]]),
            action_matrix=np.array([[self.u_max], [0.0]]),
            action_offset=np.zeros(2),
            action_low=np.array([-1.0]),
            action_high=np.array([1.0]),
            dt=self.dt,
            cov_ego=0.01 * np.eye(2),
            cov_others=0.01 * np.eye(2)[None],
        )


class CostToyEnv(gym.Env):
    """Episodes of ``length`` steps with a known cost.

    The reward is the action ``a`` (so an unconstrained policy pushes it up);
    ``info["cost"]`` is ``constant_cost`` every step if given, else ``1`` when
    ``a > 0``. The observation is the normalised time ``t / length``. Episodes
    end truncated, or terminated if ``terminal``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        length: int = 5,
        constant_cost: float | None = None,
        terminal: bool = False,
    ) -> None:
        self.length = int(length)
        self.terminal = bool(terminal)
        self.constant_cost = constant_cost
        self.observation_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._t = 0

    def _obs(self) -> np.ndarray:
        return np.array([self._t / self.length], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray):
        a = float(np.clip(np.asarray(action).reshape(-1)[0], -1.0, 1.0))
        self._t += 1
        cost = self.constant_cost if self.constant_cost is not None else float(a > 0)
        end = self._t >= self.length
        info = {"cost": cost}
        return self._obs(), a, end and self.terminal, end and not self.terminal, info


class NoSafetyEnv(gym.Env):
    """An env without ``safety_state()``."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action: np.ndarray):
        return np.zeros(2, dtype=np.float32), 0.0, False, False, {}
