"""``benchmarks/falsify.py``: the search runs and replays, its host
perturbation stays within the bounds the filter is told, bad options raise."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pcbf_filter.errors import InvalidArgumentError

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "falsify.py"


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("falsify")


@pytest.fixture(scope="module")
def tiny_run(bench, tmp_path_factory):
    """A run of one generation of 5 on RampMerge-v0, within the assumptions:
    its folder, its JSON and what it printed."""
    out = tmp_path_factory.mktemp("falsify")
    args = ["--budget", "5", "--envs", "RampMerge-v0", "--modes", "within"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert bench.main([*args, "--out", str(out)]) == 0
    return out, json.loads((out / "falsify.json").read_text()), printed.getvalue()


def test_the_run_writes_its_json_and_prints_its_section(bench, tiny_run):
    _, data, printed = tiny_run
    assert data["meta"]["command"].startswith("python benchmarks/falsify.py")
    assert data["meta"]["code"] == bench.code_version() != ""
    (run,) = data["runs"]
    assert (run["env_id"], run["mode"], run["evaluations"]) == (
        "RampMerge-v0",
        "within",
        5,
    )
    best = run["best"]
    assert best["steps"] > 0 and best["min_distance_m"] > 0.0
    assert best["noise_max"] <= best["noise_bound"] + 1e-12
    assert best["accel_applied"] == [0.0, 0.0]  # RampMerge declares no spread
    text = bench.section(data)
    assert printed == text + "\n" and "| RampMerge-v0 | within |" in text
    assert f"| {best['min_gap_m']:.2f} | {best['min_distance_m']:.2f} |" in text


def test_the_best_vector_replays_to_the_recorded_objective(bench, tiny_run):
    out, data, _ = tiny_run
    (run,) = data["runs"]
    assert run["best"]["objective"] == run["objective"]
    # From the JSON, in a fresh space: bit for bit.
    sp = bench.space("RampMerge-v0", "within")
    again = bench.episode(sp, run["x"], run["seed"], filtered=True)
    assert again == run["best"]
    text = bench.replay(out / "falsify.json", ["RampMerge-v0"], ["within"])
    assert "gave objective" not in text and "| RampMerge-v0 | within |" in text


def test_jobs_do_not_change_the_search(bench):
    one = bench.falsify("RampMerge-v0", "outside", 10, 3, jobs=1)
    two = bench.falsify("RampMerge-v0", "outside", 10, 3, jobs=2)
    assert one["x"] == two["x"] and one["objective"] == two["objective"]
    assert one["evaluations"] == 10


def _runs_within(bounds, u):
    """Whether every run of n <= window draws of ``u`` sums to <= radius sqrt(n)."""
    prefix = np.concatenate([np.zeros((1, 2)), np.cumsum(u, axis=0)])
    for n in range(1, bounds.window + 1):
        sums = np.linalg.norm(prefix[n:] - prefix[:-n], axis=1)
        if (sums > bounds.radius * np.sqrt(n) + 1e-9).any():
            return False
    return True


def test_envelope_bounds_every_run_and_keeps_draws_that_fit(bench):
    rng = np.random.default_rng(0)
    u = rng.normal(size=(120, 2)) * 3.0 + 1.0  # biased: long runs would drift
    out = bench.envelope(u, 2.0, 40)
    bounds = bench.Bounds(
        2.0, 40, (0.0, 0.0), True, np.eye(2)[None], np.zeros((1, 2)), 0.1
    )
    assert _runs_within(bounds, out) and not _runs_within(bounds, u)
    # Each draw is shrunk along itself, never turned.
    cross = out[:, 0] * u[:, 1] - out[:, 1] * u[:, 0]
    assert np.allclose(cross, 0.0) and (np.einsum("ij,ij->i", out, u) >= 0).all()
    small = np.full((50, 2), 0.01)
    np.testing.assert_array_equal(bench.envelope(small, 2.0, 40), small)


def test_needed_spread_measures_against_the_lookaheads_prediction(bench):
    dt, t = 0.1, np.arange(100) * 0.1
    along = np.stack([np.ones(100), np.zeros(100)], axis=1)
    # Reported 0, realised 1 m/s^2: the spread it needed is 1.
    v = (10.0 + t)[:, None] * along
    assert bench.needed_spread(v, 0.0 * along, dt, 60) == pytest.approx([1.0, 0.0])
    # Reported -2 and kept at it beyond the prediction's 1 s hold: harder
    # braking, -2 (6 - 1) / 6 at the horizon; nothing faster.
    v = np.maximum(20.0 - 2.0 * t, 0.0)[:, None] * along
    faster, braking = bench.needed_spread(v, -2.0 * along, dt, 60)
    assert faster == pytest.approx(0.0, abs=1e-12)
    assert braking == pytest.approx(-2.0 * 5.0 / 6.0)


def _vector(sp, fill):
    """``sp``'s vector with each block at ``fill[name]`` (a number or an
    array of the block's size), random actions elsewhere."""
    rng = np.random.default_rng(1)
    parts = []
    for name, n, lo, hi in sp.blocks:
        parts.append(
            np.broadcast_to(fill[name], n) if name in fill else rng.uniform(lo, hi, n)
        )
    return np.concatenate(parts)


