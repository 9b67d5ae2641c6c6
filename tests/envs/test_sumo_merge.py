"""Tests of SumoRampMerge-v0 (envs/sumo). They need the extra pcbf-sb3[sumo]
(CI installs it); only the missing-extra test runs without it."""

from __future__ import annotations

import math
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.sumo import SumoNotInstalledError, SumoRampMergeConfig, build_network
from envs.sumo.road import rectangles_overlap
from pcbf_filter import SafetyState

ENV_ID = "SumoRampMerge-v0"
FULL = np.array([1.0], dtype=np.float32)


@pytest.fixture
def sumo() -> None:
    pytest.importorskip("sumo", reason="needs the extra pcbf-sb3[sumo]")
    pytest.importorskip("traci", reason="needs the extra pcbf-sb3[sumo]")


def rollout(env: gym.Env, seed: int, action=FULL, steps: int = 300) -> list:
    """(obs, reward, info) of a constant-action episode."""
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(action)
        out.append((obs, r, info))
        if term or trunc:
            break
    return out


# ----------------------------------------------------------- the extra
def test_without_the_extra_make_raises_one_error_naming_it(monkeypatch) -> None:
    # import envs works without SUMO (it is imported above); gym.make names the extra.
    monkeypatch.setitem(sys.modules, "sumo", None)  # "import sumo" fails
    monkeypatch.delenv("SUMO_HOME", raising=False)
    with pytest.raises(SumoNotInstalledError, match=r"pcbf-sb3\[sumo\]") as exc:
        gym.make(ENV_ID)
    assert isinstance(exc.value, ImportError)


# ----------------------------------------------------------- config
def test_misspelt_keyword_raises_type_error_naming_it() -> None:
    with pytest.raises(TypeError, match="merge_ofset"):
        SumoRampMergeConfig(merge_ofset=3.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("dt", 0.0),
        ("u_min", 1.0),
        ("host_sigma", 1.5),
        ("merge_offset", 90.0),
        ("dest_after_merge", 500.0),
        ("ego_start_range", (0.0, 110.0)),
        ("ego_speed_range", (5.0, 40.0)),
        ("host_flow_vph", (100.0, -1.0)),
        ("host_flow_vph", (1.0, 2.0, 3.0)),
        ("car_follow_model", "Wiedemann"),
        ("safety_hosts", "left"),
        ("backend", "ray"),
        ("n_obs_hosts", 0),
        ("host_noise", "no-such-preset"),
        ("host_accel_spread", -0.5),
        ("host_accel_spread", float("nan")),
    ],
)
def test_invalid_config_raises_value_error_naming_the_field(field, value) -> None:
    with pytest.raises(ValueError, match=field):
        SumoRampMergeConfig(**{field: value})


def test_accel_spread_is_the_measured_bound_of_the_car_following_model() -> None:
    from envs.sumo.config import MEASURED_ACCEL_SPREAD

    for model in ("Krauss", "IDM"):
        c = SumoRampMergeConfig(car_follow_model=model)
        assert c.host_accel_spread == MEASURED_ACCEL_SPREAD[model] > 0
    assert SumoRampMergeConfig(host_accel_spread=0.0).host_accel_spread == 0.0
    # Krauss's random braking is taken back: a larger bound than IDM's.
    assert MEASURED_ACCEL_SPREAD["Krauss"] > MEASURED_ACCEL_SPREAD["IDM"]


# ----------------------------------------------------------- network
def test_network_is_built_once_into_a_digest_cache_atomically(sumo, tmp_path) -> None:
    with ThreadPoolExecutor(2) as pool:
        paths = list(pool.map(lambda _: build_network(tmp_path), range(2)))
    assert paths[0] == paths[1] and paths[0].exists()
    assert paths[0].parent.parent == tmp_path and len(paths[0].parent.name) == 16
    assert [p.name for p in tmp_path.iterdir()] == [
        paths[0].parent.name
    ]  # no temp dirs
    mtime = paths[0].stat().st_mtime_ns
    assert build_network(tmp_path) == paths[0] and paths[0].stat().st_mtime_ns == mtime
    text = paths[0].read_text()
    for lane in ("ramp_0", "merge_0", "merge_1", "merge_2", "main_out_0"):
        assert f'id="{lane}"' in text


# ----------------------------------------------------------- gym API
def test_gymnasium_and_sb3_check_env(sumo) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(ENV_ID, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()


def test_registration_spaces_and_info(sumo) -> None:
    env = gym.make(ENV_ID)
    assert env.spec is not None and env.spec.max_episode_steps == 300
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    u = env.unwrapped
    assert env.observation_space.shape == (8 + 6 * 4,)
    assert len(u.observation_names()) == env.observation_space.shape[0]
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"cost", "min_distance", "collision", "merged", "is_success"}
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"x": 1})
    env.close()


