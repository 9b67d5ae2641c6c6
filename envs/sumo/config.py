"""The parameters of SumoRampMerge-v0 (:class:`SumoRampMergeConfig`) and the
SUMO demand (vehicle types, routes, flows) they give."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Literal

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import choice, integer, positive_scalar, real, real_pair

from .._config import ConfigMixin, real_sequence
from ..noise_presets import resolve_noise

__all__ = [
    "KMH",
    "MEASURED_ACCEL_SPREAD",
    "SumoRampMergeConfig",
    "routes_xml",
    "sumo_options",
]

KMH = 1.0 / 3.6
_LANE_LIMIT = 16.67  # [m/s] speed limit of every lane (ramp.edg.xml)
_X_END = 250.0  # [m] end of the main road (ramp.nod.xml)


@dataclass(frozen=True, eq=False)
class SumoRampMergeConfig(ConfigMixin):
    """Parameters of :class:`SumoRampMergeEnv` (SI units unless the name says).

    Parameters
    ----------
    dt : float, default 0.1, [s]
        Control step = SUMO's ``--step-length``.
    u_min, u_max : float, default -6.0, 3.0, [m/s^2]
        Ego acceleration for actions -1 and +1 (RampMerge-v0's).
    desired_speed_kmh : float, default 50.0, [km/h]
        Ego speed the reward asks for.
    ego_max_speed : float, default 30.0, [m/s]
        Cap on the ego's speed (``SafetyState.speed_max``).
    ego_start_range : (float, float), default (0.0, 10.0), [m]
        Ego centre's initial arc length on the ramp.
    ego_speed_range : (float, float), default (8.0, 12.0), [m/s]
        Ego's initial speed.
    host_speed_kmh : float, default 50.0, [km/h]
        Mean desired speed of the hosts (their speed factor's mean times the
        60 km/h limit).
    host_speed_dev : float, default 0.1
        Standard deviation of the hosts' speed factor (relative; cut at
        +-2 sd).
    host_flow_vph : (float, float), default (900.0, 450.0), [veh/h]
        Poisson inflow on the right and on the left main lane.
    host_flow_scale : (float, float), default (0.75, 1.25)
        Each episode scales both flows by a factor uniform in this range
        (SUMO's ``--scale``).
    car_follow_model : {"Krauss", "IDM"}, default "Krauss"
        Hosts' SUMO car-following model.
    host_sigma : float, default 0.5
        Krauss driver imperfection (random braking) in [0, 1]; unused by IDM.
    host_noise : NoiseModel, str, float or None, default None
        The hosts' velocity noise ``safety_state()`` reports, see
        :func:`envs.noise_presets.resolve_noise`; ``None`` is isotropic 0.25 m/s
        (it covers the one-step prediction error of the Krauss hosts, see
        docs/sumo.md). SUMO's hosts are random by their own models; this
        model is what the filter assumes.
    host_accel_spread : float or None, default None, [m/s^2]
        ``safety_state().accel_spread``: how much harder than they report the
        hosts may accelerate along their lane in the next seconds. ``None``:
        the bound measured for ``car_follow_model``
        (:data:`MEASURED_ACCEL_SPREAD`); ``0`` counts on the reported
        accelerations.
    merge_offset : float, default 30.0, [m]
        Distance into the acceleration lane where the ego's lane change starts.
    lane_change_duration : float, default 2.0, [s]
        Duration of every lane change (SUMO's ``--lanechange.duration``).
    dest_after_merge : float, default 90.0, [m]
        Destination distance after the lane change's start, along the road.
    r_safe : float, default 8.0, [m]
        Radius of ``info["cost"]``.
    safety_hosts : {"target_lane", "all"}, default "target_lane"
        Hosts that ``info["cost"]``, ``info["min_distance"]`` and
        ``safety_state()`` count: those within one lane width of the right main
        lane's centre (in it, or changing into or out of it), or every host.
        A host driving in the left lane is 3.5 m beside the right lane and
        7 m beside the acceleration lane, inside ``r_safe`` whenever it passes,
        which no longitudinal control can prevent.
    sensor_range : float, default 100.0, [m]
        Hosts farther from the ego (centre distance) are not seen.
    n_obs_hosts : int, default 4
        Host blocks in the observation (nearest first, any lane).
    warmup_range : (float, float), default (25.0, 35.0), [s]
        SUMO runs this long (uniform) before the ego enters, so the main road
        holds traffic.
    w_distance, w_speed : float, default 1.0, 1.0
        Reward weights (RampMerge-v0's reward).
    collision_penalty : float, default 100.0
        Subtracted once on a collision.
    vehicle_length, vehicle_width : float, default 4.5, 1.8, [m]
        Footprint of every vehicle.
    backend : {"auto", "libsumo", "traci"}, default "auto"
        ``libsumo`` (in-process, one per process), ``traci`` (a SUMO process
        per env), or ``auto``: libsumo if free in this process, else TraCI.
    """

    dt: float = 0.1
    u_min: float = -6.0
    u_max: float = 3.0
    desired_speed_kmh: float = 50.0
    ego_max_speed: float = 30.0
    ego_start_range: tuple[float, float] = (0.0, 10.0)
    ego_speed_range: tuple[float, float] = (8.0, 12.0)
    host_speed_kmh: float = 50.0
    host_speed_dev: float = 0.1
    host_flow_vph: tuple[float, float] = (900.0, 450.0)
    host_flow_scale: tuple[float, float] = (0.75, 1.25)
    car_follow_model: Literal["Krauss", "IDM"] = "Krauss"
    host_sigma: float = 0.5
    host_noise: Any = None
    host_accel_spread: float | None = None
    merge_offset: float = 30.0
    lane_change_duration: float = 2.0
    dest_after_merge: float = 90.0
    r_safe: float = 8.0
    safety_hosts: Literal["target_lane", "all"] = "target_lane"
    sensor_range: float = 100.0
    n_obs_hosts: int = 4
    warmup_range: tuple[float, float] = (25.0, 35.0)
    w_distance: float = 1.0
    w_speed: float = 1.0
    collision_penalty: float = 100.0
    vehicle_length: float = 4.5
    vehicle_width: float = 1.8
    backend: Literal["auto", "libsumo", "traci"] = "auto"
    host_noise_model: NoiseModel = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._each(positive_scalar, _POSITIVE)
        self._each(positive_scalar, _NON_NEGATIVE, allow_zero=True)
        self._put("u_min", real("u_min", self.u_min, high=0.0, high_open=True))
        if round(self.dt, 3) != self.dt or self.dt > 1.0:
            raise InvalidArgumentError(
                "dt", f"must be a multiple of 1 ms and <= 1 s, got {self.dt}"
            )
        real("host_sigma", self.host_sigma, high=1.0)
        # The acceleration lane is 115 m long.
        real("merge_offset", self.merge_offset, high=70.0)
        if self.dest_after_merge > _X_END - 60.0 - self.merge_offset:
            raise InvalidArgumentError(
                "dest_after_merge", "must end at least 60 m before the main road's end"
            )
        names = (
            "ego_start_range",
            "ego_speed_range",
            "host_flow_scale",
            "warmup_range",
        )
        self._each(real_pair, names, low=0.0)
        flows = real_sequence("host_flow_vph", self.host_flow_vph, 2, low=0.0)
        self._put("host_flow_vph", flows)
        if self.ego_start_range[1] > 100.0:
            raise InvalidArgumentError(
                "ego_start_range", "must lie on the first 100 m of the 120 m ramp"
            )
        if self.ego_speed_range[1] > self.ego_max_speed:
            raise InvalidArgumentError("ego_speed_range", "must be <= ego_max_speed")
        choice("car_follow_model", self.car_follow_model, ("Krauss", "IDM"))
        choice("safety_hosts", self.safety_hosts, ("target_lane", "all"))
        choice("backend", self.backend, ("auto", "libsumo", "traci"))
        self._put("n_obs_hosts", integer("n_obs_hosts", self.n_obs_hosts, low=1))
        self._put(
            "host_noise_model",
            resolve_noise(self.host_noise, NoiseModel.isotropic(0.25)),
        )
        spread = self.host_accel_spread
        self._put(
            "host_accel_spread",
            MEASURED_ACCEL_SPREAD[self.car_follow_model]
            if spread is None
            else positive_scalar("host_accel_spread", spread, allow_zero=True),
        )


def routes_xml(c: SumoRampMergeConfig) -> str:
    """The demand: host and ego vehicle types, the two routes, the flows."""
    mean = c.host_speed_kmh * KMH / _LANE_LIMIT
    dev = c.host_speed_dev
    lo, hi = max(mean - 2 * dev, 0.1), mean + 2 * dev
    factor = f"normc({mean:.6g},{dev:.6g},{lo:.6g},{hi:.6g})"
    sigma = f' sigma="{c.host_sigma:.6g}"' if c.car_follow_model == "Krauss" else ""
    size = f'length="{c.vehicle_length:.6g}" width="{c.vehicle_width:.6g}"'
    u_brake = -c.u_min
    flows = "".join(
        f'    <flow id="host{lane}" type="host" route="main" begin="0" end="1e6" '
        f'period="exp({rate / 3600.0:.9g})" departLane="{lane}" '
        f'departSpeed="desired"/>\n'
        for lane, rate in enumerate(c.host_flow_vph)
        if rate > 0.0
    )
    return (
        "<routes>\n"
        f'    <vType id="host" vClass="passenger" {size} minGap="2.5" accel="2.6" '
        f'decel="4.5" emergencyDecel="9" speedFactor="{factor}" '
        f'carFollowModel="{c.car_follow_model}"{sigma} laneChangeModel="LC2013"/>\n'
        # The ego declares the braking it can do: hosts behind it keep the gap
        # that braking needs.
        f'    <vType id="ego" vClass="custom1" {size} minGap="2.5" '
        f'accel="{c.u_max:.6g}" decel="{u_brake:.6g}" emergencyDecel="{u_brake:.6g}" '
        f'maxSpeed="{c.ego_max_speed:.6g}" sigma="0" color="0,0,255"/>\n'
        '    <route id="main" edges="main_in merge main_out"/>\n'
        '    <route id="ego_route" edges="ramp merge main_out"/>\n'
        f"{flows}"
        "</routes>\n"
    )


def sumo_options(
    c: SumoRampMergeConfig,
    net: str | os.PathLike[str],
    routes: str,
    seed: int,
    scale: float,
) -> list[str]:
    """SUMO's command line for one episode: the network and demand files,
    ``--seed`` and the flow ``--scale`` of the episode, the step, the lane
    change duration and the collision handling of ``c``."""
    return [
        "--net-file", str(net),
        "--route-files", routes,
        "--step-length", f"{c.dt:.3f}",
        "--step-method.ballistic", "true",
        "--seed", str(seed),
        "--scale", f"{scale:.9g}",
        "--lanechange.duration", f"{c.lane_change_duration:.6g}",
        "--collision.action", "warn",
        "--collision.check-junctions", "true",
        "--collision.mingap-factor", "0",
        "--time-to-teleport", "-1",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
    ]  # fmt: skip


#: Fields that must be > 0 and those that must be >= 0.
#: How much harder than reported SUMO's hosts accelerate [m/s^2], per
#: car-following model: the 99th percentile over every host and step of
#: ``2 (x_real(t) - x_pred(t)) / t^2`` for 0.5 <= t <= 6 s, ``x`` the advance
#: along the host's heading and ``x_pred`` the prediction at its reported speed
#: and acceleration (stopping, not reversing), rounded up over flows x0.5, x1
#: and x2 of the default (20 episodes each, random ego actions;
#: ``benchmarks/sumo_spread.py``). Krauss's random braking ("dawdling") is reported
#: as a deceleration the driver then takes back: hence its larger bound.
MEASURED_ACCEL_SPREAD = {"Krauss": 1.4, "IDM": 0.6}

_POSITIVE = (
    "dt",
    "u_max",
    "desired_speed_kmh",
    "ego_max_speed",
    "host_speed_kmh",
    "lane_change_duration",
    "dest_after_merge",
    "sensor_range",
    "vehicle_length",
    "vehicle_width",
)
_NON_NEGATIVE = (
    "host_speed_dev",
    "host_sigma",
    "merge_offset",
    "r_safe",
    "w_distance",
    "w_speed",
    "collision_penalty",
)
