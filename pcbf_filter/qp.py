"""The CBF-QP of paper App. A Eq. 5 and its least-violation fallback.

Problem, in the agent's action space ``a`` (n_a = n)::

    min_a |a - a_nom|^2   s.t.   a_min <= a <= a_max,   A a <= b.

When the rows and the bounds cannot all hold, the filter returns the
least-violating action within bounds, the solution of the slack-relaxed QP::

    min_{a, s} |a - a_nom|^2 + rho |s|^2   s.t.   A_n a - s <= b_n,  s >= 0,  bounds,

on rows normalised to unit length (``A_n = A_i / |A_i|``), so ``s`` is the
distance in action space by which each half-space is missed. Its status is
``infeasible_relaxed`` and the violation is reported; ``strict=True`` raises
instead. Rows whose ``A_i`` is numerically zero cannot be influenced by the
action: they are dropped from the optimisation, and if they are violated
(``b_i < 0``) the result is flagged infeasible with that violation.

Two backends solve it:

``"osqp"``
    One OSQP workspace per row count, set up once with a fixed (dense, explicit
    zeros kept) sparsity pattern; each call only ``update``\\ s the vectors and
    matrix values and warm-starts ``solve`` (OSQP's public calls only). OSQP
    does not report a rejected update, after which ``solve`` answers the
    previous problem, so every answer is checked against the call's own
    problem (KKT conditions, or an infeasibility certificate) and one that
    fails is replaced by the exact backend's where it applies, else by a
    fresh set-up's.
``"exact"``
    Closed forms for ``n <= 2`` and a few rows. In 1-D the feasible set is an
    interval. In 2-D the optimum is the projection onto the most violated
    constraint when that is feasible, and otherwise lies on the line of a
    constraint the nominal action violates, where it is a 1-D interval clip;
    the best of those clips is the optimum. One problem is solved in plain
    floats, a batch vectorised with numpy over all its (problem, line) pairs.
    The infeasible (relaxed) problem is solved by enumerating which rows are
    penalised and which bounds bind.
``"auto"``
    ``"exact"`` when it applies (``n <= 2``, at most :data:`EXACT_MAX_ROWS` rows),
    else ``"osqp"``.

Tolerances are relative to the problem's scale: a row holds when
``A_n a <= b_n + 1e-9 s`` with the box scale ``s = max(1, |a_min|, |a_max|)``
(the answer lies in the box). The exact 2-D geometry places each line from
its point nearest the origin rather than from the nominal action, and ranks
candidates by ``|a - a_nom|^2 - |a_nom|^2``, so a nominal far outside the box
(up to ``1e20``; beyond, and for bounds beyond it,
:class:`~pcbf_filter.errors.InvalidArgumentError`) is filtered as accurately
as floats allow (to ``~1e-16 |a_nom|``), by one problem and in a batch alike.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from operator import mul
from typing import Any, Literal

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from ._validation import FloatArray, as_finite_array, check_shape, positive_scalar
from .errors import InfeasibleSafetyError, InvalidArgumentError

__all__ = [
    "CBFQP",
    "EXACT_MAX_ROWS",
    "BatchFilterResult",
    "FilterResult",
    "FilterStatus",
]

EXACT_MAX_ROWS = 6
"""Largest row count the exact backend accepts (its infeasible-case enumeration
grows like 2^rows)."""

Backend = Literal["auto", "osqp", "exact"]
BoolArray = NDArray[np.bool_]

# Feasibility tolerance on unit-normalised rows (i.e. in action units), relative
# to the box scale ``max(1, |a_min|, |a_max|)``: the answer lies in the box, so
# that is the size of the numbers whose round-off the tolerance must absorb.
_FEAS_REL = 1e-9
# Tolerance of the checks of OSQP's answers (its eps_abs), relative to the box
# scale as well.
_OSQP_REL = 1e-6
# Nominal actions and bounds beyond this magnitude [action units] are rejected:
# OSQP takes 1e30 for infinity, and squares of such numbers must not overflow.
_MAGNITUDE_MAX = 1e20
# Unit rows' right-hand sides are clipped to +-this: beyond the box and the
# nominal by orders of magnitude, a row never binds (or is hopeless either
# way), while its square would overflow the relaxed objective.
_RHS_MAX = 1e25
# Rows with |A_i| below this (relative to 1) are treated as action-independent.
_ZERO_ROW = 1e-12
_INTERVENTION_TOL = 1e-9


class FilterStatus(str, Enum):
    """Outcome of one filter call."""

    OPTIMAL = "optimal"
    """The QP was feasible and solved to tolerance."""
    INFEASIBLE_RELAXED = "infeasible_relaxed"
    """No action satisfies every row within bounds; the least-violating one is
    returned."""
    INACCURATE = "inaccurate"
    """OSQP stopped before full accuracy; the action is within bounds but may
    miss rows."""

    def __str__(self) -> str:
        return self.value


_STATUS_BY_VALUE = {s.value: s for s in FilterStatus}


@dataclass(frozen=True)
class FilterResult:
    """Result of filtering one action (compare qpsolvers' ``Solution``).

    Attributes
    ----------
    action : ndarray, shape (n,)
        The safe action, always within ``[a_min, a_max]`` and finite.
    nominal : ndarray, shape (n,)
        The action that was asked for.
    intervened : bool
        Whether ``action`` differs from ``nominal``.
    status : FilterStatus
        ``optimal``, ``infeasible_relaxed`` or ``inaccurate``.
    violation : float
        ``max_i (A_i action - b_i)^+`` in row units (0 when every row holds).
    slack : ndarray, shape (m,)
        ``(A action - b)^+`` per row, in row units.
    active : ndarray of bool, shape (m,)
        Rows that bind (hold with equality) or are violated at ``action``.
    backend : str
        ``"osqp"`` or ``"exact"``.
    fallback : str
        ``""`` when ``action`` is the QP's; otherwise the backup manoeuvre of
        the look-ahead (:mod:`pcbf_filter.lookahead`) that certifies the action
        that replaced it (``"brake"``, ``"hold"`` or ``"throttle"``).
    backup_margin : float or None, [m]
        The look-ahead margin of ``action`` (``>= 0``: some backup keeps
        ``R_safe`` over the horizon); ``None`` when the look-ahead did not run.
    """

    action: FloatArray
    nominal: FloatArray
    intervened: bool
    status: FilterStatus
    violation: float
    slack: FloatArray
    active: BoolArray
    backend: str
    fallback: str = ""
    backup_margin: float | None = None

    @property
    def infeasible(self) -> bool:
        """True when the rows and bounds could not all hold."""
        return self.status is FilterStatus.INFEASIBLE_RELAXED

    @classmethod
    def _unchecked(cls, **fields: Any) -> FilterResult:
        """Internal constructor for the solver's own results: a frozen
        dataclass's ``__init__`` costs a few microseconds per call, which is
        a sizeable part of one filtered env step."""
        out = object.__new__(cls)
        out.__dict__.update(fields)
        return out


@dataclass(frozen=True)
class BatchFilterResult:
    """Results of filtering ``N`` actions at once; fields as in :class:`FilterResult`.

    Attributes
    ----------
    action, nominal : ndarray, shape (N, n)
    intervened : ndarray of bool, shape (N,)
    status : ndarray of str, shape (N,)
        :class:`FilterStatus` values.
    violation : ndarray, shape (N,)
    slack : ndarray, shape (N, m)
    active : ndarray of bool, shape (N, m)
    backend : str
    fallback : ndarray of str, shape (N,), optional
        Per problem as :attr:`FilterResult.fallback`; ``None`` means all ``""``.
    backup_margin : ndarray, shape (N,), optional, [m]
        Per problem as :attr:`FilterResult.backup_margin`, NaN where the
        look-ahead did not run; ``None`` means it ran for none.
    """

    action: FloatArray
    nominal: FloatArray
    intervened: BoolArray
    status: NDArray[np.str_]
    violation: FloatArray
    slack: FloatArray
    active: BoolArray
    backend: str
    fallback: NDArray[np.str_] | None = None
    backup_margin: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def infeasible(self) -> BoolArray:
        """Per problem, whether the rows and bounds could not all hold."""
        return np.asarray(self.status == FilterStatus.INFEASIBLE_RELAXED.value)

    def __getitem__(self, i: int) -> FilterResult:
        margin = None
        if self.backup_margin is not None:
            m = float(self.backup_margin[i])
            margin = None if math.isnan(m) else m
        return FilterResult._unchecked(
            action=self.action[i],
            nominal=self.nominal[i],
            intervened=bool(self.intervened[i]),
            status=_STATUS_BY_VALUE[str(self.status[i])],
            violation=float(self.violation[i]),
            slack=self.slack[i],
            active=self.active[i],
            backend=self.backend,
            fallback="" if self.fallback is None else str(self.fallback[i]),
            backup_margin=margin,
        )


def _check_magnitude(name: str, arr: FloatArray) -> None:
    """Reject entries beyond :data:`_MAGNITUDE_MAX`."""
    if arr.size and float(np.max(np.abs(arr))) > _MAGNITUDE_MAX:
        raise InvalidArgumentError(
            name,
            f"entries up to {float(np.max(np.abs(arr))):.3g} exceed "
            f"{_MAGNITUDE_MAX:g} [action units]",
        )


@lru_cache(maxsize=16)
def _all_optimal(N: int) -> NDArray[np.str_]:
    """Status array of ``N`` optimal results (copying it beats filling one)."""
    out = np.full(N, FilterStatus.OPTIMAL.value, dtype="<U18")
    out.flags.writeable = False
    return out


@lru_cache(maxsize=64)
def _relaxed_patterns(m: int, n: int) -> tuple[BoolArray, NDArray[np.int8]]:
    """All (penalised-row subset, box-face pattern) pairs of the relaxed problem."""
    rows = np.array(list(itertools.product((False, True), repeat=m)), dtype=bool)
    rows = rows.reshape(2**m, m)
    faces = np.array(list(itertools.product((0, -1, 1), repeat=n)), dtype=np.int8)
    P = np.repeat(rows, len(faces), axis=0)
    F = np.tile(faces, (len(rows), 1))
    return P, F


class CBFQP:
    """Safety filter QP ``min |a - a_nom|^2 s.t. a_min <= a <= a_max, A a <= b``.

    Parameters
    ----------
    n_actions : int
        Action dimension ``n``.
    a_min, a_max : float or array_like, shape (n,)
        Action bounds (the env's action space, e.g. -1 and 1).
    backend : {"auto", "osqp", "exact"}, default "auto"
        Solver; see the module docstring.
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
        if isinstance(n_actions, bool) or not isinstance(n_actions, (int, np.integer)):
            raise InvalidArgumentError(
                "n_actions", f"expected an int, got {n_actions!r}"
            )
        if n_actions < 1:
            raise InvalidArgumentError("n_actions", f"must be >= 1, got {n_actions}")
        self.n = int(n_actions)
        self.a_min = self._bound("a_min", a_min)
        self.a_max = self._bound("a_max", a_max)
        if np.any(self.a_min > self.a_max):
            raise InvalidArgumentError("a_min", "must be <= a_max elementwise")
        if backend not in ("auto", "osqp", "exact"):
            raise InvalidArgumentError(
                "backend", f"must be 'auto', 'osqp' or 'exact', got {backend!r}"
            )
        if backend == "exact" and self.n > 2:
            raise InvalidArgumentError(
                "backend", f"'exact' supports n_actions <= 2, got {self.n}"
            )
        self.backend: Backend = backend
        self.strict = bool(strict)
        self.slack_weight = positive_scalar("slack_weight", slack_weight)
        self._workspaces: dict[int, _OSQPWorkspace] = {}
        # The bounds as floats, for the single-problem path.
        self._lo: list[float] = self.a_min.tolist()
        self._hi: list[float] = self.a_max.tolist()
        # Box scale and the feasibility tolerance relative to it [action units].
        self._scale = max(1.0, *map(abs, self._lo), *map(abs, self._hi))
        self._tol = _FEAS_REL * self._scale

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
        """Number of OSQP workspaces set up so far (one per row count)."""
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
        return self._solve_one(a, A_arr, b_arr)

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
        return self._solve(a, A_arr, b_arr)

    # ---------------------------------------------------------------- internal
    def _solve_one(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray
    ) -> FilterResult:
        """Single-problem path of :meth:`_solve`. The bookkeeping runs in plain
        floats: inside an env wrapper a dozen numpy calls on arrays of a few
        entries would cost more than the solve."""
        m, n = A.shape
        backend = self.backend_for(m)
        if n == 1 and backend == "exact":
            return self._solve_one_1d(a_nom, A, b)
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
            if backend == "exact":  # n == 2 here
                An, bn = A * inv[:, None], b * inv
                x0, y0, feas = _solve_2d(
                    a[0], a[1], An.tolist(), bn.tolist(), lo, hi, self._tol
                )
                xs = [x0, y0]
                if not feas:
                    xs = _exact_relaxed(
                        a_nom[None],
                        An[None],
                        bn[None],
                        self.a_min,
                        self.a_max,
                        self.slack_weight,
                    )[0].tolist()
            else:
                xs, feas, inaccurate = self._workspace(m).solve(a_nom, A, b, inv)
                inaccurate = inaccurate and feas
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
        """:meth:`_solve_one` for one action dimension, in one pass over the rows
        (the per-step path of a longitudinal-action env)."""
        a, lo, hi = float(a_nom[0]), self._lo[0], self._hi[0]
        if not -_MAGNITUDE_MAX <= a <= _MAGNITUDE_MAX:
            _check_magnitude("a_nom", a_nom)
        x = lo if a < lo else (hi if a > hi else a)
        g, c = A.ravel().tolist(), b.tolist()
        unit_g, unit_c = [], []
        relaxed = unsafe = False
        tol = self._tol
        for gi, ci in zip(g, c, strict=True):
            ag = abs(gi)
            if ag > _ZERO_ROW:
                unit_g.append(gi / ag)
                unit_c.append(ci / ag)
                unsafe = unsafe or gi * x > ci + tol * ag
            else:  # the action cannot change this row
                relaxed = relaxed or ci < 0.0
        if unsafe:
            x, feasible = _solve_1d(
                a, unit_g, unit_c, lo, hi, self.slack_weight, self._tol
            )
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
        return self._result(
            np.array([x]),
            a_nom,
            abs(x - a) > _INTERVENTION_TOL,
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

    def _solve(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray
    ) -> BatchFilterResult:
        N, m = b.shape
        n = self.n
        backend = self.backend_for(m)
        # Planes (see ``_plane_dot``): rows Ap (n, m, N), bp (m, N), actions (n, N).
        Ap = np.ascontiguousarray(A.transpose(2, 1, 0))
        bp = np.ascontiguousarray(b.T)
        ap = np.ascontiguousarray(a_nom.T)
        lo, hi = self.a_min[:, None], self.a_max[:, None]
        if n == 1:
            norms = np.abs(Ap[0])
        elif n == 2:
            norms = np.hypot(Ap[0], Ap[1])  # no overflow of huge entries' squares
        else:
            peak = np.max(np.abs(Ap), axis=0)
            with np.errstate(invalid="ignore"):
                unit = np.where(peak > 0.0, Ap / peak, 0.0)
            norms = peak * np.sqrt(np.sum(unit * unit, axis=0))
        ctrl = norms > _ZERO_ROW
        relaxed = np.zeros(N, dtype=bool)
        all_ctrl = bool(ctrl.all())
        # (A huge b over a tiny |A| overflows to inf, which the clip handles.)
        with np.errstate(over="ignore"):
            if all_ctrl:
                An, bn = Ap / norms, bp / norms
            else:
                # Rows the action cannot influence are dropped from the
                # optimisation; violated ones make the problem infeasible.
                norms = np.where(ctrl, norms, 1.0)
                An = np.where(ctrl, Ap / norms, 0.0)
                bn = np.where(ctrl, bp / norms, 1.0)
                relaxed = np.any(~ctrl & (bp < 0.0), axis=0)
        np.clip(bn, -_RHS_MAX, _RHS_MAX, out=bn)
        action = np.minimum(np.maximum(ap, lo), hi)
        inaccurate = np.zeros(N, dtype=bool)

        if backend == "exact":
            # The closed forms handle safe nominal actions themselves (as
            # cheaply as checking them first would).
            todo = np.arange(N)
        else:
            # Most steps the nominal action is already safe: no solve needed.
            unsafe = np.any(_plane_dot(An, action) > bn + self._tol, axis=0)
            todo = np.flatnonzero(unsafe)
        if todo.size == N:  # no copies when every problem needs a solve
            an, Ant, bnt = ap, An, bn
        elif todo.size:
            an = np.take(ap, todo, axis=1)
            Ant, bnt = np.take(An, todo, axis=2), np.take(bn, todo, axis=1)
        if todo.size:
            if backend == "exact":
                x, feasible = _exact_hard(
                    an, Ant, bnt, self.a_min, self.a_max, self._tol
                )
                bad = np.flatnonzero(~feasible)
                if n == 1 and 0 < bad.size <= 64:
                    # A few infeasible 1-D problems: the closed form in floats
                    # beats the vectorised pattern enumeration's set-up.
                    lo1, hi1 = self._lo[0], self._hi[0]
                    for j in bad.tolist():
                        x[0, j] = _solve_1d(
                            float(an[0, j]),
                            Ant[0, :, j].tolist(),
                            bnt[:, j].tolist(),
                            lo1,
                            hi1,
                            self.slack_weight,
                            self._tol,
                        )[0]
                elif bad.size:
                    x[:, bad] = _exact_relaxed(
                        an[:, bad].T,
                        Ant[:, :, bad].transpose(2, 1, 0),
                        bnt[:, bad].T,
                        self.a_min,
                        self.a_max,
                        self.slack_weight,
                    ).T
                inacc = np.zeros(todo.size, dtype=bool)
            else:
                ws = self._workspace(m)
                rows, rhs = Ant.transpose(2, 1, 0), bnt.T
                x = np.empty((n, todo.size))
                feasible = np.empty(todo.size, dtype=bool)
                inacc = np.empty(todo.size, dtype=bool)
                ones = np.ones(m)
                for j in range(todo.size):
                    x[:, j], feasible[j], inacc[j] = ws.solve(
                        an[:, j], rows[j], rhs[j], ones
                    )
            x = np.minimum(np.maximum(x, lo), hi)
            if todo.size == N:
                action, inaccurate = x, inacc & feasible
                relaxed |= ~feasible
            else:
                action[:, todo] = x
                relaxed[todo] |= ~feasible
                inaccurate[todo] = inacc & feasible

        resid = _plane_dot(Ap, action) - bp
        slack = np.maximum(resid, 0.0)
        violation = slack.max(axis=0) if m else np.zeros(N)
        # Active: binding to 1e-7 in action units, or violated.
        active = resid >= -1e-7 * norms
        if not all_ctrl:
            active = (active & ctrl) | (resid > 0.0)
        status = _all_optimal(N).copy()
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

    def _workspace(self, m: int) -> _OSQPWorkspace:
        ws = self._workspaces.get(m)
        if ws is None:
            ws = _OSQPWorkspace(self.n, m, self.a_min, self.a_max, self.slack_weight)
            self._workspaces[m] = ws
        return ws


# ---------------------------------------------------------------------- exact
# The exact backend works on "row planes": a batch of m rows of n-vectors is
# held as An (n, m, N) and bn (m, N), so every per-row reduction runs along the
# long batch axis, which numpy vectorises (reducing the short last axis of an
# (N, m) array costs ~10x more per element).
_BOX_X = np.array([[1.0], [0.0], [-1.0], [0.0]])
_BOX_Y = np.array([[0.0], [1.0], [0.0], [-1.0]])
# |g_k . d_j| below this: row k is parallel to the line of row j.
_PARALLEL = 1e-12


def _plane_dot(Ap: FloatArray, x: FloatArray) -> FloatArray:
    """``A_i x`` per row and problem: Ap (n, m, N), x (n, N) -> (m, N)."""
    out = Ap[0] * x[0]
    for i in range(1, Ap.shape[0]):
        out += Ap[i] * x[i]
    return np.asarray(out)


def _exact_hard(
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


def _solve_2d(
    ax: float,
    ay: float,
    rows: list[list[float]],
    rhs: list[float],
    lo: list[float],
    hi: list[float],
    tol: float,
) -> tuple[float, float, bool]:
    """Exact 2-D filter of one problem on unit rows, in plain floats.

    The algorithm of :func:`_exact_hard` (stage 1, then the 1-D clip on the line
    of every violated constraint) for a single problem, where a few dozen float
    operations beat a hundred numpy calls. Returns (x, y, feasible); when
    infeasible, the nominal action is returned for the caller to relax.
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


def _solve_1d(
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


def _exact_relaxed(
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
    P, F = _relaxed_patterns(m, n)  # (K, m), (K, n)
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


# ----------------------------------------------------------------------- osqp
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
    "warm_starting": True,
}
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


class _OSQPWorkspace:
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
        self._relaxed_Ax = self._relaxed_AT.reshape(-1)
        self._relaxed_l = np.concatenate([np.full(m, -big), np.zeros(m), lo])
        self._relaxed_u = np.concatenate([np.ones(m), np.full(m, big), hi])
        self._relaxed_q = np.zeros(n + m)
        self._hard = self._setup_hard()
        self._relaxed = self._setup_relaxed()

    def _setup_hard(self) -> osqp.OSQP:
        """A fresh hard-QP solver holding the current buffers."""
        solver = osqp.OSQP()
        solver.setup(
            P=sp.csc_matrix(2.0 * np.eye(self.n)),
            q=self._hard_q,
            A=_dense_csc(self._hard_AT.T),
            l=self._hard_l,
            u=self._hard_u,
            **_OSQP_SETTINGS,
        )
        self.n_setups += 1
        return solver

    def _setup_relaxed(self) -> osqp.OSQP:
        """A fresh relaxed-QP solver holding the current buffers."""
        n, m = self.n, self.m
        weights = np.concatenate([np.full(n, 2.0), np.full(m, 2.0 * self._rho)])
        solver = osqp.OSQP()
        solver.setup(
            P=sp.csc_matrix(np.diag(weights)),
            q=self._relaxed_q,
            A=_dense_csc(self._relaxed_AT.T),
            l=self._relaxed_l,
            u=self._relaxed_u,
            **{**_OSQP_SETTINGS, "max_iter": 20000, "scaling": 10},
        )
        self.n_setups += 1
        return solver

    def solve(
        self, a_nom: FloatArray, A: FloatArray, b: FloatArray, inv: FloatArray
    ) -> tuple[list[float], bool, bool]:
        """Solve on the unit rows ``inv_i A_i a <= inv_i b_i``.

        Returns (x, feasible, inaccurate).
        """
        n, m = self.n, self.m
        lo, hi = self._lo, self._hi
        # Per call only vectors and matrix values change: the rows are scaled
        # straight into the buffers handed to the solver.
        np.multiply(A.T, inv, out=self._hard_AT_rows)
        np.multiply(b, inv, out=self._hard_u_rows)
        np.clip(self._hard_u_rows, -_RHS_MAX, _RHS_MAX, out=self._hard_u_rows)
        np.multiply(a_nom, -2.0, out=self._hard_q)
        An, bn = self._hard_AT_rows.T, self._hard_u_rows  # views of this call's rows
        status, x, y, cert = _update_and_solve(
            self._hard, self._hard_q, self._hard_l, self._hard_u, self._hard_Ax
        )
        certified = self._hard_certified(status, x, y, cert, a_nom, An, bn)
        if not certified and not self._exact_ok:
            # A fresh set-up holds this call's data for sure; its status stands.
            self._hard = self._setup_hard()
            status, x, y, cert = _solve(self._hard)
            certified = True
        if certified and status in _SOLVED:
            return x.tolist(), True, False
        if self._exact_ok and not (certified and status in _INFEASIBLE):
            # ADMM can stall on degenerate problems (nearly parallel rows, thin
            # feasible slivers), and an answer that failed its check is not
            # used; where the exact enumeration applies it takes over.
            xe, fe = _exact_hard(
                a_nom[:, None], An.T[..., None], bn[:, None], lo, hi, self._tol_exact
            )
            if fe[0]:
                return xe[:, 0].tolist(), True, False
            xr = _exact_relaxed(a_nom[None], An[None], bn[None], lo, hi, self._rho)
            return xr[0].tolist(), False, False
        if status in _INACCURATE and np.all(np.isfinite(x)):
            xc = np.clip(x, lo, hi)
            if np.all(An @ xc <= bn + self._tol_p):
                return xc.tolist(), True, True
        # Infeasible (or unreliable): the least-violating action.
        self._relaxed_AT[:n, :m] = An.T
        self._relaxed_u[:m] = bn
        self._relaxed_q[:n] = -2.0 * a_nom
        _, xs, _, _ = _update_and_solve(
            self._relaxed,
            self._relaxed_q,
            self._relaxed_l,
            self._relaxed_u,
            self._relaxed_Ax,
        )
        xr = xs[:n]
        if not self._relaxed_certified(xr, a_nom, An, bn):
            if self._exact_ok:
                xr = _exact_relaxed(a_nom[None], An[None], bn[None], lo, hi, self._rho)[
                    0
                ]
            else:
                self._relaxed = self._setup_relaxed()
                xr = _solve(self._relaxed)[1][:n]
                if not np.all(np.isfinite(xr)):
                    # OSQP failed outright: the bound-clipped nominal, flagged
                    # infeasible by the caller.
                    xr = np.clip(a_nom, lo, hi)
        feasible = bool(np.all(An @ np.clip(xr, lo, hi) <= bn + 0.1 * self._tol_p))
        feasible = feasible and status not in _INFEASIBLE
        # Reaching here with rows satisfied means OSQP was unsure, not infeasible.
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
    ``A_x`` (column-major, as set up) of a workspace, then solve (see
    :func:`_solve`).

    ``lower`` goes with ``upper`` every time: given ``u`` alone, OSQP checks it against
    the ``l`` it holds, which its rescaling on each matrix update rounds, and
    rejects an equality bound (``l == u``) that the rounding made cross.
    """
    solver.update(q=q, l=lower, u=upper, Ax=A_x)
    return _solve(solver)


def _solve(solver: osqp.OSQP) -> tuple[int, FloatArray, FloatArray, FloatArray]:
    """Solve; returns (status, x, y, primal infeasibility certificate)."""
    res = solver.solve(raise_error=False)
    status = int(res.info.status_val)
    if status in _INACCURATE:
        # A warm start from an unrelated previous problem can stall ADMM; a
        # cold start converges in a few dozen iterations on these sizes.
        solver.warm_start(x=np.zeros(solver.n), y=np.zeros(solver.m))
        res = solver.solve(raise_error=False)
        status = int(res.info.status_val)
    x = np.array(res.x, dtype=np.float64)
    return status, x, np.asarray(res.y), np.asarray(res.prim_inf_cert)