def test_one_seed_one_episode_on_both_backends_in_one_process(sumo) -> None:
    a = gym.make(ENV_ID)
    b = gym.make(ENV_ID)  # libsumo is taken by a: auto gives b a TraCI SUMO
    half = np.array([0.4], dtype=np.float32)
    ra, rb = rollout(a, 5, half, 80), rollout(b, 5, half, 80)
    assert {a.unwrapped.backend, b.unwrapped.backend} == {"libsumo", "traci"}
    assert len(ra) == len(rb)
    for (oa, ra_, ia), (ob, rb_, ib) in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra_ == rb_ and ia == ib
    other = rollout(a, 6, half, 80)
    assert not np.array_equal(other[0][0], ra[0][0])
    a.close()
    b.close()


def test_close_ends_sumo_and_frees_libsumo(sumo) -> None:
    a = gym.make(ENV_ID, backend="traci")
    a.reset(seed=0)
    proc = a.unwrapped._sim.api._process
    assert proc.poll() is None
    a.close()
    assert proc.wait(timeout=10) is not None
    b = gym.make(ENV_ID)
    b.reset(seed=0)
    assert b.unwrapped.backend == "libsumo"
    b.close()
    c = gym.make(ENV_ID)  # libsumo free again after b closed
    c.reset(seed=0)
    assert c.unwrapped.backend == "libsumo"
    c.close()
    with pytest.raises(RuntimeError, match="libsumo"):
        d, e = gym.make(ENV_ID, backend="libsumo"), gym.make(ENV_ID, backend="libsumo")
        try:
            d.reset(seed=0)
            e.reset(seed=0)
        finally:
            d.close()
            e.close()


def test_dummy_vec_env_with_the_batched_filter(sumo) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_ext import PCBFVecEnvFilter

    venv = PCBFVecEnvFilter(DummyVecEnv([lambda: gym.make(ENV_ID)] * 2))
    venv.seed(0)
    venv.reset()
    backends = sorted(venv.get_attr("backend"))
    assert backends == ["libsumo", "traci"]
    for _ in range(10):
        _, rewards, _, infos = venv.step(np.ones((2, 1), dtype=np.float32))
        assert np.all(np.isfinite(rewards)) and all("pcbf" in i for i in infos)
    venv.close()


@pytest.mark.slow  # starts two Python processes (~7 s)
def test_subproc_vec_env_with_the_batched_filter(sumo) -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sb3_ext import PCBFVecEnvFilter

    venv = PCBFVecEnvFilter(
        make_vec_env("envs:" + ENV_ID, n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    )
    obs = venv.reset()
    assert obs.shape == (2, 32)
    for _ in range(20):
        obs, rewards, _, infos = venv.step(np.ones((2, 1), dtype=np.float32))
        assert np.all(np.isfinite(rewards)) and "pcbf" in infos[0]
    venv.close()


# ----------------------------------------------------------- dynamics
def test_ego_speed_follows_the_action_map_and_never_reverses(sumo) -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=1)
    u = env.unwrapped
    for a in [1.0, 0.2, -0.5, -1.0, -1.0, -1.0, -1.0, 0.0]:
        s = u.safety_state()
        assert isinstance(s, SafetyState)
        low = float(s.action_low[0])
        act = max(a, low)
        t = s.v_ego / max(np.linalg.norm(s.v_ego), 1e-9)
        acc = s.action_matrix[:, 0] * act + s.action_offset
        want = float(np.linalg.norm(s.v_ego)) + float(acc @ t) * s.dt
        env.step(np.array([a], dtype=np.float32))
        assert u._v == pytest.approx(max(want, 0.0), abs=1e-6)
    for _ in range(30):
        env.step(np.array([-1.0], dtype=np.float32))
    assert u._v == 0.0
    env.close()


def test_safety_state_is_sumos_view_with_path_and_reactive_hosts(sumo) -> None:
    env = gym.make(ENV_ID, safety_hosts="all")
    env.reset(seed=2)
    u = env.unwrapped
    for _ in range(60):
        s = u.safety_state()
        k = s.n_others
        assert s.p_others.shape == (k, 2) and s.others_yield.all()
        assert s.accel_spread == u.config.host_accel_spread
        # Each host's allowed speed bounds the speed it reaches.
        assert s.others_speed_max.shape == (k,)
        assert np.all(np.hypot(*s.v_others.T) <= s.others_speed_max + 1e-6)
        assert s.speed_max == u.config.ego_max_speed
        # The path starts behind or at the ego and passes within 0.5 m of it.
        seg_a, seg_b = s.path[:-1], s.path[1:]
        d = seg_b - seg_a
        tau = np.clip(np.einsum("ij,ij->i", s.p_ego - seg_a, d) / (d * d).sum(1), 0, 1)
        assert np.min(np.hypot(*(seg_a + tau[:, None] * d - s.p_ego).T)) < 0.5
        assert s.path[-1, 1] == pytest.approx(u._road.y_target)
        if k:
            dist = np.hypot(*(s.p_others - s.p_ego).T)
            assert np.all(np.diff(dist) >= 0) and dist.max() <= u.config.sensor_range
        env.step(np.array([1 / 3], dtype=np.float32))
    env.close()


