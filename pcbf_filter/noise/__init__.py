"""Velocity-noise models ``eps ~ N(mean, Sigma)`` (paper Eq. 1): fit, track, check.

The paper's dynamics are ``p' = v + eps``, ``v' = u``. Over one observation step
``dt`` that is ``p_{t+1} = p_t + v_t dt + eps_t dt``, so the noise of a recorded
trajectory is the *residual velocity*

    eps_t = (p_{t+1} - p_t) / dt - v_pred_t

where ``v_pred_t`` is what a predictor expects the vehicle to drive at:

``"constant_velocity"``
    ``v_pred_t = v_t`` (the paper's model; ``t = 0 .. T-2``).
``"constant_acceleration"``
    ``v_pred_t = v_t + (v_t - v_{t-1}) / 2`` (the mean velocity over the step if the
    last velocity change repeats; ``t = 1 .. T-2``).

Contents
--------
NoiseModel
    A validated Gaussian ``(mean, Sigma)``.
noise_residuals, fit_noise_model
    Residuals of trajectories and a (robust, optionally calibrated) Gaussian fit.
calibrate_noise_model
    Inflate ``Sigma`` until the chance constraint's empirical coverage reaches eta.
coverage_check, residual_coverage, CoverageReport
    The chance constraint's promise ``Pr(c^T eps <= c^T mean + Phi^-1(eta)
    sqrt(c^T Sigma c)) >= eta`` measured on data.
OnlineNoiseEstimator
    Running per-vehicle mean and covariance (forgetting factor or window) for a
    filter that learns the other drivers' noise while it runs.

numpy/scipy only, like the rest of :mod:`pcbf_filter`.

Modules
-------
:mod:`~pcbf_filter.noise.model`
    :class:`NoiseModel`.
:mod:`~pcbf_filter.noise.residuals`
    The predictors and :func:`noise_residuals`.
:mod:`~pcbf_filter.noise.fit`
    :func:`fit_noise_model` (sample or MCD).
:mod:`~pcbf_filter.noise.coverage`
    :func:`coverage_check`, :func:`residual_coverage`, :class:`CoverageReport`,
    :func:`calibrate_noise_model`.
:mod:`~pcbf_filter.noise.online`
    :class:`OnlineNoiseEstimator`.
"""

from .coverage import (
    DEFAULT_DIRECTIONS,
    DEFAULT_ETAS,
    CoverageReport,
    calibrate_noise_model,
    coverage_check,
    residual_coverage,
)
from .fit import MIN_FIT_SAMPLES, MIN_ROBUST_SAMPLES, fit_noise_model
from .model import NoiseModel
from .online import OnlineNoiseEstimator
from .residuals import PREDICTORS, Predictor, noise_residuals

__all__ = [
    "DEFAULT_DIRECTIONS",
    "DEFAULT_ETAS",
    "MIN_FIT_SAMPLES",
    "MIN_ROBUST_SAMPLES",
    "PREDICTORS",
    "CoverageReport",
    "NoiseModel",
    "OnlineNoiseEstimator",
    "Predictor",
    "calibrate_noise_model",
    "coverage_check",
    "fit_noise_model",
    "noise_residuals",
    "residual_coverage",
]
