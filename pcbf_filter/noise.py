"""Velocity-noise models ``eps ~ N(mean, Sigma)`` (paper Eq. 1)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validation import FloatArray, as_finite_array, check_covariance, check_shape
from .errors import InvalidArgumentError

__all__ = ["NoiseModel"]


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
    """

    mean: FloatArray
    cov: FloatArray
    n_samples: int = 0

    def __post_init__(self) -> None:
        mean = as_finite_array("mean", self.mean)
        check_shape("mean", mean, (2,))
        cov = as_finite_array("cov", self.cov)
        check_shape("cov", cov, (2, 2))
        check_covariance("cov", cov)
        if int(self.n_samples) < 0:
            raise InvalidArgumentError(
                "n_samples", f"must be >= 0, got {self.n_samples}"
            )
        for name, arr in (("mean", mean), ("cov", cov)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "n_samples", int(self.n_samples))

    @classmethod
    def isotropic(cls, sigma: float, mean: Any = (0.0, 0.0)) -> NoiseModel:
        """Zero-correlation model with standard deviation ``sigma`` [m/s] per axis."""
        s = float(sigma)
        if not np.isfinite(s) or s < 0:
            raise InvalidArgumentError("sigma", f"must be finite and >= 0, got {sigma}")
        return cls(mean=np.asarray(mean, dtype=float), cov=np.eye(2) * s**2)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> FloatArray:
        """Draw ``eps`` samples, shape (2,) or (size, 2), with ``rng``."""
        return np.asarray(
            rng.multivariate_normal(self.mean, self.cov, size=size, method="cholesky")
        )
