"""The velocity-noise model ``eps ~ N(mean, Sigma)`` of paper Eq. 1."""

from __future__ import annotations

import json
from dataclasses import dataclass
from os import PathLike
from typing import Any

import numpy as np

from ..errors import InvalidArgumentError
from ..validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_shape,
    instance,
    integer,
    positive_scalar,
)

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
        n_samples = integer("n_samples", self.n_samples, low=0)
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
        instance("path", data, dict, "a JSON object at the top level")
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