def test_highway_hosts_stay_within_the_declared_spread_and_speeds(bench):
    sp = bench.space("HighwayRampMerge-v0", "within")
    noise = np.tile([1.0, -1.0], sp.split(np.zeros(len(sp.bounds)))["noise"].size // 2)
    x = _vector(sp, {"accel": 1.0, "noise": noise, "action": -0.2})
    env, hosts = bench.make(sp, x)
    env.reset(seed=0)
    base = env.unwrapped
    spread = base.safety_state().accel_spread
    assert spread > 0.0 and hosts.bounds.accel == (0.0, spread)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.array([-0.2], np.float32))
        done = terminated or truncated
        if done:
            break
        a = hosts.applied[-1]
        assert (a >= 0.0).all() and (a <= spread).all()
        state = base.safety_state()
        speed = np.linalg.norm(state.v_others, axis=1)
        assert (speed[a > 0] <= state.others_speed_max[a > 0] + 1e-9).all()
    applied = np.array(hosts.applied)
    assert applied.max() > 0.5 * spread  # the plan asked for the whole spread
    # Noise at its bound: each draw z, every run within z sqrt(n).
    norms = np.linalg.norm(hosts.noise, axis=-1)
    assert norms.max() == pytest.approx(hosts.bounds.radius)
    assert all(_runs_within(hosts.bounds, u) for u in hosts.noise)
    env.close()


def test_ramp_hosts_get_their_noise_through_the_buffer_and_no_acceleration(bench):
    sp = bench.space("RampMergeMulti-v0", "within")
    assert "accel" not in sp.split(np.zeros(len(sp.bounds)))  # spread 0: none
    x = _vector(sp, {"noise": 1.0, "ego_s": 5.0, "host_t": 0.5, "contested": 0.5})
    env, hosts = bench.make(sp, x)
    env.reset(seed=4)
    snap = env.unwrapped.get_state()
    b = hosts.bounds
    eps = b.mean[:, None] + np.einsum("kab,ktb->kta", b.root, hosts.noise)
    np.testing.assert_allclose(
        snap.noise[:300, 2:],
        eps.transpose(1, 0, 2).reshape(300, -1),
        rtol=0,
        atol=1e-15,
    )
    np.testing.assert_allclose(snap.ego[:2], env.unwrapped.geometry.point(5.0)[:2])
    assert np.linalg.norm(hosts.noise, axis=-1).max() <= b.radius + 1e-12
    for _ in range(20):
        env.step(np.array([1.0], np.float32))
    assert not np.array(hosts.applied).any()
    env.close()


