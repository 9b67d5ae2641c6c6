"""``benchmarks/filter_speed.py``: its floor column answers the same QPs."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.parametrize(("n", "m"), [(1, 2), (2, 3)])
def test_filter_speed_floor_solves_the_workspace_problem(load_benchmark, n, m):
    """Column (e) of benchmarks/filter_speed.py, OSQP's public calls alone, is a
    fair floor of the workspace: it answers the same QPs (the exact backend's
    projections, to OSQP's polished accuracy)."""
    from pcbf_filter import CBFQP

    speed = load_benchmark("filter_speed")
    probs = speed.make_problems(np.random.default_rng(1), n, m, 20)
    floor = speed.osqp_floor(n, m)
    exact = CBFQP(n, -1, 1, backend="exact")
    for a_nom, A, b in probs:
        np.testing.assert_allclose(
            floor(a_nom, A, b), exact.solve(a_nom, A, b).action, atol=1e-4
        )
