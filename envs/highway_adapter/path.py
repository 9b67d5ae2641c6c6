"""The ego's path: its lane's centre line and the lanes its route takes next.

The lane keeping (:class:`.ego.LaneKeptEgo`) follows ``target_lane_index`` and,
2.5 m before the lane's end (highway-env's ``after_end``), switches to
``road.network.next_lane(target, route, position)``. :func:`ego_path` walks
the same function ahead of the ego and appends every lane it picks to the
ego's ``route``, so the ego later takes exactly the lanes the path shows (on a
fork without a route, ``next_lane`` would pick the nearest branch from where
the ego happens to be; with the route it takes the planned one).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane

__all__ = ["ego_path"]

#: The path starts this far behind the ego's projection on its lane [m].
BEHIND = 2.0
#: Sample spacing along curved lanes [m].
SPACING = 2.0
#: Lanes walked at most per call (a safety net for tiny looping lanes).
_MAX_LANES = 200


def ego_path(ego: Any, network: Any, length: float) -> np.ndarray:
    """The centre line the ego's lane keeping follows, shape (P, 2) [m].

    From :data:`BEHIND` behind the ego's projection on its target lane along
    that lane, then the lanes ``next_lane`` picks after it (planned into
    ``ego.route``), until ``length`` [m] ahead of the ego are covered; where
    the road ends, straight on along the last lane's heading.
    """
    index = ego.target_lane_index
    lane = network.get_lane(index)
    s = float(lane.local_coordinates(ego.position)[0])
    start = min(max(s - BEHIND, 0.0), lane.length)
    pieces = [_centre(lane, start, lane.length)]
    covered = lane.length - s
    route = _route_from(ego, index)
    planned = 1  # route[0] is the current lane
    for _ in range(_MAX_LANES):
        if covered >= length:
            break
        if planned < len(route):
            nxt = _follow(network, index, route[planned:], lane)
        else:
            nxt = network.next_lane(index, position=_switch_point(lane))
            if nxt == index:
                break  # the road ends here
            route.append(nxt)
        planned += 1
        index, lane = nxt, network.get_lane(nxt)
        pieces.append(_centre(lane, 0.0, lane.length))
        covered += lane.length
    ego.route = route
    path = _joined(pieces)
    if covered < length:
        end, heading = path[-1], lane.heading_at(lane.length)
        tail = end + (length - covered) * np.array(
            [math.cos(heading), math.sin(heading)]
        )
        path = np.vstack([path, tail])
    return path


def _route_from(ego: Any, index: tuple[Any, ...]) -> list[tuple[Any, ...]]:
    """The ego's route as ``[current lane, next lanes...]``: its planned lanes
    after the current one if it has a route through it, else just the lane."""
    route = list(ego.route or [])
    if route and route[0][:2] == index[:2]:
        return [index, *route[1:]]
    return [index]


def _follow(
    network: Any, index: tuple[Any, ...], rest: list[Any], lane: AbstractLane
) -> tuple[Any, ...]:
    """The lane ``next_lane`` picks after ``index`` with ``rest`` planned
    (given a copy: ``next_lane`` pops what it has passed)."""
    return tuple(
        network.next_lane(index, route=[index, *rest], position=_switch_point(lane))
    )


def _switch_point(lane: AbstractLane) -> np.ndarray:
    """Where the lane keeping switches to the next lane (``after_end``)."""
    return lane.position(lane.length - AbstractLane.VEHICLE_LENGTH / 2, 0.0)


def _centre(lane: AbstractLane, s0: float, s1: float) -> np.ndarray:
    """Centre-line points of ``lane`` from ``s0`` to ``s1`` [m], shape (n, 2):
    the two ends of a straight lane, every :data:`SPACING` m of a curved one."""
    if type(lane) is StraightLane:
        s = np.array([s0, s1])
    else:
        s = np.linspace(s0, s1, max(math.ceil((s1 - s0) / SPACING), 1) + 1)
    return np.array([lane.position(float(x), 0.0) for x in s], dtype=float)


def _joined(pieces: list[np.ndarray]) -> np.ndarray:
    """The pieces as one polyline without repeated points."""
    pts = np.vstack(pieces)
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
    return pts[keep]
