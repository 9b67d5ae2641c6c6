"""Exact backend, batched: ``N`` problems of ``n <= 2`` vectorised with numpy.

1-D: the feasible set is an interval, the answer the clipped nominal. 2-D:
the projection onto the most violated constraint when that is feasible, else
the best 1-D interval clip on the line of a constraint the nominal violates.
Infeasible problems go to :func:`pcbf_filter.qp.relaxed.exact_relaxed` (or,
a few 1-D ones, to :func:`pcbf_filter.qp.exact_float.solve_1d`). Problems
are held as row planes (:mod:`pcbf_filter.qp.planes`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..validation import FloatArray
from ._common import BoolArray, Box
from .exact_float import solve_1d
from .relaxed import exact_relaxed

__all__ = ["exact_hard", "solve_planes"]

# Normals of the box faces a_x <= hi_x, a_y <= hi_y, -a_x <= -lo_x, -a_y <= -lo_y.
_BOX_X = np.array([[1.0], [0.0], [-1.0], [0.0]])
_BOX_Y = np.array([[0.0], [1.0], [0.0], [-1.0]])
# |g_k . d_j| below this: row k is parallel to the line of row j.
_PARALLEL = 1e-12


def exact_hard(
    a_nom: FloatArray, An: FloatArray, bn: FloatArray, box: Box
) -> tuple[FloatArray, BoolArray]:
    """Exact solution of the hard QP for n <= 2 on unit rows.

    1. ``n == 1``: the interval clip, :func:`_hard_1d`.
    2. The candidate constraints of each problem, the rows and the box faces
       some nominal action violates, and their violations at the nominal:
       :func:`_candidates`.
    3. Stage 1, the projection onto the most violated candidate, which is the
       optimum where it is feasible (most problems): :func:`_stage1`.
    4. Stage 2 for the rest, the best 1-D clip on the lines of the candidates
       the nominal violates: :func:`_stage2`.

    Parameters
    ----------
    a_nom : ndarray, shape (n, N)
        Nominal actions as planes.
    An : ndarray, shape (n, m, N)
        Unit-normalised rows as planes.
    bn : ndarray, shape (m, N)
    box : (lo, hi, tol)
        Bounds, shape (n,), and feasibility tolerance [action units].

    Returns
    -------
    x : ndarray, shape (n, N)
    feasible : ndarray of bool, shape (N,)
    """
    if An.shape[0] == 1:
        return _hard_1d(a_nom, An[0], bn, box)
    gx, gy, h, v, faces = _candidates(a_nom, An, bn, box)
    x = a_nom.copy()
    feasible = np.ones(a_nom.shape[1], dtype=bool)
    if gx.shape[0] == 0:  # no rows, every nominal inside the box
        return x, feasible
    rest = _stage1(x, a_nom, An, bn, (gx, gy, h, v), box)
    if rest.size:
        _stage2(x, feasible, rest, a_nom, An, bn, (gx, gy, h, v), faces, box)
    return x, feasible


def _hard_1d(
    a_nom: FloatArray, g: FloatArray, bn: FloatArray, box: Box
) -> tuple[FloatArray, BoolArray]:
    """1-D: the feasible set is an interval, the answer the nominal action
    clipped into it (rows ``g`` (m, N), ``bn`` (m, N))."""
    lo, hi, tol = box
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = bn / g
    upper = np.min(np.where(g > 0, ratio, np.inf), axis=0, initial=hi[0])
    lower = np.max(np.where(g < 0, ratio, -np.inf), axis=0, initial=lo[0])
    feasible = lower <= upper + tol
    x1 = np.minimum(np.maximum(a_nom[0], lower), np.maximum(upper, lower))
    return x1[None], feasible


def _candidates(
    a_nom: FloatArray, An: FloatArray, bn: FloatArray, box: Box
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, list[int]]:
    """The 2-D candidate constraints ``g a <= h``: the m rows and the box
    faces (a_x <= hi_x, a_y <= hi_y, -a_x <= -lo_x, -a_y <= -lo_y) that some
    nominal action violates by more than ``tol``.

    Returns ``gx, gy, h, v`` (c, N): the candidates and their violations at
    the nominal (rows are unit, so in action units), and the indices of the
    faces among them.
    """
    lo, hi, tol = box
    m, N = bn.shape
    ax, ay = a_nom[0], a_nom[1]
    v_all = np.empty((m + 4, N))
    np.multiply(An[0], ax, out=v_all[:m])
    v_all[:m] += An[1] * ay
    v_all[:m] -= bn
    v_all[m], v_all[m + 1] = ax - hi[0], ay - hi[1]
    v_all[m + 2], v_all[m + 3] = lo[0] - ax, lo[1] - ay
    # A face only becomes a candidate (the line the optimum may lie on) when
    # some nominal action violates it; usually none does.
    faces = np.flatnonzero(np.any(v_all[m:] > tol, axis=1)).tolist()
    if not faces:
        return An[0], An[1], bn, v_all[:m], faces
    c = m + len(faces)
    gx, gy, h = np.empty((c, N)), np.empty((c, N)), np.empty((c, N))
    gx[:m], gy[:m], h[:m] = An[0], An[1], bn
    gx[m:], gy[m:] = _BOX_X[faces], _BOX_Y[faces]
    h[m:] = _face_h(lo, hi)[faces, None]
    return gx, gy, h, v_all[[*range(m), *(m + i for i in faces)]], faces


def _face_h(lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Right-hand sides of the four box faces, in :data:`_BOX_X` order."""
    return np.array([hi[0], hi[1], -lo[0], -lo[1]])


