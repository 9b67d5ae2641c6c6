"""The parameters of the RampMerge envs (:class:`RampMergeConfig`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import choice, integer, positive_scalar, real, real_pair

from .._config import ConfigMixin, vehicle_noises
from .._geometry import RampGeometry

__all__ = ["KMH", "ActionMode", "RampMergeConfig"]

ActionMode = Literal["longitudinal", "2d"]

KMH = 1.0 / 3.6  # [m/s per km/h]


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
        self._each(positive_scalar, _POSITIVE)
        self._each(positive_scalar, _NON_NEGATIVE, allow_zero=True)
        self._put("u_min", real("u_min", self.u_min, high=0.0, high_open=True))
        real("ramp_angle_deg", self.ramp_angle_deg, high=80.0, high_open=True)
        self._put("n_hosts", integer("n_hosts", self.n_hosts, low=1, high=16))
        choice("action_mode", self.action_mode, ("longitudinal", "2d"))
        self._put(
            "ego_speed_range",
            real_pair("ego_speed_range", self.ego_speed_range, low=0.1),
        )
        self._each(real_pair, ("ego_start_range", "host_gap_range"), low=0.0)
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


#: Fields that must be > 0 and those that must be >= 0.
_POSITIVE = (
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
)
_NON_NEGATIVE = (
    "w_distance",
    "w_speed",
    "collision_penalty",
    "r_safe",
    "contest_window",
    "spawn_distance",
    "spawn_offset",
    "host_ki",
)