def test_every_searched_ramp_start_is_one_the_env_could_draw(bench):
    """The box's corners (each host's position is monotone in each start
    parameter): hosts clear of the ego by r_safe + 4 m; one beyond the
    destination is respawned by the env's first step."""
    import itertools

    sp = bench.space("RampMergeMulti-v0", "within")
    ranges = {name: (lo, hi) for name, _, lo, hi in sp.blocks}
    names = ["ego_s", "ego_v", "host_t", "contested", "gaps"]
    for kmh in bench.RAMP_HOST_KMH:
        env, _ = bench.make(sp, _vector(sp, {"host_kmh": kmh}))
        base = env.unwrapped
        for corner in itertools.product(*(ranges[n] for n in names)):
            p = dict(zip(names, corner, strict=True))
            p["contested"] = min(p["contested"], 2.999)
            parts = {n: np.full(2 if n == "gaps" else 1, v) for n, v in p.items()}
            ego, hosts = bench.ramp_start(base, parts)
            dist = np.hypot(*(hosts[:, :2] - ego[:2]).T)
            assert (dist > base.config.r_safe + 4.0).all()
        env.close()
    # The earliest arrival at 20 km/h with the last host contested.
    x = _vector(sp, {"host_kmh": 20.0, "ego_s": 10.0, "ego_v": 12.0, "host_t": 0.0})
    parts = sp.split(x)
    parts.update(contested=np.array([2.5]), gaps=np.full(2, 40.0))
    env, hosts = bench.make(sp, np.concatenate(list(parts.values())))
    env.reset(seed=0)
    base = env.unwrapped
    assert base.get_state().hosts[0, 0] > base.geometry.x_dest
    close = bench.Closeness(base.safety_state(), track=True)
    _, _, _, _, info = env.step(np.array([0.0], np.float32))
    assert (base.get_state().hosts[:, 0] < base.geometry.x_dest).all()
    close.add(base.safety_state(), info)
    assert close.respawn_step.tolist() == [1, -np.inf, -np.inf]
    env.close()


def test_outside_allows_more_than_within(bench):
    within = bench.space("RampMerge-v0", "within")
    outside = bench.space("RampMerge-v0", "outside")
    assert "accel" in outside.split(np.zeros(len(outside.bounds)))
    x = _vector(outside, {"noise": 1.0, "accel": 0.0})
    env, hosts = bench.make(outside, x)
    env.reset(seed=0)
    wide = hosts.bounds
    env.step(np.array([0.0], np.float32))
    assert hosts.applied[-1].tolist() == [-bench.OUTSIDE_ACCEL]
    env.close()
    env, hosts = bench.make(within, x[: len(within.bounds)])
    env.reset(seed=0)
    assert wide.radius == pytest.approx(2 * hosts.bounds.radius)
    assert np.linalg.norm(hosts.noise, axis=-1).max() <= hosts.bounds.radius + 1e-12
    env.close()


def test_sumo_runs_its_own_drivers_and_outside_declares_half_their_spread(bench):
    pytest.importorskip("sumo", reason="needs the extra pcbf-sb3[sumo]")
    from envs.sumo.config import MEASURED_ACCEL_SPREAD

    spreads = []
    for mode in bench.MODES:
        sp = bench.space("SumoRampMerge-v0", mode)
        assert [b[0] for b in sp.blocks] == [
            "action", "ego_s", "ego_v", "flow_scale", "warmup", "traffic"
        ]  # fmt: skip
        out = bench.episode(sp, _vector(sp, {"action": 0.3}), 0, filtered=True)
        assert out["steps"] > 0 and out["closest_respawned"] is None
        spreads.append(out["declared_spread"])
    assert spreads == [
        MEASURED_ACCEL_SPREAD["Krauss"],
        MEASURED_ACCEL_SPREAD["Krauss"] / 2,
    ]


