"""Footprints: the clearance of the ego's and another vehicle's rectangles.

A state with a ``footprint = (length, width)`` [m] gives every vehicle that
rectangle, along its heading (the ego's: its path's direction at each sample;
another vehicle's: its velocity after the acceleration). Their clearance is
the separating-axis gap on the four axes (:func:`_clearance`): ``> 0`` the
rectangles do not overlap. The ranking of candidates when none is
recoverable reads it (:mod:`~pcbf_filter.lookahead.ranking`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..validation import FloatArray
from .ego import _STOP_SPEED, _Ego


def sampled_clearance(
    ego: _Ego,
    wo: Any,
    z: Any,
    s: FloatArray,
    c: Any,
    r: Any,
    footprint: tuple[float, float],
) -> FloatArray:
    """The clearance [m] of the rectangles (C, B, k, J) at the sampled check's
    points: the ego on its path at ``z`` (C, B, J), complex, arc lengths
    ``s``, the other vehicles with velocities ``wo`` (k,) at relative
    positions ``r`` (C, B, k, J) and closest points ``c``.

    1. The ego's heading at each sample: its path's direction there; each
       segment takes the smaller clearance at the headings of both its ends
       (the tail: the horizon's).
    2. The clearance at each segment's closest point and at each sample."""
    u = np.interp(s + 0.5, ego.ps, ego.pz) - z
    u = (u / np.maximum(np.abs(u), 1e-12))[:, :, None]  # (C, B, 1, J)
    ux, uy = u.real, u.imag
    # Segments j (between samples j and j + 1) at the headings of both
    # ends; the tail at the horizon's.
    ux1 = np.concatenate([ux[..., 1:], ux[..., -1:]], -1)
    uy1 = np.concatenate([uy[..., 1:], uy[..., -1:]], -1)
    end_speed = np.abs(wo)
    known = end_speed > _STOP_SPEED
    ox = np.where(known, wo.real, 1.0) / np.where(known, end_speed, 1.0)
    oy = np.where(known, wo.imag, 0.0) / np.where(known, end_speed, 1.0)
    o = (ox[:, None], oy[:, None], known[:, None])  # (k, 1)
    cx, cy, rx, ry = c.real, c.imag, r.real, r.imag
    # Shared by the three calls: the pair's reach at the headings (at the
    # later ends': the same, shifted by one sample) and the closest
    # points' projections on the others' axes.
    reach = _pair_reach(ux, uy, o[0], o[1], footprint)
    reach1 = (
        np.concatenate([reach[0][..., 1:], reach[0][..., -1:]], -1),
        np.concatenate([reach[1][..., 1:], reach[1][..., -1:]], -1),
    )
    other = (np.abs(cx * o[0] + cy * o[1]), np.abs(cy * o[0] - cx * o[1]))
    return np.asarray(
        np.minimum(
            np.minimum(
                _clearance(cx, cy, ux, uy, *o, footprint, reach, other),
                _clearance(cx, cy, ux1, uy1, *o, footprint, reach1, other),
            ),
            _clearance(rx, ry, ux, uy, *o, footprint, reach),
        )
    )


def _pair_reach(
    ux: FloatArray,
    uy: FloatArray,
    ox: FloatArray,
    oy: FloatArray,
    footprint: tuple[float, float],
) -> tuple[FloatArray, FloatArray]:
    """Half-extents [m] of two ``footprint`` rectangles with headings ``u`` and
    ``o`` together, along either heading and across it (of
    :func:`_clearance`)."""
    hl, hw = 0.5 * footprint[0], 0.5 * footprint[1]
    cos = np.abs(ux * ox + uy * oy)
    sin = np.abs(ux * oy - uy * ox)
    return hl + hl * cos + hw * sin, hw + hl * sin + hw * cos


def _clearance(
    px: FloatArray,
    py: FloatArray,
    ux: FloatArray,
    uy: FloatArray,
    ox: FloatArray,
    oy: FloatArray,
    o_known: Any,
    footprint: tuple[float, float],
    reach: tuple[FloatArray, FloatArray] | None = None,
    other: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Clearance [m] of two ``footprint = (length, width)`` rectangles, the
    ego's (heading ``u``) at ``p`` from the other's (heading ``o``), by the
    separating-axis test on the four axes: the largest gap between their
    projections. ``> 0``: the rectangles do not overlap; ``<= 0`` they may.
    An other vehicle without a heading (``o_known`` false, stopped) is taken
    in every orientation (its half-diagonal). ``reach``
    (:func:`_pair_reach` of ``u`` and ``o``) and ``other`` (``|p . o|,
    |p x o|``) may be passed where several calls share them."""
    hl, hw = 0.5 * footprint[0], 0.5 * footprint[1]
    reach_l, reach_w = (
        _pair_reach(ux, uy, ox, oy, footprint) if reach is None else reach
    )
    along_o, across_o = (
        (np.abs(px * ox + py * oy), np.abs(py * ox - px * oy))
        if other is None
        else other
    )
    along_e = np.abs(px * ux + py * uy)
    across_e = np.abs(py * ux - px * uy)
    gap = np.maximum(
        np.maximum(along_o - reach_l, across_o - reach_w),
        np.maximum(along_e - reach_l, across_e - reach_w),
    )
    if np.all(o_known):  # (every other vehicle has a heading)
        return np.asarray(gap)
    diag = math.hypot(hl, hw)
    unknown = np.maximum(along_e - (hl + diag), across_e - (hw + diag))
    return np.asarray(np.where(o_known, gap, unknown))
