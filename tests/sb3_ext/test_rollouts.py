"""The rollout collection shared by SAPORM and PPOLagrangian (sb3_ext.rollouts)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from envs.toy import CostToyEnv, LeaderFollowEnv
from pcbf_filter.errors import InvalidTypeError
from sb3_ext.ppo_lagrangian import PPOLagrangian
from sb3_ext.saporm import SAPORM, SAPORMRolloutBuffer

th.set_num_threads(1)

NET = {"net_arch": {"pi": [8], "vf": [8]}}


class _Noop(BaseCallback):
    def _on_step(self) -> bool:
        return True


def _collect(model, buffer=None) -> None:
    """One rollout of ``model.n_steps`` into ``buffer`` (default: the model's)."""
    model._setup_learn(model.n_steps)
    cb = _Noop()
    cb.init_callback(model)
    buf = model.rollout_buffer if buffer is None else buffer
    model.collect_rollouts(model.env, cb, buf, model.n_steps)


def _lagrangian(**kw) -> PPOLagrangian:
    kw.setdefault("n_steps", 20)
    model = PPOLagrangian(
        "MlpPolicy",
        CostToyEnv(constant_cost=1.0, **kw.pop("env_kw", {})),
        policy_kwargs=NET,
        batch_size=10,
        seed=0,
        device="cpu",
        **kw,
    )
    model.set_logger(configure(None, []))
    return model


def test_truncated_episodes_bootstrap_reward_and_cost_with_the_critics():
    # CostToyEnv: 5-step episodes ending truncated in the state t / 5 = 1,
    # cost 1 every step, reward the clipped action.
    model = _lagrangian()
    _collect(model)
    buf = model.rollout_buffer
    ends = np.isclose(buf.observations[:, 0, 0], 0.8)  # the step before s_T
    assert ends.sum() == 4
    terminal = th.ones(1, 1)
    with th.no_grad():
        v_r = float(model.policy.predict_values(terminal))
        v_c = float(model.policy.predict_costs(terminal))
    np.testing.assert_allclose(buf.costs[ends, 0], 1.0 + model.gamma * v_c, rtol=1e-6)
    np.testing.assert_array_equal(buf.costs[~ends, 0], 1.0)
    reward = np.clip(buf.actions[:, 0, 0], -1.0, 1.0)
    np.testing.assert_allclose(
        buf.rewards[ends, 0] - reward[ends], model.gamma * v_r, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(buf.rewards[~ends, 0], reward[~ends], rtol=1e-6)
    # The episode sums are taken before the bootstrap: 5 steps of cost 1.
    assert model._rollout_ep_costs == [5.0] * 4
    assert model.episode_cost() == 5.0


def test_without_a_cost_critic_costs_are_stored_raw_and_have_no_gae():
    model = SAPORM(
        "MlpPolicy",
        LeaderFollowEnv(),
        n_steps=180,
        policy_kwargs=NET,
        seed=0,
        device="cpu",
    )
    _collect(model)
    buf = model.rollout_buffer
    assert set(np.unique(buf.costs)) <= {0.0, 1.0}  # info["cost"], no V_c term
    assert buf.costs.any()
    assert not buf.cost_values.any() and not buf.cost_advantages.any()
    assert len(model._rollout_ep_costs) == 3


def test_samples_align_extra_arrays_with_sb3s_own():
    # Two envs; each stored array encodes its (step, env) so a batch row must
    # carry the same code in every field, whatever the shuffle.
    box = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    n, e, k = 6, 2, 3
    buf = SAPORMRolloutBuffer(n, box, box, "cpu", n_envs=e)
    code = (10 * np.arange(n)[:, None] + np.arange(e)[None, :]).astype(np.float32)
    for t in range(n):
        c = code[t]
        buf.add(
            c[:, None],
            c[:, None],
            np.zeros(e),
            np.zeros(e),
            th.as_tensor(c[:, None]),
            th.zeros(e),
            cbf_A=np.broadcast_to(c[:, None, None, None], (e, 2, k, 1)).copy(),
            cbf_b=np.broadcast_to(c[:, None, None], (e, 2, k)).copy(),
            cbf_valid=np.ones((e, 2, k), bool),
            cost=c,
            cost_value=th.as_tensor(c[:, None]),
        )
    buf.compute_returns_and_advantage(th.zeros(e, 1), np.zeros(e))
    np.random.seed(0)  # noqa: NPY002  (the buffer's shuffle)
    batch = next(buf.get(batch_size=5))
    assert batch._fields[-5:] == (
        "cost_advantages",
        "cost_returns",
        "cbf_A",
        "cbf_b",
        "cbf_valid",
    )
    rows = batch.observations[:, 0]
    assert batch.old_values.shape == batch.cost_returns.shape == (5,)
    assert batch.cbf_A.shape == (5, 2, k, 1) and batch.cbf_b.shape == (5, 2, k)
    assert th.equal(batch.old_values, rows)
    assert th.equal(batch.cbf_A[:, 1, 2, 0], rows)
    assert th.equal(batch.cbf_b[:, 0, 1], rows)
    flat_costs = buf.costs.flatten()  # flattened in place, SB3's order
    flat_obs = buf.observations[:, 0]
    np.testing.assert_array_equal(flat_costs, flat_obs)


def test_collect_rollouts_names_a_buffer_of_the_wrong_class():
    model = _lagrangian()
    box = model.observation_space
    plain = RolloutBuffer(20, box, model.action_space, "cpu")
    with pytest.raises(InvalidTypeError, match="rollout_buffer") as err:
        _collect(model, plain)
    assert err.value.argument == "rollout_buffer"


@pytest.mark.parametrize("algo", ["ppo-lag", "saporm"])
def test_episode_cost_bookkeeping_is_not_saved(algo, tmp_path):
    if algo == "ppo-lag":
        model = _lagrangian()
    else:
        model = SAPORM(
            "MlpPolicy", LeaderFollowEnv(max_steps=12), n_steps=24, device="cpu"
        )
        model.set_logger(configure(None, []))
    model.learn(model.n_steps)
    assert model._rollout_ep_costs
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as zf:
        data = json.loads(zf.read("data"))
    for name in ("_ep_cost_running", "_rollout_ep_costs", "_cost_window"):
        assert name not in data
    loaded = type(model).load(tmp_path / "m.zip", device="cpu")
    assert loaded.episode_cost() is None
