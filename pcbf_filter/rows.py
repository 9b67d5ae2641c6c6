"""The arithmetic of the CBF rows on validated arrays (paper Eq. 3 and the
order-2 barrier of :mod:`pcbf_filter.constraints`).

:func:`rows_unchecked` is what :func:`pcbf_filter.pairwise_constraints` and
:func:`pcbf_filter.constraints_from_state` call once their inputs are
checked. One state with a few other vehicles is built in plain floats
(:func:`_float_rows`: the numpy calls' overhead exceeds the arithmetic of one
env step), anything else vectorised (:func:`_rows_vector`); the two paths do
the same operations in the same order (a test holds them equal). The
symbols are those of :mod:`pcbf_filter.constraints`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import InvalidArgumentError
from .validation import FloatArray

__all__ = ["Gains", "rows_unchecked"]

Gains = tuple[float, float, float, float, float]
"""``(r_safe, alpha, alpha2, q, dt)``: safety radius [m], first gain [1/s]
(``alpha`` for order 1, ``alpha1`` for order 2), ``alpha2`` [1/s] (order 2),
noise quantile :func:`pcbf_filter.noise_quantile` and time unit [s] (order 1)."""

_SCALAR_MAX_K = 8
"""Up to this many other vehicles, one state's rows are built in plain floats."""


def rows_unchecked(
    arrays: tuple[FloatArray, ...],
    gains: Gains,
    order: int,
    mode: str,
    M: FloatArray | None = None,
    u0: FloatArray | None = None,
    ao: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """The rows ``A a <= b`` of :func:`pcbf_filter.pairwise_constraints` on
    validated arrays.

    Internal: callers guarantee shapes, finiteness and PSD covariances (e.g.
    :func:`pcbf_filter.constraints_from_state`, whose :class:`SafetyState` and
    :class:`FilterConfig` were validated on construction).

    1. One state (``pe`` of shape (2,)) with at most :data:`_SCALAR_MAX_K`
       others: :func:`_rows_scalar`, in plain floats.
    2. Otherwise :func:`_rows_vector`, with numpy's overflow warnings off;
       rows that are not finite raise, naming the input of largest magnitude.

    Parameters
    ----------
    arrays : tuple of ndarray
        ``(pe, ve, po, vo, me, ce, mo, co)``: ego position, velocity, the
        others' positions and velocities, the ego's noise mean and covariance,
        the others' noise means and covariances, shapes as
        :func:`pcbf_filter.pairwise_constraints` takes them after broadcasting.
    gains : Gains
        ``(r_safe, alpha, alpha2, q, dt)``, see :data:`Gains`.
    order : {1, 2}
        Barrier order.
    mode : {"coupled", "decoupled"}
        Row layout.
    M, u0 : ndarray, optional
        The action map ``u = M a + u0``; ``None``: rows in ``u``.
    ao : ndarray, optional
        The others' accelerations (order 2); ``None`` is zero.
    """
    if arrays[0].ndim == 1 and arrays[2].shape[0] <= _SCALAR_MAX_K:
        return _rows_scalar(arrays, ao, gains, order, mode, M, u0)
    inputs = (*arrays, ao, M, u0)
    # Overflow (positions or covariances of absurd magnitude) is reported by
    # name below, not as a numpy warning.
    with np.errstate(over="ignore", invalid="ignore"):
        A, b = _rows_vector(inputs, gains, order, mode)
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        _raise_overflow(inputs)
    return A, b


def _rows_vector(
    inputs: tuple[Any, ...], gains: Gains, order: int, mode: str
) -> tuple[FloatArray, FloatArray]:
    """The vectorised arithmetic of :func:`rows_unchecked`.

    1. Relative position ``dp``, mean relative velocity ``w`` and summed
       covariance ``dSigma`` per other vehicle.
    2. Right-hand sides: :func:`_rhs_first` (order 1) or :func:`_rhs_second`.
    3. The rows ``A`` and their order: :func:`_assemble`.
    4. Rows on ``u = M a + u0`` become rows on ``a``: ``A M a <= b - A u0``.

    ``inputs`` are ``(pe, ve, po, vo, me, ce, mo, co, ao, M, u0)``.
    """
    pe, ve, po, vo, me, ce, mo, co, ao, M, u0 = inputs
    dp = pe[..., None, :] - po  # (..., k, 2)
    w = (ve[..., None, :] - vo) + (me[..., None, :] - mo)  # mean relative velocity
    dcov = ce[..., None, :, :] + co  # (..., k, 2, 2)
    coupled = mode == "coupled"
    if order == 1:
        a_scale = -2.0 * gains[4]
        rhs = _rhs_first(dp, w, dcov, gains, coupled)
    else:
        a_scale = -2.0
        acc = np.zeros_like(dp) if ao is None else ao
        rhs = _rhs_second(dp, w, dcov, acc, gains, coupled)
    A, b = _assemble(dp, rhs, a_scale, coupled)
    if M is None or u0 is None:
        return A, b
    A_a = A @ M
    b_a = b - (A @ u0[..., :, None])[..., 0]
    return A_a, b_a


def _rhs_first(
    dp: FloatArray, w: FloatArray, dcov: FloatArray, gains: Gains, coupled: bool
) -> FloatArray:
    """Order-1 right-hand sides: (..., k) coupled, per axis (..., k, 2)
    decoupled (paper Eq. 3)."""
    r_safe, alpha, _, q, _ = gains
    if coupled:
        dx, dy = dp[..., 0], dp[..., 1]
        h = dx * dx + dy * dy - r_safe * r_safe
        margin = q * np.sqrt(np.maximum(_quad(dcov, dx, dy), 0.0))
        return np.asarray(2.0 * (dx * w[..., 0] + dy * w[..., 1]) + alpha * h - margin)
    var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)  # (..., k, 2)
    margin_axis = q * np.abs(dp) * np.sqrt(np.maximum(var, 0.0))
    return np.asarray(2.0 * dp * w + alpha * (dp**2 - r_safe * r_safe) - margin_axis)


