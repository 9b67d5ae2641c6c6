"""The safety state of a highway-env env, from highway-env's own objects.

Every field (:class:`pcbf_filter.SafetyState`), with its highway-env source:

- ``p_ego``, ``v_ego``: the ego's ``position`` and ``velocity`` (``speed``
  along ``heading``) [m, m/s].
- ``p_others``, ``v_others``: every vehicle of ``road.vehicles`` whose centre
  is within ``sensor_range`` of the ego's (``road.close_vehicles_to``), in
  road order; their number varies from step to step.
- ``accel_others``: each one's last commanded acceleration
  (``vehicle.action["acceleration"]``) along its heading [m/s^2].
- ``others_speed_max``: each one's IDM desired speed, ``target_speed``
  clipped to its lane's speed limit (as ``IDMVehicle.acceleration`` does);
  a vehicle without a speed controller keeps its speed.
- ``others_yield``: ``True`` for IDM drivers on the ego's lane (IDM brakes
  for the vehicle ahead on its own lane only: one about to enter the ego's
  lane at a merge, a roundabout or a junction does not see the ego yet),
  ``False`` for anything else.
- ``footprint``: the largest ``LENGTH x WIDTH`` among the ego and the
  vehicles in range (highway-env's collision rectangles; 5 x 2 m).
- ``action_matrix``, ``action_offset``: ``ContinuousAction``'s map of the
  action ``a`` in [-1, 1] to the acceleration along the heading ``t``,
  ``lmap(a, [-1, 1], acceleration_range)``: ``M = t (hi - lo) / 2``,
  ``u0 = t (hi + lo) / 2``. The acceleration is held over the policy step, so
  the speed after it is exactly ``speed + (M a + u0) . t dt`` (below the cap).
- ``dt``: the policy step, ``(simulation_frequency // policy_frequency) /
  simulation_frequency`` [s] (``1 / policy_frequency`` when it divides).
- ``path``: :func:`.path.ego_path`, covering ``path_time * speed_max``.
- ``speed_max``: the ego's ``MAX_SPEED`` (``speed_range``'s upper end if
  given); it never reverses (:class:`.ego.LaneKeptEgo`).
- noise: ``host_noise`` for every other vehicle, none for the ego.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from pcbf_filter import SafetyState
from pcbf_filter.lookahead.footprint import rect_clearance

from ..highway_merge.road import host_desired_speed
from .config import HighwayAdapterConfig
from .path import ego_path

__all__ = [
    "IDM_DEFAULTS",
    "clearances",
    "footprint_of",
    "lane_change_crash",
    "policy_dt",
    "restore_idm_defaults",
    "safety_state",
]

#: ``IDMVehicle``'s class parameters as highway-env defines them (read when
#: this module is imported). highway-env's intersection-v0 overwrites them on
#: the class, for every env of the process, whenever it makes its vehicles.
IDM_DEFAULTS: dict[str, float] = {
    name: float(getattr(IDMVehicle, name))
    for name in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
}

#: A crash partner this far off the ego's lane centre [m], heading along it
#: within :data:`_ALONG` [rad], was changing into the ego's lane.
_OFF_CENTRE = 1.0
_ALONG = math.radians(30.0)
#: Footprints closer than this [m] count as touching (the crash partner).
_TOUCH = 0.5


def restore_idm_defaults() -> None:
    """Put :data:`IDM_DEFAULTS` back on ``IDMVehicle`` (what intersection-v0
    changed), so that an env made afterwards drives highway-env's default
    IDM whatever ran before it in the process."""
    for name, value in IDM_DEFAULTS.items():
        setattr(IDMVehicle, name, value)


def policy_dt(config: dict[str, Any]) -> float:
    """The time one ``env.step`` advances [s]: highway-env's frames per
    policy step over its simulation frequency."""
    sim = int(config["simulation_frequency"])
    frames = int(sim // config["policy_frequency"])
    return frames / sim


def footprint_of(vehicles: list[Any]) -> tuple[float, float]:
    """The largest ``(LENGTH, WIDTH)`` [m] among ``vehicles``."""
    return (
        max(float(v.LENGTH) for v in vehicles),
        max(float(v.WIDTH) for v in vehicles),
    )


def _unit(heading: float) -> tuple[float, float]:
    return math.cos(heading), math.sin(heading)


def clearances(
    ego: Any, others: list[Any], footprint: tuple[float, float]
) -> np.ndarray:
    """Footprint clearance [m] of the ego to each of ``others``, shape (k,):
    the gap between the two ``footprint`` rectangles along their headings
    (``<= 0``: they overlap)."""
    ux, uy = _unit(float(ego.heading))
    out = np.empty(len(others))
    for j, v in enumerate(others):
        ox, oy = _unit(float(v.heading))
        px, py = (float(x) for x in v.position - ego.position)
        out[j] = rect_clearance(px, py, ux, uy, ox, oy, True, *footprint)
    return out


def _yields(vehicle: Any, ego: Any) -> bool:
    """An IDM driver on the ego's lane (it brakes for the ego ahead)."""
    return isinstance(vehicle, IDMVehicle) and vehicle.lane_index == ego.lane_index


