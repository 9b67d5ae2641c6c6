"""The filter-safety benchmark's headline rows at a small episode count.

``benchmarks/filter_safety.py`` runs >= 100 episodes per row; these rows are the
ones the issue reported broken (policies that never collide unfiltered and did
behind the filter), on a few episodes, through the benchmark's own code.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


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
    text = bench.markdown(rows, [t], {"command": "x", "episodes": 10, "date": "d",
                                      "wall_min": 0.1, "machine": "m"})  # fmt: skip
    assert "no: no collision" in text and "Targets met in 0 of 1 rows." in text


def test_highway_beside_replays_the_benchmark_episodes(bench, load_benchmark):
    beside = load_benchmark("highway_beside")
    # The filter before the hosts' unpredicted-acceleration bound, whose
    # misses these tools classify (with it, seeds 5000-5002 keep R_safe).
    old = {"host_accel_spread": 0.0}
    job = {
        "env_id": "HighwayRampMerge-v0",
        "setting": "hosts 22-28 m/s",
        "env_kwargs": old,
        "driver": "coast",
        "form": "order2",
        "episodes": 3,
        "ppo_path": None,
    }
    row = bench.run_one(job)
    n = beside.count(old, "coast", 3, beside=3.0)
    # The same episodes as the benchmark's row (seeds, filter, driver).
    assert n["steps"] == row["steps"]
    assert n["infeasible"] == round(row["qp_infeasible_rate"] * row["steps"])
    assert n["violation"] == round(row["cost_rate"] * row["steps"])
    assert n["infeasible"] > 0  # seeds 5000-5002 do have such steps to classify
    assert 0 <= n["infeasible_beside"] <= n["infeasible"]
    nowhere = beside.count(old, "coast", 3, beside=float("inf"))
    assert nowhere["infeasible_beside"] == nowhere["violation_beside"] == 0
    everywhere = beside.count(old, "coast", 3, beside=0.0)
    assert everywhere["infeasible_beside"] == everywhere["infeasible"]
    assert everywhere["violation_beside"] == everywhere["violation"]


def test_highway_oracle_drives_plans_on_copies_of_the_benchmark_episode(
    monkeypatch, load_benchmark
):
    """The oracle's filter count is the benchmark episode's (seed 5001, coast:
    4 steps inside R_safe), its best plan never does worse on them, and
    driving a plan from a copy is deterministic (the same count twice)."""
    oracle = load_benchmark("highway_oracle")
    monkeypatch.setattr(oracle, "LEVELS", (-1.0, 1.0))
    monkeypatch.setattr(oracle, "SWITCH_S", (1.0,))
    assert len(oracle.plans(0.2)) == 4
    # The filter before the hosts' unpredicted-acceleration bound (with it,
    # seed 5001 keeps R_safe: tests/envs/test_filter_hard_cases.py).
    job = {"kwargs": {"host_accel_spread": 0.0}, "driver": "coast", "leads": [1.0]}
    assert oracle.episode({**job, "seed": 5003}) is None  # kept R_safe throughout
    out = oracle.episode({**job, "seed": 5001})
    (lead,) = out["leads"]
    assert lead["filter_inside"] == 4 and out["first_inside_step"] == 38
    assert lead["best_inside"] is not None and lead["best_inside"] <= 4
    env = gym.make("HighwayRampMerge-v0").unwrapped
    env.reset(seed=5001)
    for _ in range(10):
        env.step(np.array([0.0], dtype=np.float32))
    a = oracle.drive(env, (-1.0, 5, 1.0))
    assert a == oracle.drive(env, (-1.0, 5, 1.0))
    assert a != oracle.drive(env, (1.0, 0, 1.0))
    env.close()


def test_filter_safety_compare_sets_a_variant_beside_the_default(load_benchmark):
    """A variant row that collides where the default filter did not loses its
    targets, and the table names the failed check."""
    import json

    cmp = load_benchmark("filter_safety_compare")
    rows = json.loads((ROOT / "benchmarks/results/filter_safety.json").read_text())
    key = ("HighwayRampMerge-v0", "hosts 22-28 m/s", "hold_speed")
    base = [r for r in rows["rows"] if (r["env_id"], r["setting"], r["driver"]) == key]
    assert sorted(r["form"] for r in base) == ["none", "order2", "paper"]
    default = next(r for r in base if r["form"] == "order2")
    assert default["collisions"] == 0
    variant = {**default, "form": "v", "collisions": 1, "collision_rate": 0.01}
    text = cmp.compare(base, [variant])
    assert "targets met 1 -> 0 of 1 rows" in text
    assert "| hosts 22-28 m/s | hold_speed | 0 -> 1 |" in text
    assert text.rstrip().endswith("yes / no | no collision |")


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


def test_training_overhead_breakdown_accounts_for_every_step(load_benchmark):
    """The breakdown times one look-ahead call per PPO step, sorts each into
    one outcome, and leaves the filter's own function in place afterwards."""
    import pcbf_filter.filter as filter_module

    bench = load_benchmark("training_overhead")
    before = filter_module.choose_action
    rows = bench.breakdown(steps=256, n_steps=64)
    assert filter_module.choose_action is before
    assert sum(r["steps"] for r in rows.values()) == 256
    assert sum(r["share_of_time"] for r in rows.values()) == pytest.approx(1.0)
    # A fresh PPO policy brakes on the ramp, far from the host: the broad
    # phase keeps most of its actions.
    assert rows["kept by the broad phase"]["share_of_steps"] > 0.5
    assert set(rows) <= {
        "kept by the broad phase",
        "kept by the samples",
        "replaced by a recoverable action",
        "no recoverable action (ranked)",
    }
