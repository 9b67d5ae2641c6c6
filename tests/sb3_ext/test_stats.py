"""Confidence intervals of the comparison tables."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from sb3_ext.experiments.stats import mean_ci


def test_mean_ci_is_the_student_t_interval():
    x = [0.1, 0.4, 0.35, 0.2, 0.9]
    mean, half, n = mean_ci(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))
    assert n == 5
    assert mean == pytest.approx(np.mean(x))
    assert (mean - half, mean + half) == pytest.approx((lo, hi))
    # Three seeds: t_{0.975, 2} = 4.303 standard errors.
    _, half3, _ = mean_ci([0.0, 1.0, 2.0])
    assert half3 == pytest.approx(4.3027 * 1.0 / math.sqrt(3), rel=1e-4)


def test_mean_ci_edge_cases_and_nan_skipping():
    assert mean_ci([])[2] == 0 and math.isnan(mean_ci([])[0])
    mean, half, n = mean_ci([2.0, float("nan")])
    assert (mean, n) == (2.0, 1) and math.isnan(half)
    assert mean_ci([3.0, 3.0, 3.0]) == (3.0, 0.0, 3)
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([1.0, 2.0], confidence=1.0)
