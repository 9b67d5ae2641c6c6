"""``benchmarks/filter_safety.py``: its headline rows at a small episode count.

``benchmarks/filter_safety.py`` runs >= 100 episodes per row; these rows are the
ones the issue reported broken (policies that never collide unfiltered and did
behind the filter), on a few episodes, through the benchmark's own code.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("filter_safety")


HEADLINE = [
    ("RampMerge-v0", "host 40 km/h", {"host_speed_kmh": 40.0}, "uniform_random"),
    ("RampMergeMulti-v0", "host 40 km/h", {"host_speed_kmh": 40.0}, "coast"),
    ("RampMerge-v0", "host 60 km/h", {"host_speed_kmh": 60.0}, "slow_creep"),
    ("RampMerge-v0", "host 40 km/h", {"host_speed_kmh": 40.0}, "full_throttle"),
    ("HighwayRampMerge-v0", "hosts 22-28 m/s", {}, "full_brake"),
]


@pytest.mark.parametrize(("env_id", "setting", "kwargs", "driver"), HEADLINE)
def test_headline_rows(bench, env_id, setting, kwargs, driver):
    rows = [
        bench.run_one(
            {
                "env_id": env_id,
                "setting": setting,
                "env_kwargs": kwargs,
                "driver": driver,
                "form": form,
                "episodes": 6,
                "ppo_path": None,
            }
        )
        for form in ("none", "order2")
    ]
    (target,) = bench.check_targets(rows)
    failed = [name for name, ok in target["checks"].items() if not ok]
    assert target["met"], f"{env_id} {driver}: {failed} {rows[1]}"
    none, new = rows
    assert new["collisions"] == 0
    assert new["cost_rate"] <= none["cost_rate"] + 1e-12
    assert new["qp_infeasible_rate"] <= 0.01


def test_targets_flag_a_collision_and_the_markdown_names_it(bench):
    rows = [
        {
            "env_id": "RampMerge-v0", "setting": "s", "driver": "coast", "form": f,
            "collisions": c, "episodes": 10.0, "cost_rate": v,
            "cost_rate_after_clear": v, "qp_infeasible_rate": 0.0,
            "fallback_rate": 0.0, "intervention_rate": 0.0, "success_rate": 1.0,
            "time_to_merge_s": 8.0, "mean_speed": 9.0, "steps": 100.0,
        }
        for f, c, v in (("none", 0, 0.0), ("order2", 1, 0.02))
    ]  # fmt: skip
    (t,) = bench.check_targets(rows)
    assert not t["met"]
    assert (
        not t["checks"]["no collision"] and not t["checks"]["violation <= unfiltered"]
    )
    meta = {"command": "x", "episodes": 10}
    text = bench.section({"meta": meta, "rows": rows, "targets": [t]})
    assert "no: no collision" in text and "Targets met in 0 of 1 rows." in text


def test_sumo_rows_run_through_the_same_code(bench):
    """SumoRampMerge-v0 is one more env of the benchmark (its own setting)."""
    pytest.importorskip("libsumo")
    [(label, kwargs)] = bench.settings("SumoRampMerge-v0")
    row = bench.run_one(
        {
            "env_id": "SumoRampMerge-v0",
            "setting": label,
            "env_kwargs": kwargs,
            "driver": "full_throttle",
            "form": "order2",
            "episodes": 1,
            "ppo_path": None,
        }
    )
    assert row["episodes"] == 1 and row["steps"] > 0
    assert row["collisions"] == 0


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_highway_env_rows_run_through_the_adapter(bench):
    """highway-env's merge-v0 (pcbf/merge-v0): full throttle crashes
    unfiltered and not behind the filter; the rows count cut-ins apart."""
    label, kwargs = bench.settings("pcbf/merge-v0")[0]
    rows = [
        bench.run_one(
            {
                "env_id": "pcbf/merge-v0",
                "setting": label,
                "env_kwargs": kwargs,
                "driver": "full_throttle",
                "form": form,
                "episodes": 3,
                "ppo_path": None,
            }
        )
        for form in ("none", "order2")
    ]
    none, new = rows
    assert none["collisions"] >= 1 and new["collisions"] == 0
    assert new["cost_rate"] <= none["cost_rate"]
    assert {"collisions_lane_change", "qp_infeasible_rate"} <= set(new)
    (target,) = bench.check_targets(rows)
    assert target["checks"]["no collision"]


def test_cut_in_crashes_are_shown_and_left_out_of_the_collision_target(bench):
    rows = [
        {
            "env_id": "pcbf/highway-v0", "setting": "s", "driver": "coast",
            "form": f, "collisions": c, "collisions_lane_change": k,
            "episodes": 10.0, "cost_rate": 0.0, "cost_rate_after_clear": 0.0,
            "qp_infeasible_rate": 0.0, "fallback_rate": 0.0,
            "intervention_rate": 0.0, "success_rate": 0.0,
            "time_to_merge_s": float("nan"), "mean_speed": 9.0, "steps": 100.0,
        }
        for f, c, k in (("none", 3, 1), ("order2", 2, 2))
    ]  # fmt: skip
    (t,) = bench.check_targets(rows)
    assert t["checks"]["no collision"]
    rows[1]["collisions"] = 3
    (t,) = bench.check_targets(rows)
    assert not t["checks"]["no collision"]
    text = bench.section(
        {"meta": {"command": "x", "episodes": 10}, "rows": rows, "targets": [t]}
    )
    assert "3/10 (2 cut-in)" in text and "highway-env's own envs" in text
