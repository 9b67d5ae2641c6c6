"""Dual / KKT math of SAPO-RM's linearized constrained policy step (numpy only).

Everything here is expressed in an abstract inner product: the caller supplies

``q = g^T H^-1 g``, ``r = C^T H^-1 g`` (shape (m,)), ``S = C^T H^-1 C`` (shape (m, m))
and ``z = J - d`` (shape (m,)), where ``g`` is the gradient of the surrogate to be
**maximised** (SB3's convention), ``C = [grad J_1, ..., grad J_m]`` the constraint
gradients and ``H`` the Fisher (KL Hessian). The linearized problem is::

    max_D  g^T D   s.t.  z + C^T D <= 0,   1/2 D^T H D <= delta.          (P)

Its Lagrangian dual (see docs/saporm.md for the derivation and the sign change
from the paper's "min over a loss" form) is::

    max_{lam > 0, nu >= 0}  -(q - 2 r^T nu + nu^T S nu) / (2 lam) - lam delta + nu^T z

with primal recovery ``D* = H^-1 (g - C nu*) / lam*``. The feasibility problem
(paper app. B, Duan et al.)::

    delta_min = min_D 1/2 D^T H D  s.t.  z + C^T D <= 0
              = max_{nu >= 0} -nu^T S nu / 2 + nu^T z

gives the recovery direction ``D = -H^-1 C nu_f`` (the minimum-norm direction
that satisfies the linearized constraints).

Both duals are solved exactly by enumerating active sets, which is cheap for the
``m <= 2`` constraints (J_x, J_y) SAPO-RM has; any ``m <= 8`` is accepted.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from pcbf_filter.errors import InvalidArgumentError, InvalidShapeError, NonFiniteError
from pcbf_filter.validation import real

__all__ = [
    "FeasibilityDual",
    "OptimCase",
    "SubspaceStep",
    "TrustRegionDual",
    "select_step",
    "solve_feasibility_dual",
    "solve_trust_region_dual",
]

_MAX_CONSTRAINTS = 8
# Relative tolerance used for the KKT sign checks of the enumerated candidates.
_KKT_RTOL = 1e-9


@dataclass(frozen=True)
class FeasibilityDual:
    """Solution of ``max_{nu >= 0} -nu^T S nu / 2 + nu^T z``.

    Attributes
    ----------
    nu : ndarray, shape (m,)
        Optimal multipliers (zeros when unbounded).
    delta_min : float
        Optimal value: the smallest KL (quadratic model) at which the linearized
        constraints can be met; ``inf`` if no step can meet them.
    bounded : bool
        ``False`` when the dual is unbounded (the linearized constraints
        contradict each other, e.g. opposite gradients with both violated).
    """

    nu: np.ndarray
    delta_min: float
    bounded: bool

    def feasible(self, delta: float) -> bool:
        """Whether a step inside the trust region ``delta`` can meet the constraints."""
        return self.bounded and self.delta_min <= delta


@dataclass(frozen=True)
class TrustRegionDual:
    """Solution of the dual of problem (P).

    Attributes
    ----------
    lam : float
        Optimal multiplier of the trust region, ``> 0``.
    nu : ndarray, shape (m,)
        Optimal constraint multipliers, ``>= 0``.
    value : float
        Dual objective at the optimum (``= -max g^T D`` of (P)).
    kkt_exact : bool
        ``True`` when the returned point satisfies every KKT sign condition of its
        active set to tolerance; ``False`` means the best numerically admissible
        candidate was returned (near-degenerate input).
    """

    lam: float
    nu: np.ndarray
    value: float
    kkt_exact: bool


def _check_inputs(S: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``S`` (symmetrised) and ``z`` as float arrays, checked."""
    S = np.asarray(S, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 1:
        raise InvalidShapeError("z", f"expected shape (m,), got {z.shape}")
    m = z.shape[0]
    if m > _MAX_CONSTRAINTS:
        raise InvalidArgumentError(
            "z", f"at most {_MAX_CONSTRAINTS} constraints, got {m}"
        )
    if S.shape != (m, m):
        raise InvalidShapeError("S", f"expected shape ({m}, {m}), got {S.shape}")
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(z))):
        raise NonFiniteError("S", "S and z must be finite")
    S = 0.5 * (S + S.T)
    if m and np.min(np.linalg.eigvalsh(S)) < -1e-8 * max(1.0, float(np.max(np.abs(S)))):
        raise InvalidArgumentError("S", "must be positive semi-definite")
    return S, z


