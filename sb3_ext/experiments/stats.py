"""Confidence intervals of the comparison's tables and figures."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import as_finite_array, real

__all__ = ["mean_ci", "wilson_interval"]


def _confidence(value: Any) -> float:
    """A two-sided confidence level, in the open interval (0, 1)."""
    return real("confidence", value, low=0, high=1, low_open=True, high_open=True)


def mean_ci(
    values: Iterable[float], confidence: float = 0.95
) -> tuple[float, float, int]:
    """Mean and Student-t confidence half-width of independent samples.

    ``mean +- half`` covers the true mean with probability ``confidence`` if the
    samples (e.g. one metric over training seeds) are i.i.d. normal: ``half =
    t_{(1+confidence)/2, n-1} * s / sqrt(n)`` with ``s`` the sample std
    (ddof=1). NaN samples are skipped.

    Parameters
    ----------
    values : iterable of float
    confidence : float, default 0.95
        In (0, 1).

    Returns
    -------
    mean : float
        NaN without samples.
    half_width : float
        NaN with fewer than two samples (no spread to estimate); 0 if all equal.
    n : int
        Samples used.
    """
    confidence = _confidence(confidence)
    x = np.asarray(list(values), dtype=np.float64)
    x = x[~np.isnan(x)]
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(x.mean())
    if n == 1:
        return mean, math.nan, 1
    from scipy.stats import t

    half = float(t.ppf(0.5 * (1.0 + confidence), n - 1) * x.std(ddof=1) / math.sqrt(n))
    return mean, half, n


def wilson_interval(
    successes: Any, trials: Any, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion, inside [0, 1].

    Parameters
    ----------
    successes, trials : array_like
        Counts ``k`` and ``n`` (broadcast); ``n = 0`` gives ``(nan, nan)``.
    confidence : float, default 0.95
        Two-sided level, in (0, 1).

    Returns
    -------
    low, high : ndarray
        ``(p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``,
        ``p = k / n``, ``z`` the normal quantile of ``(1 + confidence) / 2``.

    Raises
    ------
    InvalidArgumentError
        If a count is negative or non-finite, ``k > n``, or ``confidence`` is
        outside (0, 1).
    """
    from scipy.stats import norm

    confidence = _confidence(confidence)
    k, n = np.broadcast_arrays(
        as_finite_array("successes", successes), as_finite_array("trials", trials)
    )
    if np.any(k < 0) or np.any(n < 0):
        raise InvalidArgumentError("successes", "counts must be >= 0")
    if np.any(k > n):
        raise InvalidArgumentError("successes", "must be <= trials")
    z = float(norm.ppf(0.5 + 0.5 * confidence))
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1.0 + z * z / n
        centre = (p + z * z / (2.0 * n)) / denom
        half = z * np.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    # The bounds are exactly 0 at k = 0 and 1 at k = n; say so, not 1 - 1e-16.
    low = np.where(k == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where(k == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    low = np.where(n > 0, low, np.nan)
    high = np.where(n > 0, high, np.nan)
    return low, high
