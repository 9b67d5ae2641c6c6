"""Exact backend, one problem in plain floats (``n <= 2``).

Inside an env wrapper a dozen numpy calls on arrays of a few entries cost more
than the solve, so one problem is solved with Python floats: 1-D as an
interval clip (:func:`filter_1d` does the whole call in one pass over the
rows), 2-D by the algorithm of :func:`pcbf_filter.qp.exact_batch.exact_hard`
(:func:`solve_2d`), infeasible 2-D problems by
:func:`pcbf_filter.qp.relaxed.exact_relaxed`.
"""

from __future__ import annotations

import math

from ..validation import FloatArray
from ._common import _MAGNITUDE_MAX, _RHS_MAX, _ZERO_ROW, Box, _check_magnitude
from .relaxed import exact_relaxed

__all__ = ["filter_1d", "solve_1d", "solve_2d", "step_2d"]

# |g_k . d_j| below this: row k is parallel to the line of row j.
_PARALLEL = 1e-12


def filter_1d(
    a_nom: FloatArray,
    A: FloatArray,
    b: FloatArray,
    lo: float,
    hi: float,
    rho: float,
    tol: float,
) -> tuple[float, bool, float, list[float], list[bool]]:
    """One 1-D problem in one pass over the rows (the per-step path of a
    longitudinal-action env).

    Returns
    -------
    x : float
        The answer, within ``[lo, hi]``.
    relaxed : bool
        Whether the rows and bounds could not all hold.
    violation : float
        ``max_i (A_i x - b_i)^+``.
    slack, active : list
        Per row ``(A_i x - b_i)^+`` and whether it binds or is violated.
    """
    a = float(a_nom[0])
    if not -_MAGNITUDE_MAX <= a <= _MAGNITUDE_MAX:
        _check_magnitude("a_nom", a_nom)
    x = lo if a < lo else (hi if a > hi else a)
    g, c = A.ravel().tolist(), b.tolist()
    unit_g, unit_c = [], []
    relaxed = unsafe = False
    for gi, ci in zip(g, c, strict=True):
        ag = abs(gi)
        if ag > _ZERO_ROW:
            unit_g.append(gi / ag)
            unit_c.append(ci / ag)
            unsafe = unsafe or gi * x > ci + tol * ag
        else:  # the action cannot change this row
            relaxed = relaxed or ci < 0.0
    if unsafe:
        x, feasible = solve_1d(a, unit_g, unit_c, lo, hi, rho, tol)
        x = lo if x < lo else (hi if x > hi else x)
        relaxed = relaxed or not feasible
    slack, active = [], []
    violation = 0.0
    for gi, ci in zip(g, c, strict=True):
        r = gi * x - ci
        ag = abs(gi)
        slack.append(r if r > 0.0 else 0.0)
        active.append(r > 0.0 or (ag > _ZERO_ROW and r >= -1e-7 * ag))
        violation = r if r > violation else violation
    return x, relaxed, violation, slack, active


def step_2d(
    a_nom: FloatArray, An: FloatArray, bn: FloatArray, box: Box, rho: float
) -> tuple[list[float], bool, bool]:
    """One 2-D problem on unit rows: (x, feasible, inaccurate); the relaxed
    answer where infeasible (never inaccurate)."""
    lo, hi, tol = box
    a = a_nom.tolist()
    x0, y0, feas = solve_2d(
        a[0], a[1], An.tolist(), bn.tolist(), lo.tolist(), hi.tolist(), tol
    )
    if feas:
        return [x0, y0], True, False
    xs = exact_relaxed(a_nom[None], An[None], bn[None], lo, hi, rho)[0].tolist()
    return xs, False, False


