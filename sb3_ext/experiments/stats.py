"""Confidence intervals for the comparison tables."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from pcbf_filter.errors import InvalidArgumentError

__all__ = ["mean_ci"]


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
    if not 0.0 < float(confidence) < 1.0:
        raise InvalidArgumentError(
            "confidence", f"must be in (0, 1), got {confidence!r}"
        )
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
