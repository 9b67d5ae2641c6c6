"""PCBFWrapper, the batched VecEnv filter and the safety logging callback.

Uses a small 1-D car-following env so the expected filter behaviour has a
closed form; the RampMerge envs have their own outcome tests in tests/envs.
"""

from __future__ import annotations

import csv
import dataclasses
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from pcbf_filter import (
    CBFQP,
    FilterConfig,
    InvalidArgumentError,
    InvalidShapeError,
    InvalidTypeError,
    NonFiniteError,
    SafetyFilter,
    SafetyState,
    constraints_from_state,
)
from pcbf_filter.noise import NoiseModel
from sb3_ext import (
    InterventionCost,
    PCBFVecEnvFilter,
    PCBFWrapper,
    SafetyLoggingCallback,
)

U_MIN, U_MAX, DT = -6.0, 3.0, 0.1


class Follow(gym.Env):
    """Ego behind a leader on a line; action in [-1, 1] -> [U_MIN, U_MAX]."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, n_leaders: int = 1):
        self.n = n_leaders
        self.observation_space = gym.spaces.Box(-1e4, 1e4, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self):
        j = int(np.argmin(np.abs(self.xl - self.x)))  # nearest leader
        gap = np.clip([self.xl[j] - self.x, self.vl[j] - self.v], -1e4, 1e4)
        return gap.astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = 0.0, float(self.np_random.uniform(12, 18))
        self.xl = 25.0 + 15.0 * np.arange(self.n) + self.np_random.uniform(0, 5, self.n)
        self.vl = self.np_random.uniform(6, 10, self.n)
        return self._obs(), {}

    def safety_state(self):
        k = self.n
        return SafetyState(
            p_ego=[self.x, 0.0],
            v_ego=[self.v, 0.0],
            p_others=np.stack([self.xl, np.zeros(k)], 1),
            v_others=np.stack([self.vl, np.zeros(k)], 1),
            action_matrix=[[(U_MAX - U_MIN) / 2], [0.0]],
            action_offset=[(U_MAX + U_MIN) / 2, 0.0],
            action_low=[-1.0],
            action_high=[1.0],
            dt=DT,
            cov_others=np.broadcast_to(np.eye(2) * 0.04, (k, 2, 2)),
        )

    def step(self, action):
        u = (U_MAX - U_MIN) / 2 * float(action[0]) + (U_MAX + U_MIN) / 2
        self.v = self.v + u * DT
        self.x += self.v * DT
        self.xl = self.xl + self.vl * DT
        d = float(np.min(np.abs(self.xl - self.x)))
        collision = d < 4.5
        info = {"cost": float(d < 8.0), "min_distance": d, "collision": collision}
        return self._obs(), -abs(self.v - 10.0) / 10, collision, False, info


class NoSafety(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)


class Discrete(Follow):
    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Discrete(3)


def run(env, steps, action=1.0):
    env.reset(seed=0)
    infos = []
    for _ in range(steps):
        _, _, term, trunc, info = env.step(np.array([action], np.float32))
        infos.append(info)
        if term or trunc:
            break
    return infos


def test_wrapper_prevents_the_crash_of_full_throttle():
    bare = run(Follow(), 150)
    assert any(i["collision"] for i in bare)
    # The paper's rows with a dt = 0.5 s look-ahead have the authority to brake
    # in time; the default filter (order-2 rows, look-ahead guard) does too.
    for filt in (
        run(PCBFWrapper(Follow(), order=1, dt=0.5, lookahead="off"), 150),
        run(PCBFWrapper(Follow()), 150),
    ):
        assert not any(i["collision"] for i in filt)
        assert min(i["min_distance"] for i in filt) > 8.0
        assert any(i["pcbf"]["intervened"] for i in filt)


def test_intervention_cost_adds_the_weight_where_the_filter_replaced():
    """Each step's cost is the env's R_safe cost plus ``weight`` exactly where
    ``info["pcbf"]["intervened"]``; full throttle at a leader is replaced on
    some steps and not on others."""
    plain = run(PCBFWrapper(Follow()), 150)
    costed = run(InterventionCost(PCBFWrapper(Follow()), weight=2.5), 150)
    assert len(plain) == len(costed)
    flags = [i["pcbf"]["intervened"] for i in plain]
    assert any(flags) and not all(flags)
    for a, b in zip(plain, costed, strict=True):
        assert b["pcbf"]["intervened"] == a["pcbf"]["intervened"]
        assert b["cost"] == a["cost"] + 2.5 * a["pcbf"]["intervened"]


def test_intervention_cost_needs_a_filter_and_a_positive_weight():
    with pytest.raises(TypeError, match="PCBFWrapper"):
        InterventionCost(Follow())
    for bad, error in ((0.0, ValueError), (float("nan"), ValueError), ("1", TypeError)):
        with pytest.raises(error, match="weight"):
            InterventionCost(PCBFWrapper(Follow()), weight=bad)
    # Other wrappers between it and the filter are fine.
    env = InterventionCost(gym.wrappers.TimeLimit(PCBFWrapper(Follow()), 10))
    assert env.weight == 1.0


@pytest.mark.parametrize(
    "kw",
    [
        dict(order=1, dt=0.3, eta=0.95, lookahead="off"),
        dict(eta=0.95, lookahead="off"),
        dict(eta=0.95),
    ],
)
def test_wrapper_action_is_the_filter_solution_at_the_state(kw):
    env = PCBFWrapper(Follow(), **kw)
    env.reset(seed=3)
    cfg = FilterConfig(**kw)
    for _ in range(40):
        state = env.unwrapped.safety_state()
        A, b = constraints_from_state(state, cfg)
        qp = CBFQP(1, -1.0, 1.0).solve([1.0], A, b)
        expected = SafetyFilter(cfg, CBFQP(1, -1.0, 1.0)).filter(state, [1.0])
        if cfg.lookahead == "off":
            assert expected.action == qp.action and expected.fallback == ""
        _, _, term, _, info = env.step(np.array([1.0], np.float32))
        np.testing.assert_allclose(info["pcbf"]["safe_action"], expected.action)
        assert info["pcbf"]["status"] == qp.status.value
        assert info["pcbf"]["intervened"] == expected.intervened
        assert info["pcbf"]["fallback"] == expected.fallback
        np.testing.assert_array_equal(info["pcbf"]["nominal_action"], [1.0])
        if term:
            break


def test_wrapper_records_constructor_args_and_rejects_bad_envs():
    env = PCBFWrapper(Follow(), alpha=2.0, backend="osqp")
    assert env._saved_kwargs["alpha"] == 2.0 and env._saved_kwargs["backend"] == "osqp"
    assert env.config.alpha == 2.0
    with pytest.raises(TypeError, match="safety_state"):
        PCBFWrapper(NoSafety())
    with pytest.raises(TypeError, match="Box"):
        PCBFWrapper(Discrete())
    with pytest.raises(ValueError, match="eta"):
        PCBFWrapper(Follow(), eta=1.5)
    with pytest.raises(ValueError, match="noise_model"):
        PCBFWrapper(Follow(), noise_model="gaussian")


def test_fixed_noise_model_replaces_the_envs():
    big = NoiseModel(mean=np.zeros(2), cov=np.eye(2) * 4.0)
    env = PCBFWrapper(Follow(), noise_model=big)
    env.reset(seed=0)
    s = env.current_state()
    np.testing.assert_allclose(s.cov_others, [np.eye(2) * 4.0])
    # A larger noise makes the row tighter (smaller b).
    _, b_env = constraints_from_state(env.unwrapped.safety_state(), env.config)
    _, b_big = constraints_from_state(s, env.config)
    assert b_big[0] < b_env[0]


@pytest.mark.parametrize(
    "vec_cls",
    [DummyVecEnv, lambda fns: SubprocVecEnv(fns, start_method="fork")],
    ids=["dummy", "subproc"],
)
def test_vecenv_filter_equals_per_env_wrapper(vec_cls):
    n_envs, steps = 3, 60
    kw = dict(dt=0.4, eta=0.95)
    fns = [lambda i=i: Follow(n_leaders=1 + i % 2) for i in range(n_envs)]
    venv = PCBFVecEnvFilter(vec_cls(fns), **kw)
    venv.seed(11)
    venv.reset()
    singles = [PCBFWrapper(Follow(n_leaders=1 + i % 2), **kw) for i in range(n_envs)]
    for i, e in enumerate(singles):
        e.reset(seed=11 + i)
    rng = np.random.default_rng(0)
    try:
        for _ in range(steps):
            actions = rng.uniform(-1, 1, (n_envs, 1)).astype(np.float32)
            _, _, dones, infos = venv.step(actions)
            for i, e in enumerate(singles):
                _, _, term, trunc, info = e.step(actions[i])
                np.testing.assert_allclose(
                    infos[i]["pcbf"]["safe_action"],
                    info["pcbf"]["safe_action"],
                    atol=1e-9,
                )
                assert infos[i]["pcbf"]["status"] == info["pcbf"]["status"]
                assert bool(dones[i]) == (term or trunc)
                if term or trunc:
                    e.reset()  # the VecEnv auto-resets without a seed too
    finally:
        venv.close()


def test_vecenv_filter_rejects_envs_without_safety_state():
    with pytest.raises(TypeError, match="safety_state"):
        PCBFVecEnvFilter(DummyVecEnv([NoSafety]))


def test_safety_callback_logs_the_keys(tmp_path):
    env = PCBFWrapper(gym.wrappers.TimeLimit(Follow(), max_episode_steps=40), dt=0.3)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_epochs=1,
        seed=0,
        policy_kwargs={"net_arch": [8]},
        device="cpu",
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    cb = SafetyLoggingCallback()
    model.learn(256, callback=cb)
    with open(tmp_path / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    keys = set(rows[0])
    for key in (
        "safety/intervention_rate",
        "safety/qp_infeasible_rate",
        "safety/fallback_rate",
        "rollout/ep_cost_mean",
        "safety/min_distance",
        "safety/collision_rate",
    ):
        assert key in keys, key
        assert len(key) <= 36
    rates = [
        float(r["safety/intervention_rate"])
        for r in rows
        if r["safety/intervention_rate"]
    ]
    assert rates and all(0.0 <= x <= 1.0 for x in rates)
    fb = [float(r["safety/fallback_rate"]) for r in rows if r["safety/fallback_rate"]]
    assert fb and all(0.0 <= x <= 1.0 for x in fb)
    # The callback's episode bookkeeping matches the episodes it saw.
    assert len(cb.ep_costs) == len(cb.ep_collisions) >= 1


class ShiftedLeaders(gym.Wrapper):
    """A wrapper that changes the safety state: every leader 15 m closer."""

    def safety_state(self):
        state = self.env.unwrapped.safety_state()
        return dataclasses.replace(state, p_others=state.p_others - [15.0, 0.0])


def test_both_filters_see_the_safety_state_of_a_wrapper_in_the_chain():
    # The wrapper, the VecEnv filter and SAPORM all find safety_state()
    # through the chain: a wrapper that changes the state changes what both
    # filters build their rows from, and the two agree.
    plain, shifted = PCBFWrapper(Follow()), PCBFWrapper(ShiftedLeaders(Follow()))
    plain.reset(seed=3)
    shifted.reset(seed=3)
    np.testing.assert_array_equal(
        shifted.current_state().p_others, plain.current_state().p_others - [15.0, 0.0]
    )
    action = np.array([1.0], np.float32)
    near, far = shifted.filter(action), plain.filter(action)
    assert near.backup_margin < far.backup_margin - 1.0

    venv = PCBFVecEnvFilter(DummyVecEnv([lambda: ShiftedLeaders(Follow())]))
    venv.seed(3)
    venv.reset()
    venv.step(action[None])
    shifted.reset(seed=3)
    _, _, _, _, info = shifted.step(action)
    np.testing.assert_array_equal(
        venv.last_result[0].action, info["pcbf"]["safe_action"]
    )


def test_online_noise_model_adapts_from_the_observed_hosts():
    # The leaders move deterministically, so the estimate must fall well below
    # the env's declared prior (0.04 I) once enough steps are seen.
    env = PCBFWrapper(
        gym.wrappers.TimeLimit(Follow(), 200), noise_model="online", dt=0.5
    )
    env.reset(seed=0)
    prior = env.current_state().cov_others[0]
    np.testing.assert_allclose(prior, np.eye(2) * 0.04)
    for _ in range(60):
        env.step(np.array([0.0], np.float32))
    learned = env.current_state().cov_others[0]
    assert np.trace(learned) < 0.1 * np.trace(prior)
    # Reading the state does not feed the estimator.
    np.testing.assert_array_equal(env.current_state().cov_others[0], learned)
    env.reset(seed=1)
    np.testing.assert_allclose(env.current_state().cov_others[0], prior)

    venv = PCBFVecEnvFilter(DummyVecEnv([Follow, Follow]), noise_model="online", dt=0.5)
    venv.reset()
    for _ in range(60):
        venv.step(np.zeros((2, 1), np.float32))
    states = venv.venv.env_method("safety_state")
    for est, state in zip(venv._noise, states, strict=True):
        assert np.trace(est.apply(state).cov_others[0]) < 0.1 * np.trace(prior)


@pytest.mark.parametrize(
    "env_id", ["RampMerge-v0", "RampMerge2D-v0", "RampMergeMulti-v0"]
)
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_sb3_algorithms_learn_on_the_wrapped_ramp_merge(env_id, algo):
    from stable_baselines3 import SAC

    import envs  # noqa: F401  (registers the ids)

    env = PCBFWrapper(gym.make(env_id))
    seen: list[bool] = []

    class Record(SafetyLoggingCallback):
        def _on_step(self) -> bool:
            seen.extend(bool(i["pcbf"]["intervened"]) for i in self.locals["infos"])
            return super()._on_step()

    common = dict(seed=0, policy_kwargs={"net_arch": [16]}, device="cpu")
    if algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, **common)
    else:
        model = SAC(
            "MlpPolicy",
            env,
            learning_starts=64,
            batch_size=32,
            buffer_size=1000,
            **common,
        )
    model.learn(200, callback=Record())
    assert model.num_timesteps >= 200 and len(seen) >= 200
    obs, _ = env.reset(seed=5)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(env.action_space.dtype))


def test_wrappers_reject_bad_nominal_actions_naming_them():
    """NaN, inf and nominals whose square overflows the QP's objective are
    rejected at the wrapper under the caller's name; finite ones of any sane
    magnitude are filtered (a far nominal lands on the bound)."""
    env = PCBFWrapper(Follow())
    env.reset(seed=0)
    for bad, err in (
        (np.nan, NonFiniteError),
        (np.inf, NonFiniteError),
        (1e200, InvalidArgumentError),
    ):
        with pytest.raises(err) as info:
            env.step(np.array([bad]))
        assert info.value.argument == "action"
    _, _, _, _, info = env.step(np.array([-1e12]))
    assert info["pcbf"]["safe_action"][0] == -1.0
    venv = PCBFVecEnvFilter(DummyVecEnv([Follow, Follow]))
    try:
        venv.reset()
        for bad, err in (
            (np.array([[np.nan], [0.0]]), NonFiniteError),
            (np.array([[1e200], [0.0]]), InvalidArgumentError),
            (np.zeros(3), InvalidArgumentError),
        ):
            with pytest.raises(err) as info:
                venv.step(bad)
            assert info.value.argument == "actions"
    finally:
        venv.close()
    with pytest.raises(InvalidArgumentError) as info:
        PCBFWrapper(Follow(), noise_model="gaussian")
    assert info.value.argument == "noise_model"


@pytest.mark.parametrize(
    "bad",
    ["0.5", np.array([0.5 + 0.0j]), np.array([0.5], dtype=object), None],
)
def test_wrapper_refuses_actions_that_are_not_real_numbers(bad):
    """A string is not parsed, a complex number not truncated, an object
    array not converted, and ``None`` is named for what it is."""
    env = PCBFWrapper(Follow())
    env.reset(seed=0)
    with pytest.raises(InvalidTypeError) as info:
        env.step(bad)
    assert info.value.argument == "action"
    if bad is None:
        assert "None" in str(info.value)


def test_wrappers_refuse_actions_of_another_shape():
    env = PCBFWrapper(Follow())
    env.reset(seed=0)
    with pytest.raises(InvalidShapeError) as info:
        env.step(np.array([[0.5]]))  # (1, n), not the space's (n,)
    assert info.value.argument == "action"
    venv = PCBFVecEnvFilter(DummyVecEnv([Follow, Follow]))
    try:
        venv.reset()
        with pytest.raises(InvalidShapeError) as info:
            venv.step(np.zeros(2))  # the right total size, not (num_envs, n)
        assert info.value.argument == "actions"
    finally:
        venv.close()


def test_the_filter_takes_a_number_for_a_1d_action_and_refuses_strings():
    env = PCBFWrapper(Follow())
    env.reset(seed=0)
    state = env.current_state()
    assert env.safety_filter.filter(state, 0.5).action.shape == (1,)
    with pytest.raises(InvalidTypeError) as info:
        env.safety_filter.filter(state, ["0.5"])
    assert info.value.argument == "action"