def _stage1(
    x: FloatArray,
    a_nom: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    cands: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    box: Box,
) -> NDArray[np.intp]:
    """Stage 1 of :func:`exact_hard`: write into ``x`` (2, N) the projection
    of each nominal onto its most violated candidate (the nominal itself where
    none is violated); return the problems where that projection is not
    feasible.

    The projection, if feasible, is the optimum: it is the closest point of a
    half-space that holds the feasible set. It is taken from the line's point
    nearest the origin, h_j g_j, plus (a . d_j) d_j along the line (d_j =
    (-g_jy, g_jx)): a - v_j g_j would cancel the nominal's magnitude when it
    lies far outside the box.
    """
    gx, gy, h, v = cands
    lo, hi, tol = box
    ax, ay = a_nom[0], a_nom[1]
    N = ax.shape[0]
    # Flat indices: take() on them is a few times faster than 2-D fancy indexing.
    flat = np.argmax(v, axis=0) * N + np.arange(N)
    v1, h1 = v.take(flat), h.take(flat)
    g1x, g1y = gx.take(flat), gy.take(flat)
    tau1 = ay * g1x - ax * g1y
    x1, y1 = h1 * g1x - tau1 * g1y, h1 * g1y + tau1 * g1x
    done = np.all(An[0] * x1 + An[1] * y1 <= bn + tol, axis=0)
    done &= (x1 >= lo[0] - tol) & (x1 <= hi[0] + tol)
    done &= (y1 >= lo[1] - tol) & (y1 <= hi[1] + tol)
    x[0], x[1] = x1, y1
    unviolated = v1 <= tol  # feasible to tolerance: keep the nominal
    if unviolated.any():
        x[:, unviolated] = a_nom[:, unviolated]
    return np.flatnonzero(~(done | unviolated))


def _stage2(
    x: FloatArray,
    feasible: BoolArray,
    rest: NDArray[np.intp],
    a_nom: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    cands: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    faces: list[int],
    box: Box,
) -> None:
    """Stage 2 of :func:`exact_hard` for the problems ``rest``, into ``x``
    and ``feasible``.

    At the optimum x*, a_nom - x* = sum_k mu_k g_k over active constraints
    with mu_k >= 0, so |x* - a_nom|^2 = sum_k mu_k v_k > 0 puts x* on the
    line of a constraint the nominal violates. On each such line the optimum
    over the feasible set is a 1-D interval clip, and the best of those is x*.

    1. One line per (problem, violated candidate); every constraint's bound
       on the line's parameter: :func:`_line_bounds`.
    2. Per line the clip of the nominal's parameter into its interval, and
       the objective there (``inf`` where the interval is empty).
    3. Per problem the best line's point; no line: infeasible.
    """
    gx, gy, h, v = cands
    tol = box[2]
    m, N = bn.shape
    jc, ip = np.nonzero(v[:, rest] > tol)
    col = rest[ip]  # (L,) problem of each line
    flat = jc * N + col
    cx, cy, ch = gx.take(flat), gy.take(flat), h.take(flat)
    # The line's own constraint holds on all of it (its r_j is round-off).
    own = jc.copy()
    if faces:
        on_face = jc >= m
        own[on_face] = m + np.asarray(faces, dtype=np.intp)[jc[on_face] - m]
    t_lo, t_hi, ok = _line_bounds(An, bn, box, col, (cx, cy, ch), own)
    ax_c, ay_c = a_nom[0].take(col), a_nom[1].take(col)
    t = np.minimum(np.maximum(t_lo, ay_c * cx - ax_c * cy), np.maximum(t_hi, t_lo))
    px, py = ch * cx - t * cy, ch * cy + t * cx
    # |x - a|^2 - |a|^2: the objective without the nominal's square, which
    # would swamp the differences between candidates of a far nominal.
    obj = np.where(ok, px * (px - 2.0 * ax_c) + py * (py - 2.0 * ay_c), np.inf)
    best = np.full(N, np.inf)
    np.minimum.at(best, col, obj)
    # Ties are one point (the optimum is unique), so any winner will do.
    w = np.flatnonzero(ok & (obj == best.take(col)))
    cw = col[w]
    x[0, cw] = px[w]
    x[1, cw] = py[w]
    feasible[rest] = np.isfinite(best.take(rest))


