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
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import Any, Literal

import numpy as np
from scipy.special import ndtri

from ._validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_eta,
    check_shape,
    int_at_least,
    positive_scalar,
)
from .errors import InvalidArgumentError, InvalidShapeError, NonFiniteError

__all__ = [
    "DEFAULT_DIRECTIONS",
    "DEFAULT_ETAS",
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

Predictor = Literal["constant_velocity", "constant_acceleration"]
PREDICTORS: tuple[str, ...] = ("constant_velocity", "constant_acceleration")
_ROBUST = ("mcd",)

NDArrayBool = np.ndarray[Any, np.dtype[np.bool_]]

#: Confidence levels of the coverage table.
DEFAULT_ETAS: tuple[float, ...] = (0.9, 0.95, 0.99)

#: Directions checked when none are given: 8 unit vectors 45 degrees apart, so both
#: tails of both axes and of both diagonals are tested.
DEFAULT_DIRECTIONS: FloatArray = np.array(
    [[math.cos(a), math.sin(a)] for a in np.arange(8) * (math.pi / 4)]
)
DEFAULT_DIRECTIONS.setflags(write=False)

#: Smallest number of residuals a fit accepts (a 2-D covariance needs 3 points).
MIN_FIT_SAMPLES = 3
#: Smallest number of residuals the robust (MCD) fit accepts.
MIN_ROBUST_SAMPLES = 10


@dataclass(frozen=True)
class NoiseModel:
    """Gaussian velocity noise of one vehicle.

    Parameters
    ----------
    mean : ndarray, shape (2,), [m/s]
        Mean of ``eps``.
    cov : ndarray, shape (2, 2), [m^2/s^2]
        Covariance ``Sigma`` of ``eps``; symmetric positive semidefinite.
    n_samples : int, default 0
        Number of residuals the model was fitted on (0 for a prior).
    inflation : float, default 1.0
        Factor by which ``cov`` was multiplied by :func:`calibrate_noise_model`
        (1 for a plain fit or a prior). Informational only.
    """

    mean: FloatArray
    cov: FloatArray
    n_samples: int = 0
    inflation: float = 1.0

    def __post_init__(self) -> None:
        mean = as_finite_array("mean", self.mean)
        check_shape("mean", mean, (2,))
        cov = as_finite_array("cov", self.cov)
        check_shape("cov", cov, (2, 2))
        check_covariance("cov", cov)
        try:
            n_samples = int(self.n_samples)
        except (TypeError, ValueError, OverflowError):
            n_samples = -1
        if n_samples < 0:
            raise InvalidArgumentError(
                "n_samples", f"must be an int >= 0, got {self.n_samples!r}"
            )
        inflation = positive_scalar("inflation", self.inflation)
        for name, arr in (("mean", mean), ("cov", cov)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "n_samples", n_samples)
        object.__setattr__(self, "inflation", inflation)

    @classmethod
    def isotropic(cls, sigma: float, mean: Any = (0.0, 0.0)) -> NoiseModel:
        """Zero-correlation model with standard deviation ``sigma`` [m/s] per axis."""
        s = positive_scalar("sigma", sigma, allow_zero=True)
        return cls(mean=np.asarray(mean, dtype=float), cov=np.eye(2) * s**2)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> FloatArray:
        """Draw ``eps`` samples, shape (2,) or (size, 2), with ``rng``."""
        return np.asarray(
            rng.multivariate_normal(self.mean, self.cov, size=size, method="cholesky")
        )

    def scaled(self, factor: float) -> NoiseModel:
        """The same model with ``cov`` multiplied by ``factor`` (> 0)."""
        f = positive_scalar("factor", factor)
        return NoiseModel(
            mean=self.mean,
            cov=self.cov * f,
            n_samples=self.n_samples,
            inflation=self.inflation * f,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with keys ``mean``, ``cov``, ``n_samples``, ``inflation``."""
        return {
            "mean": [float(x) for x in self.mean],
            "cov": [[float(x) for x in row] for row in self.cov],
            "n_samples": self.n_samples,
            "inflation": self.inflation,
        }

    @classmethod
    def from_json(
        cls, path: str | PathLike[str], *, calibrated: bool = False
    ) -> NoiseModel:
        """Load a model written by ``pcbf noise fit``.

        Parameters
        ----------
        path : path-like
            JSON file with keys ``mean`` (2,), ``cov`` (2, 2), ``n_samples`` and,
            optionally, ``calibrated`` (``{"cov": ..., "inflation": ...}``).
        calibrated : bool, default False
            Return the calibrated covariance instead of the Gaussian fit.

        Raises
        ------
        InvalidArgumentError
            If a key is missing or ``calibrated=True`` and the file has none.
        """
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
        if not isinstance(data, dict):
            raise InvalidArgumentError("path", "JSON top level must be an object")
        for key in ("mean", "cov"):
            if key not in data:
                raise InvalidArgumentError("path", f"missing key {key!r}")
        cov = data["cov"]
        inflation = 1.0
        if calibrated:
            cal = data.get("calibrated")
            if not isinstance(cal, dict) or "cov" not in cal:
                raise InvalidArgumentError(
                    "calibrated", f"{path} has no calibrated model"
                )
            cov = cal["cov"]
            inflation = float(cal.get("inflation", 1.0))
        return cls(
            mean=np.asarray(data["mean"], dtype=float),
            cov=np.asarray(cov, dtype=float),
            n_samples=int(data.get("n_samples", 0)),
            inflation=inflation,
        )


# --------------------------------------------------------------------------- input


def _check_predictor(predictor: str) -> str:
    if predictor not in PREDICTORS:
        raise InvalidArgumentError(
            "predictor", f"must be one of {PREDICTORS}, got {predictor!r}"
        )
    return predictor


def _trajectories(name: str, value: Any) -> list[FloatArray]:
    """Accept one (T, 2) array, an (N, T, 2) array or a sequence of (T_i, 2) arrays."""
    if isinstance(value, np.ndarray) and value.ndim != 3:
        items: list[Any] = [value]
    elif isinstance(value, np.ndarray):
        items = list(value)
    elif isinstance(value, (list, tuple)):
        if len(value) == 0:
            raise InvalidArgumentError(name, "no trajectories given")
        first = np.asarray(value[0], dtype=object)
        # A list of rows [[x, y], ...] is one trajectory; a list of arrays is many.
        items = list(value) if first.ndim == 2 else [value]
    else:
        raise InvalidArgumentError(
            name,
            f"expected a (T, 2) array or a list of them, got {type(value).__name__}",
        )
    out: list[FloatArray] = []
    for i, item in enumerate(items):
        label = name if len(items) == 1 else f"{name}[{i}]"
        try:
            arr = np.asarray(item, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(label, f"not a numeric array ({exc})") from None
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InvalidShapeError(label, f"expected shape (T, 2), got {arr.shape}")
        bad = ~np.all(np.isfinite(arr), axis=1)
        if np.any(bad):
            rows = np.flatnonzero(bad)
            raise NonFiniteError(
                label,
                f"{rows.size} row(s) contain NaN or infinity (first: row {rows[0]})",
            )
        out.append(arr)
    return out


def _paired(
    positions: Any, velocities: Any
) -> tuple[list[FloatArray], list[FloatArray]]:
    ps = _trajectories("positions", positions)
    vs = _trajectories("velocities", velocities)
    if len(ps) != len(vs):
        raise InvalidShapeError(
            "velocities", f"{len(vs)} trajectories for {len(ps)} position trajectories"
        )
    for i, (p, v) in enumerate(zip(ps, vs, strict=True)):
        if p.shape != v.shape:
            label = "velocities" if len(ps) == 1 else f"velocities[{i}]"
            raise InvalidShapeError(label, f"shape {v.shape} != positions' {p.shape}")
    return ps, vs


def _residuals_one(
    p: FloatArray, v: FloatArray, dt: float, predictor: str
) -> tuple[FloatArray, FloatArray]:
    """Residual velocities of one trajectory and the step index ``t`` of each."""
    steps = (p[1:] - p[:-1]) / dt  # mean velocity over each step
    if predictor == "constant_velocity":
        return steps - v[:-1], np.arange(p.shape[0] - 1)
    if p.shape[0] < 3:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    v_pred = v[1:-1] + 0.5 * (v[1:-1] - v[:-2])
    return steps[1:] - v_pred, np.arange(1, p.shape[0] - 1)


def _all_residuals(
    positions: Any, velocities: Any, dt: float, predictor: str
) -> tuple[list[FloatArray], list[FloatArray]]:
    dt = positive_scalar("dt", dt)
    _check_predictor(predictor)
    ps, vs = _paired(positions, velocities)
    res, idx = [], []
    for p, v in zip(ps, vs, strict=True):
        r, t = _residuals_one(p, v, dt, predictor)
        res.append(r)
        idx.append(t)
    return res, idx


def noise_residuals(
    positions: Any,
    velocities: Any,
    dt: float,
    predictor: Predictor = "constant_velocity",
) -> FloatArray:
    """Residual velocities ``eps_t`` of one or several trajectories.

    Parameters
    ----------
    positions : array_like, shape (T, 2), or a sequence of (T_i, 2) arrays, [m]
        Positions sampled every ``dt``; one array per vehicle.
    velocities : same structure as ``positions``, [m/s]
        Velocities at the same samples.
    dt : float
        Sampling interval [s], > 0.
    predictor : {"constant_velocity", "constant_acceleration"}
        See the module docstring.

    Returns
    -------
    ndarray, shape (n, 2), [m/s]
        All residuals, trajectories concatenated in order. A trajectory shorter
        than the predictor needs (2 rows, resp. 3) contributes none.

    Raises
    ------
    InvalidArgumentError, InvalidShapeError, NonFiniteError
        For ``dt <= 0``, an unknown predictor, mismatched shapes or NaN rows.
    """
    res, _ = _all_residuals(positions, velocities, dt, predictor)
    return np.concatenate(res, axis=0) if res else np.zeros((0, 2))


# --------------------------------------------------------------------------- fit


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
    if robust is False or robust is None:
        return None
    if robust is True:
        return "mcd"
    if isinstance(robust, str) and robust in _ROBUST:
        return robust
    raise InvalidArgumentError(
        "robust", f"must be a bool or one of {_ROBUST}, got {robust!r}"
    )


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
    """Fit ``eps ~ N(mean, Sigma)`` to the residual velocities of trajectories.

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
        ``False``: sample mean and unbiased sample covariance. ``True`` / ``"mcd"``:
        reweighted minimum covariance determinant (75 % support), which ignores
        the outliers real tracking data has, with consistency factors so it is
        unbiased for Gaussian data.
    calibrate : float or sequence of float, optional
        If given, inflate ``Sigma`` (never shrink) by the smallest factor with which
        the chance constraint's in-sample coverage reaches every listed eta, see
        :func:`calibrate_noise_model`.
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
        ``MIN_FIT_SAMPLES`` (robust: ``MIN_ROBUST_SAMPLES``) residuals.
    InvalidShapeError
        Positions and velocities of different shapes or not (T, 2).
    NonFiniteError
        NaN or infinite rows.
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


# --------------------------------------------------------------------------- coverage


def _model_etas_residuals(
    model: Any, eta: float | Iterable[float], residuals: Any, empty: str
) -> tuple[FloatArray, FloatArray]:
    """The checked inputs of :func:`residual_coverage` and
    :func:`calibrate_noise_model`: the confidence levels and the residuals as a
    non-empty finite (n, 2) array (``empty``: the message when there are none)."""
    if not isinstance(model, NoiseModel):
        raise InvalidArgumentError(
            "model", f"expected a NoiseModel, got {type(model).__name__}"
        )
    etas = _etas(eta)
    x = as_finite_array("residuals", residuals)
    check_shape("residuals", x, (None, 2))
    if x.shape[0] == 0:
        raise InvalidArgumentError("residuals", empty)
    return etas, x


def _etas(eta: float | Iterable[float]) -> FloatArray:
    values = [eta] if isinstance(eta, (int, float)) else list(eta)
    if not values:
        raise InvalidArgumentError("eta", "no confidence level given")
    return np.array([check_eta(e) for e in values], dtype=np.float64)


def _direction_rows(name: str, directions: Any, n: int) -> FloatArray | None:
    """``None`` (default set) or validated (n, 2) per-sample directions."""
    if directions is None:
        return None
    d = as_finite_array(name, directions)
    if d.shape == (2,):
        d = np.broadcast_to(d, (n, 2))
    check_shape(name, d, (n, 2))
    if np.any(np.einsum("ij,ij->i", d, d) == 0.0):
        raise InvalidArgumentError(name, "a direction is the zero vector")
    return np.asarray(d, dtype=np.float64)


def _step_directions(
    directions: Any, positions: Any, res: list[FloatArray], idx: list[FloatArray]
) -> FloatArray | None:
    """Pick the directions of the residual steps out of per-sample directions."""
    if directions is None:
        return None
    n_traj = len(res)
    n_res = sum(r.shape[0] for r in res)
    try:
        single = np.asarray(directions, dtype=np.float64)
    except (TypeError, ValueError):
        single = None  # ragged: one array per trajectory
    if single is not None and single.shape == (2,):
        return _direction_rows("directions", single, n_res)
    ds = _trajectories("directions", directions)
    if len(ds) != n_traj:
        raise InvalidShapeError(
            "directions", f"{len(ds)} trajectories for {n_traj} position trajectories"
        )
    ps = _trajectories("positions", positions)
    rows = []
    for i, (d, p, t) in enumerate(zip(ds, ps, idx, strict=True)):
        if d.shape != p.shape:
            label = "directions" if n_traj == 1 else f"directions[{i}]"
            raise InvalidShapeError(label, f"shape {d.shape} != positions' {p.shape}")
        rows.append(d[np.asarray(t, dtype=int)])
    return np.concatenate(rows, axis=0)


def _scores(
    model: NoiseModel, residuals: FloatArray, directions: FloatArray | None
) -> FloatArray:
    """Standardised projections ``c^T (eps - mean) / sqrt(c^T Sigma c)``.

    Shape (n, d): one column per default direction, or (n, 1) for per-sample
    directions. The chance constraint at eta held at a check iff its score is
    ``<= Phi^-1(eta)``. A zero-variance direction scores +inf when the residual
    exceeds the mean along it (no margin can cover it) and -inf otherwise.
    """
    diff = residuals - model.mean
    if directions is None:
        c = DEFAULT_DIRECTIONS
        proj = diff @ c.T
        var = np.broadcast_to(np.einsum("di,ij,dj->d", c, model.cov, c), proj.shape)
    else:
        proj = np.einsum("ni,ni->n", diff, directions)[:, None]
        var = np.einsum("ni,ij,nj->n", directions, model.cov, directions)[:, None]
    sd = np.sqrt(np.maximum(var, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = proj / sd
    z = np.where(sd > 0, z, np.where(proj > 0, np.inf, -np.inf))
    return np.asarray(z)


@dataclass(frozen=True)
class CoverageReport:
    """Empirical coverage of the chance constraint at several confidence levels.

    Attributes
    ----------
    eta : ndarray, shape (m,)
        Confidence levels checked.
    coverage : ndarray, shape (m,)
        Fraction of checks at which ``c^T eps <= c^T mean + Phi^-1(eta)
        sqrt(c^T Sigma c)`` held.
    n : int
        Number of residual steps checked.
    standard_error : ndarray, shape (m,)
        ``sqrt(eta (1 - eta) / n)``: the standard error of the coverage if the
        model were right. With the default direction set the coverage is the mean
        over ``n_directions`` dependent checks per step, whose standard error is at
        most this, so ``n`` counts steps, not checks.
    n_directions : int
        Checks per step: ``len(DEFAULT_DIRECTIONS)``, or 1 with given directions.
    per_direction : ndarray, shape (m, n_directions)
        Coverage of each default direction (one column for given directions).
    """

    eta: FloatArray
    coverage: FloatArray
    n: int
    standard_error: FloatArray
    n_directions: int
    per_direction: FloatArray

    def __post_init__(self) -> None:
        for name in ("eta", "coverage", "standard_error", "per_direction"):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def z_scores(self) -> FloatArray:
        """``(coverage - eta) / standard_error``: negative means under-coverage."""
        return np.asarray((self.coverage - self.eta) / self.standard_error)

    def holds(self, k: float = 3.0) -> NDArrayBool:
        """Per eta, whether the promise holds within ``k`` standard errors."""
        return np.asarray(self.coverage >= self.eta - k * self.standard_error)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the report."""
        return {
            "eta": self.eta.tolist(),
            "coverage": self.coverage.tolist(),
            "n": self.n,
            "standard_error": self.standard_error.tolist(),
            "n_directions": self.n_directions,
        }


def residual_coverage(
    model: NoiseModel,
    residuals: Any,
    directions: Any = None,
    eta: float | Iterable[float] = DEFAULT_ETAS,
) -> CoverageReport:
    """Coverage of the chance constraint on given residuals.

    Parameters
    ----------
    model : NoiseModel
        The model the filter would use.
    residuals : array_like, shape (n, 2), [m/s]
        Observed noise (e.g. :func:`noise_residuals`).
    directions : array_like, shape (n, 2) or (2,), optional
        Constraint direction ``c`` at each residual (any positive scale; in the
        filter ``c = -2 dp`` points from the vehicle to the other one).
        ``None``: every residual is checked along each :data:`DEFAULT_DIRECTIONS`.
    eta : float or sequence of float
        Confidence levels in (0.5, 1).

    Returns
    -------
    CoverageReport
    """
    etas, x = _model_etas_residuals(model, eta, residuals, "no residuals to check")
    n = x.shape[0]
    d = _direction_rows("directions", directions, n)
    z = _scores(model, x, d)
    quant = ndtri(etas)
    held = z[None, :, :] <= quant[:, None, None]  # (m, n, d)
    per_dir = held.mean(axis=1)
    return CoverageReport(
        eta=etas,
        coverage=per_dir.mean(axis=1),
        n=n,
        standard_error=np.sqrt(etas * (1.0 - etas) / n),
        n_directions=z.shape[1],
        per_direction=per_dir,
    )


def coverage_check(
    model: NoiseModel,
    positions: Any,
    velocities: Any,
    dt: float,
    *,
    directions: Any = None,
    eta: float | Iterable[float] = DEFAULT_ETAS,
    predictor: Predictor = "constant_velocity",
) -> CoverageReport:
    """Measure the chance constraint's probabilistic promise on trajectories.

    The filter's row for a pair bounds the noise projected on the constraint
    direction ``c``: it promises ``Pr(c^T eps <= c^T mean + Phi^-1(eta)
    sqrt(c^T Sigma c)) >= eta``. This returns, per eta, the fraction of steps of
    the trajectories at which that inequality held for the observed ``eps``.

    Parameters
    ----------
    model : NoiseModel
        Model under test (fit it on other data for an out-of-sample figure).
    positions, velocities : see :func:`fit_noise_model`
    dt : float
        Sampling interval [s], > 0.
    directions : optional
        ``c`` per sample, same structure as ``positions`` (e.g. for car following
        the follower-to-leader vector), or one (2,) vector for all steps; ``None``
        checks each step along every :data:`DEFAULT_DIRECTIONS`.
    eta : float or sequence of float, default (0.9, 0.95, 0.99)
        Confidence levels.
    predictor : {"constant_velocity", "constant_acceleration"}
        Must match the one the model was fitted with.

    Returns
    -------
    CoverageReport
    """
    res, idx = _all_residuals(positions, velocities, dt, predictor)
    x = np.concatenate(res, axis=0)
    d = _step_directions(directions, positions, res, idx)
    return residual_coverage(model, x, d, eta)


def calibrate_noise_model(
    model: NoiseModel,
    residuals: Any,
    eta: float | Iterable[float] = 0.99,
    *,
    directions: Any = None,
) -> NoiseModel:
    """Inflate ``Sigma`` so the chance constraint's coverage on ``residuals`` >= eta.

    Real drivers are not Gaussian: a Gaussian fit usually under-covers at high
    eta. Scaling ``Sigma`` by ``s^2`` turns the check ``score <= Phi^-1(eta)`` into
    ``score <= s Phi^-1(eta)``, so the smallest sufficient ``s`` is an order
    statistic of the scores divided by ``Phi^-1(eta)``; with several etas or
    several directions (the default set) the largest such ``s`` is used, so every
    direction reaches every eta. The mean is kept; ``Sigma`` is never shrunk
    (``s >= 1``).

    Parameters
    ----------
    model : NoiseModel
        Fitted model.
    residuals : array_like, shape (n, 2), [m/s]
        The fitting residuals.
    eta : float or sequence of float, default 0.99
        Level(s) to reach.
    directions : array_like, shape (n, 2) or (2,), optional
        As in :func:`residual_coverage`.

    Returns
    -------
    NoiseModel
        ``cov`` multiplied by ``s^2``, ``inflation = s^2`` times the input's.

    Raises
    ------
    InvalidArgumentError
        If no finite inflation reaches eta (a residual lies off the mean along a
        direction in which ``Sigma`` is zero).
    """
    etas, x = _model_etas_residuals(
        model, eta, residuals, "no residuals to calibrate on"
    )
    d = _direction_rows("directions", directions, x.shape[0])
    # One column per direction: each direction must reach eta on its own, so the
    # promise holds whichever way the other vehicle lies.
    z = np.sort(_scores(model, x, d), axis=0)
    n = z.shape[0]
    scale = 1.0
    for e in etas:
        k = math.ceil(e * n - 1e-9)  # checks that must hold per direction
        need = float(np.max(z[max(k, 1) - 1])) / float(ndtri(e))
        if not np.isfinite(need):
            raise InvalidArgumentError(
                "model", f"no inflation of Sigma reaches coverage {e}: zero variance"
            )
        scale = max(scale, need)
    # A hair above the order statistic so the boundary check holds despite round-off.
    factor = (scale * (1.0 + 1e-9)) ** 2 if scale > 1.0 else 1.0
    return model.scaled(factor) if factor > 1.0 else model


# --------------------------------------------------------------------------- online


class _Track:
    """Running noise statistics of one observed vehicle."""

    __slots__ = ("buf", "m", "p_prev", "s", "v_prev", "v_prev2", "w", "w2")

    def __init__(self, window: int | None) -> None:
        self.p_prev: FloatArray | None = None
        self.v_prev: FloatArray | None = None
        self.v_prev2: FloatArray | None = None
        self.w = 0.0  # sum of weights
        self.w2 = 0.0  # sum of squared weights
        self.m = np.zeros(2)
        self.s = np.zeros((2, 2))
        self.buf: deque[FloatArray] | None = deque(maxlen=window) if window else None

    def add(self, eps: FloatArray, lam: float) -> None:
        if self.buf is not None:
            self.buf.append(eps)
            return
        # Weighted Welford with all old weights multiplied by lam (West 1979).
        self.w = lam * self.w + 1.0
        self.w2 = lam * lam * self.w2 + 1.0
        delta = eps - self.m
        self.m = self.m + delta / self.w
        self.s = lam * self.s + np.outer(delta, eps - self.m)

    def n_eff(self) -> float:
        return float(len(self.buf)) if self.buf is not None else self.w

    def stats(self) -> tuple[FloatArray, FloatArray | None]:
        if self.buf is not None:
            if not self.buf:
                return np.zeros(2), None
            x = np.asarray(self.buf)
            mean = x.mean(axis=0)
            cov = np.cov(x, rowvar=False, ddof=1) if x.shape[0] > 1 else None
            return mean, cov
        denom = self.w - self.w2 / self.w if self.w > 0 else 0.0
        if denom <= 1e-12:
            return self.m.copy(), None
        s = self.s / denom
        return self.m.copy(), 0.5 * (s + s.T)


class OnlineNoiseEstimator:
    """Per-vehicle running estimate of the other drivers' velocity noise.

    Feed it each step's observation of the other vehicles; it keeps each vehicle's
    previous position and velocity, forms the residual ``eps = (p - p_prev) / dt
    - v_pred`` (see the module docstring) and updates a running mean and
    covariance, with exponential forgetting or over a sliding window. Until a
    vehicle has ``min_samples`` (effective) residuals its estimate is blended
    linearly with the prior: weight ``w = min(1, n_eff / min_samples)`` on the
    data, ``1 - w`` on the prior, for the mean and for ``Sigma``.

    Use in a filter (what ``PCBFWrapper(noise_model="online")`` does)::

        est = OnlineNoiseEstimator(prior, n_vehicles=state.n_others)
        # after env.reset():               est.reset()
        # each step, with s = env.unwrapped.safety_state():
        est.update(s.p_others, s.v_others, s.dt)   # s.dt: time since last call
        rows = pairwise_constraints(..., mean_others=est.means(),
                                    cov_others=est.covs())

    Parameters
    ----------
    prior : NoiseModel
        Used alone before any residual and blended in below ``min_samples``.
    n_vehicles : int, optional
        Fixed number ``k`` of vehicles, identified by row index. ``None``: the
        number is taken from the first update (index identity), or vehicles are
        identified by the ``keys`` passed to :meth:`update` and may come and go.
    forgetting : float, optional
        Forgetting factor ``lam`` in (0, 1]; the effective memory is
        ``1 / (1 - lam)`` steps. Default 0.99 unless ``window`` is given.
    window : int, optional
        Use the last ``window`` residuals instead of forgetting (exclusive with
        ``forgetting``).
    min_samples : int, default 20
        Effective residuals needed before the prior is dropped; must be reachable
        (``<= window`` or ``<= 1 / (1 - lam)``).
    predictor : {"constant_velocity", "constant_acceleration"}
        Residual predictor, as in :func:`fit_noise_model`.
    """

    def __init__(
        self,
        prior: NoiseModel,
        n_vehicles: int | None = None,
        *,
        forgetting: float | None = None,
        window: int | None = None,
        min_samples: int = 20,
        predictor: Predictor = "constant_velocity",
    ) -> None:
        if not isinstance(prior, NoiseModel):
            raise InvalidArgumentError(
                "prior", f"expected a NoiseModel, got {type(prior).__name__}"
            )
        if n_vehicles is not None:
            n_vehicles = int_at_least("n_vehicles", n_vehicles, 0)
        if forgetting is not None and window is not None:
            raise InvalidArgumentError(
                "window", "give either forgetting or window, not both"
            )
        memory: float
        if window is not None:
            window = int_at_least("window", window, 2)
            self._window: int | None = window
            self._lam = 1.0
            memory = float(window)
        else:
            try:
                lam = 0.99 if forgetting is None else float(forgetting)
            except (TypeError, ValueError):
                lam = math.nan
            if not (0.0 < lam <= 1.0):
                raise InvalidArgumentError(
                    "forgetting", f"must lie in (0, 1], got {forgetting!r}"
                )
            self._window = None
            self._lam = lam
            memory = math.inf if lam == 1.0 else 1.0 / (1.0 - lam)
        min_samples = int_at_least("min_samples", min_samples, 2)
        if min_samples > memory + 1e-9:
            raise InvalidArgumentError(
                "min_samples",
                f"{min_samples} is never reached with effective memory {memory:g}",
            )
        self.prior = prior
        self.n_vehicles = None if n_vehicles is None else int(n_vehicles)
        self.min_samples = int(min_samples)
        self.predictor = _check_predictor(predictor)
        self._tracks: dict[Hashable, _Track] = {}
        self._order: list[Hashable] = []
        self._keyed: bool | None = None
        self.reset()

    @property
    def forgetting(self) -> float | None:
        """Forgetting factor, ``None`` when a window is used."""
        return None if self._window is not None else self._lam

    @property
    def window(self) -> int | None:
        """Window length, ``None`` when forgetting is used."""
        return self._window

    @property
    def keys(self) -> tuple[Hashable, ...]:
        """Vehicle identities of the rows of :meth:`means` / :meth:`covs`."""
        return tuple(self._order)

    def reset(self) -> None:
        """Forget every vehicle (call on ``env.reset()``)."""
        self._tracks = {}
        self._keyed = None
        self._order = (
            list(range(self.n_vehicles)) if self.n_vehicles is not None else []
        )

    def update(
        self,
        p_others: Any,
        v_others: Any,
        dt: float,
        keys: Sequence[Hashable] | None = None,
    ) -> None:
        """Consume one observation of the other vehicles.

        Parameters
        ----------
        p_others : array_like, shape (k, 2), [m]
            Positions now.
        v_others : array_like, shape (k, 2), [m/s]
            Velocities now.
        dt : float
            Time since the previous :meth:`update` [s], > 0 (the env step).
        keys : sequence of hashable, length k, optional
            Vehicle identities (keyed mode). A vehicle missing from an update
            keeps its statistics but its next residual starts afresh (its
            previous observation is dropped, because it is no longer ``dt`` old).

        Raises
        ------
        InvalidShapeError
            ``k`` differs from ``n_vehicles`` (or from the first update's ``k`` in
            index mode), or ``keys`` has the wrong length.
        InvalidArgumentError
            ``dt <= 0``, duplicate keys, or keys given in index mode (and vice versa).
        """
        dt = positive_scalar("dt", dt)
        p = as_finite_array("p_others", p_others)
        if p.ndim != 2 or p.shape[1] != 2:
            raise InvalidShapeError("p_others", f"expected shape (k, 2), got {p.shape}")
        v = as_finite_array("v_others", v_others)
        check_shape("v_others", v, p.shape)
        k = p.shape[0]
        keyed = keys is not None
        if self._keyed is not None and keyed != self._keyed:
            raise InvalidArgumentError(
                "keys", "give keys on every update or on none since the last reset"
            )
        if keyed:
            if self.n_vehicles is not None:
                raise InvalidArgumentError(
                    "keys", "not allowed with a fixed n_vehicles"
                )
            try:
                order = list(keys) if keys is not None else []
                distinct = len(set(order))
            except TypeError:
                raise InvalidArgumentError(
                    "keys", f"expected a sequence of hashable keys, got {keys!r}"
                ) from None
            if len(order) != k:
                raise InvalidShapeError("keys", f"{len(order)} keys for {k} vehicles")
            if distinct != k:
                raise InvalidArgumentError("keys", "duplicate vehicle keys")
        else:
            want = self.n_vehicles
            if want is None and self._keyed is not None:
                want = len(self._order)
            if want is not None and k != want:
                raise InvalidShapeError(
                    "p_others", f"expected {want} vehicles, got {k}"
                )
            order = list(range(k))
        self._keyed = keyed
        present = set(order)
        for key, old in self._tracks.items():
            if key not in present:
                old.p_prev = old.v_prev = old.v_prev2 = None
        for i, key in enumerate(order):
            if key not in self._tracks:
                self._tracks[key] = _Track(self._window)
            track = self._tracks[key]
            if track.p_prev is not None and track.v_prev is not None:
                v_pred = track.v_prev
                ready = True
                if self.predictor == "constant_acceleration":
                    ready = track.v_prev2 is not None
                    if track.v_prev2 is not None:
                        v_pred = track.v_prev + 0.5 * (track.v_prev - track.v_prev2)
                if ready:
                    track.add((p[i] - track.p_prev) / dt - v_pred, self._lam)
            track.v_prev2 = track.v_prev
            track.p_prev = p[i].copy()
            track.v_prev = v[i].copy()
        self._order = order

    def _blend(self, key: Hashable) -> tuple[FloatArray, FloatArray, float]:
        track = self._tracks.get(key)
        if track is None:
            return np.array(self.prior.mean), np.array(self.prior.cov), 0.0
        n = track.n_eff()
        mean, cov = track.stats()
        w_mean = min(1.0, n / self.min_samples)
        # Without at least two residuals there is no sample covariance yet.
        w_cov = w_mean if cov is not None else 0.0
        m = (1.0 - w_mean) * self.prior.mean + w_mean * mean
        c = (1.0 - w_cov) * self.prior.cov + (w_cov * cov if cov is not None else 0.0)
        return m, c, n

    def means(self) -> FloatArray:
        """Blended noise means, shape (k, 2) [m/s], rows in :attr:`keys` order."""
        out = np.zeros((len(self._order), 2))
        for i, key in enumerate(self._order):
            out[i] = self._blend(key)[0]
        return out

    def covs(self) -> FloatArray:
        """Blended noise covariances, shape (k, 2, 2) [m^2/s^2], :attr:`keys` order."""
        out = np.zeros((len(self._order), 2, 2))
        for i, key in enumerate(self._order):
            out[i] = self._blend(key)[1]
        return out

    def n_samples(self) -> FloatArray:
        """Effective residual counts, shape (k,), :attr:`keys` order."""
        return np.array([self._blend(key)[2] for key in self._order], dtype=np.float64)

    def models(self) -> list[NoiseModel]:
        """The blended estimates as :class:`NoiseModel` objects, :attr:`keys` order."""
        out = []
        for key in self._order:
            m, c, n = self._blend(key)
            out.append(NoiseModel(mean=m, cov=c, n_samples=round(n)))
        return out
