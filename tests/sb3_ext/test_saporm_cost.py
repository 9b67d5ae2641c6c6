"""SAPORM beyond the paper: the CPO cost constraint and the coupled (Euclidean) rows."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.policies import ActorCriticPolicy

import envs  # noqa: F401  (registers the ids)
from envs.toy import LeaderFollowEnv
from pcbf_filter import FilterConfig, InvalidArgumentError, constraints_from_states
from sb3_ext.ppo_lagrangian import CostActorCriticPolicy
from sb3_ext.saporm import SAPORM, OptimCase

th.set_num_threads(1)

NET = {"net_arch": {"pi": [16, 16], "vf": [16]}}


def _model(env=None, **kw) -> SAPORM:
    kw.setdefault("policy_kwargs", NET)
    kw.setdefault("n_steps", 96)
    kw.setdefault("batch_size", 32)
    kw.setdefault("n_critic_updates", 2)
    kw.setdefault("seed", 0)
    kw.setdefault("device", "cpu")
    kw.setdefault("cbf_dt", 0.2)
    model = SAPORM("MlpPolicy", env or LeaderFollowEnv(), **kw)
    model.set_logger(configure(None, []))
    return model


def _collect(model: SAPORM) -> None:
    """One real rollout into the buffer (no update)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _Noop(BaseCallback):
        def _on_step(self) -> bool:
            return True

    model._setup_learn(model.n_steps)
    cb = _Noop()
    cb.init_callback(model)
    model.collect_rollouts(model.env, cb, model.rollout_buffer, model.n_steps)


def _terms(model):
    data = next(iter(model.rollout_buffer.get(None)))
    params = model.actor_parameters(data.observations)
    return data, params, model.policy_terms(data, params)


def test_cost_limit_selects_the_cost_critic_policy_and_is_validated():
    assert isinstance(_model(cost_limit=1.0).policy, CostActorCriticPolicy)
    assert type(_model().policy) is not CostActorCriticPolicy
    with pytest.raises(InvalidArgumentError, match="cost_limit"):
        _model(cost_limit=-1.0)
    with pytest.raises(InvalidArgumentError, match="cost_limit"):
        _model(cost_limit=float("nan"))
    with pytest.raises(TypeError, match="cost_limit"):
        _model(cost_limit=True)
    with pytest.raises(TypeError, match="policy"):
        SAPORM(ActorCriticPolicy, LeaderFollowEnv(), cost_limit=1.0)


def test_cost_constraint_is_the_measured_episode_cost_plus_the_cpo_surrogate():
    model = _model(cost_limit=1.0, n_steps=180)  # three 60-step episodes
    _collect(model)
    ep_costs = list(model._rollout_ep_costs)
    assert len(ep_costs) == 3
    expected = float(np.mean(ep_costs))
    assert expected > 0  # the random policy gets within r_safe of the leader
    # The buffer's costs are info["cost"] (0/1 here), the last step of each
    # time-limited episode plus gamma V_c of its terminal state.
    costs = model.rollout_buffer.costs.reshape(-1)
    plain = np.isin(costs, [0.0, 1.0])
    assert (~plain).sum() <= len(ep_costs)  # only truncated episode ends
    data, params, terms = _terms(model)
    assert terms.J.shape == (3,)
    # At the rollout policy ratio = 1 and A_c is centred: J_c is the measurement.
    assert terms.J[2] == pytest.approx(expected, rel=1e-5)
    # Its gradient is (1 / (1 - gamma)) grad mean(ratio A_c).
    dist = model.policy.get_distribution(data.observations)
    ratio = th.exp(dist.log_prob(data.actions) - data.old_log_prob)
    adv_c = data.cost_advantages - data.cost_advantages.mean()
    surrogate = (ratio * adv_c).mean() / (1.0 - model.gamma)
    grads = th.autograd.grad(surrogate, params)
    flat = th.cat([g.reshape(-1) for g in grads])
    np.testing.assert_allclose(terms.C[2].numpy(), flat.numpy(), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(model.constraint_limits(), [0.0, 0.0, 1.0])


def test_binding_cost_constraint_turns_the_step_away_from_costly_actions():
    """Reward and cost both favour raising the mean; above the cost limit
    SAPORM must lower it, without the limit it raises it."""

    def step_direction(cost_limit):
        model = _model(cost_limit=cost_limit, n_steps=180)
        _collect(model)
        buf = model.rollout_buffer
        next(iter(buf.get(None)))  # flattens the arrays in place (buffer order)
        obs = th.as_tensor(buf.observations)
        with th.no_grad():
            mu = model.policy.get_distribution(obs).mode().numpy()
        sign = np.where(buf.actions > mu, 1.0, -1.0).astype(np.float32)
        buf.advantages[:] = sign
        buf.cost_advantages[:] = sign
        buf.cbf_valid[:] = 0.0  # only the cost constraint is in play
        model._rollout_ep_costs = [5.0]
        _, params, terms = _terms(model)
        prop = model.propose_step(terms.g, terms.C, terms.J, terms.hvp)
        model._set_params(
            params, [p.detach().clone() for p in params], 1e-2 * prop.direction
        )
        with th.no_grad():
            mu_new = model.policy.get_distribution(obs).mode().numpy()
        return prop, float(np.mean(mu_new - mu))

    prop, move = step_direction(cost_limit=1.0)
    assert prop.used[2]
    assert prop.case in (OptimCase.RECOVERY, OptimCase.FEASIBLE_ACTIVE)
    assert move < 0
    prop_loose, move_loose = step_direction(cost_limit=100.0)
    assert prop_loose.case in (OptimCase.FEASIBLE_INACTIVE, OptimCase.UNCONSTRAINED)
    assert move_loose > 0


def test_cost_critic_regresses_on_the_cost_returns():
    """The update fits V_c to the rollout's TD(lambda) cost returns (and
    leaves the value critic's targets alone)."""
    model = _model(cost_limit=1.0, n_steps=240, n_critic_updates=30)
    _collect(model)
    buf = model.rollout_buffer
    obs = th.as_tensor(buf.observations.reshape(-1, 3))
    target = th.as_tensor(buf.cost_returns.reshape(-1))
    assert float(target.std()) > 0.1  # a real regression problem

    def error() -> float:
        with th.no_grad():
            pred = model.policy.predict_costs(obs).flatten()
        return float(((pred - target) ** 2).mean())

    before = error()
    model.train()
    assert error() < 0.5 * before
    assert model.logger.name_to_value["train/episode_cost"] == pytest.approx(
        np.mean(model._rollout_ep_costs)
    )


def test_cost_model_save_load_identical_predictions(tmp_path):
    model = _model(cost_limit=0.5, n_steps=120)
    model.learn(240)
    model.save(tmp_path / "m.zip")
    loaded = SAPORM.load(tmp_path / "m.zip", device="cpu")
    assert isinstance(loaded.policy, CostActorCriticPolicy)
    assert loaded.cost_limit == 0.5
    obs = np.stack([LeaderFollowEnv().reset(seed=s)[0] for s in range(8)])
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0],
        loaded.predict(obs, deterministic=True)[0],
    )
    with th.no_grad():
        t = th.as_tensor(obs)
        np.testing.assert_array_equal(
            model.policy.predict_costs(t).numpy(),
            loaded.policy.predict_costs(t).numpy(),
        )


