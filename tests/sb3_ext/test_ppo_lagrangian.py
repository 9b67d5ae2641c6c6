"""PPO-Lagrangian: cost buffer, multiplier update, learning, save/load, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.logger import configure

from sb3_ext.ppo_lagrangian import PPOLagrangian
from sb3_ext.rollouts import CostRolloutBuffer

th.set_num_threads(1)

NET = {"net_arch": {"pi": [8], "vf": [8]}}


def _model(env, **kw) -> PPOLagrangian:
    kw.setdefault("n_steps", 20)
    kw.setdefault("batch_size", 10)
    kw.setdefault("n_epochs", 2)
    kw.setdefault("policy_kwargs", NET)
    kw.setdefault("seed", 0)
    kw.setdefault("device", "cpu")
    model = PPOLagrangian("MlpPolicy", env, **kw)
    model.set_logger(configure(None, []))
    return model


@pytest.mark.parametrize(
    ("cost_limit", "expected"),
    # Episode cost 5 (1 per step, 5 steps); lr 0.1, from 1.0, two updates.
    [(2.0, [1.3, 1.6]), (4.5, [1.05, 1.1]), (8.0, [0.7, 0.4]), (30.0, [0.0, 0.0])],
)
def test_multiplier_rises_above_the_limit_and_falls_clipped_at_zero(
    cost_env_cls, cost_limit, expected
):
    model = _model(
        cost_env_cls(constant_cost=1.0),
        cost_limit=cost_limit,
        lagrangian_lr=0.1,
        initial_multiplier=1.0,
    )
    seen = []
    for _ in range(2):
        model.learn(20, reset_num_timesteps=False)
        assert model.episode_cost() == pytest.approx(5.0)
        seen.append(model.lagrange_multiplier)
    np.testing.assert_allclose(seen, expected, atol=1e-12)


def test_max_multiplier_clips_from_above(cost_env_cls):
    model = _model(
        cost_env_cls(constant_cost=1.0),
        cost_limit=0.0,
        lagrangian_lr=10.0,
        max_multiplier=3.0,
    )
    model.learn(20)
    assert model.lagrange_multiplier == 3.0


def test_cost_gae_is_reward_gae_of_the_costs():
    from gymnasium import spaces

    box = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    rng = np.random.default_rng(0)
    n, e = 12, 2
    costs = rng.uniform(size=(n, e)).astype(np.float32)
    cvals = rng.uniform(size=(n, e)).astype(np.float32)
    starts = (rng.uniform(size=(n, e)) < 0.2).astype(np.float32)
    ours = CostRolloutBuffer(n, box, box, "cpu", gae_lambda=0.9, gamma=0.95, n_envs=e)
    ref = RolloutBuffer(n, box, box, "cpu", gae_lambda=0.9, gamma=0.95, n_envs=e)
    for t in range(n):
        common = (np.zeros((e, 1)), np.zeros((e, 1)), np.ones(e), starts[t])
        ours.add(
            *common,
            th.zeros(e, 1),
            th.zeros(e),
            cost=costs[t],
            cost_value=th.as_tensor(cvals[t]),
        )
        ref.add(*common[:2], costs[t], starts[t], th.as_tensor(cvals[t]), th.zeros(e))
    last_c, dones = th.as_tensor([[0.3], [0.7]]), np.array([0.0, 1.0])
    ours.compute_returns_and_advantage(th.zeros(e, 1), dones, last_cost_values=last_c)
    ref.compute_returns_and_advantage(last_c, dones)
    np.testing.assert_allclose(ours.cost_advantages, ref.advantages, rtol=1e-6)
    np.testing.assert_allclose(ours.cost_returns, ref.returns, rtol=1e-6)
    assert (
        ours.advantages.shape == (n, e) and ours.cost_advantages is not ours.advantages
    )
    # Reward GAE is untouched (rewards 1, values 0).
    assert np.all(ours.advantages > 0)
    batch = next(ours.get(batch_size=None))
    assert batch.cost_returns.shape == (n * e,)


def test_penalty_trades_reward_for_cost(cost_env_cls):
    """Reward = a, cost = [a > 0]: PPO learns a > 0, a large fixed multiplier a < 0."""
    env_kw = {"n_steps": 64, "batch_size": 64, "n_epochs": 5, "learning_rate": 1e-2}
    ppo = PPO(
        "MlpPolicy", cost_env_cls(), seed=0, device="cpu", policy_kwargs=NET, **env_kw
    )
    ppo.learn(600)
    lag = _model(
        cost_env_cls(),
        cost_limit=0.0,
        lagrangian_lr=0.0,
        initial_multiplier=20.0,
        **env_kw,
    )
    lag.learn(600)
    obs = np.linspace(0.0, 0.8, 5, dtype=np.float32)[:, None]
    a_ppo = ppo.predict(obs, deterministic=True)[0]
    a_lag = lag.predict(obs, deterministic=True)[0]
    assert np.all(a_ppo > 0.2)
    assert np.all(a_lag < 0.0)


def test_save_load_round_trip_and_seeded_runs(cost_env_cls, tmp_path):
    def run():
        model = _model(cost_env_cls(), cost_limit=0.5, lagrangian_lr=0.2)
        model.learn(60)
        return model

    a, b = run(), run()
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert th.equal(pa, pb)
    assert a.lagrange_multiplier == b.lagrange_multiplier > 0.0
    a.save(tmp_path / "lag.zip")
    loaded = PPOLagrangian.load(tmp_path / "lag.zip", device="cpu")
    assert loaded.lagrange_multiplier == a.lagrange_multiplier
    assert loaded.cost_limit == 0.5
    obs = np.linspace(0.0, 1.0, 7, dtype=np.float32)[:, None]
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0],
        a.predict(obs, deterministic=True)[0],
    )
    with th.no_grad():
        t = th.as_tensor(obs)
        assert th.equal(loaded.policy.predict_costs(t), a.policy.predict_costs(t))


def test_cost_critic_learns_the_cost_to_go(cost_env_cls):
    # Cost 1 per step over terminating 5-step episodes: at time t the cost to
    # go is sum_{k < 5 - t} gamma^k.
    gamma = 0.9
    model = _model(
        cost_env_cls(constant_cost=1.0, terminal=True),
        n_steps=50,
        batch_size=50,
        gae_lambda=1.0,
        gamma=gamma,
        n_epochs=10,
        learning_rate=3e-2,
        lagrangian_lr=0.0,
    )
    model.learn(300)
    t = np.arange(5)
    with th.no_grad():
        obs = th.as_tensor((t / 5)[:, None], dtype=th.float32)
        pred = model.policy.predict_costs(obs).numpy().ravel()
    np.testing.assert_allclose(pred, (1 - gamma ** (5 - t)) / (1 - gamma), rtol=0.2)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"lagrangian_lr": -1.0}, "lagrangian_lr"),
        ({"initial_multiplier": -0.1}, "initial_multiplier"),
        ({"cost_limit": float("nan")}, "cost_limit"),
        ({"initial_multiplier": 2.0, "max_multiplier": 1.0}, "max_multiplier"),
    ],
)
def test_bad_settings_name_the_argument(cost_env_cls, kwargs, argument):
    with pytest.raises(ValueError, match=argument) as err:
        _model(cost_env_cls(), **kwargs)
    assert err.value.argument == argument


def test_rollout_buffer_class_must_keep_costs(cost_env_cls):
    with pytest.raises(TypeError, match="CostRolloutBuffer"):
        _model(cost_env_cls(), rollout_buffer_class=RolloutBuffer)
