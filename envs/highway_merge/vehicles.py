"""The ego of HighwayRampMerge-v0 (a lane-kept vehicle with a commanded
acceleration, and its action type) and the spawn of ego and hosts."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import ActionType
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from ..highway_adapter.ego import LaneKeptEgo
from .config import HighwayRampMergeConfig
from .road import MERGE_LANE, PARALLEL_LANE, RAMP_LANE

__all__ = ["HostVehicle", "LaneKeepingVehicle", "LongitudinalAction", "spawn"]


class HostVehicle(IDMVehicle):
    """highway-env's IDM driver with its published parameters pinned here.

    highway-env's ``intersection-v0`` overwrites ``IDMVehicle``'s class
    attributes (jam distance, comfort accelerations) for every env of the
    process once one is made; the hosts of HighwayRampMerge-v0 keep these
    whatever ran before them, so a seed gives one episode.
    """

    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH  # [m]
    COMFORT_ACC_MAX = 3.0  # [m/s^2]
    COMFORT_ACC_MIN = -5.0  # [m/s^2]


class LaneKeepingVehicle(LaneKeptEgo):
    """Ego whose acceleration is commanded and whose steering keeps its lane.

    :class:`envs.highway_adapter.LaneKeptEgo` (highway-env's cascaded lateral
    controller towards ``target_lane_index``, the commanded acceleration held
    over the policy step and clamped so the speed stays in ``[0, max_speed]``);
    after ``merge_offset`` metres of the parallel lane the target becomes the
    right main lane (the merge).
    """

    def __init__(self, road: Any, position: Any, heading: float, speed: float) -> None:
        super().__init__(road, position, heading, speed, sim_dt=1.0 / 15.0)
        self.merge_offset = 0.0

    def update_target_lane(self) -> None:
        if self.target_lane_index == PARALLEL_LANE:
            lane = self.road.network.get_lane(PARALLEL_LANE)
            if lane.local_coordinates(self.position)[0] >= self.merge_offset:
                self.target_lane_index = MERGE_LANE


class LongitudinalAction(ActionType):
    """Action type: ``a in [-1, 1]`` -> acceleration ``u_min .. u_max`` [m/s^2]."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self._cfg = env.cfg

    def space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    @property
    def vehicle_class(self) -> type[LaneKeepingVehicle]:
        return LaneKeepingVehicle

    def to_acceleration(self, action: np.ndarray) -> float:
        a = float(np.clip(action[0], -1.0, 1.0))
        half = 0.5 * (self._cfg.u_max - self._cfg.u_min)
        mid = 0.5 * (self._cfg.u_max + self._cfg.u_min)
        return mid + half * a

    def act(self, action: np.ndarray) -> None:
        self.controlled_vehicle.acceleration_command = self.to_acceleration(action)


def spawn(
    road: Any, rng: np.random.Generator, c: HighwayRampMergeConfig
) -> tuple[LaneKeepingVehicle, list[HostVehicle]]:
    """Put the ego on the on-ramp and ``c.n_hosts`` IDM hosts on the main lanes.

    1. The ego starts at a uniform distance in ``ego_start_range`` along the
       ramp with a uniform speed in ``ego_speed_range``.
    2. Each host draws its lane from ``host_lanes``; the ``m`` hosts of a lane
       take uniform positions in ``host_spawn_range`` at least
       ``host_min_gap`` apart (:func:`_host_positions`).
    3. Each host drives at a uniform speed in ``host_speed_range``.

    Returns the ego and the hosts in spawn order, both added to ``road``.
    """
    ramp = road.network.get_lane(RAMP_LANE)
    s0 = float(rng.uniform(*c.ego_start_range))
    ego = LaneKeepingVehicle(
        road,
        ramp.position(s0, 0.0),
        heading=ramp.heading_at(s0),
        speed=float(rng.uniform(*c.ego_speed_range)),
    )
    ego.merge_offset = c.merge_offset
    ego.sim_dt = 1.0 / c.simulation_frequency
    ego.MAX_SPEED = c.ego_max_speed
    road.vehicles.append(ego)
    hosts = []
    for lane_id, x in _host_positions(rng, c):
        lane = road.network.get_lane(("a", "b", lane_id))
        speed = float(rng.uniform(*c.host_speed_range))
        host = HostVehicle(
            road,
            lane.position(x, 0.0),
            heading=lane.heading_at(x),
            speed=speed,
            enable_lane_change=c.host_lane_change,
        )
        road.vehicles.append(host)
        hosts.append(host)
    return ego, hosts


def _host_positions(
    rng: np.random.Generator, c: HighwayRampMergeConfig
) -> list[tuple[int, float]]:
    """(lane id, position along the lane [m]) of each host, by lane."""
    lanes = rng.choice(np.asarray(c.host_lanes), size=c.n_hosts)
    lo, hi = c.host_spawn_range
    slots: list[tuple[int, float]] = []
    for lane_id in c.host_lanes:
        m = int(np.sum(lanes == lane_id))
        if m == 0:
            continue
        # Uniform positions with a guaranteed gap: sort draws on a shortened
        # interval, then push the i-th one i gaps forward.
        free = hi - lo - (m - 1) * c.host_min_gap
        xs = np.sort(rng.uniform(0.0, free, size=m)) + lo
        xs += c.host_min_gap * np.arange(m)
        slots.extend((int(lane_id), float(x)) for x in xs)
    return slots