def test_a_collision_within_the_assumptions_is_reported_with_its_replay(bench):
    best = {
        "rejected": False, "objective": -0.3, "min_gap_m": -0.3, "min_distance_m": 4.1,
        "inside_steps": 12, "collision": True, "steps": 80, "closest_step": 80,
        "closest_respawned": False, "closest_host_spread": [0.4, -0.1],
        "closest_host_over_cap": 0.0, "declared_spread": 0.5, "noise_bound": 2.33,
        "accel_bound": [0.0, 0.0], "noise_max": 2.0, "accel_applied": [0.0, 0.0],
    }  # fmt: skip
    run = {
        "env_id": "RampMergeMulti-v0", "mode": "within", "evaluations": 50,
        "objective": -0.3, "wall_s": 3.0, "cpu_s": 2.0, "best": best,
        "unfiltered": {**best, "collision": True},
    }  # fmt: skip
    result = {"meta": {"command": "python benchmarks/falsify.py", "name": "f2"}}
    text = bench.section({**result, "runs": [run]})
    assert "**Defect: a collision within the assumptions on RampMergeMulti-v0**" in text
    assert "--replay --envs RampMergeMulti-v0 --modes within --name f2" in text
    respawned = {**run, "best": {**best, "closest_respawned": True}}
    text = bench.section({**result, "runs": [respawned]})
    assert "Defect" not in text and "yes (a respawned host)" in text
    harder = {**run, "best": {**best, "closest_host_spread": [0.7, -0.1]}}
    text = bench.section({**result, "runs": [harder]})
    assert "Defect" not in text and "yes (its host needed a spread of 0.70)" in text
    outside = {**run, "mode": "outside"}
    assert "The search found no collision within the assumptions." in bench.section(
        {**result, "runs": [outside]}
    )


KNOWN = json.loads((SCRIPT.parent / "falsify_known.json").read_text())["cases"]


@pytest.fixture(
    scope="module", params=KNOWN, ids=lambda c: f"{c['env_id']}-{c['mode']}"
)
def known(bench, request):
    """A case an earlier search found, replayed behind today's filter."""
    c = request.param
    return bench.episode(bench.space(c["env_id"], c["mode"]), c["x"], c["seed"], True)


def test_a_known_case_stays_within_the_assumptions(bench, known):
    # Its host needed no more than the declared spread, kept to its desired
    # speed and did not respawn: a collision there is the filter's defect.
    assert bench.outside_reason(known) is None


@pytest.mark.xfail(
    strict=True,
    reason="HighwayRampMerge-v0: a merge ahead of a faster host behind into the "
    "gap before a slower one; no backup is 'throttle, then follow the leader' "
    "(docs/filter.md, the guarantee and its assumptions)",
)
def test_a_known_case_stays_clear(known):
    assert not known["collision"]


def test_a_known_case_is_replayed_and_reported(bench, known):
    # Step 6 replays the corpus's case as the test above does, and the
    # section says whether it is still a defect.
    (case,) = bench.known_cases(["HighwayRampMerge-v0"], ["within"])
    assert case["best"] == known
    result = {"meta": {"command": "x", "name": "falsify"}, "runs": [], "known": [case]}
    verdict = bench._verdict(result)
    if known["collision"]:
        assert "Known defect, still there" in verdict[1]
    else:
        assert f"now clear, gap {known['min_gap_m']:.2f} m" in verdict[1]
    assert bench.known_cases(["RampMerge-v0"], ["within", "outside"]) == []


@pytest.mark.parametrize(
    ("args", "argument"),
    [
        (["--budget", "0"], "--budget"),
        (["--envs", "RampMerge-v1"], "--envs"),
        (["--modes", "inside"], "--modes"),
        (["--jobs", "0"], "--jobs"),
    ],
)
def test_bad_options_raise_naming_them(bench, tmp_path, args, argument):
    with pytest.raises(InvalidArgumentError) as err:
        bench.main([*args, "--out", str(tmp_path)])
    assert err.value.argument == argument
    assert not list(tmp_path.iterdir())


def test_runs_as_a_script():
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True,
        check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("usage:") and "--budget" in out.stdout
