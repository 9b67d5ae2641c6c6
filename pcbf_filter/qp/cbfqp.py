"""The :class:`CBFQP` class: validation, the backend choice and the result
bookkeeping around the backends of :mod:`pcbf_filter.qp`."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from operator import mul
from typing import Any, Literal

import numpy as np

from ..errors import InfeasibleSafetyError, InvalidArgumentError
from ..validation import (
    FloatArray,
    as_finite_array,
    check_shape,
    choice,
    flag,
    integer,
    positive_scalar,
)
from ._common import (
    _FEAS_REL,
    _INTERVENTION_TOL,
    _MAGNITUDE_MAX,
    _ZERO_ROW,
    EXACT_MAX_ROWS,
    Backend,
    BoolArray,
    Box,
    _check_magnitude,
)
from .exact_batch import solve_planes as solve_planes_exact
from .exact_float import filter_1d, step_2d
from .osqp_ import OSQPWorkspace
from .osqp_ import solve_planes as solve_planes_osqp
from .planes import PlaneSolver, plane_answers, plane_dot, row_report, unit_planes
from .results import BatchFilterResult, FilterResult, FilterStatus

__all__ = ["CBFQP"]


class CBFQP:
    """Safety filter QP ``min |a - a_nom|^2 s.t. a_min <= a <= a_max, A a <= b``.

    Parameters
    ----------
    n_actions : int
        Action dimension ``n``.
    a_min, a_max : float or array_like, shape (n,)
        Action bounds (the env's action space, e.g. -1 and 1).
    backend : {"auto", "osqp", "exact"}, default "auto"
        Solver; see :mod:`pcbf_filter.qp`.
    strict : bool, default False
        Raise :class:`~pcbf_filter.errors.InfeasibleSafetyError` on infeasible
        problems instead of returning the least-violating action.
    slack_weight : float, default 1e3
        ``rho`` of the relaxed QP (rows are unit-normalised, so a miss of 0.01
        action units costs as much as moving the action by ``0.01 sqrt(rho)``).
        Larger values favour least violation over closeness to the nominal
        action; beyond ~1e4 OSQP's relaxed solve loses accuracy.

    Examples
    --------
    >>> qp = CBFQP(1, -1.0, 1.0)
    >>> res = qp.solve([0.8], A=[[2.0]], b=[1.0])  # 2 a <= 1
    >>> float(res.action[0]), res.intervened, str(res.status)
    (0.5, True, 'optimal')
    """

    def __init__(
        self,
        n_actions: int,
        a_min: Any,
        a_max: Any,
        backend: Backend = "auto",
        strict: bool = False,
        slack_weight: float = 1e3,
    ) -> None:
        self.n = integer("n_actions", n_actions, low=1)
        self.a_min = self._bound("a_min", a_min)
        self.a_max = self._bound("a_max", a_max)
        if np.any(self.a_min > self.a_max):
            raise InvalidArgumentError("a_min", "must be <= a_max elementwise")
        self.backend: Backend = choice("backend", backend, ("auto", "osqp", "exact"))
        if backend == "exact" and self.n > 2:
            raise InvalidArgumentError(
                "backend", f"'exact' supports n_actions <= 2, got {self.n}"
            )
        self.strict = flag("strict", strict)
        self.slack_weight = positive_scalar("slack_weight", slack_weight)
        self._workspaces: dict[int, OSQPWorkspace] = {}
        # The single-problem solver per row count (see ``_single``).
        self._singles: dict[int, Callable[..., FilterResult]] = {}
        # The bounds as floats, for the single-problem path.
        self._lo: list[float] = self.a_min.tolist()
        self._hi: list[float] = self.a_max.tolist()
        # Box scale and the feasibility tolerance relative to it [action units].
        self._scale = max(1.0, *map(abs, self._lo), *map(abs, self._hi))
        self._tol = _FEAS_REL * self._scale
        self._box: Box = (self.a_min, self.a_max, self._tol)

    def _bound(self, name: str, value: Any) -> FloatArray:
        arr = as_finite_array(name, value)
        if arr.ndim == 0:
            arr = np.full(self.n, float(arr))
        check_shape(name, arr, (self.n,))
        _check_magnitude(name, arr)
        # A read-only copy: the single-problem path keeps the bounds as floats.
        arr = arr.copy()
        arr.setflags(write=False)
        return arr

    @property
    def n_setups(self) -> int:
        """Number of OSQP set-ups so far: the hard QP's workspace once per row
        count, the relaxed QP once per infeasible problem."""
        return sum(ws.n_setups for ws in self._workspaces.values())

    def backend_for(self, n_rows: int) -> Literal["osqp", "exact"]:
        """The backend used for problems with ``n_rows`` rows."""
        if self.backend == "auto":
            exact_ok = self.n <= 2 and n_rows <= EXACT_MAX_ROWS
            return "exact" if exact_ok else "osqp"
        if self.backend == "exact" and n_rows > EXACT_MAX_ROWS:
            raise InvalidArgumentError(
                "A",
                f"backend 'exact' supports at most {EXACT_MAX_ROWS} rows, got {n_rows}",
            )
        return self.backend

    # ------------------------------------------------------------------ public
    def solve(self, a_nom: Any, A: Any, b: Any) -> FilterResult:
        """Filter one action.

        Parameters
        ----------
        a_nom : array_like, shape (n,)
            Nominal action.
        A : array_like, shape (m, n)
            Constraint rows in action space.
        b : array_like, shape (m,)
            Right-hand sides.

        Returns
        -------
        FilterResult

        Raises
        ------
        InvalidArgumentError
            Bad shapes (:class:`~pcbf_filter.errors.InvalidShapeError`), NaN
            or infinity (:class:`~pcbf_filter.errors.NonFiniteError`), or a
            nominal beyond ``1e20``.
        InfeasibleSafetyError
            ``strict`` and the problem is infeasible.
        """
        a = as_finite_array("a_nom", a_nom)
        check_shape("a_nom", a, (self.n,))
        A_arr = as_finite_array("A", A)
        if A_arr.ndim == 1 and A_arr.size == 0:
            A_arr = A_arr.reshape(0, self.n)
        check_shape("A", A_arr, (None, self.n))
        b_arr = as_finite_array("b", b)
        check_shape("b", b_arr, (A_arr.shape[0],))
        return self._single(A_arr.shape[0])(a, A_arr, b_arr)

    def _solve_checked(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray
    ) -> FilterResult:
        """:meth:`solve` on inputs its caller has checked: ``a_nom`` (n,) finite,
        ``A`` (m, n) and ``b`` (m,) finite float64 rows (e.g. built by
        :func:`pcbf_filter.constraints_from_state` from a validated state)."""
        return self._single(A.shape[0])(a_nom, A, b)

    def solve_batch(self, a_nom: Any, A: Any, b: Any) -> BatchFilterResult:
        """Filter ``N`` actions; vectorised on the exact backend.

        Parameters
        ----------
        a_nom : array_like, shape (N, n)
        A : array_like, shape (N, m, n)
        b : array_like, shape (N, m)

        Returns
        -------
        BatchFilterResult
        """
        a = as_finite_array("a_nom", a_nom)
        check_shape("a_nom", a, (None, self.n))
        _check_magnitude("a_nom", a)
        N = a.shape[0]
        A_arr = as_finite_array("A", A)
        check_shape("A", A_arr, (N, None, self.n))
        b_arr = as_finite_array("b", b)
        check_shape("b", b_arr, (N, A_arr.shape[1]))
        return self._solve_batch(a, A_arr, b_arr)

    # ---------------------------------------------------------------- internal
    def _single(self, m: int) -> Callable[..., FilterResult]:
        """The single-problem path for ``m`` rows, chosen once per row count:
        the 1-D float pass, or the shared float bookkeeping around the exact
        2-D step or the OSQP workspace."""
        fn = self._singles.get(m)
        if fn is None:
            backend = self.backend_for(m)
            if backend == "exact" and self.n == 1:
                fn = self._solve_one_1d
            elif backend == "exact":
                fn = functools.partial(
                    self._solve_one, step=self._step_2d, backend="exact"
                )
            else:
                fn = functools.partial(
                    self._solve_one, step=self._step_osqp, backend="osqp"
                )
            self._singles[m] = fn
        return fn

    def _step_2d(
        self, a_nom: FloatArray, An: FloatArray, bn: FloatArray, inv: FloatArray
    ) -> tuple[list[float], bool, bool]:
        return step_2d(a_nom, An * inv[:, None], bn * inv, self._box, self.slack_weight)

    def _step_osqp(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray, inv: FloatArray
    ) -> tuple[list[float], bool, bool]:
        xs, feas, inaccurate = self._workspace(A.shape[0]).solve(a_nom, A, b, inv)
        return xs, feas, inaccurate and feas

    def _solve_one(
        self,
        a_nom: FloatArray,
        A: FloatArray,
        b: FloatArray,
        step: Callable[..., tuple[list[float], bool, bool]],
        backend: str,
    ) -> FilterResult:
        """One problem of ``n >= 2`` (or on OSQP): the bookkeeping in plain
        floats around ``step(a_nom, A, b, inv) -> (x, feasible, inaccurate)``,
        which solves on the unit rows ``inv_i A_i a <= inv_i b_i``."""
        m = A.shape[0]
        lo, hi = self._lo, self._hi
        a = a_nom.tolist()
        if min(a) < -_MAGNITUDE_MAX or max(a) > _MAGNITUDE_MAX:
            _check_magnitude("a_nom", a_nom)
        rows, rhs = A.tolist(), b.tolist()
        clipped = [
            min(max(ai, li), hi_i) for ai, li, hi_i in zip(a, lo, hi, strict=True)
        ]
        norms = [math.hypot(*row) for row in rows]
        relaxed = inaccurate = unsafe = False
        for row, ci, nr in zip(rows, rhs, norms, strict=True):
            if nr > _ZERO_ROW:
                unsafe = unsafe or sum(map(mul, row, clipped)) > ci + self._tol * nr
            else:  # the action cannot change this row; violated, it is infeasible
                relaxed = relaxed or ci < 0.0
        x = clipped
        if unsafe:
            # The solvers take unit rows A_i / |A_i|, with action-independent
            # rows neutralised to 0 a <= 1.
            inv = np.array([1.0 / nr if nr > _ZERO_ROW else 0.0 for nr in norms])
            if min(norms) <= _ZERO_ROW:
                A, b = A * inv[:, None], np.where(inv > 0.0, b * inv, 1.0)
                inv = np.ones(m)
            xs, feas, inaccurate = step(a_nom, A, b, inv)
            x = [
                min(max(xi, li), hi_i) for xi, li, hi_i in zip(xs, lo, hi, strict=True)
            ]
            relaxed = relaxed or not feas
        resid = [sum(map(mul, row, x)) - ci for row, ci in zip(rows, rhs, strict=True)]
        active = [
            r > 0.0 or (nr > _ZERO_ROW and r >= -1e-7 * nr)
            for r, nr in zip(resid, norms, strict=True)
        ]
        slack = [r if r > 0.0 else 0.0 for r in resid]
        return self._result(
            np.array(x),
            a_nom,
            any(abs(xi - ai) > _INTERVENTION_TOL for xi, ai in zip(x, a, strict=True)),
            relaxed,
            inaccurate,
            max(slack, default=0.0),
            slack,
            active,
            backend,
        )

    def _solve_one_1d(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray
    ) -> FilterResult:
        """One problem of one action dimension on the exact backend."""
        x, relaxed, violation, slack, active = filter_1d(
            a_nom, A, b, self._lo[0], self._hi[0], self.slack_weight, self._tol
        )
        return self._result(
            np.array([x]),
            a_nom,
            abs(x - float(a_nom[0])) > _INTERVENTION_TOL,
            relaxed,
            False,
            violation,
            slack,
            active,
            "exact",
        )

    def _result(
        self,
        action: FloatArray,
        a_nom: FloatArray,
        intervened: bool,
        relaxed: bool,
        inaccurate: bool,
        violation: float,
        slack: list[float],
        active: list[bool],
        backend: str,
    ) -> FilterResult:
        """The :class:`FilterResult` of one solve (raises if strict and infeasible)."""
        if relaxed:
            status = FilterStatus.INFEASIBLE_RELAXED
            if self.strict:
                raise InfeasibleSafetyError(
                    f"safety QP infeasible; least violation {violation:.4g}",
                    violation=violation,
                )
        elif inaccurate:
            status = FilterStatus.INACCURATE
        else:
            status = FilterStatus.OPTIMAL
        return FilterResult._unchecked(
            action=action,
            nominal=a_nom,
            intervened=intervened,
            status=status,
            violation=violation,
            slack=np.array(slack, dtype=np.float64),
            active=np.array(active, dtype=bool),
            backend=backend,
        )

    def _solve_batch(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray
    ) -> BatchFilterResult:
        """``N`` problems on row planes (:mod:`pcbf_filter.qp.planes`).

        1. Planes: rows Ap (n, m, N), bp (m, N), actions (n, N).
        2. Unit rows, action-independent ones dropped (and, violated, flagging
           their problem infeasible): :func:`~pcbf_filter.qp.planes.unit_planes`.
        3. The answers: :func:`~pcbf_filter.qp.planes.plane_answers` with the
           backend's solver (:meth:`_plane_solver`).
        4. Slack, active rows, violation and status at the answers; raises if
           ``strict`` and a problem is infeasible.
        """
        N, m = b.shape
        backend = self.backend_for(m)
        Ap = np.ascontiguousarray(A.transpose(2, 1, 0))
        bp = np.ascontiguousarray(b.T)
        ap = np.ascontiguousarray(a_nom.T)
        norms, ctrl, all_ctrl, An, bn, relaxed = unit_planes(Ap, bp)
        solve, check_first = self._plane_solver(backend, m)
        action, relaxed, inaccurate = plane_answers(
            ap, An, bn, relaxed, self._box, solve, check_first
        )
        slack, active = row_report(plane_dot(Ap, action) - bp, norms, ctrl, all_ctrl)
        violation = slack.max(axis=0) if m else np.zeros(N)
        status = np.full(N, FilterStatus.OPTIMAL.value, dtype="<U18")
        status[inaccurate] = FilterStatus.INACCURATE.value
        status[relaxed] = FilterStatus.INFEASIBLE_RELAXED.value
        intervened = np.any(np.abs(action - ap) > _INTERVENTION_TOL, axis=0)
        if self.strict and np.any(relaxed):
            worst = float(violation[relaxed].max())
            raise InfeasibleSafetyError(
                f"safety QP infeasible for {int(relaxed.sum())} of {N} problem(s); "
                f"least violation {worst:.4g}",
                violation=worst,
            )
        return BatchFilterResult(
            action=np.ascontiguousarray(action.T),
            nominal=a_nom.copy(),
            intervened=intervened,
            status=status,
            violation=violation,
            slack=np.ascontiguousarray(slack.T),
            active=np.ascontiguousarray(active.T),
            backend=backend,
        )

    def _plane_solver(self, backend: str, m: int) -> tuple[PlaneSolver, bool]:
        """The solver of unit row planes on ``backend`` (``m`` rows) for
        :func:`~pcbf_filter.qp.planes.plane_answers`, and whether safe nominal
        actions are to be found first (OSQP; the exact closed forms handle them
        themselves, as cheaply as checking them first would)."""
        if backend == "exact":
            return self._planes_exact, False
        return functools.partial(self._planes_osqp, m), True

    def _planes_exact(
        self, an: FloatArray, An: FloatArray, bn: FloatArray
    ) -> tuple[FloatArray, BoolArray, BoolArray]:
        x, feasible = solve_planes_exact(an, An, bn, self._box, self.slack_weight)
        return x, feasible, np.zeros(feasible.size, dtype=bool)

    def _planes_osqp(
        self, m: int, an: FloatArray, An: FloatArray, bn: FloatArray
    ) -> tuple[FloatArray, BoolArray, BoolArray]:
        return solve_planes_osqp(self._workspace(m), an, An, bn)

    def _workspace(self, m: int) -> OSQPWorkspace:
        ws = self._workspaces.get(m)
        if ws is None:
            ws = OSQPWorkspace(self.n, m, self.a_min, self.a_max, self.slack_weight)
            self._workspaces[m] = ws
        return ws
