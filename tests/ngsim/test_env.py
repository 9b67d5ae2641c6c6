"""NGSIMMerge-v0: checkers, Eq. 1 dynamics, reward, safety interface, data paths."""

from __future__ import annotations

import json
import math
import os

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.ngsim.env import NGSIMMergeConfig, NGSIMMergeEnv, default_data_dir
from envs.ngsim.storage import load_dataset
from pcbf_filter import FilterConfig, SafetyState, constraints_from_state
from pcbf_filter.noise import NoiseModel

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")


def test_gymnasium_and_sb3_checkers(dataset_dir):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(gym.make("NGSIMMerge-v0", data_dir=str(dataset_dir)).unwrapped)
    sb3_check_env(NGSIMMergeEnv(data_dir=str(dataset_dir)))
    check_env(gym.make("NGSIMMerge-v0").unwrapped)


def test_shipped_dataset_is_synthetic_and_small():
    d = default_data_dir()
    man = json.loads((d / "manifest.json").read_text())
    assert man["synthetic"] is True
    # The paper-size set (~100,000 steps, 1,032 merges) stays a few MB.
    assert sum(p.stat().st_size for p in d.iterdir()) < 4_000_000
    assert man["splits"]["test"] >= 50
    assert sum(e.n_steps for e in load_dataset(d).episodes) >= 100_000
    env = gym.make("NGSIMMerge-v0")
    assert env.unwrapped.data_dir == d
    assert len(env.unwrapped.episodes) == man["splits"]["train"]


def test_data_dir_sources(dataset_dir, tmp_path, monkeypatch):
    env = gym.make("NGSIMMerge-v0", data_dir=str(dataset_dir), split="val")
    assert all(e.split == "val" for e in env.unwrapped.episodes)
    monkeypatch.setenv("PCBF_NGSIM_DATA", str(dataset_dir))
    assert NGSIMMergeEnv().data_dir == dataset_dir
    with pytest.raises(FileNotFoundError, match="nowhere"):
        NGSIMMergeEnv(data_dir=str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=r"manifest\.json"):
        NGSIMMergeEnv(data_dir=str(tmp_path))
    monkeypatch.setenv("PCBF_NGSIM_DATA", str(tmp_path / "envvar"))
    with pytest.raises(FileNotFoundError, match="envvar"):
        NGSIMMergeEnv()


def test_config_validation(dataset_dir):
    with pytest.raises(TypeError, match="rollout_lenght"):
        NGSIMMergeEnv(rollout_lenght=4)
    with pytest.raises(TypeError, match="rollout_lenght"):
        gym.make("NGSIMMerge-v0", rollout_lenght=4)
    with pytest.raises(ValueError, match="split"):
        NGSIMMergeConfig(split="dev")
    with pytest.raises(ValueError, match="u_min"):
        NGSIMMergeConfig(u_min=2.0, u_max=1.0)
    with pytest.raises(ValueError, match="rollout_length"):
        NGSIMMergeConfig(rollout_length=0)
    with pytest.raises(TypeError, match="rollout_length"):
        NGSIMMergeConfig(rollout_length=2.5)
    with pytest.raises(ValueError, match="r_safe"):
        NGSIMMergeConfig(r_safe=-1)
    with pytest.raises(ValueError, match="host_noise"):
        NGSIMMergeConfig(host_noise="no-such-preset")
    with pytest.raises(TypeError, match="config"):
        NGSIMMergeEnv(config={"split": "train"})
    cfg = NGSIMMergeConfig(data_dir=str(dataset_dir))
    with pytest.raises(AttributeError):
        cfg.split = "val"  # type: ignore[misc]
    assert cfg.replace(split="test").split == "test"


def test_seeded_reset_is_reproducible(dataset_dir):
    a = NGSIMMergeEnv(data_dir=str(dataset_dir))
    b = NGSIMMergeEnv(data_dir=str(dataset_dir))
    starts = set()
    for seed in range(6):
        oa, ia = a.reset(seed=seed)
        ob, ib = b.reset(seed=seed)
        np.testing.assert_array_equal(oa, ob)
        assert ia == ib
        starts.add((ia["episode_index"], ia["data_index"]))
        for _ in range(3):
            act = np.array([0.3], dtype=np.float32)
            ra = a.step(act)
            rb = b.step(act)
            np.testing.assert_array_equal(ra[0], rb[0])
            assert ra[1:] == rb[1:]
    assert len(starts) > 1  # random episode / start state


