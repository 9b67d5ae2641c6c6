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
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from scipy.special import ndtri

from .errors import InvalidArgumentError, InvalidShapeError
from .validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_eta,
    check_shape,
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
    if mode not in _MODES:
        raise InvalidArgumentError("mode", f"must be one of {_MODES}, got {mode!r}")
    return 1 if mode == "coupled" else 2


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
    if noise_form not in _NOISE_FORMS:
        raise InvalidArgumentError(
            "noise_form", f"must be one of {_NOISE_FORMS}, got {noise_form!r}"
        )
    order = check_order(order)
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
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise InvalidArgumentError("order", f"expected the int 1 or 2, got {order!r}")
    if order not in (1, 2):
        raise InvalidArgumentError("order", f"must be 1 or 2, got {order}")
    return int(order)


def _broadcast_vec(
    name: str, value: Any, lead: tuple[int, ...], k: int | None
) -> FloatArray:
    """Validate a per-vehicle vector argument and broadcast to ``lead + (k?, 2)``."""
    target = (*lead, 2) if k is None else (*lead, k, 2)
    if value is None:
        return np.zeros(target)
    arr = as_finite_array(name, value)
    base = (2,) if k is None else (k, 2)
    if arr.shape != base and arr.shape != target:
        raise InvalidShapeError(
            name, f"expected shape {base} or {target}, got {arr.shape}"
        )
    return np.broadcast_to(arr, target)


def _broadcast_cov(
    name: str, value: Any, lead: tuple[int, ...], k: int | None
) -> FloatArray:
    """Validate a covariance argument and broadcast to ``lead + (k?, 2, 2)``."""
    target = (*lead, 2, 2) if k is None else (*lead, k, 2, 2)
    if value is None:
        return np.zeros(target)
    arr = as_finite_array(name, value)
    base = (2, 2) if k is None else (k, 2, 2)
    if arr.shape != base and arr.shape != target:
        raise InvalidShapeError(
            name, f"expected shape {base} or {target}, got {arr.shape}"
        )
    if arr.size:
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
    required = (
        {"alpha": alpha, "dt": dt}
        if order == 1
        else {"alpha1": alpha1, "alpha2": alpha2}
    )
    for name, value in required.items():
        if value is None:
            raise InvalidArgumentError(name, f"is required for order={order}")
    if order == 1:
        gain = positive_scalar("alpha", alpha)
        dt = positive_scalar("dt", dt)
        alpha2_f = 0.0
    else:
        gain = positive_scalar("alpha1", alpha1)
        alpha2_f = positive_scalar("alpha2", alpha2)
        dt = 0.0
    q = noise_quantile(eta, noise_form, order)
    rows_per_vehicle(mode)  # validates mode before any work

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
    k = po.shape[-2]
    vo = as_finite_array("v_others", v_others)
    check_shape("v_others", vo, (*lead, k, 2))

    me = _broadcast_vec("mean_ego", mean_ego, lead, None)
    mo = _broadcast_vec("mean_others", mean_others, lead, k)
    ce = _broadcast_cov("cov_ego", cov_ego, lead, None)
    co = _broadcast_cov("cov_others", cov_others, lead, k)
    ao = _broadcast_vec("accel_others", accel_others, lead, k)

    M = u0 = None
    if action_map is not None:
        M, u0 = _check_action_map(action_map, lead)
    return rows_unchecked(
        pe,
        ve,
        po,
        vo,
        me,
        ce,
        mo,
        co,
        r_safe=r_safe,
        alpha=gain,
        q=q,
        dt=dt,
        mode=mode,
        M=M,
        u0=u0,
        order=order,
        alpha2=alpha2_f,
        ao=ao,
    )


