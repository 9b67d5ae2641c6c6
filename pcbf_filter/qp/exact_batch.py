"""Exact backend, batched: ``N`` problems of ``n <= 2`` vectorised with numpy.

1-D: the feasible set is an interval, the answer the clipped nominal. 2-D:
the projection onto the most violated constraint when that is feasible, else
the best 1-D interval clip on the line of a constraint the nominal violates.
Infeasible problems go to :func:`pcbf_filter.qp.relaxed.exact_relaxed` (or,
a few 1-D ones, to :func:`pcbf_filter.qp.exact_float.solve_1d`).
"""

from __future__ import annotations

import numpy as np

from ..validation import FloatArray
from ._common import BoolArray
from .exact_float import solve_1d
from .relaxed import exact_relaxed

__all__ = ["exact_hard", "plane_dot", "solve_planes"]

# The exact backend works on "row planes": a batch of m rows of n-vectors is
# held as An (n, m, N) and bn (m, N), so every per-row reduction runs along the
# long batch axis, which numpy vectorises (reducing the short last axis of an
# (N, m) array costs ~10x more per element).
_BOX_X = np.array([[1.0], [0.0], [-1.0], [0.0]])
_BOX_Y = np.array([[0.0], [1.0], [0.0], [-1.0]])
# |g_k . d_j| below this: row k is parallel to the line of row j.
_PARALLEL = 1e-12


def plane_dot(Ap: FloatArray, x: FloatArray) -> FloatArray:
    """``A_i x`` per row and problem: Ap (n, m, N), x (n, N) -> (m, N)."""
    out = Ap[0] * x[0]
    for i in range(1, Ap.shape[0]):
        out += Ap[i] * x[i]
    return np.asarray(out)


