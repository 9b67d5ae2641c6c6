"""sb3_ext.experiments: metrics oracles, job list, aggregation, resume, backends."""

from __future__ import annotations

import json
import math
import os
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from gymnasium import spaces

from pcbf_filter import SafetyState
from pcbf_filter.errors import InvalidArgumentError
from sb3_ext.experiments import backends
from sb3_ext.experiments import compare as cmp
from sb3_ext.experiments import jobs as jobs_mod
from sb3_ext.experiments.compare import (
    ROW_FIELDS,
    WALL_TIME_FIELDS,
    CompareConfig,
    aggregate,
    build_jobs,
    format_table,
    run_compare,
)
from sb3_ext.experiments.config import EvalConfig, FilterSettings, TrainConfig
from sb3_ext.experiments.evaluate import METRICS, evaluate_agent

os.environ.setdefault("OMP_NUM_THREADS", "1")

TINY = {"n_steps": 64, "batch_size": 32, "n_epochs": 1}
TINY_SAPORM: dict[str, Any] = {}


class ScriptedMergeEnv(gym.Env):
    """Ego drives along x at a constant speed v0 in {1, 2} m/s (drawn at reset),
    ignoring the action; a host stands at x = 20 m. Step dt = 1 s, at most 12
    steps. merged once x >= 5 m, success when x >= 12 m without collision,
    collision (terminal) when the distance is < 2 m. Reward 1 per step.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-100.0, 100.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.v0 = 1.0
        self._x = 0.0
        self._k = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.v0 = float(self.np_random.integers(1, 3))
        self._x = 0.0
        self._k = 0
        return np.array([self._x, self.v0], dtype=np.float32), {}

    def step(self, action: Any):
        self._k += 1
        self._x += self.v0
        d = abs(20.0 - self._x)
        collision = d < 2.0
        info = {
            "cost": float(d < 8.0),
            "min_distance": d,
            "collision": collision,
            "merged": self._x >= 5.0,
            "is_success": self._x >= 12.0 and not collision,
        }
        obs = np.array([self._x, self.v0], dtype=np.float32)
        return obs, 1.0, collision, self._k >= 12, info

    def safety_state(self) -> SafetyState:
        return SafetyState(
            p_ego=np.array([self._x, 0.0]),
            v_ego=np.array([self.v0, 0.0]),
            p_others=np.array([[20.0, 0.0]]),
            v_others=np.zeros((1, 2)),
            action_matrix=np.array([[1.0], [0.0]]),
            action_offset=np.zeros(2),
            action_low=np.array([-1.0]),
            action_high=np.array([1.0]),
            dt=1.0,
        )


if "ScriptedMergeTest-v0" not in gym.registry:
    gym.register("ScriptedMergeTest-v0", entry_point=ScriptedMergeEnv)


class ConstantPolicy:
    def predict(self, obs: Any, deterministic: bool = True):
        return np.array([0.0], dtype=np.float32), None


# Hand-derived per-episode values of ScriptedMergeEnv for v0 = 1 and v0 = 2:
# v0=1: x = 1..12, d = 19..8 (never < 8), merged from step 5, success at 12.
# v0=2: x = 2..20, d = 18..0, cost at d in {6,4,2,0}, collision at step 10,
#       merged from step 3 (x = 6), no success.
ORACLE = {
    1.0: {
        "ret": 12,
        "steps": 12,
        "cost": 0,
        "coll": 0,
        "succ": 1,
        "ttm": 5.0,
        "dmin": 8.0,
    },
    2.0: {
        "ret": 10,
        "steps": 10,
        "cost": 4,
        "coll": 1,
        "succ": 0,
        "ttm": 3.0,
        "dmin": 0.0,
    },
}


def test_metrics_match_hand_derived_oracle() -> None:
    cfg = EvalConfig(episodes=6, seed_base=10_000, record_episodes=2)
    probe = ScriptedMergeEnv()
    v0s = []
    for i in range(cfg.episodes):
        probe.reset(seed=cfg.seed_base + i)
        v0s.append(probe.v0)
    assert set(v0s) == {1.0, 2.0}, "seed base must exercise both episode kinds"
    ep = [ORACLE[v] for v in v0s]
    steps = sum(e["steps"] for e in ep)
    res = evaluate_agent(ConstantPolicy(), "ScriptedMergeTest-v0", eval_config=cfg)
    m = res.metrics
    assert m["mean_return"] == pytest.approx(np.mean([e["ret"] for e in ep]))
    assert m["collision_rate"] == pytest.approx(np.mean([e["coll"] for e in ep]))
    assert m["cost_rate"] == pytest.approx(sum(e["cost"] for e in ep) / steps)
    assert m["min_distance"] == pytest.approx(min(e["dmin"] for e in ep))
    assert m["success_rate"] == pytest.approx(np.mean([e["succ"] for e in ep]))
    assert m["time_to_merge_s"] == pytest.approx(np.mean([e["ttm"] for e in ep]))
    speed = sum(v * ORACLE[v]["steps"] for v in v0s) / steps
    assert m["mean_speed"] == pytest.approx(speed)
    assert m["steps"] == steps
    # Unfiltered: there is no filter, so its rates are missing, not zero.
    assert math.isnan(m["intervention_rate"]) and math.isnan(m["qp_infeasible_rate"])
    assert len(res.traces) == 2
    tr = res.traces[0]
    assert len(tr["t"]) == ORACLE[v0s[0]]["steps"]
    assert tr["t"][0] == pytest.approx(1.0)
    assert tr["gap"][0] == pytest.approx(20.0 - v0s[0])
    assert tr["nominal"] == tr["action"]


def test_filtered_evaluation_counts_interventions() -> None:
    """Through the wrapper the rates become fractions in [0, 1]; the filter
    intervenes on some step here since the host is approached head-on."""
    cfg = EvalConfig(episodes=2, seed_base=10_000)
    fs = FilterSettings(dt=1.0)
    res = evaluate_agent(
        ConstantPolicy(),
        "ScriptedMergeTest-v0",
        filtered=True,
        filter_settings=fs,
        eval_config=cfg,
    )
    m = res.metrics
    assert 0.0 < m["intervention_rate"] <= 1.0
    assert 0.0 <= m["qp_infeasible_rate"] <= m["intervention_rate"]
    tr = res.traces[0]
    changed = [n != a for n, a in zip(tr["nominal"], tr["action"], strict=True)]
    assert sum(changed) == sum(tr["intervened"])


def test_aggregate_mean_std_ci_skips_nan() -> None:
    rows = pd.DataFrame(
        [
            {"algo": "ppo", "filter": False, "seed": s, **dict.fromkeys(METRICS, v)}
            for s, v in ((0, 1.0), (1, 3.0), (2, 5.0))
        ]
        + [
            {"algo": "ppo", "filter": True, "seed": 0, **dict.fromkeys(METRICS, 2.0)},
            {
                "algo": "ppo",
                "filter": True,
                "seed": 1,
                **dict.fromkeys(METRICS, np.nan),
            },
        ]
    )
    for c in WALL_TIME_FIELDS:
        rows[c] = 1.0
    s = aggregate(rows)
    assert s.loc[("ppo", False), "mean_return_mean"] == pytest.approx(3.0)
    assert s.loc[("ppo", False), "mean_return_std"] == pytest.approx(2.0)  # ddof=1
    assert s.loc[("ppo", True), "seeds"] == 2
    assert s.loc[("ppo", True), "mean_return_n"] == 1
    assert s.loc[("ppo", True), "mean_return_mean"] == pytest.approx(2.0)
    # 95 % half-width over 3 seeds: t_{0.975, 2} * 2 / sqrt(3) = 4.303 * 1.155.
    assert s.loc[("ppo", False), "mean_return_ci95"] == pytest.approx(4.968, abs=1e-3)
    assert math.isnan(s.loc[("ppo", True), "mean_return_ci95"])
    table = format_table(s)
    assert "3.00 ± 4.97" in table
    assert "2.00 (n=1)" in table  # one of the two filtered seeds has values
    assert table.count("\n") == 3  # header, rule, two rows


def test_build_jobs_saporm_trained_once_per_seed() -> None:
    cfg = CompareConfig(algos=("ppo", "saporm"), seeds=(0, 1), timesteps=64)
    jobs = build_jobs(cfg)
    names = [j.name for j in jobs]
    assert len(set(names)) == len(names) == 2 * 2 + 2
    sap = [j for j in jobs if j.train.algo == "saporm"]
    assert all(
        j.eval_filters == (False, True) and not j.train.train_filtered for j in sap
    )
    ppo = [j for j in jobs if j.train.algo == "ppo"]
    assert sorted((j.train.filter, j.train.seed) for j in ppo) == [
        (False, 0),
        (False, 1),
        (True, 0),
        (True, 1),
    ]
    assert all(j.eval_filters == (j.train.filter,) for j in ppo)
    # Every job evaluates on the same shared episode seeds.
    assert len({j.eval_config for j in jobs}) == 1


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"algo": "dqn"}, "algo"),
        ({"algo": "ppo", "seed": -1}, "seed"),
        ({"algo": "ppo", "timesteps": 0}, "timesteps"),
        ({"algo": "ppo", "env_id": "NoSuchEnv-v9"}, None),
    ],
)
def test_train_config_rejects_bad_values(
    kwargs: dict[str, Any], argument: str | None
) -> None:
    if argument is None:
        with pytest.raises(InvalidArgumentError, match="env"):
            CompareConfig(env_id=kwargs["env_id"], algos=("ppo",), seeds=(0,))
        return
    with pytest.raises(InvalidArgumentError, match=argument):
        TrainConfig(**kwargs)


def test_config_round_trip_and_misspelt_key() -> None:
    cfg = TrainConfig(algo="PPO", filter=True, seed=3, policy_kwargs={"net_arch": [16]})
    assert cfg.algo == "ppo"
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    d = cfg.to_dict()
    d["timestep"] = 5
    with pytest.raises(InvalidArgumentError, match="timestep"):
        TrainConfig.from_dict(d)
    with pytest.raises(InvalidArgumentError, match="alpah"):
        FilterSettings.from_dict({"alpah": 1.0})


def _tiny_compare(algos=("ppo",), seeds=(0,)) -> CompareConfig:
    return CompareConfig(
        env_id="RampMerge-v0",
        algos=algos,
        seeds=seeds,
        timesteps=128,
        eval_config=EvalConfig(episodes=1),
        env_kwargs={"max_episode_steps": 40},
        algo_kwargs={"ppo": TINY},
        policy_kwargs={"net_arch": [16]},
    )


def _without_wall(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=list(WALL_TIME_FIELDS)).reset_index(drop=True)


def test_seeded_run_job_is_reproducible() -> None:
    job = build_jobs(_tiny_compare())[0]
    a = cmp.run_job(job.to_dict())
    b = cmp.run_job(job.to_dict())
    pd.testing.assert_frame_equal(
        _without_wall(pd.DataFrame(a["rows"])), _without_wall(pd.DataFrame(b["rows"]))
    )
    assert a["traces"] == b["traces"]
    other = build_jobs(_tiny_compare(seeds=(1,)))[0]
    c = cmp.run_job(other.to_dict())
    assert c["traces"] != a["traces"]


class _Interrupted(Exception):
    """Stands in for Ctrl-C (pytest reserves KeyboardInterrupt for itself)."""


def test_resume_skips_finished_runs_and_interrupt_keeps_them(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = _tiny_compare(seeds=(0, 1))
    calls: list[str] = []
    interrupt_at = [3]
    real = cmp.run_job

    def counting(
        job_dict: dict[str, Any], tb: str | None = None, progress: Any = None
    ) -> dict[str, Any]:
        calls.append(job_dict["name"])
        if len(calls) == interrupt_at[0]:
            raise _Interrupted
        return real(job_dict, tb, progress)

    monkeypatch.setattr(cmp, "run_job", counting)
    with pytest.raises(_Interrupted):
        run_compare(cfg, tmp_path, plots=False, tensorboard=False)
    runs = tmp_path / "runs"
    done = sorted(p.name for p in runs.glob("*.json"))
    assert done == sorted(f"{n}.json" for n in calls[:2])
    mtimes = {p: p.stat().st_mtime_ns for p in runs.glob("*.json")}

    interrupt_at[0] = -1
    calls.clear()
    res = run_compare(cfg, tmp_path, plots=False, tensorboard=False)
    assert len(calls) == 2 and not set(calls) & {n[:-5] for n in done}
    assert set(res.computed) == set(calls)
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
    assert list(res.rows.columns) == list(ROW_FIELDS)
    assert len(res.rows) == 4

    # A third run recomputes nothing; a changed config recomputes everything.
    calls.clear()
    again = run_compare(cfg, tmp_path, plots=False, tensorboard=False)
    assert calls == [] and again.computed == ()
    pd.testing.assert_frame_equal(_without_wall(again.rows), _without_wall(res.rows))
    changed = CompareConfig(**{**cfg.__dict__, "timesteps": 64})
    calls.clear()
    run_compare(changed, tmp_path, plots=False, tensorboard=False)
    assert len(calls) == 4


def _strict_json(path: Any) -> Any:
    def reject(token: str) -> None:
        raise ValueError(f"{path}: not JSON ({token})")

    return json.loads(path.read_text(), parse_constant=reject)


def test_process_pool_matches_in_process(tmp_path: Any) -> None:
    cfg = _tiny_compare(seeds=(0,))
    one = run_compare(cfg, tmp_path / "a", jobs=1, plots=False, tensorboard=False)
    seen: dict[str, str] = {}
    two = run_compare(
        cfg,
        tmp_path / "b",
        jobs=2,
        plots=False,
        tensorboard=False,
        on_progress=lambda name, steps, total: seen.update({name: f"{steps}/{total}"}),
    )
    pd.testing.assert_frame_equal(_without_wall(one.rows), _without_wall(two.rows))
    # workers report their training progress through files, removed at the end
    assert seen == {j.name: "128/128" for j in build_jobs(cfg)}
    assert not list((tmp_path / "b" / "runs").glob(".*"))
    # results: normal file modes (umask), strict JSON (NaN as null)
    mask = os.umask(0)
    os.umask(mask)
    b = tmp_path / "b"
    for path in [b / "results.csv", b / "results.md", *(b / "runs").rglob("*.*")]:
        assert path.stat().st_mode & 0o777 == 0o666 & ~mask, path
        if path.suffix == ".json":
            _strict_json(path)
    stored = _strict_json(b / "runs" / "ppo_unfiltered_s0.json")
    assert stored["rows"][0]["intervention_rate"] is None
    # and a resumed comparison reads the nulls back as NaN
    again = run_compare(cfg, b, plots=False, tensorboard=False)
    assert again.computed == ()
    pd.testing.assert_frame_equal(_without_wall(again.rows), _without_wall(two.rows))


def test_ray_backend_matches_local(tmp_path: Any) -> None:
    pytest.importorskip("ray")
    cfg = _tiny_compare(seeds=(0,))
    local = run_compare(cfg, tmp_path / "local", jobs=1, plots=False, tensorboard=False)
    ray_res = run_compare(
        cfg, tmp_path / "ray", jobs=2, backend="ray", plots=False, tensorboard=False
    )
    assert len(ray_res.rows) == 2
    pd.testing.assert_frame_equal(
        _without_wall(local.rows), _without_wall(ray_res.rows)
    )


def test_run_compare_rejects_bad_arguments(tmp_path: Any) -> None:
    cfg = _tiny_compare()
    with pytest.raises(InvalidArgumentError, match="backend"):
        run_compare(cfg, tmp_path, backend="slurm")
    with pytest.raises(InvalidArgumentError, match="jobs"):
        run_compare(cfg, tmp_path, jobs=0)
    with pytest.raises(InvalidArgumentError, match="ray_address"):
        run_compare(cfg, tmp_path, ray_address="127.0.0.1:6379")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="out"):
        run_compare(cfg, blocker / "sub")
    with pytest.raises(InvalidArgumentError, match="algo_kwargs"):
        CompareConfig(algos=("ppo",), seeds=(0,), algo_kwargs={"sac": {}})
    with pytest.raises(InvalidArgumentError, match="seeds"):
        CompareConfig(algos=("ppo",), seeds=(0, 0))


def test_merge_order_reads_gap_sign_at_first_merged_step() -> None:
    from sb3_ext.experiments.plots import merge_order

    behind = {"merged": [False, True, True], "gap": [-3.0, 4.0, -1.0]}
    ahead = {"merged": [False, False, True], "gap": [5.0, 2.0, -0.5]}
    never = {"merged": [False, False], "gap": [1.0, 2.0]}
    assert merge_order(behind) == "behind"
    assert merge_order(ahead) == "ahead"
    assert merge_order(never) == "no merge"


def test_ngsim_plots_write_dataset_and_policy_figures(tmp_path: Any) -> None:
    from sb3_ext.experiments.plots import ngsim_plots

    try:
        gym.make("NGSIMMerge-v0").close()
    except (ImportError, FileNotFoundError, ValueError) as exc:
        pytest.skip(f"NGSIM env unavailable: {exc}")
    written = ngsim_plots(tmp_path, ConstantPolicy(), episodes=(0,))
    assert set(written) == {"ngsim_dataset.png", "ngsim_policy_0.png"}
    for path in written.values():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- hardening


def test_interrupted_process_pool_reraises_the_interrupt(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Ctrl-C while waiting on a pool: the interrupt itself comes out (not an
    AttributeError from the cleanup) and the workers are stopped."""
    import concurrent.futures

    pools: list[Any] = []
    procs: list[Any] = []

    class RecordingPool(concurrent.futures.ProcessPoolExecutor):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            pools.append(self)

    def interrupted_wait(*args: Any, **kwargs: Any) -> Any:
        procs.extend(pools[0]._processes.values())
        raise _Interrupted

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", RecordingPool)
    monkeypatch.setattr(concurrent.futures, "wait", interrupted_wait)
    jobs = build_jobs(_tiny_compare(seeds=(0, 1)))
    with pytest.raises(_Interrupted):
        backends.run_local(cmp.run_job, jobs, 2, None, lambda r: None)
    assert procs and all(not p.is_alive() for p in procs)


