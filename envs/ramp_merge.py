"""RampMerge: a fast pure-numpy ramp-merging environment (paper sec. 3.1, 4.1).

The ego drives a curved on-ramp that joins the host lane tangentially at the
merge point and must reach a destination after it while non-reactive human
drivers ("hosts") drive the lane. See ``docs/envs.md`` for the geometry, the
observation layout and the measured conflict shares.

Dynamics (paper Eq. 1) for every vehicle: ``p' = v + eps``, ``v' = u``, with
``eps ~ N(mean, Sigma)`` the velocity noise. The env step ``dt`` holds ``u``
constant (zero-order hold) and integrates exactly, so the realized velocity change
over one step is exactly ``u dt``; the affine map ``u = M a + u0`` reported by
:meth:`RampMergeEnv.safety_state` is therefore exact.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.state import SafetyState

from ._config import (
    ConfigMixin,
    make_config,
    pair,
    positive,
    vehicle_noises,
)
from ._geometry import RampGeometry

__all__ = [
    "RampMergeConfig",
    "RampMergeEnv",
    "RampMergeState",
    "conflict_shares",
    "hold_speed_action",
]

ActionMode = Literal["longitudinal", "2d"]

KMH = 1.0 / 3.6  # [m/s per km/h]


_NOISE_BUFFER = 512  # steps of noise drawn per Generator call


@dataclass(frozen=True, eq=False)
class RampMergeConfig(ConfigMixin):
    """Parameters of :class:`RampMergeEnv` (SI units unless the name says km/h).

    Parameters
    ----------
    dt : float, default 0.1, [s]
        Environment step (zero-order hold on the acceleration).
    u_min, u_max : float, default -6.0, 3.0, [m/s^2]
        Ego acceleration bounds along the path tangent (``u_min < 0 < u_max``);
        action ``-1`` maps to ``u_min`` and ``+1`` to ``u_max``.
    u_lat_max : float, default 3.0, [m/s^2]
        ``action_mode="2d"`` only: bound on ``|u_y|`` (``u_x`` uses u_min/u_max).
    host_speed_kmh : float, default 40.0, [km/h]
        Target speed of the hosts' PID speed controller (paper: 20, 30, 40).
    desired_speed_kmh : float, default 35.0, [km/h]
        Ego desired speed of the reward (paper app. C).
    n_hosts : int, default 1
        Number of host vehicles.
    action_mode : {"longitudinal", "2d"}, default "longitudinal"
        ``"longitudinal"``: 1-D action along the path tangent, lateral motion by
        a path-following controller. ``"2d"``: the action is ``(u_x, u_y)``.
    host_noise : NoiseModel, str, float or None, default None
        Hosts' velocity noise, see :func:`envs.noise_presets.resolve_noise`;
        ``None`` is isotropic with sigma ``DEFAULT_HOST_SIGMA`` = 0.25 m/s.
    ego_noise : NoiseModel, float or None, default None
        Ego velocity noise; ``None`` is isotropic with sigma 0.05 m/s, ``0.0``
        makes the ego deterministic.
    w_distance, w_speed : float, default 1.0, 1.0
        Reward weights of the normalised distance and speed errors.
    collision_penalty : float, default 100.0
        Subtracted once on a collision. Without it, ending the episode early by
        crashing would stop the negative per-step reward and pay off.
    r_safe : float, default 8.0, [m]
        Safety radius of ``info["cost"]``.
    ramp_radius : float, default 60.0, [m]
        Radius of the ramp's arc.
    ramp_angle_deg : float, default 30.0, [deg]
        Heading of the ramp's entry straight relative to the lane.
    ramp_entry_length : float, default 60.0, [m]
        Length of the entry straight before the arc.
    dest_after_merge : float, default 60.0, [m]
        Destination distance after the merge point.
    lane_width : float, default 3.6, [m]
        Drawn lane width (rendering only).
    vehicle_length, vehicle_width : float, default 4.5, 1.8, [m]
        Footprint (oriented rectangle) of every vehicle, for collisions.
    ego_speed_range : (float, float), default (8.0, 12.0), [m/s]
        Range of the ego's initial speed.
    ego_start_range : (float, float), default (0.0, 10.0), [m]
        Range of the ego's initial arc length.
    contest_window : float, default 1.5, [s]
        Initial states are drawn so the (contested) host reaches the merge point
        at a time uniform in ``[T_ft - w, T_cs + w]``, where ``T_ft``/``T_cs`` are
        the ego's arrival times at full throttle / at constant speed.
    host_gap_range : (float, float), default (20.0, 40.0), [m]
        Gaps between consecutive hosts (``n_hosts > 1``) and on respawn.
    spawn_distance : float, default 100.0, [m]
        A host that reaches the destination before the ego respawns this far
        upstream of the merge point, plus a uniform offset in [0, spawn_offset].
    spawn_offset : float, default 40.0, [m]
    host_kp, host_ki : float, default 1.0, 0.1
        Hosts' PI speed controller gains [1/s], [1/s^2].
    host_u_max : float, default 3.0, [m/s^2]
        Bound on the hosts' acceleration.
    host_lane_gain : float, default 0.5, [1/s]
        Hosts' lateral lane keeping (``v_y = -gain * y``).
    path_kp, path_kd : float, default 4.0, 4.0
        Ego path follower gains [1/s^2], [1/s] (longitudinal mode).
    max_lateral_error : float, default 10.0, [m]
        Terminates (off road) when the ego is farther from its path
        (reachable only in ``"2d"`` mode).
    """

    dt: float = 0.1
    u_min: float = -6.0
    u_max: float = 3.0
    u_lat_max: float = 3.0
    host_speed_kmh: float = 40.0
    desired_speed_kmh: float = 35.0
    n_hosts: int = 1
    action_mode: ActionMode = "longitudinal"
    host_noise: Any = None
    ego_noise: Any = None
    w_distance: float = 1.0
    w_speed: float = 1.0
    collision_penalty: float = 100.0
    r_safe: float = 8.0
    ramp_radius: float = 60.0
    ramp_angle_deg: float = 30.0
    ramp_entry_length: float = 60.0
    dest_after_merge: float = 60.0
    lane_width: float = 3.6
    vehicle_length: float = 4.5
    vehicle_width: float = 1.8
    ego_speed_range: tuple[float, float] = (8.0, 12.0)
    ego_start_range: tuple[float, float] = (0.0, 10.0)
    contest_window: float = 1.5
    host_gap_range: tuple[float, float] = (20.0, 40.0)
    spawn_distance: float = 100.0
    spawn_offset: float = 40.0
    host_kp: float = 1.0
    host_ki: float = 0.1
    host_u_max: float = 3.0
    host_lane_gain: float = 0.5
    path_kp: float = 4.0
    path_kd: float = 4.0
    max_lateral_error: float = 10.0
    # Resolved noise models (derived in __post_init__, not constructor arguments).
    host_noise_model: NoiseModel = field(init=False, repr=False)
    ego_noise_model: NoiseModel = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in (
            "dt",
            "u_max",
            "u_lat_max",
            "host_speed_kmh",
            "desired_speed_kmh",
            "ramp_radius",
            "ramp_angle_deg",
            "ramp_entry_length",
            "dest_after_merge",
            "lane_width",
            "vehicle_length",
            "vehicle_width",
            "host_kp",
            "host_u_max",
            "host_lane_gain",
            "path_kp",
            "path_kd",
            "max_lateral_error",
        ):
            self._put(name, positive(name, getattr(self, name)))
        for name in (
            "w_distance",
            "w_speed",
            "collision_penalty",
            "r_safe",
            "contest_window",
            "spawn_distance",
            "spawn_offset",
            "host_ki",
        ):
            self._put(name, positive(name, getattr(self, name), allow_zero=True))
        try:
            u_min = float(self.u_min)
        except (TypeError, ValueError):
            raise TypeError(f"u_min: expected a number, got {self.u_min!r}") from None
        if not math.isfinite(u_min) or u_min >= 0:
            raise InvalidArgumentError(
                "u_min", f"must be finite and < 0, got {self.u_min!r}"
            )
        self._put("u_min", u_min)
        if self.ramp_angle_deg >= 80.0:
            raise InvalidArgumentError(
                "ramp_angle_deg", f"must be < 80 deg, got {self.ramp_angle_deg}"
            )
        if isinstance(self.n_hosts, bool) or not isinstance(
            self.n_hosts, (int, np.integer)
        ):
            raise TypeError(
                f"n_hosts: expected an int, got {type(self.n_hosts).__name__}"
            )
        if not 1 <= int(self.n_hosts) <= 16:
            raise InvalidArgumentError(
                "n_hosts", f"must be in [1, 16], got {self.n_hosts}"
            )
        self._put("n_hosts", int(self.n_hosts))
        if self.action_mode not in ("longitudinal", "2d"):
            raise InvalidArgumentError(
                "action_mode",
                f"must be 'longitudinal' or '2d', got {self.action_mode!r}",
            )
        self._put("ego_speed_range", pair("ego_speed_range", self.ego_speed_range, 0.1))
        self._put("ego_start_range", pair("ego_start_range", self.ego_start_range))
        self._put("host_gap_range", pair("host_gap_range", self.host_gap_range))
        merge_s = self.ramp_entry_length + self.ramp_radius * math.radians(
            self.ramp_angle_deg
        )
        if self.ego_start_range[1] >= merge_s:
            raise InvalidArgumentError(
                "ego_start_range", "the ego must start before the merge point"
            )
        if self.host_gap_range[0] < self.vehicle_length:
            raise InvalidArgumentError(
                "host_gap_range", "the smallest gap must exceed vehicle_length"
            )
        host_model, ego_model = vehicle_noises(self.host_noise, self.ego_noise)
        self._put("host_noise_model", host_model)
        self._put("ego_noise_model", ego_model)

    def geometry(self) -> RampGeometry:
        """The road described by this config."""
        return RampGeometry(
            radius=self.ramp_radius,
            theta0=math.radians(self.ramp_angle_deg),
            entry_length=self.ramp_entry_length,
            dest_after_merge=self.dest_after_merge,
        )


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


class RampMergeEnv(gym.Env):
    """Ramp merge with a curved on-ramp and non-reactive noisy hosts.

    Parameters
    ----------
    config : RampMergeConfig, optional
        Full configuration; keywords override its fields.
    render_mode : {"rgb_array"} or None
    **overrides
        Any :class:`RampMergeConfig` field. A misspelt name raises ``TypeError``.

    Notes
    -----
    Observation (float32, SI units, clipped to the declared Box): see
    :meth:`observation_names` and ``docs/envs.md``. Action: ``Box(-1, 1, (1,))``
    (longitudinal) or ``Box(-1, 1, (2,))`` (2d). Terminates on reaching the
    destination, on a collision (oriented-rectangle overlap) or off road; time
    truncation is left to the ``TimeLimit`` of ``gym.make`` (300 steps).
    """

    metadata = {  # noqa: RUF012  (gymnasium declares it an instance attribute)
        "render_modes": ["rgb_array"],
        "render_fps": 10,
    }

    def __init__(
        self,
        config: RampMergeConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        config = make_config(RampMergeConfig, config, overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidArgumentError(
                "render_mode", f"must be None or 'rgb_array', got {render_mode!r}"
            )
        self.config = config
        self.render_mode = render_mode
        self.geometry = g = config.geometry()
        self._two_d = config.action_mode == "2d"
        self._k = k = config.n_hosts
        n_a = 2 if self._two_d else 1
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
            names += [
                f"host{j} dx [m] host x - ego x",
                f"host{j} dy [m] host y - ego y",
                f"host{j} dvx [m/s] host vx - ego vx",
                f"host{j} dvy [m/s] host vy - ego vy",
                f"host{j} d [m] centre distance",
            ]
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
        z = self.np_random.standard_normal((_NOISE_BUFFER, k + 1, 2))
        out = np.empty_like(z)
        (m0, m1), (a, b, d) = self._ego_mean, self._ego_chol
        out[:, 0, 0] = m0 + a * z[:, 0, 0]
        out[:, 0, 1] = m1 + b * z[:, 0, 0] + d * z[:, 0, 1]
        (m0, m1), (a, b, d) = self._host_mean, self._host_chol
        out[:, 1:, 0] = m0 + a * z[:, 1:, 0]
        out[:, 1:, 1] = m1 + b * z[:, 1:, 0] + d * z[:, 1:, 1]
        self._noise = out.reshape(_NOISE_BUFFER, -1).tolist()
        self._noise_i = 0

    def _arrival_times(self, s0: float, v0: float) -> tuple[float, float]:
        """Ego times to the merge point at full throttle and at constant speed [s]."""
        dist = self._s_merge - s0
        a = self.config.u_max
        t_ft = (-v0 + math.sqrt(v0 * v0 + 2.0 * a * dist)) / a
        return t_ft, dist / v0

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
        c, g, rng, k = self.config, self.geometry, self.np_random, self._k
        self._reset_state_placeholders()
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
        self._update_path()
        self._draw_noise()
        return self._observation(), self._info()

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
        k = self._k
        return RampMergeState(
            n_hosts=k,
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
        state = options["state"]
        if not isinstance(state, RampMergeState):
            raise TypeError(
                f"{arg}: expected a RampMergeState, got {type(state).__name__}"
            )
        k = self._k
        if state.n_hosts != k or state.action_mode != self.config.action_mode:
            raise InvalidArgumentError(
                arg,
                f"saved from an env with n_hosts={state.n_hosts}, action_mode="
                f"{state.action_mode!r}; this env has n_hosts={k}, "
                f"action_mode={self.config.action_mode!r}",
            )
        for name, value, shape in (
            ("ego", state.ego, (4,)),
            ("hosts", state.hosts, (k, 4)),
            ("host_integrators", state.host_integrators, (k,)),
        ):
            arr = np.asarray(value)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise InvalidArgumentError(
                    arg, f"{name} must be finite with shape {shape}, got {arr.shape}"
                )
        if state.has_stream:
            assert state.rng_state is not None  # for mypy: has_stream checked it
            bit_generator = type(self.np_random.bit_generator).__name__
            if state.rng_state.get("bit_generator") != bit_generator:
                raise InvalidArgumentError(
                    arg, f"rng_state must be the state of a {bit_generator}"
                )
            noise = np.asarray(state.noise)
            if noise.shape != (_NOISE_BUFFER, 2 + 2 * k):
                raise InvalidArgumentError(
                    arg, f"noise must have shape {(_NOISE_BUFFER, 2 + 2 * k)}"
                )
            if not 0 <= int(state.noise_index) <= _NOISE_BUFFER:
                raise InvalidArgumentError(
                    arg, f"noise_index must be in [0, {_NOISE_BUFFER}]"
                )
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
            assert state.rng_state is not None  # has_stream, checked above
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
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != shape:
                raise InvalidArgumentError(
                    name, f"expected shape {shape}, got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise InvalidArgumentError(name, "must be finite")
            arrays[name] = arr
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

    def _brake_limit(self) -> float:
        """Smallest longitudinal action this step: braking may bring the speed
        along the path to zero within the step, not below (no reversing)."""
        v_t = max(self._evx * self._tx + self._evy * self._ty, 0.0)
        low = (-v_t / self._dt - self._mid) / self._half
        return -1.0 if low < -1.0 else (1.0 if low > 1.0 else low)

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

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != self.action_space.shape:
            raise InvalidArgumentError(
                "action", f"expected shape {self.action_space.shape}, got {a.shape}"
            )
        if not (math.isfinite(a[0]) and math.isfinite(a[-1])):
            raise InvalidArgumentError("action", "must be finite")
        # Out-of-range actions are clipped to the Box, as SB3 does for its policies.
        a = np.clip(a, -1.0, 1.0)
        if not self._two_d:
            # Brakes stop the car, they do not reverse it.
            a[0] = max(a[0], self._brake_limit())
        c, dt = self.config, self._dt
        ux, uy = self.ego_acceleration(a)
        if self._noise_i >= _NOISE_BUFFER:
            self._draw_noise()
        eps = self._noise[self._noise_i]
        self._noise_i += 1

        hdt2 = 0.5 * dt * dt
        self._ex += (self._evx + eps[0]) * dt + ux * hdt2
        self._ey += (self._evy + eps[1]) * dt + uy * hdt2
        self._evx += ux * dt
        self._evy += uy * dt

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
        self._steps += 1
        self._update_path()

        collision = self._collides()
        reached = self._s >= self._s_dest
        off_road = abs(self._e) > c.max_lateral_error
        if self._s >= self._s_merge and abs(self._e) < 0.5 * c.lane_width:
            self._merged = True
        if not (collision or reached):
            for j in range(self._k):
                if hx[j] >= self._x_dest:
                    self._respawn(j)
        self._collided = collision
        terminated = collision or reached or off_road

        dist = math.hypot(self._x_dest - self._ex, self._ey) / self._dist_scale
        speed_err = abs(self._vt - self._v_des) / self._v_des
        reward = -(c.w_distance * dist + c.w_speed * speed_err)
        if collision:
            reward -= c.collision_penalty
        info = self._info()
        info["is_success"] = bool(reached and not collision)
        info["off_road"] = bool(off_road)
        return self._observation(), float(reward), bool(terminated), False, info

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
            sp = math.hypot(self._hvx[j], self._hvy[j])
            hc, hs = (self._hvx[j] / sp, self._hvy[j] / sp) if sp > 1e-6 else (1.0, 0.0)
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
        d = self._min_distance()
        return {
            "cost": 1.0 if d < self.config.r_safe else 0.0,
            "min_distance": d,
            "collision": self._collided,
            "merged": self._merged,
            "is_success": False,
        }

    # ----------------------------------------------------------- interfaces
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

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without render_mode; pass render_mode='rgb_array'"
            )
            return None
        from ._render import Canvas

        c = self.config
        if self._canvas is None:
            self._canvas = Canvas(self.geometry, c.lane_width)
        hosts = []
        for j in range(self._k):
            sp = math.hypot(self._hvx[j], self._hvy[j])
            hc, hs = (self._hvx[j] / sp, self._hvy[j] / sp) if sp > 1e-6 else (1.0, 0.0)
            hosts.append((self._hx[j], self._hy[j], hc, hs))
        ec, es = self._heading()
        frame: np.ndarray = self._canvas.draw(
            (self._ex, self._ey, ec, es),
            hosts,
            c.vehicle_length,
            c.vehicle_width,
            c.r_safe,
        )
        return frame


def hold_speed_action(config: RampMergeConfig) -> float:
    """Longitudinal action with zero tangential acceleration ("constant speed")."""
    return -(config.u_max + config.u_min) / (config.u_max - config.u_min)


def conflict_shares(
    env: gym.Env[Any, Any], policy: str = "full_throttle", n_seeds: int = 200
) -> dict[str, float]:
    """How often a fixed policy collides / enters R_safe, over seeds ``0..n_seeds-1``.

    Parameters
    ----------
    env : gym.Env
        A RampMerge env, possibly wrapped (e.g. by the PCBF filter); episodes end
        on termination or truncation, or after 300 steps.
    policy : {"full_throttle", "constant_speed"}
        Action ``+1``, or :func:`hold_speed_action` (lateral component 0 in 2d).
    n_seeds : int

    Returns
    -------
    dict
        ``collision_share`` and ``near_share`` (episodes with a collision / with
        a centre distance below r_safe), ``violation_step_rate`` (share of steps
        with ``info["cost"] == 1``), ``success_share``, ``episodes``, ``steps``.
    """
    base = env.unwrapped
    if not isinstance(base, RampMergeEnv):
        raise TypeError(f"env: expected a RampMerge env, got {type(base).__name__}")
    if policy not in ("full_throttle", "constant_speed"):
        raise InvalidArgumentError("policy", f"unknown policy {policy!r}")
    if int(n_seeds) < 1:
        raise InvalidArgumentError("n_seeds", f"must be >= 1, got {n_seeds}")
    action = np.zeros(base.action_space.shape or (1,), dtype=np.float32)
    action[0] = 1.0 if policy == "full_throttle" else hold_speed_action(base.config)
    r_safe = base.config.r_safe
    collisions = near = successes = steps = violations = 0
    for seed in range(int(n_seeds)):
        _, info = env.reset(seed=seed)
        min_d, collided = info["min_distance"], False
        for _ in range(300):
            _, _, term, trunc, info = env.step(action)
            steps += 1
            violations += info["cost"]
            min_d = min(min_d, info["min_distance"])
            collided |= info["collision"]
            if term or trunc:
                break
        collisions += collided
        near += min_d < r_safe
        successes += info["is_success"]
    n = int(n_seeds)
    return {
        "collision_share": collisions / n,
        "near_share": near / n,
        "violation_step_rate": violations / steps,
        "success_share": successes / n,
        "episodes": n,
        "steps": steps,
    }
