"""benchmarks/infeasible.py: the classes of an infeasible step, the rows it
takes, and its count against the wide run's own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcbf_filter import SafetyState
from pcbf_filter.errors import InvalidArgumentError


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("infeasible")


def _state(p_other, v_other, v_ego=(10.0, 0.0)):
    return SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=list(v_ego),
        p_others=[p_other],
        v_others=[v_other],
        action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, 0.0],
        action_low=[-1.0],
        action_high=[1.0],
        dt=0.1,
    )


def test_the_lateral_offset_is_the_distance_from_the_heading_line(bench):
    # A host 20 m behind in the next lane (3.5 m over), driving along +x:
    # its heading line passes the ego 3.5 m away, whatever its distance.
    assert bench.lateral_offset(_state([-20.0, 3.5], [25.0, 0.0]), 0) == 3.5
    # Driving at 30 degrees: |(p_e - p_o) x h_o| in closed form.
    h = np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    got = bench.lateral_offset(_state([-20.0, 3.5], list(20.0 * h)), 0)
    assert got == pytest.approx(abs(20.0 * h[1] - (-3.5) * h[0]))
    # A standing host: the ego's heading stands in for its own.
    assert bench.lateral_offset(_state([30.0, -6.0], [0.0, 0.0]), 0) == 6.0


def test_an_infeasible_step_is_classed_by_its_nearest_vehicle(bench):
    state = SafetyState(
        p_ego=[0.0, 0.0], v_ego=[0.2, 0.0], p_others=[[-5.0, 3.5], [40.0, 0.0]],
        v_others=[[25.0, 0.0], [25.0, 0.0]], action_matrix=[[4.5], [0.0]],
        action_offset=[-1.5, 0.0], action_low=[-1.0], action_high=[1.0], dt=0.1,
    )  # fmt: skip
    got = bench.classify_step(state, {"backup_margin": -2.0}, r_safe=8.0)
    assert got == {
        "lateral_m": 3.5,
        "beside": True,
        "unrecoverable": True,
        "standing": True,
    }
    got = bench.classify_step(state, {"backup_margin": 0.0}, r_safe=3.0)
    assert not got["beside"] and not got["unrecoverable"]


def _row(form, rate, setting="host 100 km/h"):
    return {"env_id": "RampMerge-v0", "setting": setting, "driver": "coast",
            "form": form, "qp_infeasible_rate_after_clear": rate}  # fmt: skip


def test_the_rows_are_the_wide_rows_over_the_target(bench):
    wide = {"rows": [_row("order2", 0.05), _row("none", 0.5), _row("order2", 0.01),
                     _row("order2", 0.02, "6 hosts")]}  # fmt: skip
    got = bench.missed_rows(wide)
    assert [(r["setting"], r["env_kwargs"]) for r in got] == [
        ("host 100 km/h", {"host_speed_kmh": 100.0}),
        ("6 hosts", {"n_hosts": 6}),
    ]


def test_its_infeasible_steps_are_the_wide_runs_own(bench, load_benchmark):
    """Two episodes of a crowded highway row: the steps it classes are the
    infeasible steps after the first clear one that the wide run's metrics
    count for the same seeds."""
    from envs.drivers import make_driver
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import _episodes
    from sb3_ext.experiments.train import make_env

    row = {"env_id": "HighwayRampMerge-v0", "setting": "6 hosts",
           "driver": "full_throttle", "env_kwargs": {"n_hosts": 6}}  # fmt: skip
    got = bench.measure(row, episodes=2)
    env = make_env(row["env_id"], env_kwargs=row["env_kwargs"], filtered=True)
    cfg = EvalConfig(episodes=2, seed_base=bench.SEED_BASE)
    stats, _ = _episodes(env, make_driver(row["driver"]), cfg, True)
    env.close()
    counted = sum(ep.infeasible - ep.initial_infeasible for ep in stats)
    assert got["infeasible"] == counted >= 1
    assert 0.0 <= got["beside_unrecoverable"] <= got["beside"] <= 1.0


def test_the_section_pools_the_rows(bench):
    rows = [
        {"env_id": "E", "setting": "s", "driver": "d", "episodes": 2, "steps": 100,
         "infeasible": 3, "beside": 1.0, "beside_unrecoverable": 2 / 3,
         "unrecoverable": 2 / 3, "standing": 0.0, "lateral_median_m": 4.0},
        {"env_id": "E", "setting": "t", "driver": "d", "episodes": 2, "steps": 100,
         "infeasible": 1, "beside": 0.0, "beside_unrecoverable": 0.0,
         "unrecoverable": 1.0, "standing": 1.0, "lateral_median_m": 9.0},
    ]  # fmt: skip
    text = bench.section({"meta": {"command": "x"}, "r_safe": 8.0, "rows": rows})
    # (3 + 0) / 4 beside, (2 + 0) / 4 beside with no recoverable action.
    assert "Pooled, 75% of the infeasible steps" in text
    assert "50% beside with no recoverable action" in text
    assert "| E | s | d | 3.00% | 100% | 67% | 67% | 0% | 4.0 |" in text
    head, rule = [line for line in text.splitlines() if line.startswith("|")][:2]
    assert head.count("|") == rule.count("|") == 10  # 9 columns


def test_bad_episodes_raise_naming_the_option(bench, tmp_path):
    with pytest.raises(InvalidArgumentError, match="--episodes"):
        bench.main(["--episodes", "0", "--out", str(tmp_path)])
    assert not list(tmp_path.iterdir())
