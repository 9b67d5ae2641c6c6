"""OSQP backend: one workspace per (n, m), on OSQP's public calls only.

Set up once with a fixed (dense, explicit zeros kept) sparsity pattern; each
call ``update``\\ s the vectors and matrix values and solves from the same
start: the iterates at zero and the step size ``rho`` at its set-up value
(:func:`_solve`), so the answer depends on the call's problem alone, never on
the problems solved before it.
OSQP does not report a rejected update, after which ``solve`` answers the
previous problem, so every answer is checked against the call's own problem
(KKT conditions, or an infeasibility certificate); one that fails is replaced
by the exact backend's where it applies, else by a fresh set-up's.
"""

from __future__ import annotations

import math
from operator import mul
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..validation import FloatArray
from ._common import _FEAS_REL, _OSQP_REL, _RHS_MAX, EXACT_MAX_ROWS, BoolArray
from .exact_batch import exact_hard
from .relaxed import exact_relaxed

__all__ = ["OSQPWorkspace", "solve_planes"]

_OSQP_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "polishing": True,
    "polish_refine_iter": 5,
    # Rows arrive unit-normalised and the objective is the identity, so Ruiz
    # scaling buys nothing and costs a few microseconds per solve.
    "scaling": 0,
    "max_iter": 2000,
    # Each solve starts from zero iterates and this rho (_solve). OSQP adapts
    # rho during a solve; with the interval at 0 it picks that interval from
    # the set-up's measured time, so the same problem would iterate
    # differently from run to run: a fixed interval keeps it reproducible.
    "warm_starting": True,
    "rho": 0.1,
    "adaptive_rho_interval": 25,
}
# The relaxed QP (slack weight rho in its objective): Ruiz scaling, more iterations.
_RELAXED_SETTINGS = {**_OSQP_SETTINGS, "max_iter": 20000, "scaling": 10}
# OSQP status values as plain ints (the solver reports ints).
_SOLVED = frozenset({int(osqp.SolverStatus.OSQP_SOLVED)})
_INACCURATE = frozenset(
    int(s)
    for s in (
        osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
        osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
        osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
    )
)
_INFEASIBLE = frozenset(
    int(s)
    for s in (
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
    )
)


def _dense_csc(block: FloatArray) -> sp.csc_matrix:
    """CSC matrix storing every entry of ``block``, zeros included, so later
    value updates keep the same sparsity pattern."""
    rows, cols = block.shape
    indptr = np.arange(0, rows * cols + 1, rows, dtype=np.int64)
    indices = np.tile(np.arange(rows, dtype=np.int64), cols)
    return sp.csc_matrix(
        (block.T.reshape(-1).copy(), indices, indptr), shape=block.shape
    )