def _check_r(r: np.ndarray, m: int) -> np.ndarray:
    """``r`` as a finite float array of shape (m,)."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (m,):
        raise InvalidShapeError("r", f"expected shape ({m},), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise NonFiniteError("r", "must be finite")
    return r


def _solve_face(S_ii: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """Solve ``S_ii x = rhs``; ``None`` if the system is inconsistent (singular)."""
    x, *_ = np.linalg.lstsq(S_ii, rhs, rcond=1e-12)
    resid = S_ii @ x - rhs
    scale = max(1.0, float(np.max(np.abs(rhs))), float(np.max(np.abs(S_ii))))
    if np.max(np.abs(resid)) > 1e-8 * scale:
        return None
    return np.asarray(x)


def _subsets(m: int) -> list[tuple[int, ...]]:
    return [c for k in range(m + 1) for c in itertools.combinations(range(m), k)]


def solve_feasibility_dual(S: np.ndarray, z: np.ndarray) -> FeasibilityDual:
    """Solve ``max_{nu >= 0} -nu^T S nu / 2 + nu^T z`` exactly.

    Parameters
    ----------
    S : ndarray, shape (m, m)
        ``C^T H^-1 C``, symmetric positive semi-definite.
    z : ndarray, shape (m,)
        Constraint values minus limits, ``J - d``.

    Returns
    -------
    FeasibilityDual
    """
    S, z = _check_inputs(S, z)
    m = z.shape[0]
    if m == 0 or np.all(z <= 0.0):
        return FeasibilityDual(nu=np.zeros(m), delta_min=0.0, bounded=True)
    tol = _KKT_RTOL * max(1.0, float(np.max(np.abs(z))), float(np.max(np.abs(S))))
    best: tuple[float, np.ndarray] | None = None
    for face in _subsets(m):
        nu = np.zeros(m)
        if face:
            idx = list(face)
            sol = _solve_face(S[np.ix_(idx, idx)], z[idx])
            if sol is None or np.any(sol < -tol):
                continue
            nu[idx] = np.maximum(sol, 0.0)
        # KKT for the constraints with nu_j = 0: the dual gradient must not point
        # into the orthant.
        grad = z - S @ nu
        free = [j for j in range(m) if j not in face]
        if free and np.any(grad[free] > tol):
            continue
        value = float(-0.5 * nu @ S @ nu + nu @ z)
        if best is None or value > best[0]:
            best = (value, nu)
    if best is None:
        # No KKT point of a concave quadratic over the orthant: it is unbounded.
        return FeasibilityDual(nu=np.zeros(m), delta_min=float("inf"), bounded=False)
    return FeasibilityDual(nu=best[1], delta_min=max(best[0], 0.0), bounded=True)


def dual_objective(
    lam: float,
    nu: np.ndarray,
    q: float,
    r: np.ndarray,
    S: np.ndarray,
    z: np.ndarray,
    delta: float,
) -> float:
    """Dual function of (P) at ``(lam, nu)`` (to be maximised)."""
    quad = q - 2.0 * float(r @ nu) + float(nu @ S @ nu)
    return -quad / (2.0 * lam) - lam * delta + float(nu @ z)


#: ``(dual value, lam, nu)`` of one active set's multipliers.
_Face = tuple[float, float, np.ndarray]


def _face_solutions(
    q: float, r: np.ndarray, S: np.ndarray, z: np.ndarray, delta: float
) -> tuple[list[_Face], list[_Face]]:
    """``(value, lam, nu)`` of every active set's closed-form multipliers, split
    into the admissible ones (``nu >= 0``, the inactive linearized constraints
    met) and those that break an inactive one (the fallback)."""
    m = z.shape[0]
    # A vanishing numerator (g in the span of C, or g = 0) would give lam = 0 and
    # an undefined step; flooring it keeps the step finite and the constraints met.
    q_floor = 1e-12 * max(q, float(np.max(np.abs(S))) if m else 0.0, 1e-30)
    scale = max(1.0, abs(q), float(np.max(np.abs(S))) if m else 1.0)
    tol = 1e-7 * scale
    admissible: list[_Face] = []
    fallback: list[_Face] = []
    for face in _subsets(m):
        idx = list(face)
        candidate = _face_multipliers(idx, q, r, S, z, delta, q_floor)
        if candidate is None:
            continue
        lam, nu = candidate
        if idx and np.any(nu[idx] < -tol):
            continue
        nu = np.maximum(nu, 0.0)
        value = dual_objective(lam, nu, q, r, S, z, delta)
        # Linearized constraints at the primal point D = H^-1 (g - C nu) / lam.
        lin = z + (r - S @ nu) / lam
        free = [j for j in range(m) if j not in face]
        ctol = 1e-7 * max(1.0, float(np.max(np.abs(z))) if m else 1.0)
        if free and np.any(lin[free] > ctol):
            fallback.append((value, lam, nu))
            continue
        admissible.append((value, lam, nu))
    return admissible, fallback


def solve_trust_region_dual(
    q: float, r: np.ndarray, S: np.ndarray, z: np.ndarray, delta: float
) -> TrustRegionDual:
    """Optimal dual ``(lam*, nu*)`` of the linearized problem (P).

    For an active set ``I`` the stationarity conditions give, in closed form,
    ``lam = sqrt((q - r_I^T S_II^-1 r_I) / (2 delta - z_I^T S_II^-1 z_I))`` and
    ``nu_I = S_II^-1 (lam z_I + r_I)`` (for ``|I| = 1`` this is CPO's formula; for
    ``I`` empty the TRPO step ``lam = sqrt(q / (2 delta))``). Every active set is
    tried; the admissible one (``nu >= 0``, inactive linearized constraints
    satisfied) with the largest dual value is returned.

    Parameters
    ----------
    q : float
        ``g^T H^-1 g``, ``>= 0``.
    r : ndarray, shape (m,)
        ``C^T H^-1 g``.
    S : ndarray, shape (m, m)
        ``C^T H^-1 C``.
    z : ndarray, shape (m,)
        ``J - d``.
    delta : float
        Trust region radius (target KL), ``> 0``.

    Returns
    -------
    TrustRegionDual

    Raises
    ------
    InvalidArgumentError
        If ``delta <= 0`` or ``q < 0``, or if (P) is infeasible (check with
        :func:`solve_feasibility_dual` first).
    """
    S, z = _check_inputs(S, z)
    r = _check_r(r, z.shape[0])
    q = real("q", q, low=0.0)
    delta = real("delta", delta, low=0.0, low_open=True)
    if not solve_feasibility_dual(S, z).feasible(delta):
        raise InvalidArgumentError(
            "z",
            "the linearized problem is infeasible for this delta; "
            "use the recovery step",
        )
    admissible, fallback = _face_solutions(q, r, S, z, delta)
    if admissible:
        value, lam, nu = max(admissible, key=lambda t: t[0])
        return TrustRegionDual(lam=lam, nu=nu, value=value, kkt_exact=True)
    if fallback:
        value, lam, nu = max(fallback, key=lambda t: t[0])
        return TrustRegionDual(lam=lam, nu=nu, value=value, kkt_exact=False)
    # Only reachable when delta_min == delta to round-off: the trust region
    # touches the feasible set in one point, reached by the recovery direction.
    raise InvalidArgumentError(
        "delta", "the feasible set only touches the trust region; use the recovery step"
    )


def _face_multipliers(
    idx: list[int],
    q: float,
    r: np.ndarray,
    S: np.ndarray,
    z: np.ndarray,
    delta: float,
    q_floor: float,
) -> tuple[float, np.ndarray] | None:
    """The closed-form stationary ``(lam, nu)`` of active set ``idx`` (see
    :func:`solve_trust_region_dual`); None if the set has none."""
    nu = np.zeros(z.shape[0])
    if not idx:
        return float(np.sqrt(max(q, q_floor) / (2.0 * delta))), nu
    S_ii = S[np.ix_(idx, idx)]
    inv_z = _solve_face(S_ii, z[idx])
    inv_r = _solve_face(S_ii, r[idx])
    if inv_z is None or inv_r is None:
        return None
    num = q - float(r[idx] @ inv_r)
    den = 2.0 * delta - float(z[idx] @ inv_z)
    if den <= 0.0:
        return None
    lam = float(np.sqrt(max(num, q_floor) / den))
    nu[idx] = lam * inv_z + inv_r
    return lam, nu


class OptimCase(IntEnum):
    """Codes logged as ``train/optim_case``."""

    #: No constraint has a usable gradient: plain TRPO step.
    UNCONSTRAINED = 0
    #: Feasible, all multipliers zero (TRPO step satisfies the linearization).
    FEASIBLE_INACTIVE = 1
    #: Feasible with at least one active constraint (``nu* > 0``).
    FEASIBLE_ACTIVE = 2
    #: Infeasible: recovery step on the constraints only.
    RECOVERY = 3


@dataclass(frozen=True)
class SubspaceStep:
    """The full step of :func:`select_step`, in the searched subspace's coordinates.

    Attributes
    ----------
    basis : ndarray, shape (p, p')
        ``T`` such that ``X T`` is H-orthonormal (``X`` the caller's basis).
    w : ndarray, shape (p',)
        Step coordinates: the parameter step is ``X T w``.
    case : OptimCase
    lam : float
        Trust-region multiplier ``lam*`` (0 in recovery).
    nu : ndarray, shape (m_all,)
        Multipliers of every constraint (0 for those excluded from the dual).
    used : ndarray of bool, shape (m_all,)
        Constraints that entered the dual.
    delta_min : float
        Optimal value of the feasibility problem.
    expected_improvement : float
        ``g^T D`` (linearized surrogate gain).
    """

    basis: np.ndarray
    w: np.ndarray
    case: OptimCase
    lam: float
    nu: np.ndarray
    used: np.ndarray
    delta_min: float
    expected_improvement: float


def select_step(
    gram: np.ndarray,
    g_hat: np.ndarray,
    C_hat: np.ndarray,
    z_all: np.ndarray,
    used: np.ndarray,
    delta: float,
) -> SubspaceStep:
    """Subspace, feasibility check and case of SAPO-RM's step (paper app. B).

    The step is searched in the span of a basis ``X`` (the CG solutions
    ``[H^-1 g, H^-1 c_k ...]``), given here only through its products, so the
    returned step meets the quadratic KL model and the linearized constraints
    exactly even when CG was inexact.

    Parameters
    ----------
    gram : ndarray, shape (p, p)
        ``X^T H X``.
    g_hat : ndarray, shape (p,)
        ``X^T g``.
    C_hat : ndarray, shape (p, m)
        ``X^T C`` for the ``m = used.sum()`` used constraints.
    z_all : ndarray, shape (m_all,)
        ``J - d`` of every constraint.
    used : ndarray of bool, shape (m_all,)
        Constraints with a usable gradient; not modified.
    delta : float
        Trust-region radius (target KL), ``> 0``.

    Returns
    -------
    SubspaceStep
    """
    used = np.array(used, dtype=bool)
    m_all = used.shape[0]
    idx = [k for k in range(m_all) if used[k]]
    T, g_t, C_t = _orthonormal_coordinates(gram, g_hat, C_hat)
    q = float(g_t @ g_t)
    r = C_t.T @ g_t
    S = C_t.T @ C_t
    z = z_all[idx]
    # A constraint whose gradient vanishes in the searched subspace cannot be
    # moved by the step either.
    diag_ok = np.diag(S) > 1e-12 * max(1.0, q)
    if not np.all(diag_ok):
        for j, k in enumerate(list(idx)):
            if not diag_ok[j]:
                used[k] = False
        sel = np.flatnonzero(diag_ok)
        idx = [idx[j] for j in sel]
        C_t, r, S, z = C_t[:, sel], r[sel], S[np.ix_(sel, sel)], z[sel]
    feas = solve_feasibility_dual(S, z)
    case, lam, w, nu = _case_step(g_t, C_t, q, r, S, z, delta, feas)
    nu_full = np.zeros(m_all)
    nu_full[idx] = nu
    return SubspaceStep(
        basis=T,
        w=w,
        case=case,
        lam=float(lam),
        nu=nu_full,
        used=used,
        delta_min=float(feas.delta_min),
        expected_improvement=float(g_t @ w),
    )


def _orthonormal_coordinates(
    gram: np.ndarray, g_hat: np.ndarray, C_hat: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``T`` with ``X T`` H-orthonormal, and ``g``, ``C`` in those coordinates.

    Directions CG made (nearly) collinear are dropped; the cut-off sits above
    float32 round-off of the products.
    """
    gram = 0.5 * (gram + gram.T)
    evals, evecs = np.linalg.eigh(gram)
    keep = evals > 1e-6 * max(float(evals.max()), 1e-30)
    T = evecs[:, keep] / np.sqrt(evals[keep])  # X T is H-orthonormal
    g_t = T.T @ g_hat  # coordinates: <g, .> in the orthonormal basis
    C_t = T.T @ C_hat  # (p', m)
    return T, g_t, C_t


def _case_step(
    g_t: np.ndarray,
    C_t: np.ndarray,
    q: float,
    r: np.ndarray,
    S: np.ndarray,
    z: np.ndarray,
    delta: float,
    feas: FeasibilityDual,
) -> tuple[OptimCase, float, np.ndarray, np.ndarray]:
    """Case, ``lam``, step coordinates ``w`` and multipliers of the (used)
    constraints, in the orthonormal coordinates of :func:`select_step`.

    1. No constraint: TRPO's step ``g / lam``, ``lam = sqrt(q / (2 delta))``;
    2. feasible: the trust-region dual's ``(g - C nu) / lam``;
    3. else (or when only the recovery point is feasible) the recovery step
       ``-C nu_f`` of the feasibility dual (``-C [z > 0]`` for contradicting
       constraints: descent on the total violation), scaled to the boundary.
    """
    if z.shape[0] == 0:
        lam = float(np.sqrt(max(q, 1e-30) / (2.0 * delta)))
        return OptimCase.UNCONSTRAINED, lam, g_t / lam, np.zeros(0)
    sol = None
    if feas.feasible(delta):
        try:
            sol = solve_trust_region_dual(q, r, S, z, delta)
        except InvalidArgumentError:
            # delta_min == delta to round-off: only the recovery point is feasible.
            sol = None
    if sol is not None:
        active = np.any(sol.nu > 0.0)
        case = OptimCase.FEASIBLE_ACTIVE if active else OptimCase.FEASIBLE_INACTIVE
        return case, sol.lam, (g_t - C_t @ sol.nu) / sol.lam, sol.nu
    if feas.bounded and np.any(feas.nu > 0.0):
        v = -C_t @ feas.nu
    else:
        v = -C_t @ (z > 0).astype(np.float64)
    norm2 = float(v @ v)
    w = v * np.sqrt(2.0 * delta / max(norm2, 1e-30))
    return OptimCase.RECOVERY, 0.0, w, feas.nu
