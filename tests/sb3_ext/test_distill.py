"""``sb3_ext.distill_filter``: DAgger on the filter's safe actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO

from envs.toy import LeaderFollowEnv
from pcbf_filter import InvalidArgumentError
from sb3_ext import PCBFWrapper
from sb3_ext.distill import _fit, distill_filter


def _full_throttle(env, seed=0, **policy_kwargs):
    """A PPO whose deterministic action is +1 everywhere (the mean's bias far
    past the bound): it drives into the leader unless filtered."""
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [32, 32], **policy_kwargs},
        seed=seed,
        device="cpu",
    )
    with th.no_grad():
        model.policy.action_net.weight.mul_(0.01)
        model.policy.action_net.bias.fill_(1.5)
    return model


def _unfiltered_collisions(model, seeds):
    env = LeaderFollowEnv()
    hits = 0
    for s in seeds:
        obs, _ = env.reset(seed=s)
        done = False
        while not done:
            a, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(a)
            done = term or trunc
        hits += info["collision"]
    return hits


def test_distilled_policy_keeps_clear_without_the_filter():
    env = PCBFWrapper(LeaderFollowEnv())
    model = _full_throttle(env)
    seeds = range(1000, 1030)
    assert _unfiltered_collisions(model, seeds) >= 25
    res = distill_filter(
        model, env, iterations=5, episodes=10, epochs=20, learning_rate=1e-2, seed=0
    )
    assert [it.driver for it in res.iterations] == ["teacher"] + ["student"] * 4
    assert res.env_steps == sum(it.steps for it in res.iterations)
    assert res.iterations[-1].samples == res.env_steps
    # The full-throttle student is replaced wherever the leader is near; the
    # distilled one is replaced half as often at most and never collides.
    assert res.iterations[0].student_intervention_rate > 0.3
    assert (
        res.iterations[-1].student_intervention_rate
        < 0.5 * res.iterations[0].student_intervention_rate
    )
    assert res.iterations[-1].collisions == 0
    assert _unfiltered_collisions(model, seeds) == 0


def test_only_the_deterministic_action_moves_and_runs_repeat():
    def run():
        env = PCBFWrapper(LeaderFollowEnv())
        model = _full_throttle(env, seed=3)
        before = {k: v.clone() for k, v in model.policy.state_dict().items()}
        res = distill_filter(model, env, iterations=2, episodes=2, epochs=2, seed=7)
        return before, model.policy.state_dict(), res

    before, after, res = run()
    _, again, res2 = run()
    assert res == res2
    for k in after:
        assert th.equal(after[k], again[k]), k
    moved = {k for k in after if not th.equal(before[k], after[k])}
    assert "action_net.bias" in moved
    assert not any(k.startswith("value_net") for k in moved)
    assert "log_std" not in moved


def test_a_label_on_the_bound_is_met_by_any_action_past_it():
    env = PCBFWrapper(LeaderFollowEnv())
    model = _full_throttle(env)
    policy = model.policy
    obs = np.stack([LeaderFollowEnv().reset(seed=s)[0] for s in range(16)])
    box = (np.array([-1.0]), np.array([1.0]), False)
    opt = th.optim.Adam(policy.parameters(), lr=1e-2)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    rng = np.random.default_rng(0)
    # Mean ~1.5, label +1 (the high bound): nothing to fit.
    loss = _fit(policy, opt, obs, np.ones((16, 1)), np.ones(16), box, 3, 8, rng)
    assert loss == 0.0
    for k, v in policy.state_dict().items():
        assert th.equal(v, before[k]), k
    # Label inside the box: the mean comes down towards it.
    loss = _fit(policy, opt, obs, np.full((16, 1), 0.5), np.ones(16), box, 1, 16, rng)
    assert loss == pytest.approx((1.5 - 0.5) ** 2, rel=0.05)
    with th.no_grad():
        mean = policy._predict(th.as_tensor(obs), deterministic=True)
    assert float(mean.max()) < 1.5 - 1e-3


def _own_interventions(model, seed):
    """Steps of one filtered episode where the filter replaced the model's
    deterministic action, and the actions it took."""
    env = PCBFWrapper(LeaderFollowEnv())
    obs, _ = env.reset(seed=seed)
    hits, actions, done = 0, [], False
    while not done:
        a, _ = model.predict(obs, deterministic=True)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        hits += info["pcbf"]["intervened"]
        done = term or trunc
    return hits, np.concatenate(actions)


def test_squashed_policies_learn_the_filters_answers():
    env = PCBFWrapper(LeaderFollowEnv())
    model = PPO(
        "MlpPolicy",
        env,
        use_sde=True,
        policy_kwargs={"net_arch": [16], "squash_output": True},
        seed=0,
        device="cpu",
    )
    before, _ = _own_interventions(model, 0)
    res = distill_filter(
        model, env, iterations=3, episodes=3, epochs=50, learning_rate=1e-2, seed=0
    )
    assert res.iterations[0].driver == "teacher"
    after, actions = _own_interventions(model, 0)
    assert before >= 5
    assert after <= before // 2
    assert np.all(np.abs(actions) < 1.0)


class _DictObs(gym.Env):
    """The leader-following action space with a Dict observation."""

    def __init__(self):
        self.observation_space = gym.spaces.Dict(
            {"x": gym.spaces.Box(-1.0, 1.0, (2,), np.float32)}
        )
        self.action_space = LeaderFollowEnv().action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return {"x": np.zeros(2, np.float32)}, {}

    def step(self, action):
        return {"x": np.zeros(2, np.float32)}, 0.0, False, True, {}


def test_bad_arguments_are_named():
    env = PCBFWrapper(LeaderFollowEnv())
    model = _full_throttle(env)
    with pytest.raises(TypeError, match="env"):
        distill_filter(model, LeaderFollowEnv())
    with pytest.raises(InvalidArgumentError, match="env"):
        distill_filter(model, PCBFWrapper(LeaderFollowEnv(), noise_model="online"))
    with pytest.raises(TypeError, match="model"):
        distill_filter(object(), env)
    with pytest.raises(InvalidArgumentError, match="iterations"):
        distill_filter(model, env, iterations=0)
    with pytest.raises(TypeError, match="episodes"):
        distill_filter(model, env, episodes=2.5)
    with pytest.raises(InvalidArgumentError, match="learning_rate"):
        distill_filter(model, env, learning_rate=float("nan"))
    with pytest.raises(InvalidArgumentError, match="intervention_weight"):
        distill_filter(model, env, intervention_weight=0)
    dict_obs = PPO("MultiInputPolicy", _DictObs(), seed=0, device="cpu")
    with pytest.raises(TypeError, match="Box observation"):
        distill_filter(dict_obs, env)
    pendulum = PPO("MlpPolicy", gym.make("Pendulum-v1"), seed=0, device="cpu")
    with pytest.raises(InvalidArgumentError, match="model"):
        distill_filter(pendulum, env)


def test_the_example_distils_a_shipped_model(monkeypatch, capsys, tmp_path):
    import runpy
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "distilled.zip"
    monkeypatch.chdir(root)
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "distill_filter.py",
            "--iterations",
            "1",
            "--episodes",
            "2",
            "--eval-episodes",
            "3",
            "--out",
            str(out),
        ],
    )
    runpy.run_path(str(root / "examples" / "distill_filter.py"), run_name="__main__")
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("distillation: ")
    assert int(lines[0].split()[1]) > 0
    assert [ln.split(":")[0].strip() for ln in lines[1:]] == ["trained", "distilled"]
    assert out.is_file()
