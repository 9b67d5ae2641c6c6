"""The road of HighwayRampMerge-v0 and the path its ego's lane keeping follows.

highway-env's generic merge (:class:`MergeGenericEnv`) with its default section
lengths [m]: a straight on-ramp ``("j", "k", 0)``, a converging sine section
``("k", "b", 0)``, a parallel acceleration lane ``("b", "c", 2)`` beside the
right main lane ``("b", "c", 1)``, then the main road.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.lane import StraightLane

__all__ = ["ego_path", "host_desired_speed", "lane_change_length"]

BEFORE, CONVERGE, PARALLEL, AFTER = 150.0, 80.0, 80.0, 150.0
LANES = 2
RAMP_LANE = ("j", "k", 0)
PARALLEL_LANE = ("b", "c", LANES)
MERGE_LANE = ("b", "c", LANES - 1)
MAIN_ROADS = (("a", "b"), ("b", "c"), ("c", "d"))
X_MERGE_START = BEFORE + CONVERGE
X_END = BEFORE + CONVERGE + PARALLEL
Y_MERGE_LANE = (LANES - 1) * StraightLane.DEFAULT_WIDTH
Y_RAMP = LANES * StraightLane.DEFAULT_WIDTH + 2 * 3.25
_LANE_CHANGE_TIME = 1.0  # [s] see lane_change_length
_LANE_CHANGE_MAX = 20.0  # [m]


def ego_path(network: Any, merge_offset: float, length: float) -> np.ndarray:
    """The polyline the ego's lane keeping follows, shape (P, 2) [m], read-only:
    the ramp, the converging section (16 points), the parallel lane up to
    ``merge_offset`` [m] into it, then the lane change into the right main
    lane, reached ``length`` [m] later (:func:`lane_change_length`)."""
    converge = network.get_lane(("k", "b", 0))
    x_switch = X_MERGE_START + merge_offset
    pts = [(-100.0, Y_RAMP), (BEFORE, Y_RAMP)]
    pts += [
        tuple(converge.position(float(s), 0.0)) for s in np.linspace(5.0, CONVERGE, 16)
    ]
    pts += [(x_switch, LANES * StraightLane.DEFAULT_WIDTH)]
    pts += [
        (x_switch + length, Y_MERGE_LANE),
        (X_END + 2000.0, Y_MERGE_LANE),
    ]
    path = np.array(pts, dtype=float)
    path.flags.writeable = False
    return path


def host_desired_speed(vehicle: Any) -> float:
    """The speed [m/s] highway-env's IDM accelerates a host towards: its
    ``target_speed``, clipped to its lane's speed limit, as
    ``IDMVehicle.acceleration`` does."""
    target = float(getattr(vehicle, "target_speed", vehicle.speed))
    lane = getattr(vehicle, "lane", None)
    limit = getattr(lane, "speed_limit", None) if lane is not None else None
    if limit is not None:
        target = min(target, float(limit))
    return max(target, 0.0)


def lane_change_length(speed: float) -> float:
    """Distance [m] in which the ego's lane keeping moves it the 4 m into the
    right main lane at ``speed`` [m/s]: about one second of driving
    (highway-env's lateral controller closes the offset with a 0.6 s time
    constant), at least 6 m (its heading stays within 45 degrees of the
    lane's), at most the 20 m measured at cruising speed; whole metres, so the
    few paths are computed once."""
    return float(math.floor(min(max(speed * _LANE_CHANGE_TIME, 6.0), _LANE_CHANGE_MAX)))
