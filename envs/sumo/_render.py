"""numpy frames of SumoRampMerge-v0 (RampMerge-v0's rasterizer, SUMO's lanes)."""

from __future__ import annotations

import itertools

import numpy as np

from envs._render import _DEST, _ROAD, Canvas, _Raster

__all__ = ["SumoCanvas"]


class SumoCanvas(Canvas):
    """Background from SUMO's lane shapes; vehicles drawn by :class:`Canvas`.

    Parameters
    ----------
    shapes : dict of str to ndarray, shape (P, 2), [m]
        Lane centre lines (internal lanes included).
    widths : dict of str to float, [m]
    dest : (float, float), [m]
        Destination, marked across the road.
    footprint : (float, float), [m]
        Vehicle length and width.
    r_safe : float, [m]
        Radius of the safety ring drawn around the ego.
    width : int, [px]
    window : (x_min, x_max, y_min, y_max), [m]
        The drawn part of the network.
    """

    def __init__(
        self,
        shapes: dict[str, np.ndarray],
        widths: dict[str, float],
        dest: tuple[float, float],
        footprint: tuple[float, float],
        r_safe: float,
        width: int = 640,
        window: tuple[float, float, float, float] = (-125.0, 160.0, -30.0, 4.0),
    ) -> None:
        _Raster.__init__(self, footprint, r_safe)
        img = self._grass(window, width)
        # Each lane segment: the pixels within half a lane width of it.
        xs = self.x_min + (np.arange(self.width) + 0.5) / self.scale
        ys = self.y_max - (np.arange(self.height) + 0.5) / self.scale
        px, py = np.meshgrid(xs, ys)
        road = np.zeros(px.shape, dtype=bool)
        for lane, pts in shapes.items():
            half = 0.5 * widths[lane]
            for a, b in itertools.pairwise(pts):
                d = b - a
                t = ((px - a[0]) * d[0] + (py - a[1]) * d[1]) / max(float(d @ d), 1e-12)
                t = np.clip(t, 0.0, 1.0)
                road |= np.hypot(px - a[0] - t * d[0], py - a[1] - t * d[1]) <= half
        img[road] = _ROAD
        c = self._col(dest[0])
        r0, r1 = self._row(dest[1] + 1.75), self._row(dest[1] - 1.75)
        img[r0 : r1 + 1, max(0, c - 1) : c + 1] = _DEST
        self.background = img
