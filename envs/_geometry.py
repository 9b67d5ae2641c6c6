"""Geometry of the RampMerge road: a straight main lane and a curved on-ramp.

World frame: ``x`` along the main road (direction of travel), ``y`` to the left,
both in metres. The host lane centre line is ``y = 0``. The ego path is

1. an entry straight of length ``entry_length`` with heading ``theta0``,
2. a right-turning circular arc of radius ``radius`` from heading ``theta0`` to
   heading 0, tangent to the lane at the merge point ``(x_merge, 0)``,
3. the host lane from the merge point to the destination ``(x_dest, 0)``.

Arc length ``s`` along this path is the ego's progress: ``s = 0`` at the start
of the entry straight, ``s_merge = entry_length + radius * theta0`` at the merge
point, ``s_dest = s_merge + dest_after_merge`` at the destination. The entry
straight extends backwards past ``s = 0`` and the lane past the destination, so
every point of the plane has a projection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RampGeometry"]


@dataclass(frozen=True)
class RampGeometry:
    """Derived constants of the road and a fast scalar projection onto the path.

    Parameters
    ----------
    radius : float, [m]
        Radius of the ramp's arc.
    theta0 : float, [rad]
        Heading of the entry straight (0 < theta0 < pi/2).
    entry_length : float, [m]
        Length of the entry straight before the arc.
    dest_after_merge : float, [m]
        Distance from the merge point to the destination along the lane.
    x_merge : float, default 0.0, [m]
        ``x`` of the merge point.
    """

    radius: float
    theta0: float
    entry_length: float
    dest_after_merge: float
    x_merge: float = 0.0

    @property
    def s_arc(self) -> float:
        """Arc length at the start of the arc [m]."""
        return self.entry_length

    @property
    def s_merge(self) -> float:
        """Arc length at the merge point [m]."""
        return self.entry_length + self.radius * self.theta0

    @property
    def s_dest(self) -> float:
        """Arc length at the destination [m]."""
        return self.s_merge + self.dest_after_merge

    @property
    def x_dest(self) -> float:
        """``x`` of the destination (on the lane, ``y = 0``) [m]."""
        return self.x_merge + self.dest_after_merge

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the arc [m]."""
        return (self.x_merge, -self.radius)

    @property
    def arc_start(self) -> tuple[float, float]:
        """Point where the entry straight meets the arc [m]."""
        r, t = self.radius, self.theta0
        return (self.x_merge - r * math.sin(t), -r + r * math.cos(t))

    @property
    def start(self) -> tuple[float, float]:
        """Start of the path, ``s = 0`` [m]."""
        x1, y1 = self.arc_start
        c, s = math.cos(self.theta0), math.sin(self.theta0)
        return (x1 - self.entry_length * c, y1 - self.entry_length * s)

    def project(self, x: float, y: float) -> tuple[float, float, float, float, float]:
        """Project a point onto the path.

        Parameters
        ----------
        x, y : float, [m]

        Returns
        -------
        s : float, [m]
            Arc length of the projection.
        e : float, [m]
            Signed lateral offset, positive to the left of the path.
        tx, ty : float
            Unit tangent of the path at ``s``.
        kappa : float, [1/m]
            Signed curvature at ``s`` (negative: the arc turns right).
        """
        if x >= self.x_merge:
            return self.s_merge + (x - self.x_merge), y, 1.0, 0.0, 0.0
        r = self.radius
        cx, cy = self.x_merge, -r
        rx, ry = x - cx, y - cy
        # phi is the angle from +y about the centre, positive towards +x; the arc
        # spans phi in [-theta0, 0].
        phi = math.atan2(rx, ry)
        if phi >= -self.theta0:
            dist = math.hypot(rx, ry)
            return (
                self.s_merge + r * phi,
                dist - r,
                math.cos(phi),
                -math.sin(phi),
                -1.0 / r,
            )
        x1, y1 = self.arc_start
        c, s = math.cos(self.theta0), math.sin(self.theta0)
        dx, dy = x - x1, y - y1
        return self.entry_length + dx * c + dy * s, -dx * s + dy * c, c, s, 0.0

    def point(self, s: float) -> tuple[float, float, float, float]:
        """Point and unit tangent of the path at arc length ``s``.

        Returns
        -------
        x, y : float, [m]
        tx, ty : float
        """
        if s >= self.s_merge:
            return self.x_merge + (s - self.s_merge), 0.0, 1.0, 0.0
        if s >= self.entry_length:
            phi = (s - self.s_merge) / self.radius
            r = self.radius
            return (
                self.x_merge + r * math.sin(phi),
                -r + r * math.cos(phi),
                math.cos(phi),
                -math.sin(phi),
            )
        x0, y0 = self.start
        c, sn = math.cos(self.theta0), math.sin(self.theta0)
        return x0 + s * c, y0 + s * sn, c, sn

    def polyline(self, s_from: float, s_to: float, n: int = 200) -> np.ndarray:
        """Points of the path between two arc lengths, shape (n, 2), [m]."""
        return np.array([self.point(s)[:2] for s in np.linspace(s_from, s_to, n)])
