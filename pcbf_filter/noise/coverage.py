"""The chance constraint's promise measured on data, and the calibration
that inflates ``Sigma`` until it holds.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtri

from ..errors import InvalidArgumentError, InvalidShapeError
from ..validation import (
    FloatArray,
    as_finite_array,
    check_eta,
    check_shape,
    instance,
)
from .model import NoiseModel
from .residuals import Predictor, _all_residuals, _trajectories

__all__ = [
    "DEFAULT_DIRECTIONS",
    "DEFAULT_ETAS",
    "CoverageReport",
    "calibrate_noise_model",
    "coverage_check",
    "residual_coverage",
]


NDArrayBool = np.ndarray[Any, np.dtype[np.bool_]]

#: Confidence levels of the coverage table.
DEFAULT_ETAS: tuple[float, ...] = (0.9, 0.95, 0.99)

#: Directions checked when none are given: 8 unit vectors 45 degrees apart, so both
#: tails of both axes and of both diagonals are tested.
DEFAULT_DIRECTIONS: FloatArray = np.array(
    [[math.cos(a), math.sin(a)] for a in np.arange(8) * (math.pi / 4)]
)
DEFAULT_DIRECTIONS.setflags(write=False)


def _model_etas_residuals(
    model: Any, eta: float | Iterable[float], residuals: Any, empty: str
) -> tuple[FloatArray, FloatArray]:
    """The checked inputs of :func:`residual_coverage` and
    :func:`calibrate_noise_model`: the confidence levels and the residuals as a
    non-empty finite (n, 2) array (``empty``: the message when there are none)."""
    instance("model", model, NoiseModel, "a NoiseModel")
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
