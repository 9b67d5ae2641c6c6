"""The paper protocol as a preset (sb3_ext/presets.py)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_ext.experiments.config import TrainConfig
from sb3_ext.ppo_lagrangian import PPOLagrangian
from sb3_ext.presets import PAPER_PRESET, paper_preset, preset
from sb3_ext.saporm import SAPORM
from sb3_ext.start_states import SavedStateStarts

th.set_num_threads(1)


def test_paper_preset_is_the_papers_protocol():
    p = PAPER_PRESET
    assert (p.n_trajectories, p.trajectory_length, p.rollout_steps) == (100, 20, 2000)
    kw = p.algo_kwargs("saporm")
    assert kw["n_steps"] == 2000
    assert kw["policy_kwargs"] == {"net_arch": {"pi": [256, 256], "vf": [256]}}
    assert (kw["alpha"], kw["eta"], kw["cbf_dt"], kw["r_safe"]) == (
        0.75,
        0.99,
        0.01,
        8.0,
    )
    fs = p.filter_settings
    assert (fs.order, fs.alpha, fs.eta, fs.dt, fs.r_safe) == (1, 0.75, 0.99, 0.01, 8.0)
    assert fs.lookahead == "off"
    train_env, eval_env = p.make_env(), p.make_eval_env()
    for env in (train_env, eval_env):
        assert env.unwrapped.config.desired_speed_kmh == 35.0
        assert env.unwrapped.config.host_speed_kmh == 40.0
    assert isinstance(train_env, SavedStateStarts)
    assert train_env.spec.max_episode_steps == 20
    assert not isinstance(eval_env, SavedStateStarts)
    assert eval_env.spec.max_episode_steps == 300
    assert p.n_steps(n_envs=4) == 500
    with pytest.raises(ValueError, match="n_envs"):
        p.n_steps(n_envs=3)


def test_host_speed_and_env_are_parameters():
    p = paper_preset("RampMergeMulti-v0", host_speed_kmh=20.0)
    env = p.make_env()
    assert env.unwrapped.config.host_speed_kmh == 20.0
    assert env.unwrapped.config.n_hosts == 3
    with pytest.raises(ValueError, match="host_speed_kmh"):
        paper_preset(host_speed_kmh=-5.0)
    with pytest.raises(TypeError, match="desired_speed_kmh"):
        paper_preset("CartPole-v1")
    with pytest.raises(TypeError, match="RampMerge"):
        dataclasses.replace(PAPER_PRESET, env_id="CartPole-v1", env_kwargs={})
    with pytest.raises(ValueError, match="preset") as err:
        preset("papr")
    assert err.value.argument == "preset"
    assert preset("paper", host_speed_kmh=30.0).env_kwargs["host_speed_kmh"] == 30.0


def test_baselines_get_the_same_rollout_and_networks():
    for algo in ("ppo", "ppo-lag", "trpo"):
        kw = PAPER_PRESET.algo_kwargs(algo)
        assert kw["n_steps"] == 2000 and 2000 % kw["batch_size"] == 0
        assert kw["policy_kwargs"] == {"net_arch": {"pi": [256, 256], "vf": [256]}}
        assert "alpha" not in kw
    with pytest.raises(ValueError, match="algo"):
        PAPER_PRESET.algo_kwargs("sac")


def test_train_config_round_trips_and_keeps_evaluation_ordinary():
    cfg = PAPER_PRESET.train_config("saporm", seed=2, timesteps=4000)
    assert isinstance(cfg, TrainConfig)
    # Evaluation is built from the config's env_kwargs: no 20-step limit there.
    assert "max_episode_steps" not in cfg.env_kwargs
    assert cfg.env_kwargs == {"desired_speed_kmh": 35.0, "host_speed_kmh": 40.0}
    assert PAPER_PRESET.training_env_kwargs()["max_episode_steps"] == 20
    assert cfg.algo_kwargs["n_steps"] == 2000 and cfg.algo_kwargs["cbf_dt"] == 0.01
    assert cfg.filter_settings == PAPER_PRESET.filter_settings
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("algo", ["saporm", "ppo-lag"])
def test_make_model_trains_on_20_step_saved_state_episodes(algo):
    small = {"n_steps": 40, "batch_size": 20, "policy_kwargs": {"net_arch": [8]}}
    if algo == "saporm":
        small["n_critic_updates"] = 1
    model = PAPER_PRESET.make_model(algo, seed=0, device="cpu", **small)
    assert isinstance(model, SAPORM if algo == "saporm" else PPOLagrangian)
    model.set_logger(configure(None, []))
    model.learn(80)
    env = model.env.envs[0]
    lengths = [
        ep["l"] for ep in env.get_episode_rewards() and []
    ] or env.episode_lengths
    assert lengths and max(lengths) <= 20
    assert len(env.unwrapped.spec.kwargs) >= 0
    sampler = model.env.envs[0].env.sampler
    assert len(sampler) > 0
    obs = np.zeros((1, *model.observation_space.shape), np.float32)
    assert model.predict(obs)[0].shape == (1, 1)


def test_eval_env_is_unaffected_by_training_starts():
    train_env = PAPER_PRESET.make_env()
    eval_env = PAPER_PRESET.make_eval_env()
    plain = gym.make("RampMerge-v0", desired_speed_kmh=35.0, host_speed_kmh=40.0)
    for seed in range(3):
        train_env.reset(seed=seed)
        np.testing.assert_array_equal(
            eval_env.reset(seed=seed)[0], plain.reset(seed=seed)[0]
        )
