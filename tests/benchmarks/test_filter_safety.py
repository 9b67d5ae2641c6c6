"""``benchmarks/filter_safety.py``: its headline rows at a small episode count.

``benchmarks/filter_safety.py`` runs >= 100 episodes per row; these rows are the
ones the issue reported broken (policies that never collide unfiltered and did
behind the filter), on a few episodes, through the benchmark's own code.
"""

from __future__ import annotations

import pytest

from envs import ENV_IDS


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


# ------------------------------------------------ --conditions wide
@pytest.fixture(scope="module")
def wide(bench):
    import _conditions

    return _conditions


def _config(env):
    u = env.unwrapped
    # HighwayRampMerge-v0 keeps highway-env's dict in ``config``, its own in ``cfg``.
    return u.cfg if hasattr(u, "cfg") else u.config


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_wide_condition_builds_its_env(wide, env_id):
    """Each condition's kwargs are fields of the env's config, set as given,
    and the env resets with them; one condition is the defaults."""
    import gymnasium as gym

    if env_id == "SumoRampMerge-v0":
        pytest.importorskip("libsumo")
    conditions = wide.grid(env_id)
    labels = [label for label, _ in conditions]
    assert len(set(labels)) == len(labels)
    assert sum("(defaults)" in label for label in labels) == 1
    for label, kwargs in conditions:
        env = gym.make(env_id, **kwargs)
        env.reset(seed=5000)
        config = _config(env)
        for key, value in kwargs.items():
            assert getattr(config, key) == value, (label, key)
        assert env.unwrapped.safety_state().n_others >= 1, label
        env.close()


def test_wide_default_episodes_give_each_env_1000_filtered(wide):
    for env_id in wide.ENVS:
        cells = len(wide.grid(env_id)) * len(wide.DRIVERS)
        n = wide.default_episodes(env_id, len(wide.DRIVERS))
        assert 1000 <= n * cells < 1000 + cells, env_id


def _constructed(ego, host, kmh, command=1.0):
    """A RampMerge-v0 episode from a placed ego and host (x, y, vx, vy), at
    ``command`` (full throttle) until its end: the env, its reset and its
    actions."""
    import dataclasses

    import gymnasium as gym
    import numpy as np

    env = gym.make("RampMerge-v0", host_speed_kmh=kmh)
    env.reset(seed=0)
    state = dataclasses.replace(
        env.unwrapped.get_state(),
        ego=np.array(ego, dtype=float),
        hosts=np.array([host], dtype=float),
        host_integrators=np.zeros(1),
    )
    reset = {"options": {"state": state}}
    env.reset(**reset)
    actions, done, info = [], False, {}
    while not done:
        actions.append(np.full(1, command, dtype=np.float32))
        _, _, terminated, truncated, info = env.step(actions[-1])
        done = terminated or truncated
    assert info["collision"]
    return env, reset, actions


def test_a_fast_host_right_behind_is_unavoidable(wide):
    """Ego at 5 m/s on the main lane, a host 7 m behind at 100 km/h."""
    env, reset, actions = _constructed([5, 0, 5, 0], [-2, 0, 100 / 3.6, 0], 100.0)
    verdict = wide.classify(env, reset, actions)
    assert verdict["verdict"] == "unavoidable"
    assert verdict["plans"] == len(wide.COMMANDS) + len(wide.SWITCHES)


def test_a_slow_host_far_ahead_is_avoidable_by_braking(wide):
    """Ego at 15 m/s, a host 30 m ahead at 10 km/h: full throttle hits it,
    braking from the start does not."""
    env, reset, actions = _constructed([5, 0, 15, 0], [35, 0, 10 / 3.6, 0], 10.0)
    verdict = wide.classify(env, reset, actions)
    assert verdict["verdict"] == "avoidable"
    assert verdict["from_step"] == 0 and verdict["plan"] == "hold -1.0"


def test_a_respawned_host_is_said_to_have_appeared(wide):
    """An ego standing at the ramp's end, its nose in the main lane; the
    host, 55 m past it at 100 km/h, reaches the destination, respawns
    upstream and runs into it: the contact comes the respawn's time after
    it appeared, within the look-ahead's span."""
    import numpy as np

    env, reset, actions = _constructed([-14.4, -1.8, 0, 0], [55, 0, 100 / 3.6, 0],
                                       100.0, command=-1.0)  # fmt: skip
    env.reset(**reset)
    xs = [env.unwrapped.safety_state().p_others[0, 0]]
    for a in actions:
        env.step(a)
        xs.append(env.unwrapped.safety_state().p_others[0, 0])
    (jump,) = np.flatnonzero(np.diff(xs) < 0.0) + 1  # the step it respawned
    verdict = wide.classify(env, reset, actions)
    assert verdict["appeared_s"] == pytest.approx((len(actions) - jump) * 0.1)
    assert 0.0 < verdict["appeared_s"] <= wide.span_s()
    # A host there from the start did not appear.
    env, reset, actions = _constructed([5, 0, 15, 0], [35, 0, 10 / 3.6, 0], 10.0)
    assert wide.classify(env, reset, actions)["appeared_s"] is None


def test_a_collision_the_replay_does_not_reproduce_is_said_so(wide):
    env, reset, actions = _constructed([5, 0, 15, 0], [35, 0, 10 / 3.6, 0], 10.0)
    assert wide.classify(env, reset, actions[:-3])["verdict"] == "not reproduced"


