"""numpy rasterizer for RampMerge frames (no matplotlib, no pygame)."""

from __future__ import annotations

import math

import numpy as np

from ._geometry import RampGeometry

__all__ = ["Canvas"]

_GRASS = (96, 140, 80)
_ROAD = (90, 90, 90)
_MARK = (235, 235, 235)
_EGO = (40, 110, 230)
_HOST = (230, 170, 30)
_RING = (220, 40, 40)
_DEST = (250, 250, 250)


class Canvas:
    """Static background of one road plus drawing of the moving parts.

    Parameters
    ----------
    geometry : RampGeometry
    lane_width : float, [m]
    width : int, [px]
        Image width; the height follows from the road's aspect ratio.
    """

    def __init__(self, geometry: RampGeometry, lane_width: float, width: int = 640):
        g = geometry
        x0, y0 = g.start
        self.x_min = x0 - 10.0
        self.x_max = g.x_dest + 15.0
        self.y_min = y0 - 10.0
        self.y_max = 15.0
        self.scale = width / (self.x_max - self.x_min)  # [px/m]
        self.width = width
        self.height = max(16, math.ceil((self.y_max - self.y_min) * self.scale))
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[:] = _GRASS
        half = 0.5 * lane_width
        # Main lane: a horizontal band around y = 0 over the whole image.
        r_top, r_bot = self._row(half), self._row(-half)
        img[r_top : r_bot + 1, :] = _ROAD
        # Ramp: stamp discs of radius half a lane along the path up to the merge.
        for px, py in g.polyline(-10.0, g.s_merge, 300):
            self._disc(img, px, py, half, _ROAD)
        img[self._row(half), :] = _MARK
        img[self._row(-half), : self._col(g.x_merge)] = _MARK
        c = self._col(g.x_dest)
        img[r_top : r_bot + 1, max(0, c - 1) : c + 1] = _DEST
        self.background = img

    def _col(self, x: float) -> int:
        return int(np.clip(round((x - self.x_min) * self.scale), 0, self.width - 1))

    def _row(self, y: float) -> int:
        return int(np.clip(round((self.y_max - y) * self.scale), 0, self.height - 1))

    def _box(
        self, x: float, y: float, r: float
    ) -> tuple[slice, slice, np.ndarray, np.ndarray]:
        c0, c1 = self._col(x - r), self._col(x + r) + 1
        r0, r1 = self._row(y + r), self._row(y - r) + 1
        wx = self.x_min + (np.arange(c0, c1) + 0.5) / self.scale
        wy = self.y_max - (np.arange(r0, r1) + 0.5) / self.scale
        return slice(r0, r1), slice(c0, c1), wx[None, :], wy[:, None]

    def _disc(
        self,
        img: np.ndarray,
        x: float,
        y: float,
        r: float,
        color: tuple[int, int, int],
    ) -> None:
        rs, cs, wx, wy = self._box(x, y, r)
        mask = (wx - x) ** 2 + (wy - y) ** 2 <= r * r
        img[rs, cs][mask] = color

    def draw(
        self,
        ego: tuple[float, float, float, float],
        hosts: list[tuple[float, float, float, float]],
        length: float,
        width: float,
        r_safe: float,
    ) -> np.ndarray:
        """One frame, shape (H, W, 3), uint8.

        Parameters
        ----------
        ego : (x, y, cos, sin)
            Ego centre [m] and heading.
        hosts : list of (x, y, cos, sin)
        length, width : float, [m]
            Vehicle footprint.
        r_safe : float, [m]
            Radius of the safety ring drawn around the ego.
        """
        img = self.background.copy()
        for x, y, c, s in hosts:
            self._rect(img, x, y, c, s, length, width, _HOST)
        x, y, c, s = ego
        self._rect(img, x, y, c, s, length, width, _EGO)
        rs, cs, wx, wy = self._box(x, y, r_safe + 0.5)
        d = np.sqrt((wx - x) ** 2 + (wy - y) ** 2)
        ring = np.abs(d - r_safe) <= max(0.25, 0.6 / self.scale)
        img[rs, cs][ring] = _RING
        return img

    def _rect(
        self,
        img: np.ndarray,
        x: float,
        y: float,
        c: float,
        s: float,
        length: float,
        width: float,
        color: tuple[int, int, int],
    ) -> None:
        rs, cs, wx, wy = self._box(x, y, 0.5 * math.hypot(length, width))
        dx, dy = wx - x, wy - y
        lon = dx * c + dy * s
        lat = -dx * s + dy * c
        mask = (np.abs(lon) <= 0.5 * length) & (np.abs(lat) <= 0.5 * width)
        img[rs, cs][mask] = color
