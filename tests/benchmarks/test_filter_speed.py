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


def test_worst_case_rows_and_their_section(load_benchmark):
    """Part (f) times whole filter calls at crowded states (8 vehicles: the
    QP is infeasible on most), and the section prints them with the compile
    cost."""
    speed = load_benchmark("filter_speed")
    rows = speed.worst_case(3, 1)
    assert [r["n_a"] for r in rows] == [1, 2]
    for r in rows:
        assert r["states"] == 3 and r["max_ms"] >= r["median_ms"] > 0.0
    assert speed.crowded_state(0, 1).n_others == 8
    compile_cost = {
        f"{run}_{what}_s": 0.5
        for run in ("cold", "warm")
        for what in ("import", "first_step", "first_conflict")
    }
    compile_cost["subproc_first_vector_step_s"] = 0.25
    result = {"meta": {"command": "python benchmarks/filter_speed.py"}, "rows": []}
    text = speed.section({**result, "worst_case": rows, "compile": compile_cost})
    assert f"{rows[1]['max_ms']:.1f}" in text and "first vector step: 0.25 s" in text
