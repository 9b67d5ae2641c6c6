"""RampMerge: a fast pure-numpy ramp-merging environment (paper sec. 3.1, 4.1).

The ego drives a curved on-ramp that joins the host lane tangentially at the
merge point and must reach a destination after it while non-reactive human
drivers ("hosts") drive the lane. See ``docs/envs.md`` for the geometry and
the observation layout.

Dynamics (paper Eq. 1) for every vehicle: ``p' = v + eps``, ``v' = u``, with
``eps ~ N(mean, Sigma)`` the velocity noise. The env step ``dt`` holds ``u``
constant (zero-order hold) and integrates exactly, so the realized velocity change
over one step is exactly ``u dt``; the affine map ``u = M a + u0`` reported by
:meth:`RampMergeEnv.safety_state` is therefore exact.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces

from .._base import MergeEnv, checked_action, host_block_names
from .config import KMH, RampMergeConfig
from .safety import SafetyInterface
from .spawn import Spawning
from .state import NOISE_BUFFER, StateSnapshots

__all__ = ["RampMergeEnv"]


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def _chol2(cov: np.ndarray) -> tuple[float, float, float]:
    """Lower Cholesky factor (l00, l10, l11) of a 2x2 PSD matrix, PSD-safe."""
    a, b, d = float(cov[0, 0]), float(cov[1, 0]), float(cov[1, 1])
    l00 = math.sqrt(max(a, 0.0))
    l10 = b / l00 if l00 > 0 else 0.0
    l11 = math.sqrt(max(d - l10 * l10, 0.0))
    return l00, l10, l11


class RampMergeEnv(StateSnapshots, SafetyInterface, Spawning, MergeEnv):
    """Ramp merge with a curved on-ramp and non-reactive noisy hosts.

    Parameters
    ----------
    config : RampMergeConfig, optional
        Full configuration; keywords override its fields.
    render_mode : {"rgb_array"} or None
    **overrides
        Any :class:`RampMergeConfig` field. A misspelt name raises
        :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``).

    Notes
    -----
    Observation (float32, SI units, clipped to the declared Box): see
    :meth:`observation_names` and ``docs/envs.md``. Action: ``Box(-1, 1, (1,))``
    (longitudinal) or ``Box(-1, 1, (2,))`` (2d). Terminates on reaching the
    destination, on a collision (oriented-rectangle overlap) or off road; time
    truncation is left to the ``TimeLimit`` of ``gym.make`` (300 steps).
    """

    config_class = RampMergeConfig
    config: RampMergeConfig

    def _build(self) -> None:
        config = self.config
        self.geometry = g = config.geometry()
        self._two_d = config.action_mode == "2d"
        self._k = k = config.n_hosts
        self._n_a = n_a = 2 if self._two_d else 1
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_a,), dtype=np.float32)
        low, high = self._obs_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._obs_low = low.astype(np.float64)
        self._obs_high = high.astype(np.float64)

        c = config
        self._dt = c.dt
        self._half = 0.5 * (c.u_max - c.u_min)
        self._mid = 0.5 * (c.u_max + c.u_min)
        self._v_host = c.host_speed_kmh * KMH
        self._v_des = c.desired_speed_kmh * KMH
        self._s_merge = g.s_merge
        self._s_dest = g.s_dest
        self._x_dest = g.x_dest
        self._dist_scale = g.s_dest
        hn, en = c.host_noise_model, c.ego_noise_model
        self._host_mean = (float(hn.mean[0]), float(hn.mean[1]))
        self._host_chol = _chol2(hn.cov)
        self._ego_mean = (float(en.mean[0]), float(en.mean[1]))
        self._ego_chol = _chol2(en.cov)
        # Constant parts of every safety state, shared read-only by all of them.
        self._mean_ego, self._cov_ego = en.mean, en.cov
        self._mean_others = _frozen(np.tile(hn.mean, (k, 1)))
        self._cov_others = _frozen(np.tile(hn.cov, (k, 1, 1)))
        self._action_low = _frozen(np.full(n_a, -1.0))
        self._action_high = _frozen(np.full(n_a, 1.0))
        self._others_yield = _frozen(np.zeros(k, dtype=bool))  # non-reactive hosts
        self._footprint = (float(c.vehicle_length), float(c.vehicle_width))
        if self._two_d:
            self._M2d = _frozen(np.diag([self._half, c.u_lat_max]))
        # The ego's path as a polyline (straights by their ends, the arc every
        # 1.5 m); safety_state() hands out the part from the ego onwards.
        arc = np.arange(g.s_arc, g.s_merge, 1.5)
        knots = np.concatenate([[-50.0], arc, [g.s_merge, g.s_dest + 400.0]])
        self._path_s = knots
        self._path = _frozen(np.array([g.point(float(k))[:2] for k in knots]))
        self._canvas: Any = None
        self._reset_state_placeholders()

    # ------------------------------------------------------------------ spaces
    def _obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        g = self.geometry
        s_lo, s_hi = -200.0, g.s_dest + 200.0
        v_max = 60.0
        p_max = 400.0
        ego_lo = [
            s_lo,
            -50.0,
            -v_max,
            -v_max,
            g.s_merge - s_hi,
            g.s_dest - s_hi,
            -math.pi,
        ]
        ego_hi = [s_hi, 50.0, v_max, v_max, g.s_merge - s_lo, g.s_dest - s_lo, math.pi]
        host_lo = [-p_max, -p_max, -2 * v_max, -2 * v_max, 0.0]
        host_hi = [p_max, p_max, 2 * v_max, 2 * v_max, math.sqrt(2.0) * p_max]
        low = np.array(ego_lo + host_lo * self._k, dtype=np.float32)
        high = np.array(ego_hi + host_hi * self._k, dtype=np.float32)
        return low, high

    def observation_names(self) -> list[str]:
        """Name and unit of every observation entry, in order."""
        names = [
            "s [m] ego arc length along its path",
            "e [m] ego lateral offset from its path (left +)",
            "v_t [m/s] ego speed along the path tangent",
            "v_n [m/s] ego speed along the path normal (left +)",
            "s_merge - s [m] path distance to the merge point",
            "s_dest - s [m] path distance to the destination",
            "psi [rad] heading of the path tangent",
        ]
        for j in range(self._k):
            names += host_block_names(j)
        return names

    # ------------------------------------------------------------------- state
    def _reset_state_placeholders(self) -> None:
        k = self._k
        self._ex = self._ey = self._evx = self._evy = 0.0
        self._hx = [0.0] * k
        self._hy = [0.0] * k
        self._hvx = [0.0] * k
        self._hvy = [0.0] * k
        self._hint = [0.0] * k
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._collided = False
        self._merged = False
        self._steps = 0
        self._update_path()

    def _update_path(self) -> None:
        """Projection of the ego onto its path and the action map at this state."""
        s, e, tx, ty, kappa = self.geometry.project(self._ex, self._ey)
        self._s, self._e, self._tx, self._ty = s, e, tx, ty
        vt = self._evx * tx + self._evy * ty
        vn = -self._evx * ty + self._evy * tx
        self._vt, self._vn = vt, vn
        if self._two_d:
            self._u0x, self._u0y = self._mid, 0.0
            return
        c = self.config
        # Centripetal term plus PD on the lateral offset: the path follower.
        u_lat = kappa * vt * vt - c.path_kp * e - c.path_kd * vn
        self._u0x = tx * self._mid - ty * u_lat
        self._u0y = ty * self._mid + tx * u_lat

    def _draw_noise(self) -> None:
        """Refill the buffer of per-step noises (one Generator call per buffer)."""
        k = self._k
        z = self.np_random.standard_normal((NOISE_BUFFER, k + 1, 2))
        out = np.empty_like(z)
        (m0, m1), (a, b, d) = self._ego_mean, self._ego_chol
        out[:, 0, 0] = m0 + a * z[:, 0, 0]
        out[:, 0, 1] = m1 + b * z[:, 0, 0] + d * z[:, 0, 1]
        (m0, m1), (a, b, d) = self._host_mean, self._host_chol
        out[:, 1:, 0] = m0 + a * z[:, 1:, 0]
        out[:, 1:, 1] = m1 + b * z[:, 1:, 0] + d * z[:, 1:, 1]
        self._noise = out.reshape(NOISE_BUFFER, -1).tolist()
        self._noise_i = 0

    # -------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the initial distribution, or a saved state.

        Parameters
        ----------
        seed : int, optional
            Seeds ``np_random`` (initial state, respawns, velocity noise).
        options : dict, optional
            ``{"state": RampMergeState}`` restores a :meth:`get_state` snapshot
            instead of sampling. With ``seed=None`` the restore is exact (noise
            stream included); with a seed the vehicles, integrators, counters
            and flags are restored and the noise stream starts afresh from
            ``seed`` (needed for a state saved :meth:`RampMergeState.without_stream`).
        """
        state = self._checked_state(options)
        super().reset(seed=seed)
        if state is not None:
            return self._restore(state, fresh_stream=seed is not None)
        self._reset_state_placeholders()
        self._sample_start()
        self._update_path()
        self._draw_noise()
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = checked_action(action, self._n_a)
        # Out-of-range actions are clipped to the Box, as SB3 does for its policies.
        a = np.clip(a, -1.0, 1.0)
        if not self._two_d:
            # Brakes stop the car, they do not reverse it.
            a[0] = max(a[0], self._brake_limit())
        c, dt = self.config, self._dt
        ux, uy = self.ego_acceleration(a)
        if self._noise_i >= NOISE_BUFFER:
            self._draw_noise()
        eps = self._noise[self._noise_i]
        self._noise_i += 1

        hdt2 = 0.5 * dt * dt
        self._ex += (self._evx + eps[0]) * dt + ux * hdt2
        self._ey += (self._evy + eps[1]) * dt + uy * hdt2
        self._evx += ux * dt
        self._evy += uy * dt
        self._move_hosts(eps)
        self._steps += 1
        self._update_path()

        collision = self._collides()
        reached = self._s >= self._s_dest
        off_road = abs(self._e) > c.max_lateral_error
        if self._s >= self._s_merge and abs(self._e) < 0.5 * c.lane_width:
            self._merged = True
        if not (collision or reached):
            for j in range(self._k):
                if self._hx[j] >= self._x_dest:
                    self._respawn(j)
        self._collided = collision
        terminated = collision or reached or off_road
        reward = self._reward(collision)
        info = self._info()
        info["is_success"] = bool(reached and not collision)
        info["off_road"] = bool(off_road)
        return self._observation(), reward, bool(terminated), False, info

    def _move_hosts(self, eps: list[float]) -> None:
        """One step of the hosts: PI speed control along the lane (clipped to
        ``host_u_max``), lane keeping across it, velocity noise ``eps[2:]``."""
        c, dt = self.config, self._dt
        hdt2 = 0.5 * dt * dt
        vh, kp, ki, umax = self._v_host, c.host_kp, c.host_ki, c.host_u_max
        gain = c.host_lane_gain
        hx, hy, hvx, hvy, hint = self._hx, self._hy, self._hvx, self._hvy, self._hint
        for j in range(self._k):
            err = vh - hvx[j]
            hint[j] += err * dt
            ah = kp * err + ki * hint[j]
            ah = umax if ah > umax else (-umax if ah < -umax else ah)
            hx[j] += (hvx[j] + eps[2 + 2 * j]) * dt + ah * hdt2
            hy[j] += (hvy[j] + eps[3 + 2 * j]) * dt
            hvx[j] += ah * dt
            hvy[j] = -gain * hy[j]

    def _reward(self, collision: bool) -> float:
        """Paper app. C: weighted distance to the destination and speed error,
        minus ``collision_penalty`` on a collision."""
        c = self.config
        dist = math.hypot(self._x_dest - self._ex, self._ey) / self._dist_scale
        speed_err = abs(self._vt - self._v_des) / self._v_des
        reward = -(c.w_distance * dist + c.w_speed * speed_err)
        if collision:
            reward -= c.collision_penalty
        return float(reward)

    # ---------------------------------------------------------------- helpers
    def _min_distance(self) -> float:
        ex, ey = self._ex, self._ey
        return min(
            math.hypot(self._hx[j] - ex, self._hy[j] - ey) for j in range(self._k)
        )

    def _heading(self) -> tuple[float, float]:
        """Ego heading: its velocity direction, the path tangent when nearly still."""
        sp = math.hypot(self._evx, self._evy)
        if sp > 0.5:
            return self._evx / sp, self._evy / sp
        return self._tx, self._ty

    def _host_heading(self, j: int) -> tuple[float, float]:
        """Host ``j``'s heading: its velocity direction, ``(1, 0)`` when still."""
        sp = math.hypot(self._hvx[j], self._hvy[j])
        return (self._hvx[j] / sp, self._hvy[j] / sp) if sp > 1e-6 else (1.0, 0.0)

    def _collides(self) -> bool:
        """Oriented-rectangle overlap (separating axis test) of ego and any host."""
        c = self.config
        hl, hw = 0.5 * c.vehicle_length, 0.5 * c.vehicle_width
        reach = 2.0 * math.hypot(hl, hw)
        ec, es = self._heading()
        for j in range(self._k):
            dx, dy = self._hx[j] - self._ex, self._hy[j] - self._ey
            if dx * dx + dy * dy > reach * reach:
                continue
            hc, hs = self._host_heading(j)
            separated = False
            for ax, ay in ((ec, es), (-es, ec), (hc, hs), (-hs, hc)):
                r = (
                    hl * abs(ec * ax + es * ay)
                    + hw * abs(-es * ax + ec * ay)
                    + hl * abs(hc * ax + hs * ay)
                    + hw * abs(-hs * ax + hc * ay)
                )
                if abs(dx * ax + dy * ay) > r:
                    separated = True
                    break
            if not separated:
                return True
        return False

    def _observation(self) -> np.ndarray:
        ex, ey, evx, evy = self._ex, self._ey, self._evx, self._evy
        vals = [
            self._s,
            self._e,
            self._vt,
            self._vn,
            self._s_merge - self._s,
            self._s_dest - self._s,
            math.atan2(self._ty, self._tx),
        ]
        for j in range(self._k):
            dx, dy = self._hx[j] - ex, self._hy[j] - ey
            vals += [dx, dy, self._hvx[j] - evx, self._hvy[j] - evy, math.hypot(dx, dy)]
        obs = np.array(vals)
        np.clip(obs, self._obs_low, self._obs_high, out=obs)
        return obs.astype(np.float32)

    def _info(self) -> dict[str, Any]:
        info = self._safety_info(self._min_distance(), self._collided)
        info["merged"] = self._merged
        info["is_success"] = False
        return info

    def _frame(self) -> np.ndarray:
        from .._render import Canvas

        c = self.config
        if self._canvas is None:
            footprint = (c.vehicle_length, c.vehicle_width)
            self._canvas = Canvas(self.geometry, c.lane_width, footprint, c.r_safe)
        hosts = [
            (self._hx[j], self._hy[j], *self._host_heading(j)) for j in range(self._k)
        ]
        frame: np.ndarray = self._canvas.draw(
            (self._ex, self._ey, *self._heading()), hosts
        )
        return frame
