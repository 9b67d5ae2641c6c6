"""Saved-state starts: the sampler, the wrapper and SAPORM's ``start_states``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

import envs  # noqa: F401  (registers the ids)
from envs.ramp_merge import hold_speed_action
from sb3_ext.saporm import SAPORM
from sb3_ext.start_states import SavedStateStarts, StartStateSampler, with_start_states

th.set_num_threads(1)

IDS = ["RampMerge-v0", "RampMerge2D-v0", "RampMergeMulti-v0"]


def _closest_approach(env, action, episodes, start):
    """Per episode: minimum host distance [m] of a 20-step rollout."""
    out = []
    for i in range(episodes):
        _, info = env.reset(seed=start + i)
        d = info["min_distance"]
        for _ in range(20):
            _, _, term, trunc, info = env.step(action)
            d = min(d, info["min_distance"])
            if term or trunc:
                break
        out.append(d)
    return np.array(out)


@pytest.mark.parametrize("env_id", IDS)
def test_region_starts_reach_the_conflict_within_20_steps(env_id):
    plain = gym.make(env_id, max_episode_steps=20)
    region = SavedStateStarts(
        gym.make(env_id, max_episode_steps=20),
        StartStateSampler(p_saved=0.0, p_reset=0.0),
        save_every=0,
    )
    r_safe = plain.unwrapped.config.r_safe
    throttle = np.zeros(plain.action_space.shape, np.float32)
    throttle[0] = 1.0
    hold = throttle.copy()
    hold[0] = hold_speed_action(plain.unwrapped.config)
    # From the ordinary reset the ego is 80-90 m up the ramp: never close.
    assert np.all(_closest_approach(plain, throttle, 40, 0) > r_safe + 4.0)
    # Measured over 200 episodes: 1.00 inside r_safe at constant speed, 0.92-0.94
    # within r_safe + 4 m at full throttle.
    assert np.mean(_closest_approach(region, hold, 40, 0) < r_safe) >= 0.9
    assert np.mean(_closest_approach(region, throttle, 40, 0) < r_safe + 4.0) >= 0.75


@pytest.mark.parametrize("env_id", IDS)
def test_region_state_lies_in_the_documented_distribution(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    base = env.unwrapped
    c, g = base.config, base.geometry
    sampler = StartStateSampler()
    rng = np.random.default_rng(0)
    for _ in range(50):
        state = sampler.region_state(base, rng)
        s, e, tx, ty, _ = g.project(*state.ego[:2])
        assert abs(e) < 1e-6
        assert g.s_merge - 30.0 - 1e-6 <= s <= g.s_merge + 5.0 + 1e-6
        speed = float(np.hypot(*state.ego[2:]))
        assert 5.0 <= speed <= 12.0
        assert np.isclose(state.ego[2] * tx + state.ego[3] * ty, speed)
        assert np.all(state.hosts[:, 0] < g.x_dest)
        np.testing.assert_array_equal(state.hosts[:, 1], 0.0)
        np.testing.assert_allclose(state.hosts[:, 2], c.host_speed_kmh / 3.6)
        d = np.hypot(*(state.hosts[:, :2] - state.ego[:2]).T)
        assert d.min() > c.r_safe + sampler.start_margin
        if c.n_hosts > 1:
            gaps = -np.diff(np.sort(state.hosts[:, 0])[::-1])
            assert np.all(gaps >= c.host_gap_range[0] - 1e-9)
        _, info = env.reset(seed=1, options={"state": state})
        assert info["min_distance"] == pytest.approx(d.min())
        assert not info["collision"]


def test_buffer_is_a_ring_of_states_without_their_stream():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    sampler = StartStateSampler(capacity=3, p_saved=1.0, p_reset=0.0)
    rng = np.random.default_rng(0)
    assert sampler.sample(env, rng)[0] == "region"  # nothing saved yet
    states = []
    for _ in range(5):
        env.step(np.ones(1, np.float32))
        states.append(env.unwrapped.get_state())
        sampler.add(states[-1])
    assert len(sampler) == 3
    kept = {float(s.ego[0]) for s in sampler._states}
    assert kept == {float(s.ego[0]) for s in states[2:]}  # the oldest two dropped
    assert not any(s.has_stream for s in sampler._states)
    for _ in range(10):
        source, state = sampler.sample(env, rng)
        assert source == "saved" and float(state.ego[0]) in kept
    sampler.clear()
    assert len(sampler) == 0


def test_sources_are_drawn_with_their_probabilities():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    sampler = StartStateSampler(p_saved=0.5, p_reset=0.2)
    rng = np.random.default_rng(1)
    # Empty pool: reset and region keep their 0.2 : 0.3 proportions.
    draws = [sampler.sample(env, rng)[0] for _ in range(1000)]
    assert "saved" not in draws
    assert draws.count("reset") / 1000 == pytest.approx(0.4, abs=0.05)
    sampler.add(env.unwrapped.get_state())
    draws = [sampler.sample(env, rng)[0] for _ in range(1000)]
    for source, p in (("saved", 0.5), ("reset", 0.2), ("region", 0.3)):
        assert draws.count(source) / 1000 == pytest.approx(p, abs=0.05)


def test_wrapper_is_seeded_saves_states_and_passes_given_states_through():
    def run(seed):
        sampler = StartStateSampler(p_saved=0.4, p_reset=0.2)
        env = SavedStateStarts(
            gym.make("RampMergeMulti-v0", max_episode_steps=20), sampler
        )
        trace, sources = [], []
        env.action_space.seed(seed)
        obs, info = env.reset(seed=seed)
        for _ in range(12):
            trace.append(obs.tobytes())
            sources.append(info["start_state"])
            for _ in range(20):
                obs, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    break
            assert trunc or term  # the TimeLimit counts from each start
            obs, info = env.reset()
        return trace, sources, sampler

    trace_a, sources_a, sampler = run(3)
    trace_b, sources_b, _ = run(3)
    assert trace_a == trace_b and sources_a == sources_b
    assert run(4)[0] != trace_a
    assert set(sources_a) == {"saved", "region", "reset"}  # (seeded: deterministic)
    assert len(sampler) > 100  # every non-terminal step was saved

    env = SavedStateStarts(gym.make("RampMerge-v0"), StartStateSampler(), save_every=0)
    env.reset(seed=0)
    state = env.unwrapped.get_state()
    obs_a = env.step(np.ones(1, np.float32))[0]
    _, info = env.reset(options={"state": state})
    assert info["start_state"] == "given"
    np.testing.assert_array_equal(env.step(np.ones(1, np.float32))[0], obs_a)
    assert len(env.sampler) == 0


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"capacity": 0}, "capacity"),
        ({"p_saved": 1.5}, "p_saved"),
        ({"p_saved": 0.8, "p_reset": 0.3}, "p_reset"),
        ({"ego_speed_range": (-1.0, 2.0)}, "ego_speed_range"),
        ({"conflict_time_range": (2.0, 1.0)}, "conflict_time_range"),
        ({"host_offset": -1.0}, "host_offset"),
        ({"start_margin": float("nan")}, "start_margin"),
    ],
)
def test_bad_sampler_settings_name_the_argument(kwargs, argument):
    with pytest.raises(ValueError, match=argument) as err:
        StartStateSampler(**kwargs)
    assert err.value.argument == argument


def test_wrapper_rejects_other_envs(leader_env_cls):
    with pytest.raises(TypeError, match="RampMerge"):
        SavedStateStarts(leader_env_cls(), StartStateSampler())
    with pytest.raises(TypeError, match="sampler"):
        SavedStateStarts(gym.make("RampMerge-v0"), sampler=None)  # type: ignore[arg-type]


def _saporm(env, sampler, **kw):
    model = SAPORM(
        "MlpPolicy",
        env,
        n_steps=40,
        batch_size=20,
        n_critic_updates=1,
        cbf_dt=0.2,
        policy_kwargs={"net_arch": {"pi": [8], "vf": [8]}},
        seed=0,
        device="cpu",
        start_states=sampler,
        **kw,
    )
    model.set_logger(configure(None, []))
    return model


def test_saporm_trains_from_the_sampler_and_saves_without_it(tmp_path):
    sampler = StartStateSampler(p_saved=0.5, p_reset=0.0)
    model = _saporm(gym.make("RampMerge-v0", max_episode_steps=20), sampler)
    assert model.env.env_is_wrapped(SavedStateStarts) == [True]
    model.learn(80)
    assert len(sampler) > 40  # the rollouts fed the pool
    # Region and saved starts: every start of the training env is near the merge.
    starts = [s for s in sampler._states if s.steps == 1]
    geometry = model.env.envs[0].unwrapped.geometry
    assert starts and all(s.ego[0] > geometry.x_merge - 40.0 for s in starts)
    model.save(tmp_path / "m.zip")
    loaded = SAPORM.load(tmp_path / "m.zip", device="cpu")
    assert loaded.start_states is None
    obs = np.zeros((1, *model.observation_space.shape), np.float32)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0],
        loaded.predict(obs, deterministic=True)[0],
    )

    # Seeded: the same starts, the same parameters.
    def params(seed_model):
        seed_model.learn(80)
        return th.cat([p.detach().flatten() for p in seed_model.policy.parameters()])

    a = params(_saporm("RampMerge-v0", StartStateSampler()))
    b = params(_saporm("RampMerge-v0", StartStateSampler()))
    assert th.equal(a, b)


def test_vec_env_must_already_be_wrapped():
    sampler = StartStateSampler()
    bare = make_vec_env("RampMerge-v0", n_envs=2)
    with pytest.raises(TypeError, match="SavedStateStarts"):
        _saporm(bare, sampler)
    wrapped = make_vec_env(
        "RampMerge-v0",
        n_envs=2,
        wrapper_class=SavedStateStarts,
        wrapper_kwargs={"sampler": sampler},
    )
    model = _saporm(wrapped, sampler)
    model.learn(80)
    assert len(sampler) > 0
    env = SavedStateStarts(gym.make("RampMerge-v0"), StartStateSampler())
    with pytest.raises(ValueError, match="another sampler"):
        with_start_states(env, sampler)
    assert with_start_states(env, env.sampler) is env
    assert with_start_states(bare, None) is bare
