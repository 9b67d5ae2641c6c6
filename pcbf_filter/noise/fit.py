"""Gaussian fits of residual velocities: sample or robust (MCD), optionally
calibrated to the chance constraint's coverage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import InvalidArgumentError
from ..validation import FloatArray, choice
from .coverage import _step_directions, calibrate_noise_model
from .model import NoiseModel
from .residuals import Predictor, _all_residuals

__all__ = ["MIN_FIT_SAMPLES", "MIN_ROBUST_SAMPLES", "fit_noise_model"]


_ROBUST = ("mcd",)

#: Smallest number of residuals a fit accepts (a 2-D covariance needs 3 points).
MIN_FIT_SAMPLES = 3
#: Smallest number of residuals the robust (MCD) fit accepts.
MIN_ROBUST_SAMPLES = 10


def _mahalanobis2(x: FloatArray, mean: FloatArray, cov: FloatArray) -> FloatArray:
    diff = x - mean
    sol = np.linalg.solve(cov, diff.T).T
    return np.asarray(np.einsum("ij,ij->i", diff, sol))


def _chi2_2_ppf(q: float) -> float:
    # chi^2 with 2 dof is exponential with mean 2.
    return -2.0 * math.log1p(-q)


def _chi2_4_cdf(x: float) -> float:
    return 1.0 - math.exp(-x / 2.0) * (1.0 + x / 2.0)


def _mcd(x: FloatArray, support: float = 0.75) -> tuple[FloatArray, FloatArray]:
    """Reweighted minimum covariance determinant estimate (2-D).

    Concentration steps (Rousseeuw & Van Driessen's C-steps: refit on the ``h``
    points closest in Mahalanobis distance; the determinant never increases) from
    two deterministic starts, then the usual consistency factors for Gaussian data
    and one reweighting step at the 97.5 % chi-square cutoff.
    """
    n = x.shape[0]
    h = max(math.ceil(support * n), (n + 3) // 2)
    med = np.median(x, axis=0)
    mad = 1.4826 * np.median(np.abs(x - med), axis=0)
    spread = np.where(mad > 0, mad, np.std(x, axis=0))
    starts: list[tuple[FloatArray, FloatArray]] = [
        (x.mean(axis=0), np.cov(x, rowvar=False)),
        (med, np.diag(np.maximum(spread, 1e-12) ** 2)),
    ]
    best: tuple[float, FloatArray, FloatArray] | None = None
    for m0, s0 in starts:
        if np.linalg.det(s0) <= 0:
            continue
        idx = np.argsort(_mahalanobis2(x, m0, s0), kind="stable")[:h]
        prev: float = math.inf
        m, s = m0, s0
        for _ in range(100):
            sub = x[idx]
            m = sub.mean(axis=0)
            s = np.cov(sub, rowvar=False, ddof=0)
            det = float(np.linalg.det(s))
            if det <= 0 or det >= prev * (1.0 - 1e-12):
                break
            prev = det
            idx = np.argsort(_mahalanobis2(x, m, s), kind="stable")[:h]
        det = float(np.linalg.det(s))
        if det > 0 and (best is None or det < best[0]):
            best = (det, m, s)
    if best is None:
        raise InvalidArgumentError(
            "positions",
            "robust fit degenerate: the central residuals lie on a line or a point",
        )
    _, m, s = best
    frac = h / n
    s = s * (frac / _chi2_4_cdf(_chi2_2_ppf(frac)))
    cut = _chi2_2_ppf(0.975)
    keep = _mahalanobis2(x, m, s) <= cut
    if int(keep.sum()) < MIN_FIT_SAMPLES:
        return m, s
    sub = x[keep]
    m = sub.mean(axis=0)
    s = np.cov(sub, rowvar=False, ddof=0) * (0.975 / _chi2_4_cdf(cut))
    return m, s


def _robust_method(robust: bool | str) -> str | None:
    """The robust fit's method: ``None`` (sample fit) for ``False`` / ``None``,
    ``"mcd"`` for ``True``, a name of :data:`_ROBUST` as given."""
    if choice("robust", robust, (False, None, True, *_ROBUST)) in (False, None):
        return None
    return "mcd" if robust is True else str(robust)


def _fit_residuals(x: FloatArray, robust: str | None) -> tuple[FloatArray, FloatArray]:
    need = MIN_FIT_SAMPLES if robust is None else MIN_ROBUST_SAMPLES
    if x.shape[0] < need:
        raise InvalidArgumentError(
            "positions", f"need at least {need} residuals to fit, got {x.shape[0]}"
        )
    if robust is None:
        return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False, ddof=1))
    return _mcd(x)


def fit_noise_model(
    positions: Any,
    velocities: Any,
    dt: float,
    predictor: Predictor = "constant_velocity",
    robust: bool | str = False,
    *,
    calibrate: float | Sequence[float] | None = None,
    directions: Any = None,
) -> NoiseModel:
    """Fit ``eps ~ N(mean, Sigma)`` to the residual velocities of trajectories
    (:func:`noise_residuals`): a sample or robust fit, optionally calibrated.

    Parameters
    ----------
    positions : array_like, shape (T, 2), or a sequence of (T_i, 2) arrays, [m]
        One trajectory per vehicle, sampled every ``dt``.
    velocities : same structure as ``positions``, [m/s]
        The vehicles' velocities at the same samples.
    dt : float
        Sampling interval [s], > 0. The fitted noise is a velocity at this step;
        a model fitted at 0.1 s describes 0.1 s steps.
    predictor : {"constant_velocity", "constant_acceleration"}
        Velocity the residual is measured against (module docstring).
    robust : bool or "mcd", default False
        ``False``: sample mean and unbiased sample covariance. ``True`` /
        ``"mcd"``: reweighted minimum covariance determinant (75 % support,
        consistency factors for Gaussian data), which ignores outliers.
    calibrate : float or sequence of float, optional
        If given, inflate ``Sigma`` (never shrink) by the smallest factor with
        which the in-sample coverage reaches every listed eta
        (:func:`calibrate_noise_model`).
    directions : optional
        Constraint directions for the calibration, same structure as
        ``positions`` (one direction per sample); default
        :data:`DEFAULT_DIRECTIONS` at every step.

    Returns
    -------
    NoiseModel
        ``.mean`` (2,) [m/s], ``.cov`` (2, 2) [m^2/s^2], ``.n_samples`` residuals
        used, ``.inflation`` (1 unless calibrated).

    Raises
    ------
    InvalidArgumentError
        ``dt <= 0``, unknown predictor or robust method, fewer than
        ``MIN_FIT_SAMPLES`` (robust: ``MIN_ROBUST_SAMPLES``) residuals; as
        InvalidShapeError, positions and velocities of different shapes or
        not (T, 2); as NonFiniteError, NaN or infinite rows.
    """
    method = _robust_method(robust)
    res, idx = _all_residuals(positions, velocities, dt, predictor)
    x = np.concatenate(res, axis=0)
    mean, cov = _fit_residuals(x, method)
    # Symmetrise round-off so NoiseModel's PSD check sees an exact mirror.
    model = NoiseModel(mean=mean, cov=0.5 * (cov + cov.T), n_samples=x.shape[0])
    if calibrate is None:
        return model
    dirs = _step_directions(directions, positions, res, idx)
    return calibrate_noise_model(model, x, calibrate, directions=dirs)