def _line_bounds(
    An: FloatArray,
    bn: FloatArray,
    box: Box,
    col: NDArray[np.intp],
    line: tuple[FloatArray, FloatArray, FloatArray],
    own: NDArray[np.intp],
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """The interval ``[t_lo, t_hi]`` of each line ``h_j g_j + t d_j`` (``line``
    = ``(g_jx, g_jy, h_j)`` (L,), of problem ``col``) where all K = m + 4
    constraints hold, and whether it is non-empty.

    Constraint k reads ``t s_k <= r_k`` with ``s_k = g_k . d_j`` and ``r_k =
    h_k - h_j (g_k . g_j)``; none of it depends on the nominal, so neither
    do the feasibility decisions. ``own`` is each line's own constraint (its
    ``r`` is round-off, set to 0).
    """
    cx, cy, ch = line
    lo, hi, tol = box
    m = bn.shape[0]
    L = col.size
    # The (K, L) arrays share one buffer: freeing many large temporaries
    # makes the allocator return memory to the OS and fault it in again.
    GX, GY, H, s, r = np.empty((5, m + 4, L))
    np.take(An[0], col, axis=1, out=GX[:m])
    np.take(An[1], col, axis=1, out=GY[:m])
    np.take(bn, col, axis=1, out=H[:m])
    GX[m:], GY[m:] = _BOX_X, _BOX_Y
    H[m:] = _face_h(lo, hi)[:, None]
    np.multiply(GY, cx, out=s)
    np.multiply(GX, cy, out=r)
    s -= r
    np.multiply(GX, cx, out=r)
    GY *= cy
    r += GY
    r *= ch
    np.subtract(H, r, out=r)
    r[own, np.arange(L)] = 0.0
    pos, neg = s > _PARALLEL, s < -_PARALLEL
    moving = pos | neg
    ratio = np.divide(r, s, out=GX, where=moving)  # parallel entries: masked below
    t_hi = np.min(np.where(pos, ratio, np.inf), axis=0)
    t_lo = np.max(np.where(neg, ratio, -np.inf), axis=0)
    ok = t_lo <= t_hi + tol
    if not moving.all():
        # A parallel constraint the line lies outside of makes it infeasible.
        ok &= ~np.any(~moving & (r < -tol), axis=0)
    return t_lo, t_hi, ok


def solve_planes(
    an: FloatArray, An: FloatArray, bn: FloatArray, box: Box, rho: float
) -> tuple[FloatArray, BoolArray]:
    """Exact answers of ``N`` problems on unit rows as planes.

    1. The hard QP's answers: :func:`exact_hard` (arguments as there, ``an``
       the nominal actions).
    2. Its infeasible problems get the relaxed problem's answer (slack weight
       ``rho``): a few 1-D ones in plain floats
       (:func:`pcbf_filter.qp.exact_float.solve_1d`), the others by
       :func:`pcbf_filter.qp.relaxed.exact_relaxed`.

    Returns
    -------
    x : ndarray, shape (n, N)
        The hard QP's answer where feasible, else the relaxed one's.
    feasible : ndarray of bool, shape (N,)
    """
    x, feasible = exact_hard(an, An, bn, box)
    lo, hi, tol = box
    bad = np.flatnonzero(~feasible)
    if an.shape[0] == 1 and 0 < bad.size <= 64:
        # A few infeasible 1-D problems: the closed form in floats beats the
        # vectorised pattern enumeration's set-up.
        lo1, hi1 = float(lo[0]), float(hi[0])
        for j in bad.tolist():
            x[0, j] = solve_1d(
                float(an[0, j]),
                An[0, :, j].tolist(),
                bn[:, j].tolist(),
                lo1,
                hi1,
                rho,
                tol,
            )[0]
    elif bad.size:
        x[:, bad] = exact_relaxed(
            an[:, bad].T,
            An[:, :, bad].transpose(2, 1, 0),
            bn[:, bad].T,
            lo,
            hi,
            rho,
        ).T
    return x, feasible