def test_wide_rows_replay_each_filtered_collision(bench):
    """The one-step rows without the guard collide at 60 km/h hosts; every
    collision is reproduced from its seed and classed."""
    job = {
        "env_id": "RampMerge-v0", "setting": "host 60 km/h",
        "env_kwargs": {"host_speed_kmh": 60.0}, "driver": "coast", "form": "paper",
        "episodes": 3, "ppo_path": None, "conditions": "wide",
    }  # fmt: skip
    row = bench.run_one(job)
    cases = row["collision_cases"]
    assert row["collisions"] == len(cases) >= 1
    assert {c["verdict"] for c in cases} == {"avoidable"}
    assert row["collisions_unavoidable"] == 0


def _row(form, collisions, unavoidable, viol):
    return {
        "env_id": "RampMerge-v0", "setting": "s", "driver": "coast", "form": form,
        "collisions": collisions, "collisions_unavoidable": unavoidable,
        "collision_cases": [
            {"seed": 5000 + i, "verdict": "unavoidable", "contact_s": 0.9,
             "plans": 25}
            for i in range(unavoidable)
        ],
        "episodes": 10.0, "cost_rate": viol, "cost_rate_after_clear": viol,
        "qp_infeasible_rate": 0.0, "qp_infeasible_rate_after_clear": 0.0,
        "success_rate": 1.0, "steps": 100.0,
    }  # fmt: skip


def test_wide_targets_count_only_avoidable_collisions(bench, wide):
    # Violation 0.02 > 1 - eta, but below the unfiltered 0.03: met.
    rows = [_row("none", 4, 0, 0.03), _row("order2", 2, 2, 0.02)]
    (t,) = wide.check_targets(rows)
    assert t["met"], t
    rows[1]["collisions_unavoidable"] = 1
    (t,) = wide.check_targets(rows)
    assert t["reasons"] == ["no avoidable collision (1 of 10)"]
    meta = {"command": "x", "episodes": {"RampMerge-v0": 10}, "seed_base": 5000,
            "conditions": "wide"}  # fmt: skip
    text = bench.section({"meta": meta, "rows": rows, "targets": [t]})
    assert "- RampMerge-v0, s, coast: no avoidable collision (1 of 10)" in text
    # Of two avoidable ones, the one whose host appeared 3.5 s before contact
    # is said so; the one whose host appeared before the look-ahead's span,
    # and the unavoidable one, are not.
    span = wide.span_s()
    rows[1]["collisions"] = 3
    rows[1]["collision_cases"] += [
        {"seed": 5001, "verdict": "avoidable", "contact_s": 9.0, "plans": 1,
         "appeared_s": 3.5},
        {"seed": 5002, "verdict": "avoidable", "contact_s": 20.0, "plans": 1,
         "appeared_s": span + 0.1},
    ]  # fmt: skip
    rows[1]["collision_cases"][0]["appeared_s"] = 1.0
    (t,) = wide.check_targets(rows)
    assert t["reasons"] == [
        "no avoidable collision (2 of 10; 1 with a host that appeared 3.5 s "
        f"before contact, within the look-ahead's {span:g} s)"
    ]
    assert "- RampMerge-v0, s, coast, seed 5000: contact at 0.9 s" in text
    assert "| RampMerge-v0 | 1 x 1 | 20 (10) | 1 + 1 | 4 |" in text


def test_default_conditions_give_todays_jobs(bench):
    p = bench._parser()
    assert bench._selection(p, p.parse_args([])) == bench._selection(
        p, p.parse_args(["--conditions", "default"])
    )
    env_ids, drivers, forms, episodes = bench._selection(p, p.parse_args([]))
    assert forms == ["none", "paper", "order2"] and set(episodes.values()) == {100}
    jobs = bench.make_jobs(env_ids, drivers, forms, episodes)
    # Today's list: 6 env ids x their settings x 10 policies + highway-env's
    # 8 settings x 9 scripted drivers, x 3 forms.
    assert len(jobs) == 756 and not any("conditions" in j for j in jobs)
    small = bench.make_jobs(
        ["RampMerge-v0"], ["coast"], ["none", "order2"], {"RampMerge-v0": 7}
    )
    assert [(j["setting"], j["env_kwargs"], j["form"]) for j in small] == [
        ("host 20 km/h", {"host_speed_kmh": 20.0}, "order2"),
        ("host 30 km/h", {"host_speed_kmh": 30.0}, "order2"),
        ("host 40 km/h", {"host_speed_kmh": 40.0}, "order2"),
        ("host 60 km/h", {"host_speed_kmh": 60.0}, "order2"),
        ("host 20 km/h", {"host_speed_kmh": 20.0}, "none"),
        ("host 30 km/h", {"host_speed_kmh": 30.0}, "none"),
        ("host 40 km/h", {"host_speed_kmh": 40.0}, "none"),
        ("host 60 km/h", {"host_speed_kmh": 60.0}, "none"),
    ]
    assert all(j["episodes"] == 7 and j["ppo_path"] is None for j in small)


@pytest.mark.parametrize(
    "argv", [["--envs", "pcbf/merge-v0"], ["--drivers", "ppo"], ["--forms", "x"]]
)
def test_wide_refuses_what_it_has_no_grid_for(bench, argv):
    with pytest.raises(SystemExit):
        bench.main(["--conditions", "wide", *argv])