def lane_change_crash(ego: Any, others: list[Any], gaps: np.ndarray) -> bool:
    """Whether the crashed ego was hit by a vehicle changing into its lane:
    a crashed vehicle touching it (clearance below :data:`_TOUCH`) whose
    centre is more than :data:`_OFF_CENTRE` off the ego's lane centre while
    it heads along that lane (within :data:`_ALONG`). Longitudinal control
    alone cannot always avoid these (one cutting in beside a slow ego)."""
    if not ego.crashed:
        return False
    lane = ego.lane
    for v, gap in zip(others, gaps, strict=True):
        if not v.crashed or gap > _TOUCH:
            continue
        s, d = lane.local_coordinates(v.position)
        off = abs(math.remainder(float(v.heading) - lane.heading_at(s), math.tau))
        if abs(d) > _OFF_CENTRE and off < _ALONG:
            return True
    return False


def safety_state(base: Any, cfg: HighwayAdapterConfig) -> SafetyState:
    """The filter's view of highway-env env ``base`` (its ego a
    :class:`.ego.LaneKeptEgo`): see the module docstring for every field."""
    ego = base.vehicle
    others = base.road.close_vehicles_to(ego, cfg.sensor_range, sort=False)
    k = len(others)
    t = np.array(_unit(float(ego.heading)))
    lo, hi = (float(x) for x in base.action_type.acceleration_range)
    accel = np.zeros((k, 2))
    for j, v in enumerate(others):
        a = float((getattr(v, "action", None) or {}).get("acceleration", 0.0))
        accel[j] = a * np.array(_unit(float(v.heading)))
    noise = cfg.host_noise
    speed_max = float(ego.MAX_SPEED)
    return SafetyState(
        p_ego=np.array(ego.position, dtype=float),
        v_ego=np.array(ego.velocity, dtype=float),
        p_others=np.array([v.position for v in others], dtype=float).reshape(k, 2),
        v_others=np.array([v.velocity for v in others], dtype=float).reshape(k, 2),
        action_matrix=(t * 0.5 * (hi - lo))[:, None],
        action_offset=t * 0.5 * (hi + lo),
        action_low=np.array([-1.0]),
        action_high=np.array([1.0]),
        dt=policy_dt(base.config),
        mean_others=np.tile(noise.mean, (k, 1)),
        cov_others=np.tile(noise.cov, (k, 1, 1)),
        accel_others=accel,
        path=ego_path(ego, base.road.network, cfg.path_time * speed_max),
        speed_max=speed_max,
        others_yield=np.array([_yields(v, ego) for v in others], dtype=bool),
        footprint=footprint_of([ego, *others]),
        accel_spread=cfg.accel_spread,
        others_speed_max=np.array(
            [host_desired_speed(v) for v in others], dtype=float
        ).reshape(k),
    )