class OSQPWorkspace:
    """The hard and the relaxed QP for a fixed (n, m), each set up once.

    OSQP's public ``update`` does not report whether the solver took the new
    data, and ``solve`` after a rejected update answers the previous problem.
    So no answer is used unchecked: the hard QP's must meet the KKT conditions
    (or, if infeasible, carry a valid infeasibility certificate) of this call's
    problem, the relaxed QP's the optimality conditions of its penalty form
    over the box. An answer that fails is never returned: the exact backend
    takes over where it applies (``n <= 2``, at most :data:`EXACT_MAX_ROWS`
    rows), otherwise the workspace is set up afresh with this call's data and
    solved again.
    """

    def __init__(
        self, n: int, m: int, lo: FloatArray, hi: FloatArray, rho: float
    ) -> None:
        self.n, self.m = n, m
        self.n_setups = 0
        self._lo, self._hi, self._rho = lo, hi, rho
        self._lo_f, self._hi_f = lo.tolist(), hi.tolist()
        scale = max(1.0, float(np.max(np.abs(lo))), float(np.max(np.abs(hi))))
        # Primal tolerance of the checks [action units] and the stationarity
        # tolerance: a residual g means the answer is exact for a nominal moved
        # by g / 2, hence within g / 2 of the true one (the filter is
        # 1-Lipschitz in the nominal).
        self._tol_p = _OSQP_REL * scale
        self._tol_d = 2.0 * self._tol_p
        self._scale = scale
        self._tol_exact = _FEAS_REL * scale
        self._exact_ok = n <= 2 and m <= EXACT_MAX_ROWS
        big = float(osqp.constant("OSQP_INFTY"))
        # Buffers updated in place each call (column-major values of the
        # constraint matrices, i.e. their transposes' rows).
        # Hard QP: x = a; constraint matrix [An; I] (dense pattern).
        C = np.vstack([np.ones((m, n)), np.eye(n)])
        self._hard_AT = np.ascontiguousarray(C.T)
        self._hard_Ax = self._hard_AT.reshape(-1)  # a view: the values OSQP reads
        self._hard_AT_rows = self._hard_AT[:, :m]
        self._hard_l = np.concatenate([np.full(m, -big), lo])
        self._hard_u = np.concatenate([np.ones(m), hi])
        self._hard_u_rows = self._hard_u[:m]
        self._hard_q = np.zeros(n)
        # Relaxed QP: x = [a, s]; rows [An, -I; 0, I; I, 0].
        R = np.block(
            [
                [np.ones((m, n)), -np.eye(m)],
                [np.zeros((m, n)), np.eye(m)],
                [np.eye(n), np.zeros((n, m))],
            ]
        )
        self._relaxed_AT = np.ascontiguousarray(R.T)
        self._relaxed_l = np.concatenate([np.full(m, -big), np.zeros(m), lo])
        self._relaxed_u = np.concatenate([np.ones(m), np.full(m, big), hi])
        self._relaxed_q = np.zeros(n + m)
        # The relaxed objective's (diagonal) Hessian.
        self._relaxed_Px = np.concatenate([np.full(n, 2.0), np.full(m, 2.0 * rho)])
        self._hard = self._setup_hard()

    def _setup_hard(self) -> osqp.OSQP:
        """A fresh hard-QP solver holding the current buffers."""
        data = (self._hard_q, self._hard_AT, self._hard_l, self._hard_u)
        return self._setup(sp.csc_matrix(2.0 * np.eye(self.n)), data, _OSQP_SETTINGS)

    def _setup_relaxed(self) -> osqp.OSQP:
        """A fresh relaxed-QP solver holding the current buffers.

        Set up for every call, not updated: with Ruiz scaling (which its
        slack weight needs) OSQP rescales what it holds on a matrix update,
        and the answer then depends on the problems loaded before (133 of 300
        random problems, up to 2.7e-6 apart, with every value replaced). A
        set-up costs ~12 % of a relaxed solve (~2 ms for 3 actions, 6 rows).
        """
        data = (self._relaxed_q, self._relaxed_AT, self._relaxed_l, self._relaxed_u)
        P = sp.csc_matrix(np.diag(self._relaxed_Px))
        return self._setup(P, data, _RELAXED_SETTINGS)

    def _setup(
        self, P: sp.csc_matrix, data: tuple[FloatArray, ...], settings: dict[str, Any]
    ) -> osqp.OSQP:
        """A fresh solver of ``min x^T P x / 2 + q^T x`` s.t. ``l <= A x <= u``,
        ``data = (q, A^T, l, u)`` (``A`` stored with its dense pattern)."""
        q, AT, lower, upper = data
        solver = osqp.OSQP()
        solver.setup(P=P, q=q, A=_dense_csc(AT.T), l=lower, u=upper, **settings)
        self.n_setups += 1
        return solver

    def solve(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray, inv: FloatArray
    ) -> tuple[list[float], bool, bool]:
        """Solve on the unit rows ``inv_i A_i a <= inv_i b_i``.

        1. The hard QP: the rows scaled into its buffers (:meth:`_load_hard`),
           a solve from the set-up's start, its answer checked
           (:meth:`_hard_certified`); where the check fails and the exact
           backend does not apply, a fresh set-up's answer (which holds this
           call's data for sure).
        2. A certified solution is the answer.
        3. Where the exact backend applies (and OSQP did not certify
           infeasibility), its answer: :meth:`_exact_answer`.
        4. An inaccurate answer that meets the rows, clipped into the box,
           stands (flagged inaccurate).
        5. Otherwise the least-violating action: :meth:`_relaxed_answer`.

        Returns (x, feasible, inaccurate).
        """
        An, bn = self._load_hard(a_nom, A, b, inv)
        status, x, y, cert = _update_and_solve(
            self._hard, self._hard_q, self._hard_l, self._hard_u, self._hard_Ax
        )
        certified = self._hard_certified(status, x, y, cert, a_nom, An, bn)
        if not certified and not self._exact_ok:
            self._hard = self._setup_hard()
            status, x, y, cert = _solve(self._hard)
            certified = True
        if certified and status in _SOLVED:
            return x.tolist(), True, False
        if self._exact_ok and not (certified and status in _INFEASIBLE):
            # ADMM can stall on degenerate problems (nearly parallel rows, thin
            # feasible slivers), and an answer that failed its check is not
            # used; where the exact enumeration applies it takes over.
            return self._exact_answer(a_nom, An, bn)
        if status in _INACCURATE and np.all(np.isfinite(x)):
            xc = np.clip(x, self._lo, self._hi)
            if np.all(An @ xc <= bn + self._tol_p):
                return xc.tolist(), True, True
        return self._relaxed_answer(a_nom, An, bn, status)

    def _load_hard(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray, inv: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Write this call's unit rows and objective into the hard QP's
        buffers; returns views of the rows ``An`` (m, n) and ``bn`` (m,)."""
        # Per call only vectors and matrix values change: the rows are scaled
        # straight into the buffers handed to the solver.
        np.multiply(A.T, inv, out=self._hard_AT_rows)
        np.multiply(b, inv, out=self._hard_u_rows)
        # (np.minimum / np.maximum: np.clip's dispatch costs a few microseconds.)
        u_rows = self._hard_u_rows
        np.maximum(np.minimum(u_rows, _RHS_MAX, out=u_rows), -_RHS_MAX, out=u_rows)
        np.multiply(a_nom, -2.0, out=self._hard_q)
        return self._hard_AT_rows.T, self._hard_u_rows

    def _exact_answer(
        self, a_nom: FloatArray, An: FloatArray, bn: FloatArray
    ) -> tuple[list[float], bool, bool]:
        """The exact backend's answer: the hard QP's, or the relaxed one's
        where it is infeasible."""
        box = (self._lo, self._hi, self._tol_exact)
        xe, fe = exact_hard(a_nom[:, None], An.T[..., None], bn[:, None], box)
        if fe[0]:
            return xe[:, 0].tolist(), True, False
        return self._exact_relaxed(a_nom, An, bn).tolist(), False, False

    def _exact_relaxed(
        self, a_nom: FloatArray, An: FloatArray, bn: FloatArray
    ) -> FloatArray:
        """The least-violating action by exact enumeration."""
        lo, hi = self._lo, self._hi
        x = exact_relaxed(a_nom[None], An[None], bn[None], lo, hi, self._rho)
        return np.asarray(x[0])

    def _relaxed_answer(
        self, a_nom: FloatArray, An: FloatArray, bn: FloatArray, status: int
    ) -> tuple[list[float], bool, bool]:
        """The least-violating action from the relaxed QP (``status``: the hard
        QP's).

        1. The relaxed QP set up with this call's rows and solved
           (:meth:`_setup_relaxed`).
        2. An answer that fails its check (:meth:`_relaxed_certified`) is
           replaced by the exact enumeration where it applies (and, if OSQP
           fails outright, by the bound-clipped nominal).
        3. Rows that hold at the clipped answer after all (and no
           infeasibility certificate) mean OSQP was unsure, not infeasible:
           feasible and inaccurate.
        """
        n, m = self.n, self.m
        lo, hi = self._lo, self._hi
        self._relaxed_AT[:n, :m] = An.T
        self._relaxed_u[:m] = bn
        self._relaxed_q[:n] = -2.0 * a_nom
        xr = _solve(self._setup_relaxed())[1][:n]
        if not self._relaxed_certified(xr, a_nom, An, bn):
            if self._exact_ok:
                xr = self._exact_relaxed(a_nom, An, bn)
            elif not np.all(np.isfinite(xr)):
                # OSQP failed outright: the bound-clipped nominal, flagged
                # infeasible by the caller.
                xr = np.clip(a_nom, lo, hi)
        feasible = bool(np.all(An @ np.clip(xr, lo, hi) <= bn + 0.1 * self._tol_p))
        feasible = feasible and status not in _INFEASIBLE
        return xr.tolist(), feasible, feasible

    def _hard_certified(
        self,
        status: int,
        x: FloatArray,
        y: FloatArray,
        cert: FloatArray,
        a_nom: FloatArray,
        An: FloatArray,
        bn: FloatArray,
    ) -> bool:
        """Whether the hard QP's answer provably belongs to this call's problem:
        KKT conditions for a solution, a Farkas certificate for infeasibility."""
        m = self.m
        lo, hi, tol_p = self._lo, self._hi, self._tol_p
        if status in _SOLVED:
            # In plain floats: a few rows, where numpy calls cost more than
            # the arithmetic.
            xs, ys, a = x.tolist(), y.tolist(), a_nom.tolist()
            if not all(map(math.isfinite, xs + ys)):
                return False
            g = [2.0 * (xi - ai) for xi, ai in zip(xs, a, strict=True)]
            # Multipliers only where they may act (rows that bind, box faces
            # the answer lies on); what is left must cancel the gradient.
            for row, c, yi in zip(An.tolist(), bn.tolist(), ys[:m], strict=True):
                r = sum(map(mul, row, xs)) - c
                if r > tol_p:
                    return False
                if yi > 0.0 and r >= -tol_p:
                    g = [gi + ri * yi for gi, ri in zip(g, row, strict=True)]
            for i, (xi, li, ui, yi) in enumerate(
                zip(xs, self._lo_f, self._hi_f, ys[m:], strict=True)
            ):
                if xi < li - tol_p or xi > ui + tol_p:
                    return False
                if (yi > 0.0 and xi >= ui - tol_p) or (yi < 0.0 and xi <= li + tol_p):
                    g[i] += yi
            # Round-off of the gradient grows with the nominal's magnitude.
            tol_d = self._tol_d + 1e-13 * max(map(abs, a))
            return bool(max(map(abs, g)) <= tol_d)
        if status in _INFEASIBLE:
            if not np.all(np.isfinite(cert)):
                return False
            peak = float(np.max(np.abs(cert)))
            if peak == 0.0:
                return False
            d = cert / peak
            # Rows have no lower bound: a certificate may only push them from above.
            if m and d[:m].min() < -1e-9:
                return False
            dr, db = np.maximum(d[:m], 0.0), d[m:]
            eps = An.T @ dr + db  # zero for an exact certificate
            # For any x in the box, d^T (C x) = eps^T x <= support < 0 is then
            # impossible, so no x satisfies the rows and the bounds.
            support = bn @ dr + hi @ np.maximum(db, 0.0) + lo @ np.minimum(db, 0.0)
            slack = float(np.sum(np.abs(eps))) * self._scale
            return bool(support + slack < -tol_p)
        return False

    def _relaxed_certified(
        self, x: FloatArray, a_nom: FloatArray, An: FloatArray, bn: FloatArray
    ) -> bool:
        """Whether ``x`` minimises ``|a - a_nom|^2 + rho |(An a - bn)^+|^2`` over
        the box: its gradient vanishes, bar faces ``x`` lies on and is pushed
        against."""
        lo, hi, tol_p = self._lo, self._hi, self._tol_p
        if not np.all(np.isfinite(x)) or np.any((x < lo - tol_p) | (x > hi + tol_p)):
            return False
        g = 2.0 * (x - a_nom) + (2.0 * self._rho) * (
            An.T @ np.maximum(An @ x - bn, 0.0)
        )
        g = np.where((x >= hi - tol_p) & (g < 0.0), 0.0, g)
        g = np.where((x <= lo + tol_p) & (g > 0.0), 0.0, g)
        # OSQP's slack variables carry its tolerance into the penalty's
        # gradient amplified by rho.
        tol_d = self._tol_d * (1.0 + self._rho) + 1e-13 * float(np.max(np.abs(a_nom)))
        return bool(np.max(np.abs(g)) <= tol_d)


def _update_and_solve(
    solver: osqp.OSQP,
    q: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    A_x: FloatArray,
) -> tuple[int, FloatArray, FloatArray, FloatArray]:
    """Update q, the bounds ``lower`` and ``upper`` and the constraint values
    ``A_x`` (column-major, as set up) of the hard QP's workspace, then solve
    (see :func:`_solve`). Its scaling is off, so the update replaces what the
    workspace holds exactly (with Ruiz scaling it would not:
    :meth:`OSQPWorkspace._setup_relaxed`).

    ``lower`` goes with ``upper`` every time: given ``u`` alone, OSQP checks it
    against the ``l`` it holds and rejects an equality bound (``l == u``) that
    rounding made cross.
    """
    solver.update(q=q, l=lower, u=upper, Ax=A_x)
    return _solve(solver)


def _solve(solver: osqp.OSQP) -> tuple[int, FloatArray, FloatArray, FloatArray]:
    """Solve from the set-up's start; returns (status, x, y, primal
    infeasibility certificate).

    1. Reset the iterates to zero and ``rho`` to its set-up value: a warm
       start, or the rho the previous solve adapted to, would make the answer
       depend on the problems solved before (the same state, another action,
       up to 2e-4 apart), and a warm start from an unrelated problem can stall
       ADMM. (~4 us of a ~45 us solve on these sizes.)
    2. Solve.
    """
    solver.warm_start(x=np.zeros(solver.n), y=np.zeros(solver.m))
    solver.update_settings(rho=_OSQP_SETTINGS["rho"])
    res = solver.solve(raise_error=False)
    status = int(res.info.status_val)
    x = np.array(res.x, dtype=np.float64)
    return status, x, np.asarray(res.y), np.asarray(res.prim_inf_cert)


def solve_planes(
    ws: OSQPWorkspace, an: FloatArray, An: FloatArray, bn: FloatArray
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Answers of ``N`` problems on unit rows as planes (an (n, N), An (n, m,
    N), bn (m, N)), one workspace call each: (x (n, N), feasible, inaccurate)."""
    n, m, N = An.shape
    rows, rhs = An.transpose(2, 1, 0), bn.T
    x = np.empty((n, N))
    feasible = np.empty(N, dtype=bool)
    inacc = np.empty(N, dtype=bool)
    ones = np.ones(m)
    for j in range(N):
        x[:, j], feasible[j], inacc[j] = ws.solve(an[:, j], rows[j], rhs[j], ones)
    return x, feasible, inacc
