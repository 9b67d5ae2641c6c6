"""benchmarks/saporm_deployed.py's closed form of the clipped Gaussian's mean."""

from __future__ import annotations

import numpy as np


def test_clipped_mean_matches_monte_carlo_and_its_limits(load_benchmark):
    bench = load_benchmark("saporm_deployed")
    rng = np.random.default_rng(0)
    mu = np.array([-1.5, -0.45, 0.0, 0.52, 1.2])
    sigma = np.array([1.09, 1.09, 0.3, 1.09, 0.64])
    draws = rng.normal(mu, sigma, size=(400_000, mu.size))
    mc = np.clip(draws, -1.0, 1.0).mean(axis=0)
    np.testing.assert_allclose(bench.clipped_mean(mu, sigma), mc, atol=4e-3)
    # A narrow Gaussian is its clipped mean; a wide one shrinks towards 0.
    np.testing.assert_allclose(
        bench.clipped_mean(mu, np.full(5, 1e-6)), np.clip(mu, -1, 1), atol=1e-9
    )
    assert abs(bench.clipped_mean(np.array([0.52]), np.array([1.09]))[0]) < 0.52