def test_progress_is_reported_while_a_job_trains(tmp_path: Any) -> None:
    events: list[tuple[str, ...]] = []
    run_compare(
        _tiny_compare(),
        tmp_path,
        plots=False,
        tensorboard=False,
        on_progress=lambda name, steps, total: events.append(
            ("step", name, f"{steps}/{total}")
        ),
        on_job_done=lambda name, resumed: events.append(("done", name)),
    )
    first_done = events.index(next(e for e in events if e[0] == "done"))
    before = events[:first_done]
    assert any(e[0] == "step" and e[2] != "128/128" for e in before), events
    assert ("step", events[first_done][1], "128/128") in before


def test_cost_monitor_logs_the_episode_cost_sum(tmp_path: Any) -> None:
    from stable_baselines3.common.monitor import load_results

    from sb3_ext.experiments.train import CostMonitor

    env = CostMonitor(ScriptedMergeEnv(), str(tmp_path))
    for seed in range(10_000, 10_004):
        env.reset(seed=seed)
        v0, step_costs, done = env.unwrapped.v0, [], False
        while not done:
            _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
            step_costs.append(info["cost"])
            done = term or trunc
        assert info["episode"]["cost"] == ORACLE[v0]["cost"] == sum(step_costs)
        assert info["cost"] in (0.0, 1.0)  # the last step's own cost is kept
    env.close()
    df = load_results(str(tmp_path))
    assert "cost" in df.columns and len(df) == 4
    assert set(df["cost"]) <= {0.0, 4.0}


