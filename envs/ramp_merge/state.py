"""Snapshots of a RampMerge env: :class:`RampMergeState` and the env's
``get_state`` / ``reset(options={"state": ...})`` / ``set_state``."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import as_finite_array, check_shape, instance, integer

__all__ = ["NOISE_BUFFER", "RampMergeState", "StateSnapshots"]

NOISE_BUFFER = 512  # steps of noise drawn per Generator call


@dataclass(frozen=True, eq=False)
class RampMergeState:
    """Full snapshot of a :class:`RampMergeEnv`, from :meth:`RampMergeEnv.get_state`.

    Plain, picklable data (numpy arrays and python scalars, all copies). Restore
    with ``env.reset(options={"state": state})``: the same actions then give
    bit-identical observations, rewards and infos.

    Attributes
    ----------
    n_hosts : int
    action_mode : {"longitudinal", "2d"}
        Structure of the env it came from; restoring into another raises.
    ego : ndarray, shape (4,), [m], [m/s]
        ``(x, y, vx, vy)``.
    hosts : ndarray, shape (n_hosts, 4), [m], [m/s]
        ``(x, y, vx, vy)`` per host.
    host_integrators : ndarray, shape (n_hosts,), [m]
        Integral of each host's speed error (its PI controller's state).
    steps : int
        Steps taken since the episode's ordinary reset.
    merged, collided : bool
        Episode flags (``info["merged"]``, ``info["collision"]``).
    rng_state : dict or None
        ``env.np_random.bit_generator.state``; None for a state without its
        noise stream (:meth:`without_stream`).
    noise : ndarray, shape (512, 2 + 2 n_hosts) or None, [m/s]
        The buffer of pre-drawn per-step velocity noises.
    noise_index : int
        Next unused row of ``noise``.
    """

    n_hosts: int
    action_mode: str
    ego: np.ndarray
    hosts: np.ndarray
    host_integrators: np.ndarray
    steps: int
    merged: bool
    collided: bool
    rng_state: dict[str, Any] | None
    noise: np.ndarray | None
    noise_index: int

    @property
    def has_stream(self) -> bool:
        """Whether the state carries its noise stream (RNG state and buffer)."""
        return self.rng_state is not None and self.noise is not None

    def without_stream(self) -> RampMergeState:
        """The vehicles and flags only: ~0.5 kB instead of 16 kB (one host) to
        32 kB (three) with the ``512 x (2 + 2 n_hosts)`` noise buffer.

        Such a state is restored with ``reset(seed=s, options={"state": ...})``:
        the noise stream then starts afresh from ``s``.
        """
        return dataclasses.replace(self, rng_state=None, noise=None, noise_index=0)


class StateSnapshots:
    """The snapshot methods of :class:`envs.ramp_merge.RampMergeEnv` (a mixin:
    they read and write the env's simulation state)."""

    def get_state(self, *, with_stream: bool = True) -> RampMergeState:
        """Snapshot of everything :meth:`step` depends on (a deep copy).

        Parameters
        ----------
        with_stream : bool, default True
            Include the noise stream (RNG state and the 512-step noise buffer) so
            that ``reset(options={"state": s})`` is exact; False gives
            :meth:`RampMergeState.without_stream` without copying the buffer.

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset`.
        """
        if not self._noise:
            raise gym.error.ResetNeeded("get_state: call reset() first")
        return RampMergeState(
            n_hosts=self._k,
            action_mode=self.config.action_mode,
            ego=np.array([self._ex, self._ey, self._evx, self._evy]),
            hosts=np.array([self._hx, self._hy, self._hvx, self._hvy]).T.copy(),
            host_integrators=np.array(self._hint),
            steps=self._steps,
            merged=self._merged,
            collided=self._collided,
            rng_state=(
                dict(copy.deepcopy(self.np_random.bit_generator.state))
                if with_stream
                else None
            ),
            noise=np.array(self._noise) if with_stream else None,
            noise_index=self._noise_i if with_stream else 0,
        )

    def _checked_state(self, options: dict[str, Any] | None) -> RampMergeState | None:
        """``options["state"]`` validated against this env, or None."""
        if options is None or "state" not in options:
            return None
        arg = 'options["state"]'
        state = instance(arg, options["state"], RampMergeState, "a RampMergeState")
        k, mode = self._k, self.config.action_mode
        if state.n_hosts != k or state.action_mode != mode:
            raise InvalidArgumentError(
                arg,
                f"saved from an env with n_hosts={state.n_hosts}, action_mode="
                f"{state.action_mode!r}; this env has n_hosts={k}, "
                f"action_mode={mode!r}",
            )
        for name, value, shape in (
            ("ego", state.ego, (4,)),
            ("hosts", state.hosts, (k, 4)),
            ("host_integrators", state.host_integrators, (k,)),
        ):
            check_shape(f"{arg}.{name}", as_finite_array(f"{arg}.{name}", value), shape)
        if state.has_stream:
            rng_state = cast(dict[str, Any], state.rng_state)
            bit_generator = type(self.np_random.bit_generator).__name__
            if rng_state.get("bit_generator") != bit_generator:
                raise InvalidArgumentError(
                    arg, f"rng_state must be the state of a {bit_generator}"
                )
            noise = as_finite_array(f"{arg}.noise", state.noise)
            check_shape(f"{arg}.noise", noise, (NOISE_BUFFER, 2 + 2 * k))
            integer(f"{arg}.noise_index", state.noise_index, low=0, high=NOISE_BUFFER)
        return state

    def _restore(
        self, state: RampMergeState, *, fresh_stream: bool
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if not (fresh_stream or state.has_stream):
            raise InvalidArgumentError(
                'options["state"]',
                "has no noise stream (saved without_stream()); pass seed= to "
                "start a fresh one",
            )
        self._ex, self._ey, self._evx, self._evy = (float(v) for v in state.ego)
        hosts = np.asarray(state.hosts, dtype=np.float64)
        self._hx, self._hy, self._hvx, self._hvy = (
            [float(v) for v in hosts[:, i]] for i in range(4)
        )
        self._hint = [float(v) for v in state.host_integrators]
        self._steps = int(state.steps)
        self._merged = bool(state.merged)
        self._collided = bool(state.collided)
        self._update_path()
        if fresh_stream:
            self._draw_noise()  # np_random was just seeded by super().reset
        else:
            self.np_random.bit_generator.state = copy.deepcopy(state.rng_state)
            self._noise = np.asarray(state.noise, dtype=np.float64).tolist()
            self._noise_i = int(state.noise_index)
        return self._observation(), self._info()

    def set_state(
        self, p_ego: Any, v_ego: Any, p_hosts: Any, v_hosts: Any
    ) -> np.ndarray:
        """Overwrite the vehicles' state (e.g. to replay a saved initial state).

        Call after :meth:`reset` (which seeds the noise). The hosts' PI integrators
        are reset; episode flags (collision, merged) are cleared.

        Parameters
        ----------
        p_ego, v_ego : array_like, shape (2,), [m], [m/s]
        p_hosts, v_hosts : array_like, shape (n_hosts, 2), [m], [m/s]

        Returns
        -------
        ndarray
            The observation of the new state.
        """
        k = self._k
        arrays = {}
        for name, value, shape in (
            ("p_ego", p_ego, (2,)),
            ("v_ego", v_ego, (2,)),
            ("p_hosts", p_hosts, (k, 2)),
            ("v_hosts", v_hosts, (k, 2)),
        ):
            arrays[name] = arr = as_finite_array(name, value)
            check_shape(name, arr, shape)
        self._ex, self._ey = (float(v) for v in arrays["p_ego"])
        self._evx, self._evy = (float(v) for v in arrays["v_ego"])
        self._hx = [float(v) for v in arrays["p_hosts"][:, 0]]
        self._hy = [float(v) for v in arrays["p_hosts"][:, 1]]
        self._hvx = [float(v) for v in arrays["v_hosts"][:, 0]]
        self._hvy = [float(v) for v in arrays["v_hosts"][:, 1]]
        self._hint = [0.0] * k
        self._collided = self._merged = False
        self._update_path()
        return self._observation()
