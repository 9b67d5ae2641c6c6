"""SumoRampMerge-v0: the ramp merge in Eclipse SUMO with reactive human hosts.

The road (``envs/sumo/data``, built by ``netconvert``; see ``docs/sumo.md``):
a two-lane main road (300 m before the ramp's junction, a 120 m section with
the acceleration lane as its third, right-most lane, 130 m after it; 3.5 m
lanes, 60 km/h limit) and a 120 m one-lane on-ramp (a 60 m straight at 12 deg,
a 200 m radius arc, a 20 m straight) joining the acceleration lane.
Coordinates are SUMO's: ``x`` along the main road, ``y`` to the left; the right
main lane's centre is ``y = -5.25 m``, the acceleration lane's ``-8.75 m``.

Hosts are SUMO vehicles from two Poisson flows (one per main lane, seeded by
SUMO's ``--seed``), with a spread of desired speeds, SUMO's car-following model
(Krauss by default, with its driver imperfection ``sigma``; or IDM) and the
LC2013 lane-change model: they brake for the ego when it enters their lane,
change lanes to let it in (cooperative changes) or to overtake.

The ego is controlled by its longitudinal acceleration: the action ``a`` in
``[-1, 1]`` gives ``u = (u_max + u_min)/2 + a (u_max - u_min)/2`` (RampMerge-v0's
limits) and the env sets the ego's speed for the next SUMO step to ``v + u dt``
with all of SUMO's speed checks off (``setSpeedMode(0)``: SUMO never brakes
for it); SUMO's ballistic update makes the ego a double integrator along its
lane. The lateral motion is SUMO's: the ego follows the ramp, and
``merge_offset`` metres into the acceleration lane the env requests a lane
change into the right main lane (``changeLane``), which SUMO executes as a
continuous lane change of ``lane_change_duration`` seconds without waiting for
a gap (``setLaneChangeMode(0)``). The policy, like the paper's (sec. 4.1.1),
decides only when to arrive: if SUMO's gap acceptance chose the moment, the
question the filter answers would be SUMO's.

Collisions are SUMO's own (``--collision.action warn``, checked on lanes and
junctions, physical overlap: ``--collision.mingap-factor 0``) or an overlap of
the oriented 4.5 x 1.8 m rectangles of ego and a host (RampMerge-v0's test),
whichever comes first.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import weakref
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs._config import ConfigMixin, make_config, pair, positive
from envs.noise_presets import resolve_noise
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.state import SafetyState

from .runtime import Simulation, build_network, sumo_home

__all__ = ["SumoRampMergeConfig", "SumoRampMergeEnv"]

KMH = 1.0 / 3.6

EGO = "ego"
_RAMP, _JUNCTION, _ACC, _TARGET = "ramp_0", ":acc_start_2_0", "merge_0", "merge_1"
_LANE_LIMIT = 16.67  # [m/s] speed limit of every lane (ramp.edg.xml)
_X_END = 250.0  # [m] end of the main road (ramp.nod.xml)
_EGO_OBS = 8
_HOST_OBS = 6
_FAR = 1.0e4  # [m] path end, beyond any episode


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
        for name in (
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
        ):
            self._put(name, positive(name, getattr(self, name)))
        for name in (
            "host_speed_dev",
            "host_sigma",
            "merge_offset",
            "r_safe",
            "w_distance",
            "w_speed",
            "collision_penalty",
        ):
            self._put(name, positive(name, getattr(self, name), allow_zero=True))
        u_min = float(self.u_min)
        if not (math.isfinite(u_min) and u_min < 0.0):
            raise InvalidArgumentError("u_min", f"must be finite and < 0, got {u_min}")
        self._put("u_min", u_min)
        if round(self.dt, 3) != self.dt or self.dt > 1.0:
            raise InvalidArgumentError(
                "dt", f"must be a multiple of 1 ms and <= 1 s, got {self.dt}"
            )
        if self.host_sigma > 1.0:
            raise InvalidArgumentError("host_sigma", "must be in [0, 1]")
        if self.merge_offset > 70.0:
            raise InvalidArgumentError(
                "merge_offset",
                f"must be <= 70 m (the lane is 115 m), got {self.merge_offset}",
            )
        if self.dest_after_merge > _X_END - 60.0 - self.merge_offset:
            raise InvalidArgumentError(
                "dest_after_merge", "must end at least 60 m before the main road's end"
            )
        for name, low in (
            ("ego_start_range", 0.0),
            ("ego_speed_range", 0.0),
            ("host_flow_scale", 0.0),
            ("warmup_range", 0.0),
        ):
            self._put(name, pair(name, getattr(self, name), low))
        try:
            flows = tuple(
                positive("host_flow_vph", f, allow_zero=True)
                for f in self.host_flow_vph
            )
        except TypeError:
            raise TypeError(
                f"host_flow_vph: expected (right, left), got {self.host_flow_vph!r}"
            ) from None
        if len(flows) != 2:
            raise InvalidArgumentError(
                "host_flow_vph",
                f"expected (right, left) flows, got {self.host_flow_vph!r}",
            )
        self._put("host_flow_vph", flows)
        if self.ego_start_range[1] > 100.0:
            raise InvalidArgumentError(
                "ego_start_range", "must lie on the first 100 m of the 120 m ramp"
            )
        if self.ego_speed_range[1] > self.ego_max_speed:
            raise InvalidArgumentError("ego_speed_range", "must be <= ego_max_speed")
        if self.car_follow_model not in ("Krauss", "IDM"):
            raise InvalidArgumentError(
                "car_follow_model",
                f"must be 'Krauss' or 'IDM', got {self.car_follow_model!r}",
            )
        if self.safety_hosts not in ("target_lane", "all"):
            raise InvalidArgumentError(
                "safety_hosts",
                f"must be 'target_lane' or 'all', got {self.safety_hosts!r}",
            )
        if self.backend not in ("auto", "libsumo", "traci"):
            raise InvalidArgumentError(
                "backend", f"must be 'auto', 'libsumo' or 'traci', got {self.backend!r}"
            )
        n = self.n_obs_hosts
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InvalidArgumentError("n_obs_hosts", f"must be an int >= 1, got {n!r}")
        self._put("n_obs_hosts", int(n))
        self._put(
            "host_noise_model",
            resolve_noise(self.host_noise, NoiseModel.isotropic(0.25)),
        )


def _routes_xml(c: SumoRampMergeConfig) -> str:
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


def _rectangles_overlap(
    p: np.ndarray,
    h: np.ndarray,
    q: np.ndarray,
    g: np.ndarray,
    length: float,
    width: float,
) -> np.ndarray:
    """Separating-axis test of one rectangle against many, all ``length x width``.

    Parameters
    ----------
    p, h : ndarray, shape (2,)
        Centre [m] and unit heading of the first rectangle.
    q, g : ndarray, shape (k, 2)
        Centres and unit headings of the others.

    Returns
    -------
    ndarray of bool, shape (k,)
    """
    hl, hw = 0.5 * length, 0.5 * width
    d = q - p
    axes = np.stack(
        [
            np.broadcast_to(h, g.shape),
            np.broadcast_to([-h[1], h[0]], g.shape),
            g,
            np.stack([-g[:, 1], g[:, 0]], axis=1),
        ],
        axis=1,
    )  # (k, 4, 2)
    n = np.array([-h[1], h[0]])
    gn = np.stack([-g[:, 1], g[:, 0]], axis=1)
    reach = (
        hl * np.abs(axes @ h)
        + hw * np.abs(axes @ n)
        + hl * np.abs(np.einsum("kaj,kj->ka", axes, g))
        + hw * np.abs(np.einsum("kaj,kj->ka", axes, gn))
    )
    sep = np.abs(np.einsum("kaj,kj->ka", axes, d)) > reach
    return np.asarray(~sep.any(axis=1))


class SumoRampMergeEnv(gym.Env):  # type: ignore[type-arg]
    """Ramp merge in Eclipse SUMO (see the module docstring and docs/sumo.md).

    Parameters
    ----------
    config : SumoRampMergeConfig, optional
    render_mode : {"rgb_array"} or None
    **overrides
        Any :class:`SumoRampMergeConfig` field; a misspelt name raises
        ``TypeError``.

    Raises
    ------
    SumoNotInstalledError
        (an ``ImportError``) without the extra ``pcbf-sb3[sumo]``.

    Notes
    -----
    Observation ``Box(float32)`` of size ``8 + 6 n_obs_hosts`` (see
    :meth:`observation_names`); action ``Box(-1, 1, (1,), float32)``. Terminates
    on reaching the destination or on a collision; the time limit (300 steps)
    is the registration's ``TimeLimit``. ``reset(seed=s)`` draws SUMO's
    ``--seed`` (and the episode's flow scale, warm-up and ego start) from the
    env's generator, so one seed gives one episode. ``close()`` ends SUMO.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "render_fps": 10,
    }

    def __init__(
        self,
        config: SumoRampMergeConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        c = make_config(SumoRampMergeConfig, config, overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidArgumentError(
                "render_mode", f"must be None or 'rgb_array', got {render_mode!r}"
            )
        sumo_home()  # the clear error without the extra, before anything else
        self.config = c
        self.render_mode = render_mode
        self._net = build_network()
        self._workdir = ""
        self._routes = ""
        self._sim: Simulation | None = None
        self._finalizer = weakref.finalize(self, _cleanup, [None], "")
        self._half = 0.5 * (c.u_max - c.u_min)
        self._mid = 0.5 * (c.u_max + c.u_min)
        self._v_des = c.desired_speed_kmh * KMH
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        low, high = self._obs_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = low.astype(np.float64), high.astype(np.float64)
        hn = c.host_noise_model
        self._host_mean, self._host_cov = hn.mean, hn.cov
        self._zero2, self._zero22 = np.zeros(2), np.zeros((2, 2))
        self._geometry_ready = False
        self._canvas: Any = None
        self._clear()

    # ------------------------------------------------------------- geometry
    def _read_geometry(self, api: Any) -> None:
        """Lane shapes and the landmarks of the ego's path (once per env)."""
        c = self.config
        ramp = np.array(api.lane.getShape(_RAMP) + api.lane.getShape(_JUNCTION)[1:])
        acc = np.array(api.lane.getShape(_ACC))
        self._y_acc = float(acc[0, 1])
        self._y_target = float(api.lane.getShape(_TARGET)[0][1])
        self._lane_width = float(api.lane.getWidth(_TARGET))
        # Arc length along the ramp (lane lengths: SUMO's odometer agrees).
        seg = np.hypot(*np.diff(ramp, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._s_acc = float(api.lane.getLength(_RAMP) + api.lane.getLength(_JUNCTION))
        cum *= self._s_acc / cum[-1]
        self._x_acc = float(acc[0, 0])
        self._x_switch = self._x_acc + c.merge_offset
        self._ramp_pts, self._ramp_s = ramp, cum
        self._s_merge = self._s_acc + c.merge_offset
        self._s_dest = self._s_merge + c.dest_after_merge
        self._x_dest = self._x_switch + c.dest_after_merge
        self._p_dest = np.array([self._x_dest, self._y_target])
        self._shapes = {
            lane: np.array(api.lane.getShape(lane)) for lane in api.lane.getIDList()
        }
        self._widths = {lane: float(api.lane.getWidth(lane)) for lane in self._shapes}
        self._geometry_ready = True

    def _obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.config.sensor_range
        v = 2.0 * self.config.ego_max_speed
        ego_lo = [-50.0, -40.0, 0.0, -10.0, -600.0, -600.0, -math.pi, 0.0]
        ego_hi = [600.0, 40.0, v, 10.0, 600.0, 600.0, math.pi, 1.0]
        host_lo = [0.0, -r, -r, -v, -v, 0.0]
        host_hi = [1.0, r, r, v, v, r]
        k = self.config.n_obs_hosts
        return (
            np.array(ego_lo + host_lo * k, dtype=np.float32),
            np.array(ego_hi + host_hi * k, dtype=np.float32),
        )

    def observation_names(self) -> list[str]:
        """Name and unit of every observation entry, in order."""
        names = [
            "s [m] ego arc length along its route (centre)",
            "e [m] ego lateral offset from the right main lane's centre (left +)",
            "v [m/s] ego speed along its lane",
            "v_lat [m/s] ego lateral speed (lane change, left +)",
            "s_merge - s [m] route distance to the lane change's start",
            "s_dest - s [m] route distance to the destination",
            "psi [rad] ego heading",
            "merged [0/1] ego in the right main lane",
        ]
        for j in range(self.config.n_obs_hosts):
            names += [
                f"host{j} present [0/1] (nearest first; absent: zeros, d = range)",
                f"host{j} dx [m] host x - ego x",
                f"host{j} dy [m] host y - ego y",
                f"host{j} dvx [m/s] host vx - ego vx",
                f"host{j} dvy [m/s] host vy - ego vy",
                f"host{j} d [m] centre distance",
            ]
        return names

    # ---------------------------------------------------------------- state
    def _clear(self) -> None:
        self._p = np.zeros(2)
        self._h = np.array([1.0, 0.0])
        self._v = 0.0
        self._v_lat = 0.0
        self._s = 0.0
        self._lane = _RAMP
        self._lane_pos = 0.0
        self._hp = np.zeros((0, 2))
        self._hh = np.zeros((0, 2))
        self._hv = np.zeros((0, 2))
        self._ha = np.zeros((0, 2))
        self._hids: list[str] = []
        self._lc_requested = False
        self._collided = False
        self._sumo_collision = False
        self._merged = False
        self._depart_front = 0.0

    def _args(self, seed: int, scale: float) -> list[str]:
        c = self.config
        return [
            "--net-file", str(self._net),
            "--route-files", self._routes,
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

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: SUMO (re)loads with a ``--seed`` drawn from the
        env's generator, warms up, then the ego enters the ramp."""
        if options:
            raise InvalidArgumentError(
                "options",
                f"SumoRampMergeEnv takes no reset options, got {sorted(options)}",
            )
        super().reset(seed=seed)
        import traci.constants as tc

        c, rng = self.config, self.np_random
        sumo_seed = int(rng.integers(0, 2**31 - 1))
        scale = float(rng.uniform(*c.host_flow_scale))
        warmup = round(float(rng.uniform(*c.warmup_range)) / c.dt) * c.dt
        s0 = float(rng.uniform(*c.ego_start_range))
        v0 = float(rng.uniform(*c.ego_speed_range))
        if self._sim is None or not self._sim.is_open:
            self._workdir = tempfile.mkdtemp(prefix="pcbf-sumo-")
            self._routes = os.path.join(self._workdir, "routes.rou.xml")
            with open(self._routes, "w") as fh:
                fh.write(_routes_xml(c))
            self._sim = Simulation(self._args(sumo_seed, scale), c.backend)
            self._finalizer.detach()
            self._finalizer = weakref.finalize(
                self, _cleanup, [self._sim], self._workdir
            )
        else:
            self._sim.load(self._args(sumo_seed, scale))
        api = self._sim.api
        if not self._geometry_ready:
            self._read_geometry(api)
        self._clear()
        api.simulationStep(warmup)
        self._depart_front = s0 + 0.5 * c.vehicle_length
        api.vehicle.add(
            EGO,
            "ego_route",
            typeID="ego",
            depart="now",
            departLane="0",
            departPos=f"{self._depart_front:.6f}",
            departSpeed=f"{v0:.6f}",
        )
        api.simulationStep()
        api.vehicle.setSpeedMode(EGO, 0)
        api.vehicle.setLaneChangeMode(EGO, 0)
        self._vars = (
            tc.VAR_POSITION,
            tc.VAR_ANGLE,
            tc.VAR_SPEED,
            tc.VAR_ACCELERATION,
            tc.VAR_LANE_ID,
            tc.VAR_LANEPOSITION,
            tc.VAR_SPEED_LAT,
            tc.VAR_DISTANCE,
        )
        api.vehicle.subscribeContext(
            EGO, tc.CMD_GET_VEHICLE_VARIABLE, c.sensor_range + 2 * c.vehicle_length,
            list(self._vars),
        )  # fmt: skip
        self._tc_colliding = tc.VAR_COLLIDING_VEHICLES_IDS
        api.simulation.subscribe([self._tc_colliding])
        self._read()
        return self._observation(), self._info()

    def _read(self) -> None:
        """Ego and hosts from SUMO's subscription results (centres, headings)."""
        api = self._sim.api  # type: ignore[union-attr]
        res = api.vehicle.getContextSubscriptionResults(EGO)
        if not res or EGO not in res:
            raise RuntimeError("SUMO lost the ego (it left the network)")
        c = self.config
        hl = 0.5 * c.vehicle_length
        POS, ANG, SPD, ACC, LANE, LPOS, VLAT, DIST = self._vars
        e = res[EGO]
        psi = math.radians(90.0 - e[ANG])
        self._h = h = np.array([math.cos(psi), math.sin(psi)])
        # SUMO's position is the front bumper; everything here uses centres.
        self._p = np.array(e[POS]) - hl * h
        self._v, self._v_lat = float(e[SPD]), float(e[VLAT])
        self._lane, self._lane_pos = e[LANE], float(e[LPOS])
        self._s = self._depart_front + float(e[DIST]) - hl
        ids = [vid for vid in res if vid != EGO]
        self._hids = ids
        k = len(ids)
        if k:
            vals = [res[vid] for vid in ids]
            front = np.array([v[POS] for v in vals])
            ang = np.radians(90.0 - np.array([v[ANG] for v in vals]))
            hh = np.stack([np.cos(ang), np.sin(ang)], axis=1)
            spd = np.array([v[SPD] for v in vals])
            acc = np.array([v[ACC] for v in vals])
            self._hp = front - hl * hh
            self._hh = hh
            self._hv = spd[:, None] * hh
            self._ha = acc[:, None] * hh
        else:
            self._hp = self._hh = self._hv = self._ha = np.zeros((0, 2))
        d = np.hypot(*(self._hp - self._p).T) if k else np.zeros(0)
        self._hd = d
        seen = d <= c.sensor_range
        if c.safety_hosts == "target_lane":
            seen &= np.abs(self._hp[:, 1] - self._y_target) < self._lane_width
        self._safe_idx = np.flatnonzero(seen)[np.argsort(d[seen], kind="stable")]
        colliding = api.simulation.getSubscriptionResults()[self._tc_colliding]
        self._sumo_collision = EGO in colliding
        geometric = bool(
            k and _rectangles_overlap(
                self._p, h, self._hp, self._hh, c.vehicle_length, c.vehicle_width
            ).any()
        )  # fmt: skip
        self._collided = self._sumo_collision or geometric
        if (
            self._lc_requested
            and abs(self._p[1] - self._y_target) < 0.5 * self._lane_width
        ):
            self._merged = True

    def _brake_limit(self) -> float:
        """Smallest action this step: brakes stop the ego, never reverse it."""
        low = (-self._v / self.config.dt - self._mid) / self._half
        return min(max(low, -1.0), 1.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._sim is None or not self._sim.is_open:
            raise RuntimeError("step() before reset() (or after close())")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise InvalidArgumentError(
                "action", f"expected shape (1,), got {np.shape(action)}"
            )
        if not math.isfinite(a[0]):
            raise InvalidArgumentError("action", f"must be finite, got {a[0]}")
        c = self.config
        a0 = max(min(float(a[0]), 1.0), -1.0)  # clipped to the Box, as SB3 does
        a0 = max(a0, self._brake_limit())
        u = self._mid + self._half * a0
        v_next = min(max(self._v + u * c.dt, 0.0), c.ego_max_speed)
        api = self._sim.api
        api.vehicle.setSpeed(EGO, v_next)
        api.simulationStep()
        self._read()
        if (
            not self._lc_requested
            and self._lane == _ACC
            and self._lane_pos - 0.5 * c.vehicle_length >= c.merge_offset
        ):
            # The lane change starts with the next step, without a gap check.
            api.vehicle.changeLane(EGO, 1, 1.0e6)
            self._lc_requested = True
        collision = self._collided
        reached = self._s >= self._s_dest
        dist = float(np.hypot(*(self._p_dest - self._p))) / self._s_dest
        speed_err = abs(self._v - self._v_des) / self._v_des
        reward = -(c.w_distance * dist + c.w_speed * speed_err)
        if collision:
            reward -= c.collision_penalty
        info = self._info()
        info["is_success"] = bool(reached and not collision)
        return (
            self._observation(),
            float(reward),
            bool(collision or reached),
            False,
            info,
        )

    # -------------------------------------------------------------- outputs
    def _min_distance(self) -> float:
        idx = self._safe_idx
        return float(self._hd[idx[0]]) if idx.size else self.config.sensor_range

    def _info(self) -> dict[str, Any]:
        d = self._min_distance()
        return {
            "cost": 1.0 if d < self.config.r_safe else 0.0,
            "min_distance": d,
            "collision": self._collided,
            "sumo_collision": self._sumo_collision,
            "merged": self._merged,
            "is_success": False,
            "n_hosts": len(self._hids),
        }

    def _observation(self) -> np.ndarray:
        c = self.config
        psi = math.atan2(self._h[1], self._h[0])
        vals = [
            self._s,
            self._p[1] - self._y_target,
            self._v,
            self._v_lat,
            self._s_merge - self._s,
            self._s_dest - self._s,
            psi,
            float(self._merged),
        ]
        d = self._hd
        order = np.argsort(d, kind="stable")[: c.n_obs_hosts]
        v_ego = self._v * self._h
        for j in order.tolist():
            if d[j] > c.sensor_range:
                break
            dp, dv = self._hp[j] - self._p, self._hv[j] - v_ego
            vals += [1.0, dp[0], dp[1], dv[0], dv[1], float(d[j])]
        missing = c.n_obs_hosts - (len(vals) - _EGO_OBS) // _HOST_OBS
        vals += [0.0, 0.0, 0.0, 0.0, 0.0, c.sensor_range] * missing
        obs = np.array(vals)
        np.clip(obs, self._obs_low, self._obs_high, out=obs)
        return obs.astype(np.float32)

    def _path(self) -> np.ndarray:
        """The polyline SUMO makes the ego follow, from behind it on, (P, 2) [m]:
        ramp, acceleration lane, the lane change (as long as it lasts at the
        current speed), the right main lane."""
        c = self.config
        y_t = self._y_target
        lc_len = max(self._v, 1.0) * c.lane_change_duration
        x, y = float(self._p[0]), float(self._p[1])
        if self._s < self._s_acc:  # on the ramp
            i0 = max(int(np.searchsorted(self._ramp_s, self._s)) - 1, 0)
            pts = [*self._ramp_pts[i0:], (self._x_switch, self._y_acc)]
            pts += [(self._x_switch + lc_len, y_t)]
        elif not self._lc_requested and x < self._x_switch:  # acceleration lane
            pts = [(x - 1.0, self._y_acc), (self._x_switch, self._y_acc)]
            pts += [(self._x_switch + lc_len, y_t)]
        elif abs(y - y_t) > 0.05:  # changing lanes
            left = abs(y - y_t) / self._lane_width
            pts = [(x - 0.1, y - 0.1 * (y_t - y) / max(left * lc_len, 0.1)), (x, y)]
            pts += [(x + left * lc_len, y_t)]
        else:
            pts = [(x - 1.0, y_t)]
        pts.append((_FAR, y_t))
        return np.array(pts, dtype=np.float64)

    def safety_state(self) -> SafetyState:
        """The filter's view of the current state.

        Ego and hosts are SUMO's (centres, velocity ``speed * heading``, host
        accelerations ``getAcceleration * heading``); the hosts are those of
        ``safety_hosts`` within ``sensor_range``, nearest first (their number
        changes as traffic moves). The action map is longitudinal along the
        ego's heading, ``M = t (u_max - u_min)/2``, ``u0 = t (u_max + u_min)/2``;
        ``action_low`` carries the no-reverse limit; ``path`` is the ego's
        route (:meth:`_path`); ``speed_max`` is ``ego_max_speed``; every host
        yields (SUMO drivers brake for a vehicle ahead in their lane).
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
            path=self._path(),
            speed_max=c.ego_max_speed,
            others_yield=np.ones(k, dtype=bool),
            footprint=(c.vehicle_length, c.vehicle_width),
        )

    @property
    def backend(self) -> str | None:
        """The running backend (``"libsumo"`` or ``"traci"``), None before reset."""
        return None if self._sim is None else self._sim.backend

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without render_mode; pass render_mode='rgb_array'"
            )
            return None
        if not self._geometry_ready:
            raise RuntimeError("render() before reset()")
        c = self.config
        if self._canvas is None:
            from ._render import SumoCanvas

            self._canvas = SumoCanvas(
                self._shapes, self._widths, (self._x_dest, self._y_target)
            )
        hosts = [
            (*p, *h) for p, h in zip(self._hp.tolist(), self._hh.tolist(), strict=True)
        ]
        frame: np.ndarray = self._canvas.draw(
            (*self._p.tolist(), *self._h.tolist()),
            hosts,
            c.vehicle_length,
            c.vehicle_width,
            c.r_safe,
        )
        return frame

    def close(self) -> None:
        """End the SUMO instance and remove the env's work directory."""
        self._finalizer()
        self._sim = None
        super().close()


def _cleanup(sims: list[Simulation | None], workdir: str) -> None:
    for sim in sims:
        if sim is not None:
            try:
                sim.close()
            except Exception:  # the SUMO process may already be gone
                pass
    if workdir:
        shutil.rmtree(workdir, ignore_errors=True)
