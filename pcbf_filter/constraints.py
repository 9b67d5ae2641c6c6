"""Pairwise chance-constrained CBF rows (paper Eq. 2-3).

Notation (paper symbols, documented once here and used throughout the package):

``p``, ``v``
    Position [m] and velocity [m/s] of a vehicle in the plane, shape (2,).
``eps``
    Velocity noise of a vehicle, ``eps ~ N(mean, Sigma)`` [m/s]; the paper's Eq. 1
    is ``p' = v + eps``, ``v' = u``.
``u``
    Ego acceleration [m/s^2], shape (2,).
``r_safe``
    Safety radius R_safe [m]: the barrier is ``h = |p_e - p_m|^2 - r_safe^2``.
``alpha``
    Class-K gain of the linear CBF condition ``h_dot + alpha h >= 0`` [1/s].
``eta``
    Confidence level of the chance constraint ``Pr(h_dot + alpha h >= 0) >= eta``.
``dt``
    The paper's "time unit" [s]: ``h_dot`` is evaluated at the one-step velocity
    ``v_e + u dt``, which is how the control enters the condition. It is a filter
    parameter, not the simulator step.
``order``
    Relative degree of the barrier the rows enforce. ``order=1`` is the paper's
    one-step condition (Eq. 3, as printed): ``h_dot + alpha h >= 0`` with the
    action entering only through ``v_e + u dt``, so ``A = -2 dt dp^T``.
    ``order=2`` is the high-order (exponential) CBF of the double integrator,
    in which the acceleration enters with full weight (below).
``alpha1``, ``alpha2``
    Gains of the order-2 barrier [1/s].

Order-2 barrier
---------------
``h = |dp|^2 - r_safe^2`` has relative degree 2 in the acceleration. With the
noisy relative velocity ``w = dv + d_eps``, ``d_eps ~ N(d_mean, dSigma)`` (Eq. 1)::

    h_dot   = 2 dp^T w
    psi     = h_dot + alpha1 h
    psi_dot = 2 |w|^2 + 2 dp^T (u_e - u_m) + alpha1 h_dot

and the row is ``psi_dot + alpha2 psi >= 0``. Its exponential-CBF reading:
``h`` may shrink no faster than ``exp(-alpha1 t)`` once ``psi >= 0``, and ``psi``
recovers at rate ``alpha2``. ``psi >= 0`` lets the distance ``d`` close at most at
``alpha1 (d^2 - r_safe^2) / (2 d)`` [m/s]: a vehicle that passes at relative
speed ``w`` with closest distance ``d_pass > r_safe`` keeps ``psi >= 0`` only if
``alpha1 >= w / sqrt(d_pass^2 - r_safe^2)``. Small gains therefore forbid an
ego to wait close to a lane that hosts drive by (the row becomes infeasible as
they pass), large gains leave the anticipation to the look-ahead
(:mod:`pcbf_filter.lookahead`) and keep the row as the last-moment condition.

The condition is quadratic in the noise through ``|w|^2``. Writing ``w = w_bar +
xi`` with ``w_bar = dv + d_mean`` and ``xi ~ N(0, dSigma)``,
``|w|^2 = |w_bar|^2 + 2 w_bar^T xi + |xi|^2 >= |w_bar|^2 + 2 w_bar^T xi``, so
the linear condition ``L(xi) = L_bar + c^T xi >= 0`` with
``c = 4 w_bar + 2 (alpha1 + alpha2) dp`` implies the true one for every ``xi``. Its
chance constraint ``Pr(L >= 0) >= eta`` is exact (Blackmore et al. 2011):
``L_bar >= Phi^-1(eta) sqrt(c^T dSigma c)``; hence the true condition holds with
probability at least ``eta``, the gap being ``Pr`` of ``|xi|^2`` rescuing an
otherwise violated ``L``. The row, in ``u_e``::

    A_em = -2 dp^T
    b_em = 2 |w_bar|^2 - 2 dp^T u_m + 2 (alpha1 + alpha2) dp^T w_bar
           + alpha1 alpha2 h - Phi^-1(eta) sqrt(c^T dSigma c)

``u_m`` is the other vehicle's acceleration as the state reports it (an
estimate; the look-ahead of :mod:`pcbf_filter.lookahead` covers what it misses).
In ``"decoupled"`` mode the same holds per axis with ``h_x = dx^2 - r_safe^2``.

This module checks the arguments; the arithmetic on checked arrays is
:func:`pcbf_filter.rows.rows_unchecked`.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from scipy.special import ndtri

from .errors import InvalidArgumentError, InvalidShapeError
from .rows import rows_unchecked
from .validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_eta,
    check_shape,
    choice,
    instance,
    integer,
    positive_scalar,
)

__all__ = [
    "Mode",
    "NoiseForm",
    "check_order",
    "noise_quantile",
    "pairwise_constraints",
    "rows_per_vehicle",
    "rows_unchecked",
]

Mode = Literal["coupled", "decoupled"]
NoiseForm = Literal["exact", "paper"]

_MODES = ("coupled", "decoupled")
_NOISE_FORMS = ("exact", "paper")


def rows_per_vehicle(mode: str) -> int:
    """Number of constraint rows each other vehicle contributes in ``mode``."""
    return 1 if choice("mode", mode, _MODES) == "coupled" else 2


def noise_quantile(eta: float, noise_form: str = "exact", order: int = 1) -> float:
    """Multiplier of the rows' noise margin.

    For ``order=1`` it multiplies ``sqrt(dp^T dSigma dp)``; for ``order=2`` it is
    ``Phi^-1(eta)``, multiplying ``sqrt(c^T dSigma c)`` (see the module
    docstring), and only ``noise_form="exact"`` is defined.

    The deterministic equivalent of ``Pr(a^T c <= b) >= eta`` with
    ``a ~ N(a_bar, Sigma)`` is ``b - a_bar^T c >= Phi^-1(eta) sqrt(c^T Sigma c)``
    (Blackmore et al. 2011). With ``c = -2 dp`` the margin is
    ``2 Phi^-1(eta) sqrt(dp^T dSigma dp)``: ``noise_form="exact"``. The paper prints
    the margin without the factor 2 (Eq. 3); ``noise_form="paper"`` reproduces that
    printed form, which is less conservative than the stated guarantee.

    Parameters
    ----------
    eta : float
        Confidence level in (0.5, 1).
    noise_form : {"exact", "paper"}
        Which margin to use.
    order : {1, 2}
        Barrier order, see :func:`check_order`.

    Returns
    -------
    float
        ``order=1``: ``2 Phi^-1(eta)`` (exact) or ``Phi^-1(eta)`` (paper).
        ``order=2``: ``Phi^-1(eta)``.
    """
    eta = check_eta(eta)
    choice("noise_form", noise_form, _NOISE_FORMS)
    return _quantile(eta, noise_form, check_order(order))


def _quantile(eta: float, noise_form: str, order: int) -> float:
    """:func:`noise_quantile` of a checked ``eta``, ``noise_form`` and
    ``order`` (``"paper"`` is order 1's only)."""
    z = float(ndtri(eta))
    if order == 2:
        if noise_form != "exact":
            raise InvalidArgumentError(
                "noise_form", "'paper' is the printed form of order=1 only"
            )
        return z
    return 2.0 * z if noise_form == "exact" else z


def check_order(order: Any) -> int:
    """Return the barrier order, 1 (paper Eq. 3) or 2 (high-order CBF)."""
    return integer("order", order, low=1, high=2)


def _broadcast(
    name: str, value: Any, lead: tuple[int, ...], base: tuple[int, ...], psd: bool
) -> FloatArray:
    """A per-vehicle argument (``None``: zeros) of shape ``base`` or
    ``lead + base``, broadcast to ``lead + base``; a covariance (``psd``) must
    be positive semidefinite."""
    target = (*lead, *base)
    if value is None:
        return np.zeros(target)
    arr = as_finite_array(name, value)
    if arr.shape != base and arr.shape != target:
        raise InvalidShapeError(
            name, f"expected shape {base} or {target}, got {arr.shape}"
        )
    if psd and arr.size:
        check_covariance(name, arr)
    return np.broadcast_to(arr, target)


def pairwise_constraints(
    p_ego: Any,
    v_ego: Any,
    p_others: Any,
    v_others: Any,
    *,
    r_safe: float,
    eta: float,
    alpha: float | None = None,
    dt: float | None = None,
    order: int = 1,
    alpha1: float | None = None,
    alpha2: float | None = None,
    accel_others: Any = None,
    mean_ego: Any = None,
    cov_ego: Any = None,
    mean_others: Any = None,
    cov_others: Any = None,
    mode: Mode = "coupled",
    action_map: tuple[Any, Any] | None = None,
    noise_form: NoiseForm = "exact",
) -> tuple[FloatArray, FloatArray]:
    """Linear rows ``A u <= b`` of the pairwise probabilistic CBF.

    (Over 80 lines for its parameter reference; the work is in the helpers.)

    1. The scalars: ``r_safe``, ``order``, the gains it needs
       (:func:`_order_gains`), ``eta`` and ``noise_form`` (the quantile of
       :func:`noise_quantile`), ``mode``.
    2. The arrays: positions and velocities (:func:`_kinematics`), the noise
       terms and accelerations (:func:`_broadcast`), the action map
       (:func:`_check_action_map`).
    3. The rows: :func:`pcbf_filter.rows.rows_unchecked`.

    For ego ``e`` and each other vehicle ``m``, with ``dp = p_e - p_m``,
    ``dv = v_e - v_m``, ``d_mean = mean_e - mean_m`` and ``dSigma = Sigma_e + Sigma_m``
    (independent noises), ``order=1`` is paper Eq. 3: the chance constraint
    ``Pr(h_dot + alpha h >= 0) >= eta`` on ``h = |dp|^2 - r_safe^2`` with ``h_dot``
    taken at the one-step velocity ``v_e + u dt`` is equivalent to::

        A_em = -2 dt dp^T
        b_em = 2 dp^T (dv + d_mean) + alpha h - q sqrt(dp^T dSigma dp)

    with ``q = noise_quantile(eta, noise_form)``. ``order=2`` gives the rows of
    the high-order barrier ``psi_dot + alpha2 psi >= 0`` derived in the module
    docstring (``A_em = -2 dp^T``, the acceleration with full weight). In
    ``"decoupled"`` mode the same construction is applied per axis (``h_x = dx^2
    - r_safe^2``, ``h_y = dy^2 - r_safe^2``, the paper's J_x / J_y), giving two
    rows per vehicle.

    Coincident vehicles (``dp = 0``) give an action-independent row ``0 u <= b``
    with ``b < 0`` whenever they are not separating: infeasible, which the QP
    flags rather than hides.

    Parameters
    ----------
    p_ego, v_ego : array_like, shape (2,) or (N, 2)
        Ego position [m] and velocity [m/s]. A leading batch axis ``N`` (one entry
        per environment) batches every output.
    p_others, v_others : array_like, shape (k, 2) or (N, k, 2)
        Positions [m] and velocities [m/s] of the ``k`` other vehicles.
    r_safe : float
        Safety radius [m], ``>= 0``.
    eta : float
        Confidence level in (0.5, 1).
    alpha : float, optional
        CBF gain [1/s], ``> 0``; required for ``order=1``.
    dt : float, optional
        Time unit of the one-step velocity approximation [s], ``> 0``; required
        for ``order=1``, unused by ``order=2``.
    order : {1, 2}, default 1
        Barrier order: the paper's one-step form or the high-order CBF.
    alpha1, alpha2 : float, optional
        Gains of the order-2 barrier [1/s], ``> 0``; required for ``order=2``.
    accel_others : array_like, shape (k, 2) or (N, k, 2), optional
        The others' accelerations [m/s^2] (``order=2``); ``None`` means zero.
    mean_ego : array_like, shape (2,) or (N, 2), optional
        Mean of the ego velocity noise [m/s]; ``None`` means zero.
    cov_ego : array_like, shape (2, 2) or (N, 2, 2), optional
        Covariance of the ego velocity noise [m^2/s^2]; ``None`` means zero.
    mean_others : array_like, shape (k, 2) or (N, k, 2), optional
        Means of the others' velocity noises [m/s]; ``None`` means zero.
    cov_others : array_like, shape (k, 2, 2) or (N, k, 2, 2), optional
        Covariances of the others' velocity noises [m^2/s^2]; ``None`` means zero.
    mode : {"coupled", "decoupled"}
        ``"coupled"``: one row per vehicle on the Euclidean barrier.
        ``"decoupled"``: rows ``[x rows of vehicles 0..k-1, y rows of vehicles
        0..k-1]``.
    action_map : tuple (M, u0), optional
        Affine map from the agent's action ``a`` to the acceleration,
        ``u = M a + u0``; ``M`` shape (2, n_a) or (N, 2, n_a) [m/s^2 per action
        unit], ``u0`` shape (2,) or (N, 2) [m/s^2]. The rows are returned in action
        space: ``A M a <= b - A u0``. ``None`` means ``u = a`` (n_a = 2).
    noise_form : {"exact", "paper"}
        Noise margin, see :func:`noise_quantile` (``"paper"``: order 1 only).

    Returns
    -------
    A : ndarray, shape (rows, n_a) or (N, rows, n_a)
        Constraint matrix; ``rows = k`` (coupled) or ``2 k`` (decoupled).
    b : ndarray, shape (rows,) or (N, rows)
        Right-hand side [same units as ``A a``: m^2/s for order 1, m^2/s^2 for
        order 2].

    Raises
    ------
    InvalidArgumentError
        For out-of-domain scalars, non-PSD covariances, unknown modes.
    InvalidShapeError
        For arrays of the wrong shape.
    NonFiniteError
        For NaN or infinity anywhere.
    """
    r_safe = positive_scalar("r_safe", r_safe, allow_zero=True)
    order = check_order(order)
    gain, alpha2_f, dt_f = _order_gains(order, alpha, dt, alpha1, alpha2)
    eta = check_eta(eta)
    q = _quantile(eta, choice("noise_form", noise_form, _NOISE_FORMS), order)
    rows_per_vehicle(mode)  # validates mode before any work
    pe, ve, po, vo = _kinematics(p_ego, v_ego, p_others, v_others)
    lead, k = pe.shape[:-1], po.shape[-2]
    me = _broadcast("mean_ego", mean_ego, lead, (2,), psd=False)
    mo = _broadcast("mean_others", mean_others, lead, (k, 2), psd=False)
    ce = _broadcast("cov_ego", cov_ego, lead, (2, 2), psd=True)
    co = _broadcast("cov_others", cov_others, lead, (k, 2, 2), psd=True)
    ao = _broadcast("accel_others", accel_others, lead, (k, 2), psd=False)
    M = u0 = None
    if action_map is not None:
        M, u0 = _check_action_map(action_map, lead)
    arrays = (pe, ve, po, vo, me, ce, mo, co)
    gains = (r_safe, gain, alpha2_f, q, dt_f)
    return rows_unchecked(arrays, gains, order, mode, M, u0, ao)


def _order_gains(
    order: int, alpha: Any, dt: Any, alpha1: Any, alpha2: Any
) -> tuple[float, float, float]:
    """``(gain, alpha2, dt)`` of the rows: order 1 needs ``alpha`` and ``dt``,
    order 2 ``alpha1`` and ``alpha2`` (each ``> 0``); the other order's are 0."""
    required = (
        {"alpha": alpha, "dt": dt}
        if order == 1
        else {"alpha1": alpha1, "alpha2": alpha2}
    )
    for name, value in required.items():
        if value is None:
            raise InvalidArgumentError(name, f"is required for order={order}")
    if order == 1:
        return positive_scalar("alpha", alpha), 0.0, positive_scalar("dt", dt)
    return positive_scalar("alpha1", alpha1), positive_scalar("alpha2", alpha2), 0.0


def _kinematics(
    p_ego: Any, v_ego: Any, p_others: Any, v_others: Any
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Positions and velocities as finite arrays: the ego's (2,) or (N, 2),
    the others' (k, 2) or (N, k, 2)."""
    pe = as_finite_array("p_ego", p_ego)
    if pe.ndim not in (1, 2) or pe.shape[-1] != 2:
        raise InvalidShapeError(
            "p_ego", f"expected shape (2,) or (N, 2), got {pe.shape}"
        )
    lead: tuple[int, ...] = pe.shape[:-1]
    ve = as_finite_array("v_ego", v_ego)
    check_shape("v_ego", ve, (*lead, 2))
    po = as_finite_array("p_others", p_others)
    if po.ndim != len(lead) + 2 or po.shape[: len(lead)] != lead or po.shape[-1] != 2:
        want = "(k, 2)" if not lead else f"({lead[0]}, k, 2)"
        raise InvalidShapeError("p_others", f"expected shape {want}, got {po.shape}")
    vo = as_finite_array("v_others", v_others)
    check_shape("v_others", vo, (*lead, po.shape[-2], 2))
    return pe, ve, po, vo


def _check_action_map(
    action_map: Any, lead: tuple[int, ...]
) -> tuple[FloatArray, FloatArray]:
    """Validate ``action_map = (M, u0)``; returns M (..., 2, n_a), u0 (..., 2)."""
    instance("action_map", action_map, (tuple, list), "a pair (M, u0)")
    if len(action_map) != 2:
        raise InvalidArgumentError("action_map", "expected a pair (M, u0)")
    M_in, u0_in = action_map
    M = as_finite_array("action_map[0] (M)", M_in)
    ok = (M.ndim == 2 and M.shape[0] == 2) or (
        bool(lead) and M.ndim == 3 and M.shape[:2] == (lead[0], 2)
    )
    if not ok:
        raise InvalidShapeError(
            "action_map[0] (M)",
            f"expected shape (2, n_a) or (N, 2, n_a), got {M.shape}",
        )
    if M.shape[-1] < 1:
        raise InvalidShapeError("action_map[0] (M)", "needs at least one action column")
    u0 = _broadcast("action_map[1] (u0)", u0_in, lead, (2,), psd=False)
    return M, u0
