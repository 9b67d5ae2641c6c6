"""The relaxed (least-violation) problem, solved exactly by enumeration::

    min_a |a - a_nom|^2 + rho sum_i (A_n,i a - b_n,i)_+^2   over the box,

for a batch of problems (``n <= 2`` and at most :data:`EXACT_MAX_ROWS` rows:
the enumeration grows like ``2^m 3^n``).
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from ..validation import FloatArray
from ._common import _FEAS_REL, _RHS_MAX, BoolArray

__all__ = ["exact_relaxed", "relaxed_patterns"]


@lru_cache(maxsize=64)
def relaxed_patterns(m: int, n: int) -> tuple[BoolArray, NDArray[np.int8]]:
    """All (penalised-row subset, box-face pattern) pairs of the relaxed problem."""
    rows = np.array(list(itertools.product((False, True), repeat=m)), dtype=bool)
    rows = rows.reshape(2**m, m)
    faces = np.array(list(itertools.product((0, -1, 1), repeat=n)), dtype=np.int8)
    P = np.repeat(rows, len(faces), axis=0)
    F = np.tile(faces, (len(rows), 1))
    return P, F


def exact_relaxed(
    a_nom: FloatArray,
    An: FloatArray,
    bn: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    rho: float,
) -> FloatArray:
    """Exact minimiser over the box of |a - a_nom|^2 + rho sum (An a - bn)_+^2.

    Enumerates which rows are penalised (P) and which bounds are active (F): the
    optimum is the stationary point of the quadratic of its own pattern, so the
    consistent candidate of least true objective is the solution.
    """
    N, m, n = An.shape
    bn = np.clip(bn, -_RHS_MAX, _RHS_MAX)  # see _RHS_MAX
    P, F = relaxed_patterns(m, n)  # (K, m), (K, n)
    Pf = P.astype(np.float64)
    # Q = I + rho An_P^T An_P, r = a_nom + rho An_P^T bn_P, per (problem, pattern).
    AtA = np.einsum("kmi,pm,kmj->kpij", An, Pf, An)
    Atb = np.einsum("kmi,pm,km->kpi", An, Pf, bn)
    Q = np.eye(n) + rho * AtA
    r = a_nom[:, None, :] + rho * Atb
    fixed = F != 0  # (K, n)
    target = np.where(F < 0, lo, hi)  # (K, n)
    Q = np.where(fixed[None, :, :, None], np.eye(n)[None, None], Q)
    r = np.where(fixed[None], target[None], r)
    X = np.linalg.solve(Q, r[..., None])[..., 0]  # (N, K, n)
    resid = np.einsum("kmi,kpi->kpm", An, X) - bn[:, None, :]
    # Round-off in X grows with the nominal and the box (a looser test only
    # admits more candidates, which the objective then ranks).
    scale = np.maximum(
        max(1.0, float(np.max(np.abs(lo))), float(np.max(np.abs(hi)))),
        np.max(np.abs(a_nom), axis=1),
    )
    tol = (_FEAS_REL * scale)[:, None, None]
    consistent = np.all(np.where(P[None], resid >= -tol, resid <= tol), axis=2)
    in_box = np.all((X >= lo - tol) & (X <= hi + tol), axis=2)
    Xc = np.clip(X, lo, hi)
    GXc = np.einsum("kmi,kpi->kpm", An, Xc)
    # The objective less the constants |a_nom|^2 and bn_i^2 of rows violated
    # everywhere in the box (always penalised): those would swamp the
    # candidates' differences of a far nominal or a hopeless row.
    hopeless = bn < np.sum(np.minimum(An * lo, An * hi), axis=2)  # (N, m)
    bnk = bn[:, None, :]
    penalty = np.where(
        hopeless[:, None, :],
        GXc * (GXc - 2.0 * bnk),
        np.maximum(GXc - bnk, 0.0) ** 2,
    )
    f = np.sum(Xc * (Xc - 2.0 * a_nom[:, None, :]), axis=2) + rho * np.sum(
        penalty, axis=2
    )
    ok = consistent & in_box
    # Every problem has a consistent pattern in exact arithmetic; if round-off
    # removed it, fall back to the best clipped candidate (still within bounds).
    f_sel = np.where(ok.any(axis=1, keepdims=True), np.where(ok, f, np.inf), f)
    best = np.argmin(f_sel, axis=1)
    return np.asarray(Xc[np.arange(N), best])
