"""What the filter sees of SumoRampMerge-v0: the no-reverse limit, the ego's
path and the safety state."""

from __future__ import annotations

import numpy as np

from pcbf_filter.state import SafetyState

from .._base import no_reverse_action

__all__ = ["SafetyInterface"]


class SafetyInterface:
    """The filter's interface of :class:`envs.sumo.SumoRampMergeEnv` (a mixin:
    it reads the env's vehicles as last read from SUMO)."""

    def _brake_limit(self) -> float:
        """Smallest action this step: brakes stop the ego, never reverse it."""
        return no_reverse_action(self._v, self.config.dt, self._mid, self._half)

    def _path(self) -> np.ndarray:
        """:meth:`SumoRoad.ego_path` now, its lane change as long as it lasts
        at the current speed."""
        lc_len = max(self._v, 1.0) * self.config.lane_change_duration
        return self._geometry().ego_path(self._p, self._s, lc_len, self._lc_requested)

    def safety_state(self) -> SafetyState:
        """The filter's view of the current state.

        Ego and hosts are SUMO's (centres, velocity ``speed * heading``, host
        accelerations ``getAcceleration * heading``); the hosts are those of
        ``safety_hosts`` within ``sensor_range``, nearest first (their number
        changes as traffic moves). The action map is longitudinal along the
        ego's heading, ``M = t (u_max - u_min)/2``, ``u0 = t (u_max + u_min)/2``;
        ``action_low`` carries the no-reverse limit; ``path`` is the ego's
        route (:meth:`_path`); ``speed_max`` is ``ego_max_speed``; every host
        yields (SUMO drivers brake for a vehicle ahead in their lane);
        ``accel_spread`` is ``host_accel_spread``, ``others_speed_max`` each
        host's allowed speed (its lane's limit times its speed factor).
        """
        c, idx = self.config, self._safe_idx
        k = int(idx.size)
        t = self._h
        return SafetyState(
            p_ego=self._p,
            v_ego=self._v * t,
            p_others=self._hp[idx],
            v_others=self._hv[idx],
            action_matrix=(t * self._half)[:, None],
            action_offset=t * self._mid,
            action_low=np.array([self._brake_limit()]),
            action_high=np.array([1.0]),
            dt=c.dt,
            mean_ego=self._zero2,
            cov_ego=self._zero22,
            mean_others=np.tile(self._host_mean, (k, 1)),
            cov_others=np.tile(self._host_cov, (k, 1, 1)),
            accel_others=self._ha[idx],
            accel_spread=c.host_accel_spread,
            others_speed_max=self._hmax[idx],
            path=self._path(),
            speed_max=c.ego_max_speed,
            others_yield=np.ones(k, dtype=bool),
            footprint=(c.vehicle_length, c.vehicle_width),
        )