def test_eq1_dynamics_and_reward(dataset_dir):
    env = NGSIMMergeEnv(
        data_dir=str(dataset_dir),
        ego_noise=0.0,
        rollout_length=3,
        u_min=-4.0,
        u_max=2.0,
        w_position=1.0,
        w_velocity=0.5,
    )
    _, info = env.reset(options={"episode": 1, "start": 10})
    ep = env.episode
    assert info["data_index"] == 10
    p0, v0 = ep.ego_p[10].copy(), ep.ego_v[10].copy()
    np.testing.assert_array_equal(env.ego_state()[0], p0)
    psi = ep.ego_psi[10]
    t = np.array([math.cos(psi), math.sin(psi)])
    M, u0 = env.action_map()
    np.testing.assert_allclose(M[:, 0], t * 3.0)
    np.testing.assert_allclose(u0, t * -1.0)
    # a = +1 -> u_max along the dataset heading; a = -1 -> u_min
    np.testing.assert_allclose(env.ego_acceleration([1.0]), 2.0 * t)
    np.testing.assert_allclose(env.ego_acceleration([-1.0]), -4.0 * t)
    _, r, term, trunc, info = env.step(np.array([1.0], dtype=np.float32))
    p1 = p0 + v0 * 0.1
    v1 = v0 + 2.0 * t * 0.1
    p, v = env.ego_state()
    np.testing.assert_allclose(p, p1, atol=1e-12)
    np.testing.assert_allclose(v, v1, atol=1e-12)
    expect = -(
        np.linalg.norm(p1 - ep.ego_p[11]) + 0.5 * np.linalg.norm(v1 - ep.ego_v[11])
    )
    assert r == pytest.approx(expect, abs=1e-12)
    assert info["tracking_error"] == pytest.approx(np.linalg.norm(p1 - ep.ego_p[11]))
    assert not term and not trunc
    d = np.linalg.norm(ep.host_p[11] - p1)
    assert info["min_distance"] == pytest.approx(d)
    assert info["cost"] == (1.0 if d < 8.0 else 0.0)
    assert info["merged"] == bool(ep.t[11] >= 0)
    # host replayed from the data, whatever the ego does
    st = env.safety_state()
    np.testing.assert_array_equal(st.p_others[0], ep.host_p[11])
    np.testing.assert_array_equal(st.v_others[0], ep.host_v[11])


@pytest.mark.parametrize("alignment", [0.0, 10.0])
def test_tracking_dataset_acceleration_beats_extremes(dataset_dir, alignment):
    """Replaying the data's own acceleration tracks the data better than extremes."""
    env = NGSIMMergeEnv(
        data_dir=str(dataset_dir),
        ego_noise=0.0,
        rollout_length=None,
        heading_alignment=alignment,
        collision_distance=0.1,
    )

    def mean_error(policy):
        env.reset(options={"episode": 0, "start": 0})
        errs, done = [], False
        while not done:
            _, _, te, tr, info = env.step(policy())
            errs.append(info["tracking_error"])
            done = te or tr
        return float(np.mean(errs))

    def follow():
        k, ep = env.data_index, env.episode
        acc = (ep.ego_v[k + 1] - ep.ego_v[k]) / 0.1
        t = np.array([math.cos(ep.ego_psi[k]), math.sin(ep.ego_psi[k])])
        a = (float(acc @ t) - (-1.5)) / 4.5
        return np.array([np.clip(a, -1, 1)], dtype=np.float32)

    err = mean_error(follow)
    assert err < mean_error(lambda: np.array([1.0], dtype=np.float32))
    assert err < mean_error(lambda: np.array([-1.0], dtype=np.float32))
    if alignment:  # turning the velocity onto the heading follows the lane change
        assert err < 0.2
    else:  # the paper's model keeps the velocity direction: lateral drift
        assert err > 0.2