def test_cost_runs_are_seeded():
    a = _model(cost_limit=0.5, n_steps=64)
    a.learn(192)
    b = _model(cost_limit=0.5, n_steps=64)
    b.learn(192)
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert th.equal(pa, pb)


def test_coupled_rows_fill_the_first_group_and_leave_the_second_empty():
    env = gym.make("RampMergeMulti-v0")
    model = _model(env=env, cbf_dt=None, filter_kwargs={"order": 2, "mode": "coupled"})
    env.reset(seed=3)
    rows = model._step_extras(model.env)
    A, b, valid = rows["cbf_A"], rows["cbf_b"], rows["cbf_valid"]
    state = model.env.env_method("safety_state")
    A_ref, b_ref, valid_ref = constraints_from_states(
        state, FilterConfig(order=2, mode="coupled")
    )
    k = A_ref.shape[1]
    assert A.shape == (1, 2, k, 1)
    box = state[0]
    best = np.minimum(A_ref * box.action_low, A_ref * box.action_high).sum(axis=2)
    np.testing.assert_allclose(A[:, 0], A_ref, rtol=1e-6)
    np.testing.assert_allclose(b[:, 0], np.maximum(b_ref, best), rtol=1e-6)
    np.testing.assert_array_equal(valid[:, 0], valid_ref)
    assert not valid[:, 1].any()
    model.learn(96)
    assert model.logger.name_to_value["train/constraint_y_dropped"] == 1.0


# ------------------------------------------------------------ episode costs


def test_episode_cost_is_the_rollouts_mean_else_the_window_else_none() -> None:
    """``J_c``'s measured value: the mean cost of the episodes that ended in
    the last rollout, the recent-episode window if none did, None before any."""
    model = _model(LeaderFollowEnv(max_steps=12), cost_limit=0.5)
    assert model.episode_cost() is None
    model._rollout_ep_costs = [1.0, 3.0]
    model._cost_window.extend([5.0, 7.0])
    assert model.episode_cost() == 2.0
    model._rollout_ep_costs = []
    assert model.episode_cost() == 6.0
    _collect(model)
    ended = model.rollout_buffer.episode_starts[1:].sum() + model._last_episode_starts
    assert len(model._rollout_ep_costs) == int(ended.sum()) > 0
    assert model.episode_cost() == pytest.approx(np.mean(model._rollout_ep_costs))


def test_the_std_is_learnt() -> None:
    model = _model(LeaderFollowEnv(max_steps=12))
    _collect(model)
    data = next(iter(model.rollout_buffer.get(None)))
    assert any(
        p is model.policy.log_std for p in model.actor_parameters(data.observations)
    )