def exact_hard(
    a_nom: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    tol: float,
) -> tuple[FloatArray, BoolArray]:
    """Exact solution of the hard QP for n <= 2 on unit rows.

    Parameters
    ----------
    a_nom : ndarray, shape (n, N)
        Nominal actions as planes.
    An : ndarray, shape (n, m, N)
        Unit-normalised rows as planes.
    bn : ndarray, shape (m, N)
    lo, hi : ndarray, shape (n,)
    tol : float
        Feasibility tolerance [action units].

    Returns
    -------
    x : ndarray, shape (n, N)
    feasible : ndarray of bool, shape (N,)
    """
    n, m, N = An.shape
    if n == 1:
        # The feasible set is an interval: clip the nominal action into it.
        g = An[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = bn / g
        upper = np.min(np.where(g > 0, ratio, np.inf), axis=0, initial=hi[0])
        lower = np.max(np.where(g < 0, ratio, -np.inf), axis=0, initial=lo[0])
        feasible = lower <= upper + tol
        x1 = np.minimum(np.maximum(a_nom[0], lower), np.maximum(upper, lower))
        return x1[None], feasible
    # n == 2: the constraints g a <= h are the m rows and the four box faces
    # (a_x <= hi_x, a_y <= hi_y, -a_x <= -lo_x, -a_y <= -lo_y); v is the
    # violation of each at a_nom (rows are unit, so in action units).
    ax, ay = a_nom[0], a_nom[1]
    K = m + 4
    v_all = np.empty((K, N))
    np.multiply(An[0], ax, out=v_all[:m])
    v_all[:m] += An[1] * ay
    v_all[:m] -= bn
    v_all[m], v_all[m + 1] = ax - hi[0], ay - hi[1]
    v_all[m + 2], v_all[m + 3] = lo[0] - ax, lo[1] - ay
    # A face only becomes a candidate (the line the optimum may lie on) when
    # some nominal action violates it; usually none does.
    faces = np.flatnonzero(np.any(v_all[m:] > tol, axis=1)).tolist()
    c = m + len(faces)
    face_h = np.array([hi[0], hi[1], -lo[0], -lo[1]])
    if faces:
        gx, gy, h = np.empty((c, N)), np.empty((c, N)), np.empty((c, N))
        gx[:m], gy[:m], h[:m] = An[0], An[1], bn
        gx[m:], gy[m:] = _BOX_X[faces], _BOX_Y[faces]
        h[m:] = face_h[faces, None]
        v = v_all[[*range(m), *(m + i for i in faces)]]
    else:
        gx, gy, h, v = An[0], An[1], bn, v_all[:m]
    x = a_nom.copy()
    feasible = np.ones(N, dtype=bool)
    if c == 0:  # no rows, every nominal inside the box
        return x, feasible

    # Stage 1. The projection onto the most violated constraint alone, if
    # feasible, is the optimum (it is the closest point of a half-space that
    # holds the feasible set); most problems stop here. Flat indices: take()
    # on them is a few times faster than 2-D fancy indexing. The projection is
    # taken from the line's point nearest the origin, h_j g_j, plus (a . d_j)
    # d_j along the line (d_j = (-g_jy, g_jx)): a - v_j g_j would cancel the
    # nominal's magnitude when it lies far outside the box.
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
    rest = np.flatnonzero(~(done | unviolated))
    if rest.size == 0:
        return x, feasible

    # Stage 2. At the optimum x*, a_nom - x* = sum_k mu_k g_k over active
    # constraints with mu_k >= 0, so |x* - a_nom|^2 = sum_k mu_k v_k > 0 puts x*
    # on the line of a constraint the nominal violates. On each such line the
    # optimum over the feasible set is a 1-D interval clip, and the best of
    # those is x*. One line per (problem, violated constraint).
    jc, ip = np.nonzero(v[:, rest] > tol)
    col = rest[ip]  # (L,) problem of each line
    L = col.size
    flat = jc * N + col
    cx, cy, ch = gx.take(flat), gy.take(flat), h.take(flat)
    # Line j: h_j g_j + t d_j with d_j = (-g_jy, g_jx); none of it depends on the
    # nominal, so neither do the feasibility decisions. Constraint k (all K of
    # them) reads t s_k <= r_k with s_k = g_k . d_j and r_k = h_k - h_j (g_k .
    # g_j). The (K, L) arrays share one buffer: freeing many large temporaries
    # makes the allocator return memory to the OS and fault it in again.
    GX, GY, H, s, r = np.empty((5, K, L))
    np.take(An[0], col, axis=1, out=GX[:m])
    np.take(An[1], col, axis=1, out=GY[:m])
    np.take(bn, col, axis=1, out=H[:m])
    GX[m:], GY[m:] = _BOX_X, _BOX_Y
    H[m:] = face_h[:, None]
    np.multiply(GY, cx, out=s)
    np.multiply(GX, cy, out=r)
    s -= r
    np.multiply(GX, cx, out=r)
    GY *= cy
    r += GY
    r *= ch
    np.subtract(H, r, out=r)
    # The line's own constraint holds on all of it (its r_j is round-off).
    own = jc.copy()
    if faces:
        on_face = jc >= m
        own[on_face] = m + np.asarray(faces, dtype=np.intp)[jc[on_face] - m]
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
    ax_c, ay_c = ax.take(col), ay.take(col)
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
    return x, feasible


def solve_planes(
    an: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    tol: float,
    rho: float,
) -> tuple[FloatArray, BoolArray]:
    """Exact answers of ``N`` problems on unit rows as planes.

    Parameters
    ----------
    an : ndarray, shape (n, N)
    An : ndarray, shape (n, m, N)
    bn : ndarray, shape (m, N)
    lo, hi : ndarray, shape (n,)
    tol : float
        Feasibility tolerance [action units].
    rho : float
        Slack weight of the relaxed problem.

    Returns
    -------
    x : ndarray, shape (n, N)
        The hard QP's answer where feasible, else the relaxed one's.
    feasible : ndarray of bool, shape (N,)
    """
    x, feasible = exact_hard(an, An, bn, lo, hi, tol)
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