def rows_unchecked(
    pe: FloatArray,
    ve: FloatArray,
    po: FloatArray,
    vo: FloatArray,
    me: FloatArray,
    ce: FloatArray,
    mo: FloatArray,
    co: FloatArray,
    *,
    r_safe: float,
    alpha: float,
    q: float,
    dt: float,
    mode: str,
    M: FloatArray | None = None,
    u0: FloatArray | None = None,
    order: int = 1,
    alpha2: float = 0.0,
    ao: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """The arithmetic of :func:`pairwise_constraints` on validated arrays.

    Internal: callers guarantee shapes, finiteness and PSD covariances (e.g.
    :func:`pcbf_filter.constraints_from_state`, whose :class:`SafetyState` and
    :class:`FilterConfig` were validated on construction). ``alpha`` is the
    first gain (``alpha`` for order 1, ``alpha1`` for order 2); ``q`` is
    :func:`noise_quantile` of the config (for its order); ``ao`` the others'
    accelerations (order 2; ``None`` is zero).
    """
    if pe.ndim == 1 and po.shape[0] <= _SCALAR_MAX_K:
        arrays = (pe, ve, po, vo, me, ce, mo, co)
        gains = (r_safe, alpha, alpha2, q, dt)
        return _rows_scalar(arrays, ao, gains, order, mode, M, u0)
    inputs = (pe, ve, po, vo, me, ce, mo, co, ao, M, u0)
    # Overflow (positions or covariances of absurd magnitude) is reported by
    # name below, not as a numpy warning.
    with np.errstate(over="ignore", invalid="ignore"):
        A, b = _rows_vector(inputs, (r_safe, alpha, alpha2, q, dt), order, mode)
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        _raise_overflow(inputs)
    return A, b


def _rows_vector(
    inputs: tuple[Any, ...],
    gains: tuple[float, float, float, float, float],
    order: int,
    mode: str,
) -> tuple[FloatArray, FloatArray]:
    """The vectorised arithmetic of :func:`rows_unchecked`; ``inputs`` are
    ``(pe, ve, po, vo, me, ce, mo, co, ao, M, u0)``, ``gains`` ``(r_safe,
    alpha, alpha2, q, dt)``."""
    pe, ve, po, vo, me, ce, mo, co, ao, M, u0 = inputs
    r_safe, alpha, alpha2, q, dt = gains
    dp = pe[..., None, :] - po  # (..., k, 2)
    w = (ve[..., None, :] - vo) + (me[..., None, :] - mo)  # mean relative velocity
    dcov = ce[..., None, :, :] + co  # (..., k, 2, 2)
    dx, dy = dp[..., 0], dp[..., 1]
    coupled = mode == "coupled"
    if order == 1:
        a_scale = -2.0 * dt
        if coupled:
            h = dx * dx + dy * dy - r_safe * r_safe
            margin = q * np.sqrt(np.maximum(_quad(dcov, dx, dy), 0.0))
            b = 2.0 * (dx * w[..., 0] + dy * w[..., 1]) + alpha * h - margin
        else:
            var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)  # (..., k, 2)
            margin_axis = q * np.abs(dp) * np.sqrt(np.maximum(var, 0.0))
            b_axis = 2.0 * dp * w + alpha * (dp**2 - r_safe * r_safe) - margin_axis
    else:
        a_scale = -2.0
        acc = np.zeros_like(dp) if ao is None else ao
        g = alpha + alpha2
        c = 4.0 * w + 2.0 * g * dp  # noise direction of the linearised condition
        if coupled:
            h = dx * dx + dy * dy - r_safe * r_safe
            margin = q * np.sqrt(np.maximum(_quad(dcov, c[..., 0], c[..., 1]), 0.0))
            b = (
                2.0 * np.sum(w * w, axis=-1)
                - 2.0 * np.sum(dp * acc, axis=-1)
                + 2.0 * g * np.sum(dp * w, axis=-1)
                + alpha * alpha2 * h
                - margin
            )
        else:
            var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)
            margin_axis = q * np.abs(c) * np.sqrt(np.maximum(var, 0.0))
            b_axis = (
                2.0 * w * w
                - 2.0 * dp * acc
                + 2.0 * g * dp * w
                + alpha * alpha2 * (dp**2 - r_safe * r_safe)
                - margin_axis
            )
    if coupled:
        A = a_scale * dp
    else:
        k = dp.shape[-2]
        # Row order: all x rows, then all y rows (J_x block, J_y block).
        b = np.concatenate([b_axis[..., 0], b_axis[..., 1]], axis=-1)
        A = np.zeros((*dp.shape[:-2], 2 * k, 2))
        A[..., :k, 0] = a_scale * dx
        A[..., k:, 1] = a_scale * dy
    if M is None or u0 is None:
        return A, b
    # Rows on u = M a + u0 become rows on a: A M a <= b - A u0.
    A_a = A @ M
    b_a = b - (A @ u0[..., :, None])[..., 0]
    return A_a, b_a