def test_rollout_truncation(dataset_dir):
    env = gym.make("NGSIMMerge-v0", data_dir=str(dataset_dir))
    env.reset(seed=0, options={"episode": 0, "start": 0})
    flags = [env.step(np.zeros(1, dtype=np.float32))[2:4] for _ in range(4)]
    assert flags[:3] == [(False, False)] * 3 and flags[3] == (False, True)
    env2 = NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=50)
    n = env2.episodes[0].n_steps
    env2.reset(options={"episode": 0, "start": n - 3})
    assert env2.step(np.zeros(1))[3] is False
    _, _, term, trunc, info = env2.step(np.zeros(1))
    assert trunc and not term and info["is_success"] and info["data_index"] == n - 1
    with pytest.raises(ValueError, match="start"):
        env2.reset(options={"episode": 0, "start": n - 1})
    with pytest.raises(ValueError, match="options"):
        env2.reset(options={"episdoe": 0})
    with pytest.raises(ValueError, match="action"):
        env2.reset()
        env2.step(np.array([np.nan]))


def test_collision_terminates(dataset_dir):
    env = NGSIMMergeEnv(
        data_dir=str(dataset_dir),
        ego_noise=0.0,
        rollout_length=None,
        collision_distance=1000.0,
        collision_penalty=5.0,
    )
    env.reset(options={"episode": 0, "start": 0})
    _, r, term, trunc, info = env.step(np.zeros(1))
    assert term and not trunc and info["collision"]
    assert r <= -5.0 and not info["is_success"]
    far = NGSIMMergeEnv(
        data_dir=str(dataset_dir), ego_noise=0.0, collision_distance=0.01
    )
    far.reset(options={"episode": 0, "start": 0})
    _, r2, term2, _, info2 = far.step(np.zeros(1))
    assert not term2 and not info2["collision"] and r2 == pytest.approx(r + 5.0)


def test_safety_state_matches_constraints(dataset_dir):
    env = NGSIMMergeEnv(data_dir=str(dataset_dir), host_noise=0.4, ego_noise=0.1)
    _, info = env.reset(seed=3)
    st = env.safety_state()
    assert isinstance(st, SafetyState)
    assert st.n_others == 1 and st.n_actions == 1
    np.testing.assert_allclose(st.cov_others[0], np.eye(2) * 0.16)
    np.testing.assert_allclose(st.cov_ego, np.eye(2) * 0.01)
    assert st.dt == pytest.approx(0.1)
    _, info = env.reset(seed=3)
    assert env.safety_state().distances()[0] == pytest.approx(info["min_distance"])
    A, b = constraints_from_state(st, FilterConfig())
    assert A.shape == (1, 1) and np.all(np.isfinite(b))
    nm = NoiseModel(mean=np.array([0.1, 0.0]), cov=np.diag([0.2, 0.05]))
    env2 = NGSIMMergeEnv(data_dir=str(dataset_dir), host_noise=nm)
    env2.reset(seed=0)
    np.testing.assert_allclose(env2.safety_state().mean_others[0], [0.1, 0.0])


def _safe_fraction(env, policy, seeds):
    safe = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        m = info["min_distance"]
        done = False
        while not done:
            obs, _, te, tr, info = env.step(policy(obs))
            m = min(m, info["min_distance"])
            done = te or tr
        safe.append(m >= 8.0)
    return float(np.mean(safe))


def _towards_host(obs):
    heading, rel = obs[6:8], obs[8:10]
    return np.array([1.0 if rel @ heading > 0 else -1.0], dtype=np.float32)


def test_pcbf_wrapper_keeps_distance_more_often(dataset_dir):
    from sb3_ext import PCBFWrapper

    seeds = range(30)
    raw = NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=30, ego_noise=0.0)
    unfiltered = _safe_fraction(raw, _towards_host, seeds)
    wrapped = PCBFWrapper(
        NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=30, ego_noise=0.0)
    )
    filtered = _safe_fraction(wrapped, _towards_host, seeds)
    assert filtered > unfiltered
    wrapped.reset(seed=0)
    info = wrapped.step(np.array([1.0], dtype=np.float32))[4]
    assert set(info["pcbf"]) >= {"nominal_action", "safe_action", "intervened"}