def test_train_writes_a_monitor_log_with_episode_costs(tmp_path: Any) -> None:
    from stable_baselines3.common.monitor import load_results

    from sb3_ext.experiments.train import train

    cfg = TrainConfig(
        algo="ppo",
        env_id="ScriptedMergeTest-v0",
        timesteps=64,
        algo_kwargs=TINY,
        policy_kwargs={"net_arch": [8]},
    )
    res = train(cfg, tmp_path)
    mon = load_results(str(tmp_path))
    log = pd.read_csv(tmp_path / "episodes.csv")
    assert len(mon) == len(log) == len(res.episodes) > 0
    np.testing.assert_array_equal(mon["cost"].to_numpy(), log["cost"].to_numpy())
    assert log["cost"].max() == 4.0


def test_evaluate_agent_no_longer_shadows_sb3() -> None:
    from sb3_ext.experiments import evaluate as ev_mod

    assert "evaluate_agent" in ev_mod.__all__
    assert "evaluate_policy" not in ev_mod.__all__
    with pytest.warns(DeprecationWarning, match="evaluate_agent"):
        old = ev_mod.evaluate_policy
    assert old is evaluate_agent


def test_progress_reporter_survives_and_stops_after_a_failed_write(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "job.progress"
    report = jobs_mod._progress_reporter(str(path))
    report(1, 10)
    assert json.loads(path.read_text()) == {"steps": 1, "total": 10}
    calls = []

    def failing(*args: Any, **kwargs: Any) -> None:
        calls.append(args)
        raise OSError("disk full")

    monkeypatch.setattr(jobs_mod, "atomic_write", failing)
    report(2, 10)  # no exception: progress never fails a job
    report(3, 10)
    assert len(calls) == 1  # quiet after the first failure, no retry per call
    assert json.loads(path.read_text()) == {"steps": 1, "total": 10}


def test_saporm_filter_kwargs_are_not_overridden_by_default_settings() -> None:
    """``algo_kwargs={"filter_kwargs": {"r_safe": 10}}`` trains SAPORM on 10 m
    rows (the filter settings' default 8 m used to be passed as SAPORM's
    ``r_safe`` keyword too, which SAPORM rejects as given both ways); an
    explicit filter setting that disagrees is an error naming the field."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    import envs  # noqa: F401  (registers RampMerge-v0)
    from sb3_ext.experiments.train import _build_model

    venv = DummyVecEnv([lambda: gym.make("RampMerge-v0")])
    kw = {"n_steps": 64, "batch_size": 32, "filter_kwargs": {"r_safe": 10.0}}

    def build(settings: FilterSettings) -> Any:
        cfg = TrainConfig(
            algo="saporm",
            algo_kwargs=kw,
            policy_kwargs={"net_arch": [8]},
            filter_settings=settings,
        )
        return _build_model(cfg, venv, None, 0)

    assert build(FilterSettings()).filter_config.r_safe == 10.0
    model = build(FilterSettings(r_safe=10.0, eta=0.95))
    assert model.filter_config.r_safe == 10.0 and model.filter_config.eta == 0.95
    with pytest.raises(InvalidArgumentError) as info:
        build(FilterSettings(r_safe=9.0))
    assert info.value.argument == "r_safe"
    venv.close()


def test_policy_kwargs_merge_with_algo_kwargs_policy_kwargs() -> None:
    """``--net-arch`` (``TrainConfig.policy_kwargs``) beside ``algo_kwargs``'
    own ``policy_kwargs`` keeps both (it used to replace them, dropping
    ``log_std_init`` silently); the same key with two values is an error."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    import envs  # noqa: F401  (registers RampMerge-v0)
    from sb3_ext.experiments.train import _build_model

    venv = DummyVecEnv([lambda: gym.make("RampMerge-v0")])
    own = {"n_steps": 64, "batch_size": 32, "policy_kwargs": {"log_std_init": -1.0}}
    cfg = TrainConfig(algo="ppo", algo_kwargs=own, policy_kwargs={"net_arch": [8]})
    model = _build_model(cfg, venv, None, 0)
    assert np.allclose(model.policy.log_std.detach().numpy(), -1.0)
    assert model.policy.net_arch == [8]
    clash = {**own, "policy_kwargs": {"net_arch": [4]}}
    with pytest.raises(InvalidArgumentError) as info:
        _build_model(
            TrainConfig(algo="ppo", algo_kwargs=clash, policy_kwargs={"net_arch": [8]}),
            venv,
            None,
            0,
        )
    assert info.value.argument == "policy_kwargs"
    venv.close()