def test_ego_lane_change_merges_into_the_right_lane(sumo) -> None:
    env = gym.make(ENV_ID, host_flow_vph=(0.0, 0.0))
    steps = rollout(env, 3, np.array([1 / 3], dtype=np.float32))
    u = env.unwrapped
    last = steps[-1][2]
    assert last["is_success"] and last["merged"] and not last["collision"]
    assert u._p[1] == pytest.approx(u._road.y_target, abs=1e-6)
    assert u._lane in ("merge_1", ":acc_end_0_0", "main_out_0")
    # Reward of RampMerge-v0: distance and speed terms, no collision.
    dist = np.hypot(*(u._road.p_dest - u._p)) / u._road.s_dest
    want = -(dist + abs(u._v - u._v_des) / u._v_des)
    assert steps[-1][1] == pytest.approx(want)
    env.close()


def test_full_throttle_collides_and_sumo_reports_it(sumo) -> None:
    env = gym.make(ENV_ID)
    infos = [rollout(env, seed)[-1][2] for seed in range(3)]
    assert sum(i["collision"] for i in infos) >= 2
    assert any(i["sumo_collision"] for i in infos)
    env.close()


def test_filter_prevents_the_full_throttle_collisions(sumo) -> None:
    from sb3_ext import PCBFWrapper

    env = PCBFWrapper(gym.make(ENV_ID))
    for seed in range(1):  # seed 0 collides unfiltered (test above)
        steps = rollout(env, seed)
        assert not any(info["collision"] for _, _, info in steps)
        assert steps[-1][2]["is_success"]
    env.close()


def test_rectangle_overlap() -> None:
    h = np.array([1.0, 0.0])
    q = np.array([[4.4, 0.0], [4.6, 0.0], [0.0, 1.7], [0.0, 1.9], [3.0, 2.5]])
    g = np.array([[1.0, 0.0]] * 4 + [[math.cos(1.0), math.sin(1.0)]])
    got = rectangles_overlap(np.zeros(2), h, q, g, 4.5, 1.8)
    assert got.tolist() == [True, False, True, False, True]


def test_render_rgb_array(sumo) -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(FULL)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[1] == 640
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 4  # grass, road, ego, hosts
    env.close()


def test_default_host_noise_covers_the_hosts_one_step_prediction_error(sumo) -> None:
    # p' = v + eps with the reported acceleration held: the residual velocity of
    # SUMO's Krauss hosts (dawdling, lane changes) stays inside the model's
    # 99 % band on each axis.
    env = gym.make(ENV_ID, safety_hosts="all")
    u = env.unwrapped
    sigma = math.sqrt(float(u.config.host_noise_model.cov[0, 0]))
    res = []
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(100):
            ids, p, v, a = list(u._hids), u._hp.copy(), u._hv.copy(), u._ha.copy()
            _, _, term, trunc, _ = env.step(np.array([1 / 3], dtype=np.float32))
            if term or trunc:
                break
            now = {h: j for j, h in enumerate(u._hids)}
            dt = u.config.dt
            res += [
                (u._hp[now[h]] - p[j] - v[j] * dt - 0.5 * a[j] * dt * dt) / dt
                for j, h in enumerate(ids)
                if h in now
            ]
    res = np.abs(np.array(res))
    assert len(res) > 500
    assert np.mean(res > 2.576 * sigma, axis=0).max() <= 0.01
    env.close()


def test_idm_hosts_and_flow_settings_reach_sumo(sumo) -> None:
    krauss = gym.make(ENV_ID)
    idm = gym.make(ENV_ID, car_follow_model="IDM")
    empty = gym.make(ENV_ID, host_flow_vph=(0.0, 0.0))
    half = np.array([0.4], dtype=np.float32)
    rk, ri, re = (rollout(e, 4, half, 30) for e in (krauss, idm, empty))
    assert not np.array_equal(rk[-1][0], ri[-1][0])  # other hosts' motion
    assert rk[0][2]["n_hosts"] > 0 and all(info["n_hosts"] == 0 for *_, info in re)
    for e in (krauss, idm, empty):
        e.close()


def test_saporm_learns_on_it_with_varying_host_counts(sumo) -> None:
    from sb3_ext import SAPORM

    env = gym.make(ENV_ID)
    model = SAPORM(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_critic_updates=2,
        policy_kwargs={"net_arch": {"pi": [16], "vf": [16]}},
        seed=0,
        device="cpu",
    )
    model.learn(64)
    # The rollout held states with different numbers of counted hosts (padded).
    valid = model.rollout_buffer.cbf_valid
    counts = valid.reshape(valid.shape[0], -1).sum(axis=1)
    assert len(np.unique(counts)) > 1
    assert model.num_timesteps == 64
    env.close()


def test_a_running_sumo_env_refuses_to_be_pickled_or_copied_saying_why(sumo):
    import copy
    import pickle

    env = gym.make("SumoRampMerge-v0")
    try:
        pickle.dumps(env.unwrapped)  # before reset: nothing runs yet
        env.reset(seed=0)
        for clone in (copy.deepcopy, pickle.dumps):
            with pytest.raises(TypeError, match="SUMO simulation runs"):
                clone(env.unwrapped)
    finally:
        env.close()