def solve_2d(
    ax: float,
    ay: float,
    rows: list[list[float]],
    rhs: list[float],
    lo: list[float],
    hi: list[float],
    tol: float,
) -> tuple[float, float, bool]:
    """Exact 2-D filter of one problem on unit rows, in plain floats.

    The algorithm of :func:`pcbf_filter.qp.exact_batch.exact_hard` (stage 1,
    then the 1-D clip on the line of every violated constraint) for a single
    problem, where a few dozen float operations beat a hundred numpy calls.
    Returns (x, y, feasible); when infeasible, the nominal action is returned
    for the caller to relax.
    """
    # (Huge right-hand sides need no clipping here: float arithmetic does not
    # raise, and such rows never bind or make the problem infeasible anyway.)
    cons = [(g[0], g[1], c) for g, c in zip(rows, rhs, strict=True)]
    cons += [(1.0, 0.0, hi[0]), (0.0, 1.0, hi[1]), (-1.0, 0.0, -lo[0])]
    cons.append((0.0, -1.0, -lo[1]))
    v = [gx * ax + gy * ay - h for gx, gy, h in cons]
    vmax = max(v)
    if vmax <= tol:
        return ax, ay, True
    gx, gy, hj = cons[v.index(vmax)]
    tau = ay * gx - ax * gy
    x1, y1 = hj * gx - tau * gy, hj * gy + tau * gx
    if all(kx * x1 + ky * y1 <= hk + tol for kx, ky, hk in cons):
        return x1, y1, True
    best, bx, by = math.inf, ax, ay
    for (gx, gy, hj), vj in zip(cons, v, strict=True):
        if vj <= tol:
            continue
        dx, dy = -gy, gx
        t_lo, t_hi = -math.inf, math.inf
        # (The line's own constraint is parallel with r = h_j (1 - |g_j|^2),
        # round-off, unless |h_j| is beyond the box by ~1e6 and the line
        # outside it anyway.)
        for kx, ky, hk in cons:
            s = kx * dx + ky * dy
            r = hk - (kx * gx + ky * gy) * hj
            if s > _PARALLEL:
                t_hi = min(t_hi, r / s)
            elif s < -_PARALLEL:
                t_lo = max(t_lo, r / s)
            elif r < -tol:
                break
        else:
            if t_lo <= t_hi + tol:
                t = min(max(t_lo, ay * gx - ax * gy), max(t_hi, t_lo))
                px, py = hj * gx + t * dx, hj * gy + t * dy
                f = px * (px - 2.0 * ax) + py * (py - 2.0 * ay)
                if f < best:
                    best, bx, by = f, px, py
    return bx, by, best < math.inf


def solve_1d(
    a: float,
    g: list[float],
    c: list[float],
    lo: float,
    hi: float,
    rho: float,
    tol: float,
) -> tuple[float, bool]:
    """Exact 1-D filter on unit rows ``g_i a <= c_i`` in plain floats; returns
    (action, feasible). A few rows in Python beat a dozen numpy calls."""
    upper, lower = hi, lo
    for gi, ci in zip(g, c, strict=True):
        if gi > 0.0:
            upper = min(upper, ci / gi)
        elif gi < 0.0:
            lower = max(lower, ci / gi)
    if lower <= upper + tol:
        return min(max(a, lower), max(upper, lower)), True
    c = [min(max(ci, -_RHS_MAX), _RHS_MAX) for ci in c]  # see _RHS_MAX
    # Relaxed: f(x) = (x - a)^2 + rho sum (g x - c)_+^2 is a convex piecewise
    # quadratic with breakpoints c_i / g_i; on each piece inside the box the
    # penalised rows are fixed, so clip that piece's stationary point into it.
    cuts = sorted(
        {lo, hi, *(ci / gi for gi, ci in zip(g, c, strict=True) if gi != 0.0)}
    )
    pts = [x for x in cuts if lo <= x <= hi]
    # Rows violated everywhere in the box (c_i below the least g_i x): always
    # penalised, their constant c_i^2 is dropped from f with a^2, which would
    # swamp the pieces' differences.
    hopeless = [
        ci < (gi * lo if gi > 0.0 else gi * hi) for gi, ci in zip(g, c, strict=True)
    ]
    best_x, best_f = lo, math.inf
    for left, right in zip(pts[:-1] or pts, pts[1:] or pts, strict=True):
        mid = 0.5 * (left + right)
        q, r = 1.0, a
        for gi, ci in zip(g, c, strict=True):
            if gi * mid - ci > 0.0:
                q += rho * gi * gi
                r += rho * gi * ci
        x = min(max(r / q, left), right)
        f = x * (x - 2.0 * a)
        for gi, ci, always in zip(g, c, hopeless, strict=True):
            gx = gi * x
            f += rho * (gx * (gx - 2.0 * ci) if always else max(gx - ci, 0.0) ** 2)
        if f < best_f:
            best_x, best_f = x, f
    return best_x, False
