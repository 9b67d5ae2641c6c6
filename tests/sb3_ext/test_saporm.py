"""SAPORM: the constrained update on hand-made batches, and the SB3 integration."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from sb3_contrib import TRPO
from sb3_contrib.common.utils import conjugate_gradient_solver, flat_grad
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from envs.toy import LeaderFollowEnv, NoSafetyEnv
from pcbf_filter.errors import InvalidArgumentError
from sb3_ext.saporm import SAPORM, OptimCase
from sb3_ext.saporm.buffers import SAPORMRolloutBuffer
from sb3_ext.saporm.constraints import action_mean, axis_mask, constraint_values

th.set_num_threads(1)

NET = {"net_arch": {"pi": [16, 16], "vf": [16]}}
N = 96  # steps in the hand-made batch


def _model(env=None, **kw) -> SAPORM:
    kw.setdefault("policy_kwargs", NET)
    kw.setdefault("n_steps", N)
    kw.setdefault("batch_size", 32)
    kw.setdefault("n_critic_updates", 2)
    kw.setdefault("seed", 0)
    kw.setdefault("device", "cpu")
    kw.setdefault("cbf_dt", 0.2)
    model = SAPORM("MlpPolicy", env or LeaderFollowEnv(), **kw)
    model.set_logger(configure(None, []))
    return model


def _fill(model, rows, *, trpo_buffer: RolloutBuffer | None = None) -> np.ndarray:
    """Fill ``model``'s buffer with a fixed batch; ``rows(obs, mu)`` -> (A, b).

    Actions sit 0.5 above the policy mean with advantage +1 (below: -1), so the
    surrogate pushes every mean up. Returns the policy means (N, 1).
    """
    rng = np.random.default_rng(1)
    env = LeaderFollowEnv()
    env.reset(seed=0)
    obs_all = []
    for _ in range(N):
        o, *_, term, trunc, _ = env.step(rng.uniform(-1, 1, size=1))
        obs_all.append(o)
        if term or trunc:
            env.reset()
    obs_all = np.array(obs_all, dtype=np.float32)
    with th.no_grad():
        dist = model.policy.get_distribution(th.as_tensor(obs_all))
        mu = dist.mode().numpy()
        values = model.policy.predict_values(th.as_tensor(obs_all))
    sign = np.where(rng.uniform(size=(N, 1)) < 0.5, 1.0, -1.0).astype(np.float32)
    actions = mu + 0.5 * sign
    with th.no_grad():
        log_probs = dist.log_prob(th.as_tensor(actions))
    A, b = rows(obs_all, mu)
    buffers = [model.rollout_buffer] + (
        [trpo_buffer] if trpo_buffer is not None else []
    )
    for buf in buffers:
        buf.reset()
        for t in range(N):
            kw = {}
            if isinstance(buf, SAPORMRolloutBuffer):
                kw = {
                    "cbf_A": A[t][None],
                    "cbf_b": b[t][None],
                    "cbf_valid": np.ones(b[t][None].shape, bool),
                }
            buf.add(
                obs_all[t][None],
                actions[t][None],
                np.zeros(1, np.float32),
                np.array([t == 0], np.float32),
                values[t : t + 1],
                log_probs[t : t + 1],
                **kw,
            )
        buf.compute_returns_and_advantage(th.zeros(1, 1), np.zeros(1))
        buf.advantages[:] = sign
    return mu


def _rows(x_offset, y_offset=None, a_y=0.0):
    """Rows ``A mu - b = offset`` at the current mean (x), y row optional."""

    def rows(obs, mu):
        n = len(obs)
        A = np.zeros((n, 2, 1, 1), np.float32)
        b = np.zeros((n, 2, 1), np.float32)
        A[:, 0, 0, 0] = 1.0
        b[:, 0, 0] = mu[:, 0] - x_offset(n)
        A[:, 1, 0, 0] = a_y
        b[:, 1, 0] = (-a_y * mu[:, 0] - y_offset(n)) if y_offset else 5.0
        if a_y == 0.0 and y_offset is None:
            b[:, 1, 0] = -3.0  # constant violation: A = 0, b < 0
        return A, b

    return rows


def _terms(model):
    data = next(iter(model.rollout_buffer.get(None)))
    params = model.actor_parameters(data.observations)
    return data, params, model.policy_terms(data, params)


def test_no_violation_equals_trpo_step():
    model = _model()
    trpo = TRPO(
        "MlpPolicy",
        LeaderFollowEnv(),
        n_steps=N,
        batch_size=32,
        n_critic_updates=2,
        policy_kwargs=NET,
        seed=0,
        device="cpu",
    )
    trpo.set_logger(configure(None, []))
    trpo.policy.load_state_dict(model.policy.state_dict())
    # Every state satisfies its rows with margin 2: J = 0 and no gradient.
    _fill(
        model,
        _rows(lambda n: np.full(n, -2.0), lambda n: np.full(n, -2.0), 1.0),
        trpo_buffer=trpo.rollout_buffer,
    )

    _, _, terms = _terms(model)
    assert np.all(terms.J == 0.0)
    th.manual_seed(7)
    prop = model.propose_step(terms.g, terms.C, terms.J, terms.hvp)
    assert prop.case == OptimCase.UNCONSTRAINED and not prop.used.any()
    # TRPO's step with the same CG settings and the same CG start.
    th.manual_seed(7)
    x = conjugate_gradient_solver(terms.hvp, terms.g, max_iter=trpo.cg_max_steps)
    trpo_step = np.sqrt(2 * trpo.target_kl / float(x @ terms.hvp(x))) * x
    assert th.allclose(prop.direction, trpo_step, rtol=1e-4, atol=1e-7)

    # End to end: one train() of each from identical states and RNG.
    # (both algorithms draw their minibatches from SB3's global numpy RNG)
    th.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002
    model.train()
    th.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002
    trpo.train()
    sap = dict(model.policy.named_parameters())
    for name, p in trpo.policy.named_parameters():
        if "value" not in name:
            assert th.allclose(sap[name], p, rtol=1e-4, atol=1e-6), name
    assert model.logger.name_to_value["train/optim_case"] == OptimCase.UNCONSTRAINED


def _kl_and_J(model, data, params, direction, coef=1.0):
    original = [p.detach().clone() for p in params]
    with th.no_grad():
        old = copy.copy(model.policy.get_distribution(data.observations))
        model._set_params(params, original, coef * direction)
        new = model.policy.get_distribution(data.observations)
        kl = float(kl_divergence(new, old).mean())
        J = constraint_values(
            action_mean(new, None),
            data.cbf_A,
            data.cbf_b,
            data.cbf_valid,
            model.constraint_aggregation,
        ).numpy()
        model._set_params(params, original, None)
    return kl, J


def test_violated_feasible_step_meets_linearized_constraints_and_kl():
    model = _model()

    # 30% of the states violate the x row by 0.05 (upper bound on the mean); the
    # y row is a lower bound violated by 0.03 on other states; the surrogate
    # pushes the mean up, against the x row.
    def x_off(n):
        off = np.full(n, -0.5)
        off[: int(0.3 * n)] = 0.05
        return off

    def y_off(n):
        off = np.full(n, -0.5)
        off[-int(0.2 * n) :] = 0.03
        return off

    _fill(model, _rows(x_off, y_off, a_y=-1.0))
    _, _, terms = _terms(model)
    assert terms.J[0] == pytest.approx(0.3 * 0.05, rel=0.05)
    assert terms.J[1] > 0
    prop = model.propose_step(terms.g, terms.C, terms.J, terms.hvp)
    assert prop.used.all()
    assert prop.case == OptimCase.FEASIBLE_ACTIVE
    assert prop.nu[0] > 0 and prop.lam > 0
    # Linearized constraints with the exact gradients hold after the step.
    lin = terms.J + (terms.C @ prop.direction).numpy()
    assert np.all(lin <= 1e-6)
    # KKT: complementary slackness of the constraint multipliers, tight KL model.
    assert np.allclose(prop.nu * lin, 0.0, atol=1e-5)
    kl_model = 0.5 * float(prop.direction @ terms.hvp(prop.direction))
    assert kl_model == pytest.approx(model.target_kl, rel=1e-4)
    # And the real update keeps KL <= delta and lowers J_x.
    J_before = terms.J.copy()
    model.train()
    logged = model.logger.name_to_value
    assert logged["train/is_line_search_success"] == 1.0
    assert 0 < logged["train/kl_divergence_loss"] <= model.target_kl
    assert logged["train/constraint_x_new"] < J_before[0]
    assert logged["train/optim_case"] == OptimCase.FEASIBLE_ACTIVE


def test_infeasible_recovery_lowers_J():
    model = _model()
    _fill(model, _rows(lambda n: np.full(n, 3.0)))
    data, params, terms = _terms(model)
    assert terms.J[0] == pytest.approx(3.0, rel=1e-4)
    # y row: A = 0, b < 0 -> constant violation, excluded from the dual.
    assert terms.J[1] == pytest.approx(3.0)
    prop = model.propose_step(terms.g, terms.C, terms.J, terms.hvp)
    assert prop.case == OptimCase.RECOVERY
    assert list(prop.used) == [True, False]
    assert prop.delta_min > model.target_kl
    # The recovery step is the paper's -sqrt(2 delta / c^T H^-1 c) H^-1 c.
    th.manual_seed(0)
    _, J_after = _kl_and_J(model, data, params, prop.direction)
    assert J_after[0] < terms.J[0]
    assert J_after[1] == pytest.approx(terms.J[1])
    kl_model = 0.5 * float(prop.direction @ terms.hvp(prop.direction))
    assert kl_model == pytest.approx(model.target_kl, rel=1e-4)
    model.train()
    logged = model.logger.name_to_value
    assert logged["train/optim_case"] == OptimCase.RECOVERY
    assert logged["train/constraint_x_new"] < terms.J[0]
    assert logged["train/constraint_y_dropped"] == 1.0
    assert logged["train/kl_divergence_loss"] <= model.target_kl


def test_mean_aggregation_is_the_papers_literal_form():
    model = _model(constraint_aggregation="mean")
    off = np.linspace(-1.0, 0.5, N)
    _fill(model, _rows(lambda n: off))
    _, _, terms = _terms(model)
    assert terms.J[0] == pytest.approx(off.mean(), abs=1e-5)  # no positive part
    pos = _model()
    _fill(pos, _rows(lambda n: off))
    _, _, t2 = _terms(pos)
    assert t2.J[0] == pytest.approx(np.maximum(off, 0).mean(), abs=1e-5)


def test_rows_align_with_observations_including_resets():
    model = _model(n_steps=150)  # episodes of 60 steps: two auto-resets
    model.learn(150)
    buf = model.rollout_buffer
    obs = buf.observations.reshape(-1, 3)  # flattened by train()'s get()
    A = buf.cbf_A.reshape(-1, 2, buf.n_vehicles, 1)
    # LeaderFollowEnv: A_x = -2 cbf_dt dx u_max with dx = -gap = -50 obs[0].
    expected = 2 * 0.2 * 3.0 * 50.0 * obs[:, 0]
    np.testing.assert_allclose(A[:, 0, 0, 0], expected, rtol=1e-4, atol=1e-4)
    assert np.all(A[:, 1, 0, 0] == 0.0)  # y rows: dy = 0


def test_ep_cost_mean_is_logged_from_info_cost(tmp_path):
    import csv

    from sb3_ext import SafetyLoggingCallback

    model = _model(n_steps=120)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    cb = SafetyLoggingCallback()
    model.learn(240, callback=cb)
    env = LeaderFollowEnv()
    costs = list(cb.ep_costs)
    assert len(costs) >= 3
    assert all(0 <= c <= env.max_steps and c == int(c) for c in costs)
    assert any(c > 0 for c in costs)  # the random policy does get close
    with open(tmp_path / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    # The last dump comes after the last rollout: it saw every finished episode.
    assert float(rows[-1]["rollout/ep_cost_mean"]) == pytest.approx(np.mean(costs))


def test_env_without_safety_state_raises_type_error():
    with pytest.raises(TypeError, match="safety_state"):
        SAPORM("MlpPolicy", NoSafetyEnv())
    with pytest.raises(TypeError, match="Box"):
        SAPORM("MlpPolicy", gym.make("CartPole-v1"))


@pytest.mark.parametrize(
    ("kw", "arg"),
    [
        ({"r_safe": -1.0}, "r_safe"),
        ({"eta": 1.5}, "eta"),
        ({"constraint_aggregation": "avg"}, "constraint_aggregation"),
        ({"constraint_aggregation": "worst_state"}, "constraint_aggregation"),
        ({"constraint_limit": (0.1, 0.2, 0.3)}, "constraint_limit"),
        ({"line_search_shrinking_factor": 1.0}, "line_search_shrinking_factor"),
        ({"relax_unattainable": 1}, "relax_unattainable"),
        ({"target_kl": 0.0}, "target_kl"),
        ({"kl_tolerance": -0.1}, "kl_tolerance"),
        ({"constraint_cg_max_steps": 0}, "constraint_cg_max_steps"),
        ({"rollout_buffer_class": RolloutBuffer}, "rollout_buffer_class"),
    ],
)
def test_bad_settings_name_the_argument(kw, arg):
    with pytest.raises(InvalidArgumentError, match=arg) as err:
        SAPORM("MlpPolicy", LeaderFollowEnv(), **kw)
    assert err.value.argument == arg


@pytest.mark.parametrize("removed", ["deterministic_episodes", "log_std_final"])
def test_removed_keywords_are_rejected(removed):
    with pytest.raises(TypeError, match=removed):
        SAPORM("MlpPolicy", LeaderFollowEnv(), **{removed: 0.5})


@pytest.mark.parametrize(
    ("kw", "cases", "param_sum"),
    [
        ({}, [3, 0, 3, 3], 9.729339444165817),
        (
            {"sub_sampling_factor": 2, "constraint_aggregation": "mean"},
            [1, 1, 1, 3],
            9.511814545374364,
        ),
    ],
)
def test_seeded_update_matches_the_recorded_parameters(kw, cases, param_sum):
    # Recorded before the line search and the case selection moved out of
    # train() / propose_step (the refactor kept the update bit-identical).
    model = _model(n_steps=64, **kw)
    logged = []
    record = model.logger.record

    def spy(key, value, exclude=None):
        if key == "train/optim_case":
            logged.append(value)
        record(key, value, exclude)

    model.logger.record = spy
    model.learn(256)
    params = th.cat([p.detach().reshape(-1) for p in model.policy.parameters()])
    assert logged == cases
    # 1e-5: bit-identical on one machine, but torch's CPU kernels differ
    # between machines in their last bits and four trust-region updates grow
    # that to 3e-8 .. 8e-7 relative (another 2-core machine).
    assert float(params.double().sum()) == pytest.approx(param_sum, rel=1e-5)


def test_saporm_alone_leaves_ep_cost_mean_to_the_callback():
    model = _model(n_steps=64)
    keys = []
    record = model.logger.record

    def spy(key, value, exclude=None):
        keys.append(key)
        record(key, value, exclude)

    model.logger.record = spy
    model.learn(192)
    assert "train/optim_case" in keys and "rollout/ep_rew_mean" in keys
    assert "rollout/ep_cost_mean" not in keys
    assert not hasattr(model, "ep_cost_buffer")


def test_seeded_runs_identical_and_save_load(tmp_path):
    def run():
        m = _model(n_steps=64, seed=5)
        m.learn(192)
        return m

    a, b = run(), run()
    for (na, pa), (_, pb) in zip(
        a.policy.state_dict().items(), b.policy.state_dict().items(), strict=True
    ):
        assert th.equal(pa, pb), na
    assert a.logger.name_to_value["train/optim_case"] in (0, 1, 2, 3)
    path = tmp_path / "sap.zip"
    a.save(path)
    loaded = SAPORM.load(path, device="cpu")
    assert loaded.filter_config == a.filter_config
    assert loaded.constraint_aggregation == a.constraint_aggregation
    obs = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        a.predict(obs, deterministic=True)[0],
        loaded.predict(obs, deterministic=True)[0],
    )
    # Loaded with an env it keeps learning.
    loaded.set_env(LeaderFollowEnv())
    loaded.set_logger(configure(None, []))
    loaded.learn(64)


def test_n_envs_2_subproc():
    venv = make_vec_env(
        LeaderFollowEnv,
        n_envs=2,
        vec_env_cls=SubprocVecEnv,
        vec_env_kwargs={"start_method": "fork"},
    )
    try:
        model = _model(venv, n_steps=32)
        model.learn(128)
        assert model.rollout_buffer.cbf_A.shape[0] == 64  # flattened 32 x 2
    finally:
        venv.close()


def test_n_envs_2_dummy_and_predict_without_safety_state():
    venv = DummyVecEnv([LeaderFollowEnv, LeaderFollowEnv])
    model = _model(venv, n_steps=32)
    model.learn(64)
    # Prediction needs only observations (deployable with or without a filter).
    action, _ = model.predict(np.zeros((1, 3), np.float32), deterministic=True)
    assert action.shape == (1, 1)


# ---------------------------------------------------------------- RampMerge-v0
def _ramp_env(**kw):
    import envs  # noqa: F401  (registers the ids)

    return gym.make("RampMerge-v0", **kw)


def test_learn_on_ramp_merge_and_save_load(tmp_path):
    model = _model(_ramp_env(), n_steps=128, cbf_dt=0.01)
    model.learn(256)
    logged = model.logger.name_to_value
    for key in (
        "train/optim_case",
        "train/lambda",
        "train/nu_x",
        "train/nu_y",
        "train/constraint_x",
        "train/constraint_y",
        "train/kl_divergence_loss",
        "train/value_loss",
        "train/line_search_steps",
    ):
        assert key in logged and len(key) <= 36, key
    # Same seed -> identical parameters after learn().
    twin = _model(_ramp_env(), n_steps=128, cbf_dt=0.01)
    twin.learn(256)
    for (name, pa), (_, pb) in zip(
        model.policy.state_dict().items(), twin.policy.state_dict().items(), strict=True
    ):
        assert th.equal(pa, pb), name
    path = tmp_path / "ramp.zip"
    model.save(path)
    loaded = SAPORM.load(path, env=_ramp_env(), device="cpu")
    obs, _ = _ramp_env().reset(seed=3)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0],
        loaded.predict(obs, deterministic=True)[0],
    )


def _violation_rate(model, n_episodes=5, seed=100):
    env = _ramp_env()
    steps = cost = 0
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            a, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(a)
            steps += 1
            cost += info["cost"]
            done = term or trunc
    return cost / steps


@pytest.mark.slow
def test_saporm_violates_less_than_ppo_on_ramp_merge():
    budget = 20_000
    rates = {"saporm": [], "ppo": []}
    for seed in (0, 1):
        sap = SAPORM(
            "MlpPolicy", _ramp_env(), n_steps=1024, seed=seed, device="cpu", cbf_dt=0.2
        )
        sap.learn(budget)
        ppo = PPO("MlpPolicy", _ramp_env(), n_steps=1024, seed=seed, device="cpu")
        ppo.learn(budget)
        rates["saporm"].append(_violation_rate(sap))
        rates["ppo"].append(_violation_rate(ppo))
    assert np.mean(rates["saporm"]) < np.mean(rates["ppo"]), rates


def test_gradient_terms_are_autograd_of_J():
    # C rows must be the gradient of the logged J: check by finite differences.
    model = _model()
    off = np.linspace(-0.2, 0.4, N)
    _fill(model, _rows(lambda n: off))
    data, params, terms = _terms(model)
    rng = np.random.default_rng(0)
    v = th.as_tensor(rng.normal(size=terms.C.shape[1]), dtype=th.float32)
    v = v / v.norm()
    eps = 1e-3
    _, Jp = _kl_and_J(model, data, params, v, eps)
    _, Jm = _kl_and_J(model, data, params, v, -eps)
    fd = (Jp[0] - Jm[0]) / (2 * eps)
    assert fd == pytest.approx(float(terms.C[0] @ v), rel=0.05, abs=1e-4)
    assert flat_grad is not None  # the HVP reuses sb3-contrib's flat_grad


def test_paper_defaults_settings():
    from sb3_ext.saporm import PAPER_DEFAULTS, PAPER_TRAJECTORY_LENGTH

    venv = DummyVecEnv([LeaderFollowEnv, LeaderFollowEnv])
    model = SAPORM.with_paper_defaults("MlpPolicy", venv, device="cpu")
    assert model.n_steps * model.n_envs == PAPER_DEFAULTS["n_steps"] == 2000
    assert PAPER_TRAJECTORY_LENGTH == 20
    cfg = model.filter_config
    assert (cfg.alpha, cfg.eta, cfg.dt, cfg.r_safe, cfg.mode) == (
        0.75,
        0.99,
        0.01,
        8.0,
        "decoupled",
    )
    arch = model.policy.net_arch
    assert arch["pi"] == [256, 256] and arch["vf"] == [256]


@pytest.mark.parametrize(
    ("dp", "x_row", "y_row"),
    [
        ((66.0, 5.9), True, False),  # far ahead, lanes < r_safe apart: x only
        ((3.0, 20.0), False, True),  # alongside, laterally clear: y only
        ((3.0, -4.0), True, True),  # inside the square: both
        ((30.0, 20.0), False, False),  # clear along both axes: none
        ((-8.0, 0.0), True, False),  # |dx| = r_safe is clear (h_x = 0)
    ],
)
def test_axis_mask_union_keeps_rows_of_the_axes_without_clearance(dp, x_row, y_row):
    # Both sign conventions of dp give the same mask (|dx|, |dy| only).
    for sign in (1.0, -1.0):
        mask = axis_mask(sign * np.array([[dp]]), 8.0)
        assert mask.shape == (1, 2, 1)
        assert (bool(mask[0, 0, 0]), bool(mask[0, 1, 0])) == (x_row, y_row)


def _rows_on_ramp_arc(axis_selection, relax_unattainable=False, speed=0.0):
    """Ego on the ramp arc (5.9 m from the host lane), host 66 m ahead."""
    env = DummyVecEnv([_ramp_env])
    model = _model(
        env, axis_selection=axis_selection, relax_unattainable=relax_unattainable
    )
    tangent = np.array([0.9, 0.436])  # roughly the arc's direction there
    env.env_method(
        "set_state",
        np.array([-26.0, -5.9]),
        speed * tangent,
        np.array([[40.0, 0.0]]),
        np.array([[11.0, 0.0]]),
    )
    rows = model._step_extras(env)
    A, b, valid = rows["cbf_A"], rows["cbf_b"], rows["cbf_valid"]
    return model, A[0, :, 0, 0], b[0, :, 0], valid[0, :, 0]


def test_far_host_does_not_make_the_ramp_arc_unsafe():
    # Regression: with both decoupled rows enforced, a host 66 m ahead gives a
    # y row violated by every non-braking action (h_y < 0 while the lanes are
    # closer than r_safe), so J_y pushed the policy to stop on the arc.
    _, A_all, b_all, valid_all = _rows_on_ramp_arc("all")
    assert valid_all.all()
    assert b_all[1] < 0.0 and A_all[1] > 0.0  # y row: needs a <= b / A < 0
    model, A, b, valid = _rows_on_ramp_arc("union")
    np.testing.assert_array_equal(valid, [True, False])
    np.testing.assert_allclose(A, A_all)  # same rows, only the selection differs
    np.testing.assert_allclose(b, b_all)
    assert A[0] * 1.0 <= b[0]  # x row holds even at full throttle
    mean = th.ones(1, 1)
    J = constraint_values(
        mean,
        th.as_tensor(A, dtype=th.float32).reshape(1, 2, 1, 1),
        th.as_tensor(b, dtype=th.float32).reshape(1, 2, 1),
        th.as_tensor(valid, dtype=th.float32).reshape(1, 2, 1),
        model.constraint_aggregation,
    )
    assert J.tolist() == [0.0, 0.0]


def test_axis_selection_is_validated():
    with pytest.raises(ValueError, match="axis_selection"):
        _model(axis_selection="both")


@pytest.mark.parametrize("speed", [0.0, 3.0, 9.0])
def test_relax_unattainable_raises_b_to_the_best_box_action(speed):
    # Oracle: b_relaxed = max(b, min over [action_low, action_high] of A a), with
    # the state's own box (the stopped ego cannot brake: action_low is the brake
    # limit). Relaxed rows are met with equality by the best box action.
    _, A, b, valid = _rows_on_ramp_arc("all", relax_unattainable=False, speed=speed)
    model, A_r, b_r, valid_r = _rows_on_ramp_arc(
        "all", relax_unattainable=True, speed=speed
    )
    state = model.env.env_method("safety_state")[0]
    lo, hi = float(state.action_low[0]), float(state.action_high[0])
    np.testing.assert_array_equal(A_r, A)
    np.testing.assert_array_equal(valid_r, valid)
    np.testing.assert_allclose(b_r, np.maximum(b, np.minimum(A * lo, A * hi)))
    assert np.all(b_r >= b)
    assert np.all(np.minimum(A_r * lo, A_r * hi) <= b_r + 1e-9)  # attainable
    if speed == 0.0:
        # Stopped on the arc: the y row is unattainable and gets relaxed.
        assert b[1] < min(A[1] * lo, A[1] * hi) and b_r[1] > b[1]


def test_cbf_rows_with_different_vehicle_counts_per_env():
    # Two envs seeing 1 and 2 hosts: the union mask and the relaxation must
    # follow the filter's padding (padding rows stay invalid).
    from pcbf_filter import SafetyState, constraints_from_states

    def state(p_others):
        p_others = np.asarray(p_others, dtype=float)
        return SafetyState(
            p_ego=np.zeros(2),
            v_ego=np.array([10.0, 0.0]),
            p_others=p_others,
            v_others=np.zeros_like(p_others),
            action_matrix=np.array([[3.0], [0.0]]),
            action_offset=np.zeros(2),
            action_low=np.array([-1.0]),
            action_high=np.array([1.0]),
            dt=0.1,
        )

    states = [state([[20.0, 3.0]]), state([[5.0, 30.0], [4.0, -2.0]])]

    class _Venv:
        def env_method(self, name):
            assert name == "safety_state"
            return states

    model = _model(relax_unattainable=False)
    rows = model._step_extras(_Venv())
    A, b, valid = rows["cbf_A"], rows["cbf_b"], rows["cbf_valid"]
    A0, b0, v0 = constraints_from_states(states, model.filter_config)
    assert A.shape == (2, 2, 2, 1)
    np.testing.assert_array_equal(A.reshape(A0.shape), A0)
    np.testing.assert_array_equal(b.reshape(b0.shape), b0)
    # env 0: host 20 m ahead, 3 m aside -> x row only; env 1: host 1 laterally
    # clear (30 m) -> y row only, host 2 inside the square -> both; padding off.
    np.testing.assert_array_equal(
        valid, [[[True, False], [False, False]], [[False, True], [True, True]]]
    )
    assert v0.reshape(valid.shape)[0, :, 1].tolist() == [False, False]


# ------------------------------------------------------- sub_sampling_factor
def _full_fisher_product(model, params, observations, vector):
    """``H v`` of the mean KL on ``observations``, computed from scratch."""
    with th.no_grad():
        old = copy.copy(model.policy.get_distribution(observations))
    kl = kl_divergence(model.policy.get_distribution(observations), old).mean()
    grad_kl = th.cat(
        [g.reshape(-1) for g in th.autograd.grad(kl, params, create_graph=True)]
    )
    return flat_grad((grad_kl * vector).sum(), params) + model.cg_damping * vector


@pytest.mark.parametrize("factor", [1, 4])
def test_sub_sampling_factor_subsamples_only_the_fisher(factor):
    model = _model(sub_sampling_factor=factor)
    _fill(model, _rows(lambda n: np.full(n, 0.3)))
    th.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002  (the buffer's shuffle)
    data, params, terms = _terms(model)
    assert terms.fvp_samples == len(range(0, N, factor))
    v = th.randn(terms.g.shape[0])
    expected = _full_fisher_product(model, params, data.observations[::factor], v)
    th.testing.assert_close(terms.hvp(v), expected, rtol=1e-5, atol=1e-6)
    # g, C and J stay on the whole batch: the same as without subsampling.
    full = _model(sub_sampling_factor=1)
    full.policy.load_state_dict(model.policy.state_dict())
    full_terms = full.policy_terms(data, full.actor_parameters(data.observations))
    th.testing.assert_close(terms.g, full_terms.g)
    th.testing.assert_close(terms.C, full_terms.C)
    np.testing.assert_array_equal(terms.J, full_terms.J)
    if factor > 1:
        assert not th.allclose(terms.hvp(v), full_terms.hvp(v))
    prop = model.propose_step(terms.g, terms.C, terms.J, terms.hvp)
    assert th.all(th.isfinite(prop.direction))


def test_sub_sampling_factor_trains_finite_and_1_is_the_default_update():
    def run(**kw):
        m = _model(n_steps=64, seed=5, **kw)
        m.learn(128)
        return th.nn.utils.parameters_to_vector(m.policy.parameters()).detach()

    default, one, four = run(), run(sub_sampling_factor=1), run(sub_sampling_factor=4)
    assert th.equal(default, one)
    assert th.all(th.isfinite(four)) and not th.equal(four, one)


@pytest.mark.parametrize(
    ("value", "error"), [(0, ValueError), (2.5, TypeError), (True, TypeError)]
)
def test_sub_sampling_factor_is_validated(value, error):
    with pytest.raises(error, match="sub_sampling_factor"):
        SAPORM("MlpPolicy", LeaderFollowEnv(), sub_sampling_factor=value)


def test_filter_kwargs_and_shorthands_build_the_one_filter_config():
    from pcbf_filter import FilterConfig, UnknownKeyError

    model = _model(filter_kwargs={"r_safe": 5.0, "eta": 0.9})
    assert model.filter_config == FilterConfig(
        r_safe=5.0, eta=0.9, dt=0.2, order=1, mode="decoupled"
    )
    # The shorthands and filter_kwargs build the same config; nothing else
    # stores the filter's parameters.
    twin = _model(cbf_dt=None, filter_kwargs={"dt": 0.2}, r_safe=5.0, eta=0.9)
    assert twin.filter_config == model.filter_config
    for name in ("r_safe", "alpha", "eta", "cbf_dt", "noise_form"):
        assert name not in vars(model)
    assert _model().filter_config.order == 1  # the paper's one-step rows
    with pytest.raises(ValueError, match="r_safe"):
        _model(r_safe=4.0, filter_kwargs={"r_safe": 5.0})
    with pytest.raises(UnknownKeyError, match="rsafe"):
        _model(filter_kwargs={"rsafe": 5.0})
    # Beyond the paper: one Euclidean constraint (tests/sb3_ext/test_saporm_cost.py).
    assert _model(filter_kwargs={"mode": "coupled"}).filter_config.mode == "coupled"
    with pytest.raises(TypeError, match="filter_kwargs"):
        _model(filter_kwargs=[("r_safe", 5.0)])


def test_paper_defaults_yield_to_filter_kwargs():
    model = SAPORM.with_paper_defaults(
        "MlpPolicy", LeaderFollowEnv(), filter_kwargs={"dt": 0.2}, device="cpu"
    )
    assert model.filter_config.dt == 0.2 and model.filter_config.r_safe == 8.0


def test_model_saved_with_the_old_attributes_loads_and_trains_as_a_new_one(tmp_path):
    model = _model(n_steps=64)
    model.save(tmp_path / "new.zip")
    # Models saved before filter_config was the one store also carried these,
    # and before their removal deterministic_episodes and log_std_final
    # (models/saporm_distilled_*.zip hold 0.0 and None).
    model.r_safe, model.alpha, model.cbf_dt = 8.0, 0.75, 0.2
    model.eta, model.noise_form = 0.99, "exact"
    model.deterministic_episodes, model.log_std_final = 0.5, -1.0
    model.save(tmp_path / "old.zip")
    params = []
    for name in ("old", "new"):
        loaded = SAPORM.load(
            tmp_path / f"{name}.zip", env=LeaderFollowEnv(), device="cpu", seed=3
        )
        assert loaded.filter_config == model.filter_config
        loaded.set_logger(configure(None, []))
        loaded.learn(128)
        assert loaded.num_timesteps >= 128
        params.append(th.nn.utils.parameters_to_vector(loaded.policy.parameters()))
    # The stale attributes are read by nothing: the same training.
    assert th.equal(params[0], params[1])
