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
import tempfile
import weakref
from typing import Any

import numpy as np
from gymnasium import spaces

from pcbf_filter.errors import InvalidArgumentError

from .._base import MergeEnv, checked_action, host_block_names
from .config import KMH, SumoRampMergeConfig, routes_xml, sumo_options
from .road import ACC_LANE, RAMP_LANE, SumoRoad, rectangles_overlap
from .runtime import Simulation, build_network, close_simulations, sumo_home
from .safety import SafetyInterface

__all__ = ["SumoRampMergeConfig", "SumoRampMergeEnv"]

EGO = "ego"
_EGO_OBS = 8
_HOST_OBS = 6


class SumoRampMergeEnv(SafetyInterface, MergeEnv):
    """Ramp merge in Eclipse SUMO (see the module docstring and docs/sumo.md).

    Parameters
    ----------
    config : SumoRampMergeConfig, optional
    render_mode : {"rgb_array"} or None
    **overrides
        Any :class:`SumoRampMergeConfig` field; a misspelt name raises
        :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``).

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

    config_class = SumoRampMergeConfig
    config: SumoRampMergeConfig

    def _build(self) -> None:
        sumo_home()  # the clear error without the extra, before anything else
        c = self.config
        self._net = build_network()
        self._workdir = ""
        self._routes = ""
        self._sim: Simulation | None = None
        self._finalizer = weakref.finalize(self, close_simulations, [None], "")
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
        self._road: SumoRoad | None = None
        self._canvas: Any = None
        self._clear()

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
            names.append(
                f"host{j} present [0/1] (nearest first; absent: zeros, d = range)"
            )
            names += host_block_names(j)
        return names

    # ---------------------------------------------------------------- state
    def _clear(self) -> None:
        self._p = np.zeros(2)
        self._h = np.array([1.0, 0.0])
        self._v = 0.0
        self._v_lat = 0.0
        self._s = 0.0
        self._lane = RAMP_LANE
        self._lane_pos = 0.0
        self._hp = np.zeros((0, 2))
        self._hh = np.zeros((0, 2))
        self._hv = np.zeros((0, 2))
        self._hmax = np.zeros(0)
        self._ha = np.zeros((0, 2))
        self._hids: list[str] = []
        self._lc_requested = False
        self._collided = False
        self._sumo_collision = False
        self._merged = False
        self._depart_front = 0.0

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
        c, rng = self.config, self.np_random
        sumo_seed = int(rng.integers(0, 2**31 - 1))
        scale = float(rng.uniform(*c.host_flow_scale))
        warmup = round(float(rng.uniform(*c.warmup_range)) / c.dt) * c.dt
        s0 = float(rng.uniform(*c.ego_start_range))
        v0 = float(rng.uniform(*c.ego_speed_range))
        api = self._start(sumo_seed, scale)
        if self._road is None:
            self._road = SumoRoad.read(api, c.merge_offset, c.dest_after_merge)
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
        self._subscribe(api)
        self._read()
        return self._observation(), self._info()

    def _start(self, sumo_seed: int, scale: float) -> Any:
        """SUMO with this episode's options: started (with the demand written
        to a fresh work directory) on the first reset, else reloaded."""
        fresh = self._sim is None or not self._sim.is_open
        if fresh:
            self._workdir = tempfile.mkdtemp(prefix="pcbf-sumo-")
            self._routes = os.path.join(self._workdir, "routes.rou.xml")
            with open(self._routes, "w") as fh:
                fh.write(routes_xml(self.config))
        args = sumo_options(self.config, self._net, self._routes, sumo_seed, scale)
        if fresh:
            self._sim = Simulation(args, self.config.backend)
            self._finalizer.detach()
            self._finalizer = weakref.finalize(
                self, close_simulations, [self._sim], self._workdir
            )
        else:
            self._sim.load(args)
        return self._sim.api

    def _subscribe(self, api: Any) -> None:
        """Subscribe to the ego's surroundings and to the collisions."""
        import traci.constants as tc

        c = self.config
        self._vars = (
            tc.VAR_POSITION,
            tc.VAR_ANGLE,
            tc.VAR_SPEED,
            tc.VAR_ACCELERATION,
            tc.VAR_LANE_ID,
            tc.VAR_LANEPOSITION,
            tc.VAR_SPEED_LAT,
            tc.VAR_DISTANCE,
            tc.VAR_ALLOWED_SPEED,
        )
        api.vehicle.subscribeContext(
            EGO, tc.CMD_GET_VEHICLE_VARIABLE, c.sensor_range + 2 * c.vehicle_length,
            list(self._vars),
        )  # fmt: skip
        self._tc_colliding = tc.VAR_COLLIDING_VEHICLES_IDS
        api.simulation.subscribe([self._tc_colliding])

    def _read(self) -> None:
        """Ego and hosts from SUMO's subscription results (centres, headings)."""
        api = self._sim.api  # type: ignore[union-attr]
        res = api.vehicle.getContextSubscriptionResults(EGO)
        if not res or EGO not in res:
            raise RuntimeError("SUMO lost the ego (it left the network)")
        c, road = self.config, self._geometry()
        hl = 0.5 * c.vehicle_length
        POS, ANG, SPD, ACC, LANE, LPOS, VLAT, DIST, VMAX = self._vars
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
            # The speed each driver keeps to: its lane's limit times its speed
            # factor (SUMO's allowed speed), which it does not exceed.
            self._hmax = np.array([v[VMAX] for v in vals])
            self._hp = front - hl * hh
            self._hh = hh
            self._hv = spd[:, None] * hh
            self._ha = acc[:, None] * hh
        else:
            self._hp = self._hh = self._hv = self._ha = np.zeros((0, 2))
            self._hmax = np.zeros(0)
        d = np.hypot(*(self._hp - self._p).T) if k else np.zeros(0)
        self._hd = d
        seen = d <= c.sensor_range
        if c.safety_hosts == "target_lane":
            seen &= np.abs(self._hp[:, 1] - road.y_target) < road.lane_width
        self._safe_idx = np.flatnonzero(seen)[np.argsort(d[seen], kind="stable")]
        colliding = api.simulation.getSubscriptionResults()[self._tc_colliding]
        self._sumo_collision = EGO in colliding
        geometric = bool(
            k and rectangles_overlap(
                self._p, h, self._hp, self._hh, c.vehicle_length, c.vehicle_width
            ).any()
        )  # fmt: skip
        self._collided = self._sumo_collision or geometric
        if (
            self._lc_requested
            and abs(self._p[1] - road.y_target) < 0.5 * road.lane_width
        ):
            self._merged = True

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._sim is None or not self._sim.is_open:
            raise RuntimeError("step() before reset() (or after close())")
        a = checked_action(action, 1)
        c, road = self.config, self._geometry()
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
            and self._lane == ACC_LANE
            and self._lane_pos - 0.5 * c.vehicle_length >= c.merge_offset
        ):
            # The lane change starts with the next step, without a gap check.
            api.vehicle.changeLane(EGO, 1, 1.0e6)
            self._lc_requested = True
        collision = self._collided
        reached = self._s >= road.s_dest
        dist = float(np.hypot(*(road.p_dest - self._p))) / road.s_dest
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
        return {
            **self._safety_info(self._min_distance(), self._collided),
            "sumo_collision": self._sumo_collision,
            "merged": self._merged,
            "is_success": False,
            "n_hosts": len(self._hids),
        }

    def _observation(self) -> np.ndarray:
        c, road = self.config, self._geometry()
        psi = math.atan2(self._h[1], self._h[0])
        vals = [
            self._s,
            self._p[1] - road.y_target,
            self._v,
            self._v_lat,
            road.s_merge - self._s,
            road.s_dest - self._s,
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

    def _geometry(self) -> SumoRoad:
        """The road (read at the first reset)."""
        if self._road is None:
            raise RuntimeError("reset() first: the road is read from SUMO then")
        return self._road

    @property
    def backend(self) -> str | None:
        """The running backend (``"libsumo"`` or ``"traci"``), None before reset."""
        return None if self._sim is None else self._sim.backend

    def _frame(self) -> np.ndarray:
        if self._road is None:
            raise RuntimeError("render() before reset()")
        c, road = self.config, self._road
        if self._canvas is None:
            from ._render import SumoCanvas

            self._canvas = SumoCanvas(
                road.shapes,
                road.widths,
                (road.x_dest, road.y_target),
                (c.vehicle_length, c.vehicle_width),
                c.r_safe,
            )
        hosts = [
            (*p, *h) for p, h in zip(self._hp.tolist(), self._hh.tolist(), strict=True)
        ]
        frame: np.ndarray = self._canvas.draw(
            (*self._p.tolist(), *self._h.tolist()), hosts
        )
        return frame

    def __getstate__(self) -> dict[str, Any]:
        """Refuse to pickle or copy an env whose SUMO simulation runs: its
        state lives in SUMO (a TraCI connection, or libsumo's one simulation
        per process), not in this object."""
        if self._sim is not None and self._sim.is_open:
            raise TypeError(
                "SumoRampMergeEnv: cannot be pickled or copied while its SUMO "
                "simulation runs (the state lives in SUMO, behind a TraCI "
                "connection or libsumo); make another with "
                "gym.make('SumoRampMerge-v0', ...) and reset it with a seed "
                "(SubprocVecEnv pickles env factories, which works)"
            )
        return dict(self.__dict__)

    def close(self) -> None:
        """End the SUMO instance and remove the env's work directory."""
        self._finalizer()
        self._sim = None
        super().close()