def _rhs_second(
    dp: FloatArray,
    w: FloatArray,
    dcov: FloatArray,
    acc: FloatArray,
    gains: Gains,
    coupled: bool,
) -> FloatArray:
    """Order-2 right-hand sides (module docstring of
    :mod:`pcbf_filter.constraints`), shaped as :func:`_rhs_first`'s."""
    r_safe, alpha, alpha2, q, _ = gains
    g = alpha + alpha2
    c = 4.0 * w + 2.0 * g * dp  # noise direction of the linearised condition
    if coupled:
        dx, dy = dp[..., 0], dp[..., 1]
        h = dx * dx + dy * dy - r_safe * r_safe
        margin = q * np.sqrt(np.maximum(_quad(dcov, c[..., 0], c[..., 1]), 0.0))
        return np.asarray(
            2.0 * np.sum(w * w, axis=-1)
            - 2.0 * np.sum(dp * acc, axis=-1)
            + 2.0 * g * np.sum(dp * w, axis=-1)
            + alpha * alpha2 * h
            - margin
        )
    var = np.stack([dcov[..., 0, 0], dcov[..., 1, 1]], axis=-1)
    margin_axis = q * np.abs(c) * np.sqrt(np.maximum(var, 0.0))
    return np.asarray(
        2.0 * w * w
        - 2.0 * dp * acc
        + 2.0 * g * dp * w
        + alpha * alpha2 * (dp**2 - r_safe * r_safe)
        - margin_axis
    )


def _assemble(
    dp: FloatArray, rhs: FloatArray, a_scale: float, coupled: bool
) -> tuple[FloatArray, FloatArray]:
    """``A = a_scale dp`` (coupled: one row per vehicle) or the per-axis rows
    (decoupled: all x rows, then all y rows: the J_x block, then J_y)."""
    if coupled:
        return a_scale * dp, rhs
    k = dp.shape[-2]
    b = np.concatenate([rhs[..., 0], rhs[..., 1]], axis=-1)
    A = np.zeros((*dp.shape[:-2], 2 * k, 2))
    A[..., :k, 0] = a_scale * dp[..., 0]
    A[..., k:, 1] = a_scale * dp[..., 1]
    return A, b


def _quad(cov: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """``(x, y) cov (x, y)^T`` per vehicle; cov (..., k, 2, 2), x, y (..., k)."""
    return (
        x * x * cov[..., 0, 0]
        + x * y * (cov[..., 0, 1] + cov[..., 1, 0])
        + y * y * cov[..., 1, 1]
    )


def _rows_scalar(
    arrays: tuple[FloatArray, ...],
    ao: FloatArray | None,
    gains: Gains,
    order: int,
    mode: str,
    M: FloatArray | None,
    u0: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """:func:`rows_unchecked` for one state in plain floats.

    The same arithmetic as the vectorised path, term for term (a test holds
    them equal): for the handful of vehicles of one env step, a few dozen float
    operations cost less than the numpy calls' overhead.

    1. The rows in ``u``: :func:`_float_rows`.
    2. Rows on ``u = M a + u0`` become rows on ``a``: ``A M a <= b - A u0``.
    3. One sum is finite only if every entry is (barring a sum that
       overflows, which the elementwise check then clears); rows that are not
       finite raise, naming the input of largest magnitude.
    """
    rows, rhs = _float_rows(arrays, ao, gains, order == 2, mode == "coupled")
    if M is None or u0 is None:
        A_out, b_out = np.array(rows).reshape(len(rows), 2), np.array(rhs)
        total = sum(rhs) + sum(map(sum, rows))
    else:
        (m0, m1), (u0x, u0y) = M.tolist(), u0.tolist()
        A_a = [
            [ax * p + ay * r for p, r in zip(m0, m1, strict=True)] for ax, ay in rows
        ]
        b_a = [
            bi - (ax * u0x + ay * u0y) for (ax, ay), bi in zip(rows, rhs, strict=True)
        ]
        A_out, b_out = np.array(A_a).reshape(len(rows), len(m0)), np.array(b_a)
        total = sum(b_a) + sum(map(sum, A_a))
    if not math.isfinite(total) and not (
        np.isfinite(A_out).all() and np.isfinite(b_out).all()
    ):
        _raise_overflow((*arrays, ao, M, u0))
    return A_out, b_out


def _float_rows(
    arrays: tuple[FloatArray, ...],
    ao: FloatArray | None,
    gains: Gains,
    second: bool,
    coupled: bool,
) -> tuple[list[tuple[float, float]], list[float]]:
    """The rows in ``u`` of one state in plain floats: per other vehicle
    ``d``, ``w``, the summed covariance and the noise direction ``c``, then
    one row (coupled, margin ``q sqrt(c^T dSigma c)``) or an x and a y row
    (decoupled, all x rows first, each with its axis' margin)."""
    pe, ve, po, vo, me, ce, mo, co = arrays
    r_safe, alpha, alpha2, q, dt = gains
    (ex, ey), (evx, evy), (mex, mey) = pe.tolist(), ve.tolist(), me.tolist()
    (e00, e01), (e10, e11) = ce.tolist()
    r2 = r_safe * r_safe
    k2 = -2.0 if second else -2.0 * dt
    g, aa = alpha + alpha2, alpha * alpha2
    acc = ao.tolist() if ao is not None else [(0.0, 0.0)] * len(po)
    rows, rows_y, rhs, rhs_y = [], [], [], []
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
            continue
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
    return rows, rhs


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