def test_saporm_learns_a_few_hundred_steps(dataset_dir):
    import torch as th

    from sb3_ext import SAPORM

    th.set_num_threads(1)
    env = NGSIMMergeEnv(data_dir=str(dataset_dir))
    model = SAPORM(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        seed=0,
        device="cpu",
        n_critic_updates=2,
        policy_kwargs={"net_arch": [8, 8]},
    )
    before = (
        th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()
    )
    model.learn(192)
    after = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
    assert model.num_timesteps >= 192
    assert th.all(th.isfinite(after))
    assert not th.equal(before, after)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1,) and np.all(np.abs(action) <= 1.0)


def test_reset_by_episode_id_and_heading_alignment(dataset_dir):
    env = NGSIMMergeEnv(
        data_dir=str(dataset_dir), ego_noise=0.0, heading_alignment=10.0
    )
    target = env.episodes[2]
    _, info = env.reset(options={"episode": target.episode_id, "start": 0})
    assert info["episode_index"] == 2 and env.episode is target
    with pytest.raises(ValueError, match="episode"):
        env.reset(options={"episode": "nope:1"})
    # inside the lane change the dataset heading turns from step to step
    k = int(np.argmax(np.abs(np.diff(target.ego_psi)) > 1e-3))
    env.reset(options={"episode": 2, "start": k})
    env.step(np.array([0.2], dtype=np.float32))  # now v is along the old heading
    psi = target.ego_psi[k + 1]
    t = np.array([math.cos(psi), math.sin(psi)])
    n = np.array([-t[1], t[0]])
    v1 = env.ego_state()[1]
    assert abs(v1 @ n) > 1e-4
    env.step(np.array([0.2], dtype=np.float32))
    v2 = env.ego_state()[1]
    assert abs(v2 @ n) < 1e-9  # g = 1/dt removes the normal component in one step
    assert v2 @ t == pytest.approx(v1 @ t + (-1.5 + 0.2 * 4.5) * 0.1)


def test_vecenv_filter_runs_on_it(dataset_dir):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_ext import PCBFVecEnvFilter

    venv = PCBFVecEnvFilter(
        DummyVecEnv([lambda: NGSIMMergeEnv(data_dir=str(dataset_dir))] * 2)
    )
    venv.seed(0)
    venv.reset()
    _, _, _, infos = venv.step(np.ones((2, 1), dtype=np.float32))
    assert all("pcbf" in i and "cost" in i for i in infos)


def test_ngsim_preset_host_noise(dataset_dir):
    from envs.noise_presets import resolve_noise

    env = NGSIMMergeEnv(data_dir=str(dataset_dir), host_noise="ngsim-i80")
    env.reset(seed=0)
    ref = resolve_noise("ngsim-i80", NoiseModel.isotropic(1.0))
    st = env.safety_state()
    np.testing.assert_allclose(st.cov_others[0], ref.cov)
    np.testing.assert_allclose(st.mean_others[0], ref.mean)
    assert not np.allclose(ref.cov, np.eye(2))


def test_brakes_stop_the_ego_and_never_reverse_it(dataset_dir):
    env = NGSIMMergeEnv(data_dir=str(dataset_dir), ego_noise=0.0, rollout_length=None)
    env.reset(options={"episode": 0, "start": 0})
    for _ in range(60):
        st = env.safety_state()
        t = env.action_map()[0][:, 0] / np.linalg.norm(env.action_map()[0][:, 0])
        assert st.action_low[0] >= -1.0
        _, _, term, trunc, _ = env.step(np.array([-1.0], dtype=np.float32))
        assert float(env.ego_state()[1] @ t) >= -1e-9  # no reverse along the heading
        if term or trunc:
            break
    assert np.linalg.norm(env.ego_state()[1]) < 1e-6  # stopped
    assert st.action_low[0] > -1.0  # at a standstill the limit is above full brake


