"""Where the RampMerge vehicles start: the initial-state distribution (a
contested merge, paper sec. 4.1) and the respawn of hosts that reach the
destination first."""

from __future__ import annotations

import math

__all__ = ["Spawning"]


class Spawning:
    """The initial state and host respawns of
    :class:`envs.ramp_merge.RampMergeEnv` (a mixin: it writes the env's
    vehicles, drawing from ``np_random``)."""

    def _arrival_times(self, s0: float, v0: float) -> tuple[float, float]:
        """Ego times to the merge point at full throttle and at constant speed [s]."""
        dist = self._s_merge - s0
        a = self.config.u_max
        t_ft = (-v0 + math.sqrt(v0 * v0 + 2.0 * a * dist)) / a
        return t_ft, dist / v0

    def _sample_start(self) -> None:
        """Draw the initial state (paper sec. 4.1).

        1. The ego's arc length and speed, uniform in ``ego_start_range`` and
           ``ego_speed_range``.
        2. A contested host (uniform index) reaches the merge point at a time
           uniform in ``[T_ft - w, T_cs + w]``: the ego's arrival times at full
           throttle and at constant speed (:meth:`_arrival_times`), widened by
           ``contest_window``.
        3. The other hosts behind and ahead of it, at gaps uniform in
           ``host_gap_range``; a host beyond the destination respawns.
        4. Up to 100 tries, until every host is farther than ``r_safe + 4`` m.
        """
        c, g, rng, k = self.config, self.geometry, self.np_random, self._k
        for _ in range(100):
            s0 = float(rng.uniform(*c.ego_start_range))
            v0 = float(rng.uniform(*c.ego_speed_range))
            x, y, tx, ty = g.point(s0)
            self._ex, self._ey, self._evx, self._evy = x, y, v0 * tx, v0 * ty
            t_ft, t_cs = self._arrival_times(s0, v0)
            w = c.contest_window
            t_host = float(rng.uniform(t_ft - w, t_cs + w))
            contested = int(rng.integers(k))
            gaps = rng.uniform(*c.host_gap_range, size=max(k - 1, 1))
            vh = self._v_host
            xs = [0.0] * k
            xs[contested] = g.x_merge - vh * t_host
            for j in range(contested + 1, k):  # behind the contested host
                xs[j] = xs[j - 1] - float(gaps[j - 1])
            for j in range(contested - 1, -1, -1):  # ahead of it
                xs[j] = xs[j + 1] + float(gaps[j])
            for j in range(k):
                self._hx[j], self._hy[j] = xs[j], 0.0
                self._hvx[j], self._hvy[j] = vh, 0.0
                self._hint[j] = 0.0
            for j in range(k):
                if xs[j] >= self._x_dest:
                    self._respawn(j)
            if self._min_distance() > c.r_safe + 4.0:
                break

    def _respawn(self, j: int) -> None:
        """Put host ``j`` back upstream with a random offset, behind the others."""
        c, g = self.config, self.geometry
        x = (
            g.x_merge
            - c.spawn_distance
            - float(self.np_random.uniform(0.0, c.spawn_offset))
        )
        others = [self._hx[i] for i in range(self._k) if i != j]
        if others:
            x = min(x, min(others) - float(self.np_random.uniform(*c.host_gap_range)))
        self._hx[j], self._hy[j] = x, 0.0
        self._hvx[j], self._hvy[j] = self._v_host, 0.0
        self._hint[j] = 0.0
