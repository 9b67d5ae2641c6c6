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
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from scipy.special import ndtri

from ._validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_eta,
    check_shape,
    positive_scalar,
)
from .errors import InvalidArgumentError, InvalidShapeError

__all__ = [
    "Mode",
    "NoiseForm",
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


def noise_quantile(eta: float, noise_form: str = "exact") -> float:
    """Multiplier of ``sqrt(dp^T dSigma dp)`` in the rows' noise margin.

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

    Returns
    -------
    float
        ``2 Phi^-1(eta)`` (exact) or ``Phi^-1(eta)`` (paper).
    """
    eta = check_eta(eta)
    if noise_form not in _NOISE_FORMS:
        raise InvalidArgumentError(
            "noise_form", f"must be one of {_NOISE_FORMS}, got {noise_form!r}"
        )
    z = float(ndtri(eta))
    return 2.0 * z if noise_form == "exact" else z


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
    alpha: float,
    eta: float,
    dt: float,
    mean_ego: Any = None,
    cov_ego: Any = None,
    mean_others: Any = None,
    cov_others: Any = None,
    mode: Mode = "coupled",
    action_map: tuple[Any, Any] | None = None,
    noise_form: NoiseForm = "exact",
) -> tuple[FloatArray, FloatArray]:
    """Linear rows ``A u <= b`` of the pairwise probabilistic CBF (paper Eq. 3).

    For ego ``e`` and each other vehicle ``m``, with ``dp = p_e - p_m``,
    ``dv = v_e - v_m``, ``d_mean = mean_e - mean_m`` and ``dSigma = Sigma_e + Sigma_m``
    (independent noises), the chance constraint
    ``Pr(h_dot + alpha h >= 0) >= eta`` on ``h = |dp|^2 - r_safe^2`` with ``h_dot``
    taken at the one-step velocity ``v_e + u dt`` is equivalent to::

        A_em = -2 dt dp^T
        b_em = 2 dp^T (dv + d_mean) + alpha h - q sqrt(dp^T dSigma dp)

    with ``q = noise_quantile(eta, noise_form)``. In ``"decoupled"`` mode the same
    construction is applied per axis (``h_x = dx^2 - r_safe^2``, ``h_y = dy^2 -
    r_safe^2``, the paper's J_x / J_y), giving two rows per vehicle.

    Coincident vehicles (``dp = 0``) give the row ``0 u <= -alpha r_safe^2``: an
    infeasible row, which the QP flags rather than hides.

    Parameters
    ----------
    p_ego, v_ego : array_like, shape (2,) or (N, 2)
        Ego position [m] and velocity [m/s]. A leading batch axis ``N`` (one entry
        per environment) batches every output.
    p_others, v_others : array_like, shape (k, 2) or (N, k, 2)
        Positions [m] and velocities [m/s] of the ``k`` other vehicles.
    r_safe : float
        Safety radius [m], ``>= 0``.
    alpha : float
        CBF gain [1/s], ``> 0``.
    eta : float
        Confidence level in (0.5, 1).
    dt : float
        Time unit of the one-step velocity approximation [s], ``> 0``.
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
        Noise margin, see :func:`noise_quantile`.

    Returns
    -------
    A : ndarray, shape (rows, n_a) or (N, rows, n_a)
        Constraint matrix; ``rows = k`` (coupled) or ``2 k`` (decoupled).
    b : ndarray, shape (rows,) or (N, rows)
        Right-hand side [same units as ``A a``, m^2/s].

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
    alpha = positive_scalar("alpha", alpha)
    dt = positive_scalar("dt", dt)
    q = noise_quantile(eta, noise_form)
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
        alpha=alpha,
        q=q,
        dt=dt,
        mode=mode,
        M=M,
        u0=u0,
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
) -> tuple[FloatArray, FloatArray]:
    """The arithmetic of :func:`pairwise_constraints` on validated arrays.

    Internal: callers guarantee shapes, finiteness and PSD covariances (e.g.
    :func:`pcbf_filter.constraints_from_state`, whose :class:`SafetyState` and
    :class:`FilterConfig` were validated on construction). ``q`` is
    :func:`noise_quantile` of the config.
    """
    if pe.ndim == 1 and po.shape[0] <= _SCALAR_MAX_K:
        arrays = (pe, ve, po, vo, me, ce, mo, co)
        return _rows_scalar(arrays, r_safe, alpha, q, dt, mode, M, u0)
    dp = pe[..., None, :] - po  # (..., k, 2)
    dv = ve[..., None, :] - vo
    dmean = me[..., None, :] - mo
    dcov = ce[..., None, :, :] + co  # (..., k, 2, 2)
    dx, dy = dp[..., 0], dp[..., 1]
    if mode == "coupled":
        h = dx * dx + dy * dy - r_safe**2
        quad = (
            dx * dx * dcov[..., 0, 0]
            + dx * dy * (dcov[..., 0, 1] + dcov[..., 1, 0])
            + dy * dy * dcov[..., 1, 1]
        )
        # Clip tiny negative round-off of a PSD quadratic form before the sqrt.
        margin = q * np.sqrt(np.maximum(quad, 0.0))
        rel = dv + dmean
        b = 2.0 * (dx * rel[..., 0] + dy * rel[..., 1]) + alpha * h - margin
        A = -2.0 * dt * dp
    else:
        k = dp.shape[-2]
        var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)  # (..., k, 2)
        h_axis = dp**2 - r_safe**2
        margin_axis = q * np.abs(dp) * np.sqrt(np.maximum(var, 0.0))
        b_axis = 2.0 * dp * (dv + dmean) + alpha * h_axis - margin_axis
        # Row order: all x rows, then all y rows (J_x block, J_y block).
        b = np.concatenate([b_axis[..., 0], b_axis[..., 1]], axis=-1)
        A = np.zeros((*dp.shape[:-2], 2 * k, 2))
        A[..., :k, 0] = -2.0 * dt * dx
        A[..., k:, 1] = -2.0 * dt * dy
    if M is None or u0 is None:
        return A, b
    # Rows on u = M a + u0 become rows on a: A M a <= b - A u0.
    A_a = A @ M
    b_a = b - (A @ u0[..., :, None])[..., 0]
    return A_a, b_a


_SCALAR_MAX_K = 8
"""Up to this many other vehicles, one state's rows are built in plain floats."""


