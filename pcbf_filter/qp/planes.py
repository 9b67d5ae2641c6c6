"""Row planes: the layout of a batch of QPs, shared by the backends.

A batch of ``N`` problems of ``m`` rows of ``n``-vectors is held as ``Ap``
(n, m, N), ``bp`` (m, N) and actions ``(n, N)``, so every per-row reduction
runs along the long batch axis, which numpy vectorises (reducing the short
last axis of an (N, m) array costs ~10x more per element).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..validation import FloatArray
from ._common import _RHS_MAX, _ZERO_ROW, BoolArray, Box

__all__ = ["PlaneSolver", "plane_answers", "plane_dot", "row_report", "unit_planes"]

PlaneSolver = Callable[
    [FloatArray, FloatArray, FloatArray], tuple[FloatArray, BoolArray, BoolArray]
]
"""``solve(an, An, bn) -> (x, feasible, inaccurate)`` of problems on unit row
planes (a backend's)."""


def plane_dot(Ap: FloatArray, x: FloatArray) -> FloatArray:
    """``A_i x`` per row and problem: Ap (n, m, N), x (n, N) -> (m, N)."""
    out = Ap[0] * x[0]
    for i in range(1, Ap.shape[0]):
        out += Ap[i] * x[i]
    return np.asarray(out)


def unit_planes(
    Ap: FloatArray, bp: FloatArray
) -> tuple[FloatArray, BoolArray, bool, FloatArray, FloatArray, BoolArray]:
    """The rows of a batch normalised to unit length.

    1. Row norms ``|A_i|`` (for ``n = 2`` by ``hypot``: no overflow of huge
       entries' squares; for ``n > 2`` scaled by the largest entry).
    2. Rows with ``|A_i| <= _ZERO_ROW`` cannot be influenced by the action:
       they become ``0 a <= 1`` (norm 1), and a violated one (``b_i < 0``)
       makes its problem infeasible.
    3. Right-hand sides clipped to ``+-_RHS_MAX`` (a huge ``b`` over a tiny
       ``|A|`` overflows to inf, which the clip handles).

    Returns
    -------
    norms : ndarray, shape (m, N)
        Row norms (1 where the row is action-independent).
    ctrl : ndarray of bool, shape (m, N)
        Which rows the action influences.
    all_ctrl : bool
        ``ctrl.all()``.
    An, bn : ndarray, shapes (n, m, N), (m, N)
        The unit rows.
    relaxed : ndarray of bool, shape (N,)
        Problems infeasible through an action-independent row.
    """
    n, _, N = Ap.shape
    if n == 1:
        norms = np.abs(Ap[0])
    elif n == 2:
        norms = np.hypot(Ap[0], Ap[1])
    else:
        peak = np.max(np.abs(Ap), axis=0)
        with np.errstate(invalid="ignore"):
            unit = np.where(peak > 0.0, Ap / peak, 0.0)
        norms = peak * np.sqrt(np.sum(unit * unit, axis=0))
    ctrl = norms > _ZERO_ROW
    relaxed = np.zeros(N, dtype=bool)
    all_ctrl = bool(ctrl.all())
    with np.errstate(over="ignore"):
        if all_ctrl:
            An, bn = Ap / norms, bp / norms
        else:
            norms = np.where(ctrl, norms, 1.0)
            An = np.where(ctrl, Ap / norms, 0.0)
            bn = np.where(ctrl, bp / norms, 1.0)
            relaxed = np.any(~ctrl & (bp < 0.0), axis=0)
    np.clip(bn, -_RHS_MAX, _RHS_MAX, out=bn)
    return norms, ctrl, all_ctrl, An, bn, relaxed


def plane_answers(
    ap: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    relaxed: BoolArray,
    box: Box,
    solve: PlaneSolver,
    check_first: bool,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """The answers (n, N) of problems on unit row planes ``An``, ``bn``.

    1. The nominal actions ``ap`` (n, N) clipped into the bounds of ``box``.
    2. With ``check_first`` only the problems whose clipped nominal misses a
       row by more than ``tol`` go on (most steps none does), else all.
    3. Those are solved by ``solve`` and the answers clipped into the box.

    Returns the answers, ``relaxed`` (updated in place) with the infeasible
    problems added, and the inaccurate ones.
    """
    lo, hi, tol = box[0][:, None], box[1][:, None], box[2]
    N = ap.shape[1]
    action = np.minimum(np.maximum(ap, lo), hi)
    inaccurate = np.zeros(N, dtype=bool)
    if check_first:
        todo = np.flatnonzero(np.any(plane_dot(An, action) > bn + tol, axis=0))
    else:
        todo = np.arange(N)
    if todo.size == 0:
        return action, relaxed, inaccurate
    if todo.size == N:  # no copies when every problem needs a solve
        an, Ant, bnt = ap, An, bn
    else:
        an = np.take(ap, todo, axis=1)
        Ant, bnt = np.take(An, todo, axis=2), np.take(bn, todo, axis=1)
    x, feasible, inacc = solve(an, Ant, bnt)
    x = np.minimum(np.maximum(x, lo), hi)
    if todo.size == N:
        relaxed |= ~feasible
        return x, relaxed, inacc & feasible
    action[:, todo] = x
    relaxed[todo] |= ~feasible
    inaccurate[todo] = inacc & feasible
    return action, relaxed, inaccurate


def row_report(
    resid: FloatArray, norms: FloatArray, ctrl: BoolArray, all_ctrl: bool
) -> tuple[FloatArray, BoolArray]:
    """Slack ``(A_i x - b_i)^+`` and activity of each row from its residual
    ``A_i x - b_i`` (m, N): active rows bind to 1e-7 in action units
    (controllable ones) or are violated."""
    slack = np.maximum(resid, 0.0)
    active = resid >= -1e-7 * norms
    if not all_ctrl:
        active = (active & ctrl) | (resid > 0.0)
    return slack, active
