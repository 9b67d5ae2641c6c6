"""The road of SumoRampMerge-v0 as SUMO built it, the ego's path along it, and
the oriented-rectangle collision test."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ACC_LANE", "RAMP_LANE", "SumoRoad", "rectangles_overlap"]

# The ego's lanes: the ramp, the ramp's junction, the acceleration lane, the
# right main lane it changes into.
RAMP_LANE, _JUNCTION, ACC_LANE, _TARGET = (
    "ramp_0",
    ":acc_start_2_0",
    "merge_0",
    "merge_1",
)
_FAR = 1.0e4  # [m] path end, beyond any episode


@dataclass(frozen=True, eq=False)
class SumoRoad:
    """Lane shapes and the landmarks of the ego's path, read from SUMO once
    per env (:meth:`read`). Lengths in metres, SUMO's coordinates.

    Attributes
    ----------
    ramp_pts : ndarray, shape (R, 2)
        The ramp's centre line (ramp lane and its junction).
    ramp_s : ndarray, shape (R,)
        Arc length along it (scaled to SUMO's lane lengths).
    s_acc, y_acc : float
        Arc length and y where the acceleration lane starts.
    y_target, lane_width : float
        Centre y and width of the right main lane.
    x_switch, s_merge : float
        x and arc length where the ego's lane change starts.
    s_dest, x_dest, p_dest : float, float, ndarray (2,)
        The destination.
    shapes, widths : dict
        Every lane's centre line and width (for drawing).
    """

    ramp_pts: np.ndarray
    ramp_s: np.ndarray
    s_acc: float
    y_acc: float
    y_target: float
    lane_width: float
    x_switch: float
    s_merge: float
    s_dest: float
    x_dest: float
    p_dest: np.ndarray
    shapes: dict[str, np.ndarray]
    widths: dict[str, float]

    @classmethod
    def read(cls, api: Any, merge_offset: float, dest_after_merge: float) -> SumoRoad:
        """The road from SUMO's ``api.lane``, the lane change starting
        ``merge_offset`` into the acceleration lane and the destination
        ``dest_after_merge`` after that."""
        ramp = np.array(api.lane.getShape(RAMP_LANE) + api.lane.getShape(_JUNCTION)[1:])
        acc = np.array(api.lane.getShape(ACC_LANE))
        y_target = float(api.lane.getShape(_TARGET)[0][1])
        # Arc length along the ramp (lane lengths: SUMO's odometer agrees).
        seg = np.hypot(*np.diff(ramp, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        s_acc = float(api.lane.getLength(RAMP_LANE) + api.lane.getLength(_JUNCTION))
        cum *= s_acc / cum[-1]
        x_switch = float(acc[0, 0]) + merge_offset
        s_merge = s_acc + merge_offset
        x_dest = x_switch + dest_after_merge
        shapes = {
            lane: np.array(api.lane.getShape(lane)) for lane in api.lane.getIDList()
        }
        return cls(
            ramp_pts=ramp,
            ramp_s=cum,
            s_acc=s_acc,
            y_acc=float(acc[0, 1]),
            y_target=y_target,
            lane_width=float(api.lane.getWidth(_TARGET)),
            x_switch=x_switch,
            s_merge=s_merge,
            s_dest=s_merge + dest_after_merge,
            x_dest=x_dest,
            p_dest=np.array([x_dest, y_target]),
            shapes=shapes,
            widths={lane: float(api.lane.getWidth(lane)) for lane in shapes},
        )

    def ego_path(
        self, p: np.ndarray, s: float, lc_len: float, lc_requested: bool
    ) -> np.ndarray:
        """The polyline SUMO makes the ego follow, from behind it on, (P, 2) [m]:
        ramp, acceleration lane, the lane change (``lc_len`` [m] long), the
        right main lane; for an ego at ``p`` [m], arc length ``s`` [m], whose
        lane change was requested or not."""
        y_t = self.y_target
        x, y = float(p[0]), float(p[1])
        if s < self.s_acc:  # on the ramp
            i0 = max(int(np.searchsorted(self.ramp_s, s)) - 1, 0)
            pts = [*self.ramp_pts[i0:], (self.x_switch, self.y_acc)]
            pts += [(self.x_switch + lc_len, y_t)]
        elif not lc_requested and x < self.x_switch:  # acceleration lane
            pts = [(x - 1.0, self.y_acc), (self.x_switch, self.y_acc)]
            pts += [(self.x_switch + lc_len, y_t)]
        elif abs(y - y_t) > 0.05:  # changing lanes
            left = abs(y - y_t) / self.lane_width
            pts = [(x - 0.1, y - 0.1 * (y_t - y) / max(left * lc_len, 0.1)), (x, y)]
            pts += [(x + left * lc_len, y_t)]
        else:
            pts = [(x - 1.0, y_t)]
        pts.append((_FAR, y_t))
        return np.array(pts, dtype=np.float64)


def rectangles_overlap(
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