def _rows_scalar(
    arrays: tuple[FloatArray, ...],
    r_safe: float,
    alpha: float,
    q: float,
    dt: float,
    mode: str,
    M: FloatArray | None,
    u0: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rows_unchecked` for one state in plain floats.

    The same arithmetic as the vectorised path, term for term (a test holds
    them equal): for the handful of vehicles of one env step, a few dozen float
    operations cost less than the numpy calls' overhead. ``arrays`` are
    ``(pe, ve, po, vo, me, ce, mo, co)`` as :func:`rows_unchecked` takes them.
    """
    pe, ve, po, vo, me, ce, mo, co = arrays
    ex, ey = pe.tolist()
    evx, evy = ve.tolist()
    mex, mey = me.tolist()
    (e00, e01), (e10, e11) = ce.tolist()
    r2, k2 = r_safe**2, -2.0 * dt
    coupled = mode == "coupled"
    rows: list[tuple[float, float]] = []
    rhs: list[float] = []
    rows_y: list[tuple[float, float]] = []
    rhs_y: list[float] = []
    for (px, py), (vx, vy), (mx, my), ((c00, c01), (c10, c11)) in zip(
        po.tolist(), vo.tolist(), mo.tolist(), co.tolist(), strict=True
    ):
        dx, dy = ex - px, ey - py
        relx, rely = (evx - vx) + (mex - mx), (evy - vy) + (mey - my)
        s00, s11 = e00 + c00, e11 + c11
        if coupled:
            h = dx * dx + dy * dy - r2
            quad = dx * dx * s00 + dx * dy * ((e01 + c01) + (e10 + c10)) + dy * dy * s11
            margin = q * math.sqrt(quad if quad > 0.0 else 0.0)
            rhs.append(2.0 * (dx * relx + dy * rely) + alpha * h - margin)
            rows.append((k2 * dx, k2 * dy))
        else:
            mx_ = q * abs(dx) * math.sqrt(s00 if s00 > 0.0 else 0.0)
            my_ = q * abs(dy) * math.sqrt(s11 if s11 > 0.0 else 0.0)
            rhs.append(2.0 * dx * relx + alpha * (dx * dx - r2) - mx_)
            rhs_y.append(2.0 * dy * rely + alpha * (dy * dy - r2) - my_)
            rows.append((k2 * dx, 0.0))
            rows_y.append((0.0, k2 * dy))
    rows += rows_y
    rhs += rhs_y
    if M is None or u0 is None:
        return np.array(rows).reshape(len(rows), 2), np.array(rhs)
    # Rows on u = M a + u0 become rows on a: A M a <= b - A u0.
    (m0, m1), (u0x, u0y) = M.tolist(), u0.tolist()
    A_a = [[ax * p + ay * r for p, r in zip(m0, m1, strict=True)] for ax, ay in rows]
    b_a = [bi - (ax * u0x + ay * u0y) for (ax, ay), bi in zip(rows, rhs, strict=True)]
    return np.array(A_a).reshape(len(rows), len(m0)), np.array(b_a)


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
