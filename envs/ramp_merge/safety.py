"""What the filter sees of a RampMerge env: the action map ``u = M a + u0``
(exact over one step, see :mod:`envs.ramp_merge.env`) and the safety state."""

from __future__ import annotations

from typing import Any

import numpy as np

from pcbf_filter.state import SafetyState

from .._base import no_reverse_action

__all__ = ["SafetyInterface"]


class SafetyInterface:
    """The filter's interface of :class:`envs.ramp_merge.RampMergeEnv` (a
    mixin: it reads the env's simulation state)."""

    def _brake_limit(self) -> float:
        """Smallest longitudinal action this step: braking may bring the speed
        along the path to zero within the step, not below (no reversing)."""
        v_t = max(self._evx * self._tx + self._evy * self._ty, 0.0)
        return no_reverse_action(v_t, self._dt, self._mid, self._half)

    def ego_acceleration(self, action: Any) -> tuple[float, float]:
        """Acceleration ``u = M a + u0`` [m/s^2] the next step applies to ``action``.

        ``action`` must already lie in the action Box.
        """
        if self._two_d:
            return (
                self._mid + self._half * float(action[0]),
                self.config.u_lat_max * float(action[1]),
            )
        lon = self._half * float(action[0])
        return self._u0x + self._tx * lon, self._u0y + self._ty * lon

    def action_map(self) -> tuple[np.ndarray, np.ndarray]:
        """``(M, u0)`` with ``u = M a + u0`` exact for the next step.

        Returns
        -------
        M : ndarray, shape (2, n_a), [m/s^2 per action unit]
        u0 : ndarray, shape (2,), [m/s^2]
        """
        u0 = np.array([self._u0x, self._u0y])
        if self._two_d:
            return self._M2d.copy(), u0
        return np.array([[self._tx * self._half], [self._ty * self._half]]), u0

    def safety_state(self) -> SafetyState:
        """The current state for the probabilistic CBF filter.

        Built with :meth:`SafetyState.unchecked`: the simulation state is finite
        by construction (actions and :meth:`set_state` inputs are checked), and
        the per-step values are views of one fresh array, so the state is a
        snapshot; the tests run every state through the checked constructor.
        """
        k = self._k
        head = [self._ex, self._ey, self._evx, self._evy, self._u0x, self._u0y]
        tail = (
            []
            if self._two_d
            else [self._tx * self._half, self._ty * self._half, self._brake_limit()]
        )
        buf = np.array(
            head
            + self._hx
            + self._hy
            + self._hvx
            + self._hvy
            + self._host_accels()
            + [0.0] * k
            + tail
        )
        buf.flags.writeable = False  # before any view is taken: views inherit it
        if self._two_d:
            M, low = self._M2d, self._action_low
        else:
            M, low = buf[6 + 6 * k : 8 + 6 * k, None], buf[8 + 6 * k :]
        hosts = buf[6 : 6 + 6 * k].reshape(6, k)
        # The path from the knot behind the ego (a read-only view).
        i0 = max(int(np.searchsorted(self._path_s, self._s)) - 1, 0)
        return SafetyState.unchecked(
            p_ego=buf[0:2],
            v_ego=buf[2:4],
            p_others=hosts[0:2].T,
            v_others=hosts[2:4].T,
            action_matrix=M,
            action_offset=buf[4:6],
            action_low=low,
            action_high=self._action_high,
            dt=self._dt,
            mean_ego=self._mean_ego,
            cov_ego=self._cov_ego,
            mean_others=self._mean_others,
            cov_others=self._cov_others,
            accel_others=hosts[4:6].T,
            path=self._path[i0:],
            others_yield=self._others_yield,
            footprint=self._footprint,
        )

    def _host_accels(self) -> list[float]:
        """Each host's acceleration along the lane [m/s^2] over the next step:
        its PI speed controller's output, as :meth:`step` will compute it
        (across the lane the hosts keep a velocity law, ``v_y = -gain y``)."""
        c, vh, dt = self.config, self._v_host, self._dt
        umax = c.host_u_max
        out = []
        for j in range(self._k):
            err = vh - self._hvx[j]
            ah = c.host_kp * err + c.host_ki * (self._hint[j] + err * dt)
            out.append(umax if ah > umax else (-umax if ah < -umax else ah))
        return out
