"""highway-env's own envs behind PCBFWrapper, PCBFVecEnvFilter, the CLI and
the zoo: the adapter is found by itself (envs/highway_adapter/)."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

import envs  # noqa: F401
from envs.highway_adapter import LONGITUDINAL_ACTION, HighwayEnvAdapter
from pcbf_filter import InvalidTypeError
from sb3_ext import PCBFVecEnvFilter, PCBFWrapper

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


CONFIG = {"action": {"type": "ContinuousAction", "lateral": False}}


def _make(env_id: str = "highway-fast-v0", **kwargs) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(env_id, **kwargs)


def test_pcbf_wrapper_adapts_a_highway_env_env_by_itself():
    env = PCBFWrapper(_make(config=CONFIG))
    assert isinstance(env.env, HighwayEnvAdapter)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0], np.float32))
    assert {"pcbf", "cost", "collision"} <= set(info)
    assert info["pcbf"]["safe_action"].shape == (1,)


def test_an_adapted_env_is_not_adapted_twice():
    env = PCBFWrapper(_make("pcbf/highway-fast-v0"))
    assert not isinstance(env.env, HighwayEnvAdapter)  # gym.make's wrappers
    chain, inner = [], env.env
    while isinstance(inner, gym.Wrapper):
        chain.append(type(inner))
        inner = inner.env
    assert chain.count(HighwayEnvAdapter) == 1


def test_discrete_highway_env_names_continuous_action():
    with pytest.raises(InvalidTypeError, match="ContinuousAction"):
        PCBFWrapper(_make())


def test_vec_filter_adapts_dummy_vec_env_sub_envs():
    venv = make_vec_env("highway-fast-v0", n_envs=2, env_kwargs={"config": CONFIG})
    vf = PCBFVecEnvFilter(venv)
    assert all(isinstance(e, HighwayEnvAdapter) for e in venv.envs)
    vf.reset()
    _, _, _, infos = vf.step(np.ones((2, 1), np.float32))
    assert all("pcbf" in i and "cost" in i for i in infos)


def test_vec_filter_matches_the_per_env_wrapper():
    """One batched call per step, the same safe actions as PCBFWrapper."""
    venv = make_vec_env("pcbf/merge-v0", n_envs=1, seed=3)
    vf = PCBFVecEnvFilter(venv)
    vf.reset()
    env = PCBFWrapper(_make("pcbf/merge-v0"))
    env.reset(seed=3)
    for _ in range(4):
        _, _, dones, infos = vf.step(np.ones((1, 1), np.float32))
        _, _, term, trunc, info = env.step(np.ones(1, np.float32))
        assert np.array_equal(
            infos[0]["pcbf"]["safe_action"], info["pcbf"]["safe_action"]
        )
        if dones[0] or term or trunc:
            break


@pytest.mark.slow
def test_subproc_vec_env_needs_the_adapter_and_says_how():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # Sub-processes import highway_env through the id's module part.
    venv = make_vec_env(
        "highway_env:highway-fast-v0",
        n_envs=2,
        env_kwargs={"config": CONFIG},
        vec_env_cls=SubprocVecEnv,
    )
    try:
        with pytest.raises(
            InvalidTypeError, match=r"wrapper_class=.*HighwayEnvAdapter"
        ):
            PCBFVecEnvFilter(venv)
    finally:
        venv.close()
    venv = make_vec_env(
        "envs:pcbf/highway-fast-v0", n_envs=2, vec_env_cls=SubprocVecEnv
    )
    try:
        vf = PCBFVecEnvFilter(venv)
        vf.reset()
        _, _, _, infos = vf.step(np.ones((2, 1), np.float32))
        assert all("pcbf" in i for i in infos)
    finally:
        venv.close()


def test_cli_knows_highway_env_ids():
    from sb3_ext.cli.options import check_env

    assert check_env("highway-v0") == "highway-v0"
    assert check_env("pcbf/merge-v0") == "pcbf/merge-v0"


@pytest.mark.slow
def test_pcbf_train_and_evaluate_on_highway_env(tmp_path):
    from sb3_ext.cli import main

    common = ["--algo", "ppo", "--timesteps", "64", "--no-tensorboard"]
    common += ["--algo-kwargs", '{"n_steps": 32, "batch_size": 16}']
    kwargs = '{"config": {"action": {"type": "ContinuousAction", "lateral": false}}}'
    out = tmp_path / "filtered"
    assert main(["train", *common, "--env", "highway-fast-v0", "--filter",
                 "--env-kwargs", kwargs, "--out", str(out)]) == 0  # fmt: skip
    assert main(["evaluate", str(out / "model.zip"), "--episodes", "1"]) == 0
    out = tmp_path / "unfiltered"
    assert (
        main(["train", *common, "--env", "pcbf/highway-fast-v0", "--out", str(out)])
        == 0
    )
    assert (out / "model.zip").is_file()


@pytest.mark.slow
def test_tiny_zoo_training_on_an_adapted_id(tmp_path, monkeypatch):
    pytest.importorskip("rl_zoo3")
    from sb3_ext import zoo

    monkeypatch.chdir(tmp_path)
    args = ["train", "--algo", "ppo", "--env", "pcbf/highway-fast-v0", "-f", "logs"]
    args += ["-n", "64", "--eval-freq", "-1", "--seed", "0", "--device", "cpu"]
    args += ["--hyperparams", "n_steps:32", "batch_size:16"]
    args += ["-conf", str(zoo.hyperparams_path("ppo", filtered=True))]
    assert zoo.main(args) == 0
    assert list((tmp_path / "logs" / "ppo").glob("pcbf-highway-fast-v0_1/*.zip"))


def test_longitudinal_action_is_what_the_adapter_accepts():
    from envs.highway_adapter import check_action_config

    assert check_action_config(dict(LONGITUDINAL_ACTION)) == LONGITUDINAL_ACTION