def _quad(cov: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """``(x, y) cov (x, y)^T`` per vehicle; cov (..., k, 2, 2), x, y (..., k)."""
    return (
        x * x * cov[..., 0, 0]
        + x * y * (cov[..., 0, 1] + cov[..., 1, 0])
        + y * y * cov[..., 1, 1]
    )


_SCALAR_MAX_K = 8
"""Up to this many other vehicles, one state's rows are built in plain floats."""


def _rows_scalar(
    arrays: tuple[FloatArray, ...],
    ao: FloatArray | None,
    gains: tuple[float, float, float, float, float],
    order: int,
    mode: str,
    M: FloatArray | None,
    u0: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rows_unchecked` for one state in plain floats.

    The same arithmetic as the vectorised path, term for term (a test holds
    them equal): for the handful of vehicles of one env step, a few dozen float
    operations cost less than the numpy calls' overhead. ``arrays`` are
    ``(pe, ve, po, vo, me, ce, mo, co)`` as :func:`rows_unchecked` takes them,
    ``gains`` ``(r_safe, alpha, alpha2, q, dt)``.
    """
    pe, ve, po, vo, me, ce, mo, co = arrays
    r_safe, alpha, alpha2, q, dt = gains
    ex, ey = pe.tolist()
    evx, evy = ve.tolist()
    mex, mey = me.tolist()
    (e00, e01), (e10, e11) = ce.tolist()
    r2 = r_safe * r_safe
    coupled = mode == "coupled"
    second = order == 2
    k2 = -2.0 if second else -2.0 * dt
    g, aa = alpha + alpha2, alpha * alpha2
    acc = ao.tolist() if ao is not None else [(0.0, 0.0)] * len(po)
    rows: list[tuple[float, float]] = []
    rhs: list[float] = []
    rows_y: list[tuple[float, float]] = []
    rhs_y: list[float] = []
    for (px, py), (vx, vy), (mx, my), ((c00, c01), (c10, c11)), (ax, ay) in zip(
        po.tolist(), vo.tolist(), mo.tolist(), co.tolist(), acc, strict=True
    ):
        dx, dy = ex - px, ey - py
        wx, wy = (evx - vx) + (mex - mx), (evy - vy) + (mey - my)
        s00, s11, s01 = e00 + c00, e11 + c11, (e01 + c01) + (e10 + c10)
        if second:
            cx, cy = 4.0 * wx + 2.0 * g * dx, 4.0 * wy + 2.0 * g * dy
        else:
            cx, cy = dx, dy
        if coupled:
            h = dx * dx + dy * dy - r2
            quad = cx * cx * s00 + cx * cy * s01 + cy * cy * s11
            margin = q * math.sqrt(quad if quad > 0.0 else 0.0)
            if second:
                rhs.append(
                    2.0 * (wx * wx + wy * wy)
                    - 2.0 * (dx * ax + dy * ay)
                    + 2.0 * g * (dx * wx + dy * wy)
                    + aa * h
                    - margin
                )
            else:
                rhs.append(2.0 * (dx * wx + dy * wy) + alpha * h - margin)
            rows.append((k2 * dx, k2 * dy))
        else:
            mx_ = q * abs(cx) * math.sqrt(s00 if s00 > 0.0 else 0.0)
            my_ = q * abs(cy) * math.sqrt(s11 if s11 > 0.0 else 0.0)
            if second:
                bx = 2.0 * wx * wx - 2.0 * dx * ax + 2.0 * g * dx * wx
                by = 2.0 * wy * wy - 2.0 * dy * ay + 2.0 * g * dy * wy
                rhs.append(bx + aa * (dx * dx - r2) - mx_)
                rhs_y.append(by + aa * (dy * dy - r2) - my_)
            else:
                rhs.append(2.0 * dx * wx + alpha * (dx * dx - r2) - mx_)
                rhs_y.append(2.0 * dy * wy + alpha * (dy * dy - r2) - my_)
            rows.append((k2 * dx, 0.0))
            rows_y.append((0.0, k2 * dy))
    rows += rows_y
    rhs += rhs_y
    if M is None or u0 is None:
        A_out, b_out = np.array(rows).reshape(len(rows), 2), np.array(rhs)
        total = sum(rhs) + sum(map(sum, rows))
    else:
        # Rows on u = M a + u0 become rows on a: A M a <= b - A u0.
        (m0, m1), (u0x, u0y) = M.tolist(), u0.tolist()
        A_a = [
            [ax * p + ay * r for p, r in zip(m0, m1, strict=True)] for ax, ay in rows
        ]
        b_a = [
            bi - (ax * u0x + ay * u0y) for (ax, ay), bi in zip(rows, rhs, strict=True)
        ]
        A_out, b_out = np.array(A_a).reshape(len(rows), len(m0)), np.array(b_a)
        total = sum(b_a) + sum(map(sum, A_a))
    # One sum is finite only if every entry is (barring a sum that overflows,
    # which the elementwise check then clears).
    if not math.isfinite(total) and not (
        np.isfinite(A_out).all() and np.isfinite(b_out).all()
    ):
        _raise_overflow((pe, ve, po, vo, me, ce, mo, co, ao, M, u0))
    return A_out, b_out


_INPUT_NAMES = (
    "p_ego",
    "v_ego",
    "p_others",
    "v_others",
    "mean_ego",
    "cov_ego",
    "mean_others",
    "cov_others",
    "accel_others",
    "action_map[0] (M)",
    "action_map[1] (u0)",
)


def _raise_overflow(inputs: tuple[Any, ...]) -> None:
    """Raise for rows that overflowed from finite inputs, naming the input of
    largest magnitude (the rows square positions and velocities and weigh the
    covariances by them)."""
    peaks = {
        name: float(np.max(np.abs(arr)))
        for name, arr in zip(_INPUT_NAMES, inputs, strict=True)
        if arr is not None and np.size(arr)
    }
    name = max(peaks, key=peaks.__getitem__)
    raise InvalidArgumentError(
        name,
        f"entries up to {peaks[name]:.3g} make the CBF rows overflow "
        "(A or b not finite)",
    )


def _check_action_map(
    action_map: Any, lead: tuple[int, ...]
) -> tuple[FloatArray, FloatArray]:
    """Validate ``action_map = (M, u0)``; returns M (..., 2, n_a), u0 (..., 2)."""
    if not isinstance(action_map, (tuple, list)) or len(action_map) != 2:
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
    u0 = _broadcast_vec("action_map[1] (u0)", u0_in, lead, None)
    return M, u0
