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

    dp = pe[..., None, :] - po  # (..., k, 2)
    dv = ve[..., None, :] - vo
    dmean = me[..., None, :] - mo
    dcov = ce[..., None, :, :] + co  # (..., k, 2, 2)

    if mode == "coupled":
        h = np.einsum("...i,...i->...", dp, dp) - r_safe**2
        quad = np.einsum("...i,...ij,...j->...", dp, dcov, dp)
        # Clip tiny negative round-off of a PSD quadratic form before the sqrt.
        margin = q * np.sqrt(np.maximum(quad, 0.0))
        b = 2.0 * np.einsum("...i,...i->...", dp, dv + dmean) + alpha * h - margin
        A = -2.0 * dt * dp
    else:
        var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)  # (..., k, 2)
        h_axis = dp**2 - r_safe**2
        margin_axis = q * np.abs(dp) * np.sqrt(np.maximum(var, 0.0))
        b_axis = 2.0 * dp * (dv + dmean) + alpha * h_axis - margin_axis  # (..., k, 2)
        # Row order: all x rows, then all y rows (J_x block, J_y block).
        b = np.concatenate([b_axis[..., 0], b_axis[..., 1]], axis=-1)
        A = np.zeros((*lead, 2 * k, 2))
        A[..., :k, 0] = -2.0 * dt * dp[..., 0]
        A[..., k:, 1] = -2.0 * dt * dp[..., 1]

    if action_map is None:
        return np.ascontiguousarray(A, dtype=np.float64), np.ascontiguousarray(b)
    return _project(A, b, action_map, lead)


def _project(
    A: FloatArray, b: FloatArray, action_map: tuple[Any, Any], lead: tuple[int, ...]
) -> tuple[FloatArray, FloatArray]:
    """Map rows on ``u`` to rows on the action ``a`` through ``u = M a + u0``."""
    if not isinstance(action_map, (tuple, list)) or len(action_map) != 2:
        raise InvalidArgumentError("action_map", "expected a pair (M, u0)")
    M_in, u0_in = action_map
    M = as_finite_array("action_map[0] (M)", M_in)
    if M.ndim == 2 and M.shape[0] == 2:
        pass
    elif lead and M.ndim == 3 and M.shape[:2] == (lead[0], 2):
        pass
    else:
        raise InvalidShapeError(
            "action_map[0] (M)",
            f"expected shape (2, n_a) or (N, 2, n_a), got {M.shape}",
        )
    if M.shape[-1] < 1:
        raise InvalidShapeError("action_map[0] (M)", "needs at least one action column")
    u0 = _broadcast_vec("action_map[1] (u0)", u0_in, lead, None)
    A_a = A @ M  # (..., rows, 2) @ (..., 2, n_a)
    b_a = b - np.einsum("...ri,...i->...r", A, u0)
    return np.ascontiguousarray(A_a), np.ascontiguousarray(b_a)
