"""numpy rasterizer for the envs' ``rgb_array`` frames (no matplotlib, no pygame)."""

from __future__ import annotations

import math

import numpy as np

from ._geometry import RampGeometry

__all__ = ["Canvas", "FollowView"]

_GRASS = (96, 140, 80)
_ROAD = (90, 90, 90)
_MARK = (235, 235, 235)
_EGO = (40, 110, 230)
_HOST = (230, 170, 30)
_RING = (220, 40, 40)
_DEST = (250, 250, 250)
_GHOST = (150, 185, 240)
_TRACK = (170, 200, 245)

Color = tuple[int, int, int]


class _Raster:
    """World-to-pixel mapping (x right, y up) and shape drawing.

    ``x_min`` and ``y_max`` [m] are the world coordinates of the top-left
    corner, ``scale`` [px/m]; every vehicle is a ``footprint = (length,
    width)`` [m] rectangle, the ego has a ring of radius ``r_safe`` [m].
    """

    x_min: float
    y_max: float
    scale: float
    width: int
    height: int

    def __init__(self, footprint: tuple[float, float], r_safe: float) -> None:
        self.footprint = footprint
        self.r_safe = r_safe

    def _vehicles(
        self,
        img: np.ndarray,
        ego: tuple[float, float, float, float],
        others: list[tuple[float, float, float, float]],
    ) -> np.ndarray:
        """Draw ``others`` (x, y, cos, sin), then ``ego`` with its safety ring."""
        length, width = self.footprint
        for other in others:
            self._rect(img, *other, length, width, _HOST)
        x, y, c, s = ego
        self._rect(img, x, y, c, s, length, width, _EGO)
        self._ring(img, x, y, self.r_safe, _RING)
        return img

    def _grass(
        self, window: tuple[float, float, float, float], width: int
    ) -> np.ndarray:
        """Set the pixel grid: ``window = (x_min, x_max, y_min, y_max)`` [m]
        drawn ``width`` px wide (the height follows, at least 16 px); an image
        of grass on that grid."""
        self.x_min, self.x_max, self.y_min, self.y_max = window
        self.scale = width / (self.x_max - self.x_min)  # [px/m]
        self.width = width
        self.height = max(16, math.ceil((self.y_max - self.y_min) * self.scale))
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[:] = _GRASS
        return img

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

    def _disc(self, img: np.ndarray, x: float, y: float, r: float, c: Color) -> None:
        rs, cs, wx, wy = self._box(x, y, r)
        mask = (wx - x) ** 2 + (wy - y) ** 2 <= r * r
        img[rs, cs][mask] = c

    def _ring(self, img: np.ndarray, x: float, y: float, r: float, c: Color) -> None:
        rs, cs, wx, wy = self._box(x, y, r + 0.5)
        d = np.sqrt((wx - x) ** 2 + (wy - y) ** 2)
        ring = np.abs(d - r) <= max(0.25, 0.6 / self.scale)
        img[rs, cs][ring] = c

    def _rect(
        self,
        img: np.ndarray,
        x: float,
        y: float,
        c: float,
        s: float,
        length: float,
        width: float,
        color: Color,
    ) -> None:
        rs, cs, wx, wy = self._box(x, y, 0.5 * math.hypot(length, width))
        dx, dy = wx - x, wy - y
        lon = dx * c + dy * s
        lat = -dx * s + dy * c
        mask = (np.abs(lon) <= 0.5 * length) & (np.abs(lat) <= 0.5 * width)
        img[rs, cs][mask] = color


class Canvas(_Raster):
    """Static background of one road plus drawing of the moving parts.

    Parameters
    ----------
    geometry : RampGeometry
    lane_width : float, [m]
    footprint : (float, float), [m]
        Vehicle length and width.
    r_safe : float, [m]
        Radius of the safety ring drawn around the ego.
    width : int, [px]
        Image width; the height follows from the road's aspect ratio.
    """

    def __init__(
        self,
        geometry: RampGeometry,
        lane_width: float,
        footprint: tuple[float, float],
        r_safe: float,
        width: int = 640,
    ) -> None:
        super().__init__(footprint, r_safe)
        g = geometry
        x0, y0 = g.start
        img = self._grass((x0 - 10.0, g.x_dest + 15.0, y0 - 10.0, 15.0), width)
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

    def draw(
        self,
        ego: tuple[float, float, float, float],
        hosts: list[tuple[float, float, float, float]],
    ) -> np.ndarray:
        """One frame, shape (H, W, 3), uint8: ``ego`` and ``hosts``, each
        ``(x, y, cos, sin)``: centre [m] and heading."""
        return self._vehicles(self.background.copy(), ego, hosts)


class FollowView(_Raster):
    """A fixed-size window that follows the ego over a straight road band.

    For recorded scenes without a road model (NGSIM): the road is the band of
    lateral positions the recorded vehicles use, widened by half a lane.

    Parameters
    ----------
    y_range : (float, float), [m]
        Lateral extent of the road's lane centres.
    lane_width : float, [m]
    footprint : (float, float), [m]
        Vehicle length and width.
    r_safe : float, [m]
        Radius of the safety ring around the ego.
    width, height : int, [px]
        Frame size; the window spans ``width / scale`` metres along x.
    scale : float, [px/m]
    behind : float
        Fraction of the window behind the ego.
    """

    def __init__(
        self,
        y_range: tuple[float, float],
        lane_width: float,
        footprint: tuple[float, float],
        r_safe: float,
        width: int = 600,
        height: int = 150,
        scale: float = 7.5,
        behind: float = 0.35,
    ) -> None:
        super().__init__(footprint, r_safe)
        self.width, self.height, self.scale = width, height, scale
        self._behind = behind * width / scale
        lo, hi = y_range
        self._y_mid = 0.5 * (lo + hi)
        self._road = (lo - 0.5 * lane_width, hi + 0.5 * lane_width)
        self.x_min, self.y_max = 0.0, self._y_mid + 0.5 * height / scale

    def draw(
        self,
        ego: tuple[float, float, float, float],
        others: list[tuple[float, float, float, float]],
        ghost: tuple[float, float, float, float] | None,
        track: np.ndarray,
    ) -> np.ndarray:
        """One frame, shape (height, width, 3), uint8.

        Parameters
        ----------
        ego : (x, y, cos, sin)
            Simulated ego centre [m] and heading.
        others : list of (x, y, cos, sin)
            Other vehicles.
        ghost : (x, y, cos, sin) or None
            The recorded ego now (drawn pale, under the others).
        track : ndarray, shape (T, 2), [m]
            The recorded ego path (drawn as dots).
        """
        self.x_min = ego[0] - self._behind
        x_max = self.x_min + self.width / self.scale
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[:] = _GRASS
        lo, hi = self._road
        img[self._row(hi) : self._row(lo) + 1, :] = _ROAD
        img[self._row(hi), :] = _MARK
        img[self._row(lo), :] = _MARK
        inside = (track[:, 0] >= self.x_min - 1.0) & (track[:, 0] <= x_max + 1.0)
        for px, py in track[inside]:
            self._disc(img, float(px), float(py), 0.3, _TRACK)
        if ghost is not None:
            self._rect(img, *ghost, *self.footprint, _GHOST)
        return self._vehicles(img, ego, others)