def test_host_acceleration_is_the_causal_estimate(dataset_dir):
    env = NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=None)
    env.reset(options={"episode": 2, "start": 0})
    np.testing.assert_array_equal(env.safety_state().accel_others, [[0.0, 0.0]])
    ep = env.episode
    for k in range(1, 6):
        env.step(np.array([0.0], dtype=np.float32))
        expect = (ep.host_v[k] - ep.host_v[k - 1]) / 0.1
        np.testing.assert_allclose(env.safety_state().accel_others[0], expect)


def test_random_starts_are_never_a_collision(dataset_dir):
    env = NGSIMMergeEnv(data_dir=str(dataset_dir), rollout_length=None)
    for seed in range(200):
        _, info = env.reset(seed=seed)
        assert info["min_distance"] >= env.config.collision_distance


# ------------------------------------------------------------------ render
def test_render_rgb_array_follows_the_ego():
    env = gym.make("NGSIMMerge-v0", render_mode="rgb_array", rollout_length=None)
    assert "rgb_array" in env.metadata["render_modes"]
    env.reset(seed=0, options={"episode": 0, "start": 0})
    first = env.render()
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8
    assert first.shape == (150, 600, 3)
    colours = {tuple(c) for c in np.unique(first.reshape(-1, 3), axis=0)}
    # Ego (blue), host (orange) and the r_safe ring (red) are all drawn.
    assert {(40, 110, 230), (230, 170, 30), (220, 40, 40)} <= colours
    for _ in range(10):
        env.step(np.array([1.0], dtype=np.float32))
    # The window follows the ego: the frame changes, its size does not.
    assert env.render().shape == first.shape
    assert not np.array_equal(env.render(), first)
    env.close()


def test_render_without_mode_warns_and_bad_mode_raises():
    env = NGSIMMergeEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        NGSIMMergeEnv(render_mode="human")


def test_sb3_builds_from_the_env_id():
    """SB3 makes a string env with render_mode="rgb_array" (retrying only on a
    TypeError); the env must accept it."""
    import torch as th
    from stable_baselines3 import PPO

    th.set_num_threads(1)
    model = PPO(
        "MlpPolicy",
        "NGSIMMerge-v0",
        n_steps=32,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
    )
    model.learn(64)
    assert model.num_timesteps >= 64
    assert model.env.render_mode == "rgb_array"
    frame = model.env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_start_spread_offsets_the_start_along_the_heading(dataset_dir):
    plain = NGSIMMergeEnv(data_dir=str(dataset_dir))
    spread = NGSIMMergeEnv(data_dir=str(dataset_dir), start_spread=(2.0, 1.0))
    again = NGSIMMergeEnv(data_dir=str(dataset_dir), start_spread=(2.0, 1.0))
    dps, dvs = [], []
    for seed in range(300):
        plain.reset(seed=seed)
        p0, v0 = plain.ego_state()
        ep, k = plain.episode, plain.data_index
        np.testing.assert_array_equal(p0, ep.ego_p[k])  # (0, 0): the recorded ego
        where = {"episode": plain._ep_index, "start": k}
        _, info = spread.reset(seed=seed, options=where)
        again.reset(seed=seed, options=where)
        p, v = spread.ego_state()
        np.testing.assert_array_equal(p, again.ego_state()[0])  # seeded
        t = np.array([np.cos(ep.ego_psi[k]), np.sin(ep.ego_psi[k])])
        n = np.array([-t[1], t[0]])
        assert abs((p - p0) @ n) < 1e-9 and abs((v - v0) @ n) < 1e-9
        assert v @ t >= -1e-12  # never starts reversing
        assert info["min_distance"] >= spread.config.collision_distance
        dps.append((p - p0) @ t)
        dvs.append((v - v0) @ t)
    assert 1.6 < np.std(dps) < 2.4 and 0.8 < np.std(dvs) < 1.2
    for bad in ((-1.0, 0.0), (1.0,), (float("nan"), 0.0)):
        with pytest.raises(ValueError, match="start_spread"):
            NGSIMMergeEnv(data_dir=str(dataset_dir), start_spread=bad)
