"""Footprints: the clearance of the ego's and another vehicle's rectangles.

A state with a ``footprint = (length, width)`` [m] gives every vehicle that
rectangle, along its heading (the ego's: its path's direction at each sample;
another vehicle's: its velocity after the acceleration). Their clearance is
the separating-axis gap on the four axes (:func:`sat_gap`): ``> 0`` the
rectangles do not overlap. The ranking of candidates when none is
recoverable reads it (:mod:`~pcbf_filter.lookahead.ranking`).
"""

from __future__ import annotations

import math

from .._jit import kernel

__all__ = ["pair_reach", "rect_clearance", "sat_gap"]


@kernel
def pair_reach(
    ux: float, uy: float, ox: float, oy: float, hl: float, hw: float
) -> tuple[float, float]:
    """Half-extents [m] of two rectangles of half-length ``hl`` and
    half-width ``hw`` with headings ``u`` and ``o`` together, along either
    heading and across it (of :func:`sat_gap`)."""
    cos = abs(ux * ox + uy * oy)
    sin = abs(ux * oy - uy * ox)
    return hl + hl * cos + hw * sin, hw + hl * sin + hw * cos


@kernel
def sat_gap(
    along_o: float,
    across_o: float,
    along_e: float,
    across_e: float,
    reach_l: float,
    reach_w: float,
    o_known: bool,
    hl: float,
    hw: float,
    diag: float,
) -> float:
    """Clearance [m] of two rectangles by the separating-axis test on the
    four axes: the largest gap between their projections, from the relative
    position's projections on the other's heading (``along_o, across_o``,
    absolute) and on the ego's (``along_e, across_e``) and the pair's reach
    (:func:`pair_reach`). ``> 0``: the rectangles do not overlap; ``<= 0``
    they may. An other vehicle without a heading (``o_known`` false,
    stopped) is taken in every orientation (its half-diagonal ``diag``)."""
    if not o_known:
        return max(along_e - (hl + diag), across_e - (hw + diag))
    return max(
        max(along_o - reach_l, across_o - reach_w),
        max(along_e - reach_l, across_e - reach_w),
    )


@kernel
def rect_clearance(
    px: float,
    py: float,
    ux: float,
    uy: float,
    ox: float,
    oy: float,
    o_known: bool,
    length: float,
    width: float,
) -> float:
    """Clearance [m] of two ``length x width`` rectangles, the ego's (heading
    ``u``) at ``p`` from the other's (heading ``o``): :func:`sat_gap` with
    its projections and reach."""
    hl, hw = 0.5 * length, 0.5 * width
    reach_l, reach_w = pair_reach(ux, uy, ox, oy, hl, hw)
    along_o, across_o = abs(px * ox + py * oy), abs(py * ox - px * oy)
    along_e, across_e = abs(px * ux + py * uy), abs(py * ux - px * uy)
    diag = math.hypot(hl, hw)
    return sat_gap(
        along_o, across_o, along_e, across_e, reach_l, reach_w, o_known, hl, hw, diag
    )
