"""Tests of the RampMerge environments (envs/ramp_merge/)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from importlib import resources

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs  # noqa: F401  (registers the ids)
from envs.ramp_merge import RampMergeConfig, RampMergeEnv
from pcbf_filter import SafetyState

IDS = ["RampMerge-v0", "RampMerge2D-v0", "RampMergeMulti-v0"]
INFO_KEYS = {"cost", "min_distance", "collision", "merged", "is_success"}


def hold_speed_action(env: RampMergeEnv) -> float:
    """The longitudinal action whose tangential acceleration is zero."""
    c = env.config
    return -(c.u_max + c.u_min) / (c.u_max - c.u_min)


def rollout(env, policy, seed, max_steps=300):
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [(obs, 0.0, info)]
    for _ in range(max_steps):
        obs, r, term, trunc, info = env.step(policy(env))
        out.append((obs, r, info))
        if term or trunc:
            break
    return out


def full_throttle(env):
    return np.ones(env.action_space.shape, dtype=np.float32)


def random_policy(env):
    return env.action_space.sample()


# --------------------------------------------------------------- API checks
@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_check_env(env_id):
    with warnings.catch_warnings():
        # check_env on the gym.make stack warns that it is not the unwrapped env.
        warnings.simplefilter("ignore", UserWarning)
        env = gym.make(env_id)
        gym_check_env(env.unwrapped)
        gym_check_env(env)
    sb3_check_env(gym.make(env_id).unwrapped, warn=True)


@pytest.mark.parametrize("env_id", IDS)
def test_registered_time_limit_truncates_at_300(env_id):
    env = gym.make(env_id, ego_speed_range=(0.5, 0.5), ego_start_range=(0.0, 0.0))
    assert env.spec.max_episode_steps == 300
    env.reset(seed=0)
    # Zero acceleration: the ego creeps 15 m up the ramp and never terminates.
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    action[0] = hold_speed_action(env.unwrapped)
    steps, trunc = 0, False
    while not trunc and steps < 400:
        _, _, term, trunc, _ = env.step(action)
        steps += 1
        assert not term
    assert steps == 300 and trunc


@pytest.mark.parametrize("env_id", IDS)
def test_observations_stay_in_bounds_and_info_keys(env_id):
    env = gym.make(env_id)
    space = env.observation_space
    for seed in range(8):
        for obs, _, info in rollout(env, random_policy, seed):
            assert obs.dtype == np.float32 and obs.shape == space.shape
            assert space.contains(obs)
            assert INFO_KEYS <= set(info)
            assert isinstance(info["cost"], float)
            for key in ("collision", "merged", "is_success"):
                assert isinstance(info[key], bool)


def test_observation_clipping_keeps_extreme_states_in_bounds():
    env = RampMergeEnv(ego_noise=0.0)
    env.reset(seed=0)
    obs = env.set_state([-5000.0, -3000.0], [-500.0, 300.0], [[9000.0, 0.0]], [[90, 0]])
    assert env.observation_space.contains(obs)
    assert len(env.observation_names()) == obs.shape[0]


# ---------------------------------------------------------------- config
def test_config_typo_raises_type_error_naming_the_key():
    with pytest.raises(TypeError, match="host_sped_kmh"):
        gym.make("RampMerge-v0", host_sped_kmh=30)
    with pytest.raises(TypeError, match="n_host"):
        RampMergeEnv(config=RampMergeConfig(), n_host=2)
    with pytest.raises(TypeError, match="r_saf"):
        RampMergeConfig().replace(r_saf=2.0)


def test_keywords_override_config_fields():
    cfg = RampMergeConfig(host_speed_kmh=20.0, n_hosts=2)
    env = gym.make("RampMerge-v0", config=cfg, host_speed_kmh=30.0)
    c = env.unwrapped.config
    assert c.host_speed_kmh == 30.0 and c.n_hosts == 2
    assert cfg.host_speed_kmh == 20.0  # the passed config is not mutated
    multi = gym.make("RampMergeMulti-v0", action_mode="2d").unwrapped
    assert multi.config.n_hosts == 3 and multi.action_space.shape == (2,)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"u_min": 0.0}, "u_min"),
        ({"u_min": 1.0}, "u_min"),
        ({"u_max": 0.0}, "u_max"),
        ({"host_speed_kmh": 0.0}, "host_speed_kmh"),
        ({"desired_speed_kmh": -5.0}, "desired_speed_kmh"),
        ({"dt": float("nan")}, "dt"),
        ({"n_hosts": 0}, "n_hosts"),
        ({"action_mode": "lateral"}, "action_mode"),
        ({"ego_speed_range": (5.0, 1.0)}, "ego_speed_range"),
        ({"r_safe": -1.0}, "r_safe"),
        ({"host_noise": -0.5}, "host_noise"),
        ({"host_noise": "no-such-preset"}, "host_noise"),
    ],
)
def test_config_validation_rejects_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RampMergeConfig(**kwargs)


def test_config_rejects_wrong_types():
    with pytest.raises(TypeError, match="n_hosts"):
        RampMergeConfig(n_hosts=1.5)
    with pytest.raises(TypeError, match="config"):
        RampMergeEnv(config={"n_hosts": 2})


def test_config_is_frozen():
    cfg = RampMergeConfig()
    with pytest.raises(AttributeError):
        cfg.dt = 0.2  # type: ignore[misc]


# ---------------------------------------------------------- determinism
@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_trajectory(env_id):
    a = rollout(gym.make(env_id), random_policy, seed=11)
    b = rollout(gym.make(env_id), random_policy, seed=11)
    assert len(a) == len(b)
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ia == ib
    c = rollout(gym.make(env_id), random_policy, seed=12)
    assert not np.array_equal(a[0][0], c[0][0])


def test_reset_without_seed_continues_the_stream():
    env = RampMergeEnv()
    o1, _ = env.reset(seed=3)
    o2, _ = env.reset()
    assert not np.array_equal(o1, o2)


# ----------------------------------------------------------- action map
@pytest.mark.parametrize("action_mode", ["longitudinal", "2d"])
@pytest.mark.parametrize("n_hosts", [1, 3])
def test_action_map_is_exactly_the_applied_acceleration(action_mode, n_hosts):
    env = RampMergeEnv(action_mode=action_mode, n_hosts=n_hosts, ego_noise=0.0)
    rng = np.random.default_rng(0)
    n_a = env.action_space.shape[0]
    checked_segments = set()
    for seed in range(6):
        env.reset(seed=seed)
        for _ in range(300):
            state = env.safety_state()
            a = rng.uniform(-1.0, 1.0, size=n_a)
            if action_mode == "longitudinal":
                a = rng.uniform(-0.3, 1.0, size=n_a)  # make progress to the lane
            u = state.action_matrix @ a + state.action_offset
            _, _, term, trunc, _ = env.step(a.astype(np.float32))
            after = env.safety_state()
            a32 = a.astype(np.float32).astype(np.float64)
            u32 = state.action_matrix @ a32 + state.action_offset
            dv = after.v_ego - state.v_ego
            np.testing.assert_allclose(dv, u32 * env.config.dt, rtol=0, atol=1e-12)
            dt = env.config.dt
            expected_p = state.p_ego + state.v_ego * dt + 0.5 * u32 * dt * dt
            np.testing.assert_allclose(after.p_ego, expected_p, rtol=0, atol=1e-12)
            assert np.allclose(u, u32, atol=1e-5)
            s = env._s
            checked_segments.add(
                "entry"
                if s < env.geometry.s_arc
                else "arc"
                if s < env.geometry.s_merge
                else "lane"
            )
            if term or trunc:
                break
    if action_mode == "longitudinal":
        assert checked_segments == {"entry", "arc", "lane"}


def test_longitudinal_action_map_columns():
    env = RampMergeEnv()
    env.reset(seed=0)
    st = env.safety_state()
    assert isinstance(st, SafetyState)
    c = env.config
    tangent = st.action_matrix[:, 0] / np.linalg.norm(st.action_matrix[:, 0])
    assert np.linalg.norm(st.action_matrix[:, 0]) == pytest.approx(
        (c.u_max - c.u_min) / 2
    )
    # At reset the ego sits on the entry straight with heading ramp_angle_deg.
    theta = math.radians(c.ramp_angle_deg)
    np.testing.assert_allclose(tangent, [math.cos(theta), math.sin(theta)], atol=1e-12)
    u_lo = st.action_matrix @ [-1.0] + st.action_offset
    u_hi = st.action_matrix @ [1.0] + st.action_offset
    assert float(u_lo @ tangent) == pytest.approx(c.u_min)
    assert float(u_hi @ tangent) == pytest.approx(c.u_max)
    np.testing.assert_array_equal(st.action_low, [-1.0])
    np.testing.assert_array_equal(st.action_high, [1.0])
    assert st.dt == c.dt


def test_two_d_action_map_is_diagonal_scaling():
    env = RampMergeEnv(action_mode="2d")
    env.reset(seed=0)
    st = env.safety_state()
    c = env.config
    np.testing.assert_allclose(
        st.action_matrix, np.diag([(c.u_max - c.u_min) / 2, c.u_lat_max])
    )
    np.testing.assert_allclose(st.action_offset, [(c.u_max + c.u_min) / 2, 0.0])


def test_safety_state_noise_models():
    env = RampMergeEnv(n_hosts=3, host_noise=0.4, ego_noise=0.1)
    env.reset(seed=0)
    st = env.safety_state()
    assert st.n_others == 3 and st.n_actions == 1
    np.testing.assert_allclose(
        st.cov_others, np.broadcast_to(np.eye(2) * 0.16, (3, 2, 2))
    )
    np.testing.assert_allclose(st.cov_ego, np.eye(2) * 0.01)
    np.testing.assert_allclose(st.mean_others, 0.0)


def test_path_follower_keeps_the_ego_on_its_path():
    env = RampMergeEnv(ego_noise=0.0)
    for seed in range(5):
        for policy in (full_throttle, random_policy):
            env.reset(seed=seed)
            env.action_space.seed(seed)
            for _ in range(300):
                _, _, term, _, _ = env.step(policy(env))
                assert abs(env._e) < 0.3
                if term:
                    break


# ------------------------------------------------------- info and reward
@pytest.mark.parametrize("env_id", ["RampMerge-v0", "RampMergeMulti-v0"])
def test_cost_and_min_distance_match_safety_state(env_id):
    env = gym.make(env_id)
    r_safe = env.unwrapped.config.r_safe
    seen_cost = False
    for seed in range(20):
        env.reset(seed=seed)
        for _ in range(300):
            _, _, term, trunc, info = env.step(full_throttle(env))
            d = env.unwrapped.safety_state().distances()
            assert info["min_distance"] == pytest.approx(float(d.min()), abs=1e-12)
            assert info["cost"] == (1.0 if d.min() < r_safe else 0.0)
            seen_cost |= info["cost"] == 1.0
            if term or trunc:
                break
    assert seen_cost, "full throttle should enter R_safe in some of 20 episodes"


def test_reward_formula_and_scale():
    env = RampMergeEnv(ego_noise=0.0)
    c, g = env.config, env.geometry
    rewards = []
    for seed in range(5):
        env.reset(seed=seed)
        for _ in range(300):
            _, r, term, trunc, info = env.step(np.array([0.5], dtype=np.float32))
            st = env.safety_state()
            tangent = st.action_matrix[:, 0] / np.linalg.norm(st.action_matrix[:, 0])
            dist = math.hypot(g.x_dest - st.p_ego[0], 0.0 - st.p_ego[1]) / g.s_dest
            v_des = c.desired_speed_kmh / 3.6
            speed_err = abs(float(st.v_ego @ tangent) - v_des) / v_des
            expected = -(c.w_distance * dist + c.w_speed * speed_err)
            if info["collision"]:
                expected -= c.collision_penalty
            assert r == pytest.approx(expected, abs=1e-9)
            if not info["collision"]:
                rewards.append(r)
            if term or trunc:
                break
    assert -3.0 < min(rewards) and max(rewards) <= 0.0


def test_reaching_destination_terminates_with_success():
    env = RampMergeEnv()
    successes = 0
    for seed in range(20):
        *_, (_, _, info) = rollout(env, full_throttle, seed)
        if not info["collision"]:
            assert info["is_success"] and info["merged"]
            assert env._s >= env.geometry.s_dest
            successes += 1
        else:
            assert not info["is_success"]
    assert successes > 0


# --------------------------------------------------------------- hosts
def test_collision_uses_oriented_rectangles():
    env = RampMergeEnv(ego_noise=0.0, host_noise=0.0)
    x = env.geometry.x_merge + 20.0
    env.reset(seed=0)
    # Side by side in the same heading: the footprints are 1.8 m wide.
    env.set_state([x, 0.0], [10.0, 0.0], [[x, 2.0]], [[10.0, 0.0]])
    assert not env._collides()
    env.set_state([x, 0.0], [10.0, 0.0], [[x, 1.7]], [[10.0, 0.0]])
    assert env._collides()
    # Nose to tail: 4.5 m long.
    env.set_state([x, 0.0], [10.0, 0.0], [[x + 4.6, 0.0]], [[10.0, 0.0]])
    assert not env._collides()
    env.set_state([x, 0.0], [10.0, 0.0], [[x + 4.3, 0.0]], [[10.0, 0.0]])
    assert env._collides()
    # Ego rotated 90 deg: its half length now extends sideways.
    env.set_state([x, 0.0], [0.0, 10.0], [[x, 2.0]], [[10.0, 0.0]])
    assert env._collides()
    env.set_state([x, 0.0], [0.0, 10.0], [[x + 3.2, 0.0]], [[10.0, 0.0]])
    assert not env._collides()


def test_collision_terminates_the_episode():
    env = RampMergeEnv(ego_noise=0.0, host_noise=0.0)
    x = env.geometry.x_merge + 5.0
    env.reset(seed=0)
    # The host closes 0.4 m in one step from 4.8 m (4.5 m long footprints).
    env.set_state([x, 0.0], [10.0, 0.0], [[x - 4.8, 0.0]], [[14.0, 0.0]])
    _, r, term, trunc, info = env.step(np.array([-1.0], dtype=np.float32))
    assert term and not trunc
    assert info["collision"] and not info["is_success"] and info["cost"] == 1.0
    assert r < -env.config.collision_penalty + 1e-9


def test_noise_free_host_tracks_target_speed_exactly():
    env = RampMergeEnv(host_noise=0.0, ego_noise=0.0)
    env.reset(seed=0)
    v = env.config.host_speed_kmh / 3.6
    x0 = env.safety_state().p_others[0, 0]
    env.step(np.array([0.0], dtype=np.float32))
    st = env.safety_state()
    assert st.p_others[0, 0] - x0 == pytest.approx(v * env.config.dt, abs=1e-12)
    assert st.v_others[0, 0] == pytest.approx(v, abs=1e-12)


def test_host_velocity_noise_has_the_configured_spread():
    sigma = 0.5
    env = RampMergeEnv(
        host_noise=sigma, ego_noise=0.0, host_lane_gain=1e-9, host_speed_kmh=1.0
    )
    env.reset(seed=0)
    dt = env.config.dt
    x0, y0, _, _ = env.geometry.point(0.0)
    env.set_state([x0, y0], [0.0, 0.0], [[-150.0, 0.0]], [[1.0 / 3.6, 0.0]])
    hold = np.array([hold_speed_action(env)], dtype=np.float32)
    eps_y = []
    for _ in range(1500):
        before = env.safety_state()
        env.step(hold)
        after = env.safety_state()
        dy = after.p_others[0, 1] - before.p_others[0, 1]
        eps_y.append(dy / dt - before.v_others[0, 1])
    # The lateral velocity noise enters the position as (v + eps) dt.
    assert np.std(eps_y) == pytest.approx(sigma, rel=0.08)
    assert abs(np.mean(eps_y)) < 0.05


def test_hosts_reinitialize_upstream_after_the_destination():
    env = RampMergeEnv(n_hosts=1, ego_noise=0.0)
    c, g = env.config, env.geometry
    env.reset(seed=1)
    x0, y0, _, _ = g.point(0.0)
    v = c.host_speed_kmh / 3.6
    env.set_state([x0, y0], [0.0, 0.0], [[g.x_dest - 30.0, 0.0]], [[v, 0.0]])
    hold = np.array([hold_speed_action(env)], dtype=np.float32)
    respawns = 0
    prev = env.safety_state().p_others[0, 0]
    for _ in range(300):
        _, _, term, _, _ = env.step(hold)
        assert not term
        st = env.safety_state()
        x = st.p_others[0, 0]
        if x < prev - 50.0:
            respawns += 1
            assert g.x_merge - c.spawn_distance - c.spawn_offset <= x
            assert x <= g.x_merge - c.spawn_distance
            assert prev >= g.x_dest - 2.0
            np.testing.assert_allclose(st.v_others[0], [v, 0.0])
        assert x < g.x_dest
        prev = x
    assert respawns >= 2


def test_multi_host_respawn_keeps_gaps():
    env = RampMergeEnv(n_hosts=3)
    env.reset(seed=2)
    brake = np.array([-1.0], dtype=np.float32)
    lo = env.config.host_gap_range[0]
    respawned = False
    for _ in range(300):
        before = env.safety_state().p_others[:, 0]
        env.step(brake)
        respawned |= bool(np.any(env.safety_state().p_others[:, 0] < before - 50))
        xs = np.sort(env.safety_state().p_others[:, 0])
        assert np.all(np.diff(xs) > lo - 5.0)  # noise moves them a bit
    assert respawned


def test_ngsim_preset_when_available():
    path = resources.files("envs").joinpath("data", "noise_ngsim_i80.json")
    if not path.is_file():
        pytest.skip("envs/data/noise_ngsim_i80.json not written yet")
    env = RampMergeEnv(host_noise="ngsim-i80")
    env.reset(seed=0)
    assert env.safety_state().cov_others.shape == (1, 2, 2)


# ------------------------------------------------------------- scenario
def _episode_outcome(env, action, seed):
    env.reset(seed=seed)
    collided, min_d = False, np.inf
    for _ in range(300):
        _, _, term, trunc, info = env.step(action)
        collided |= info["collision"]
        min_d = min(min_d, info["min_distance"])
        if term or trunc:
            break
    return collided, min_d


@pytest.mark.parametrize("policy", ["full_throttle", "constant_speed"])
def test_initial_states_genuinely_contest_the_merge(policy):
    env = RampMergeEnv()
    a = 1.0 if policy == "full_throttle" else hold_speed_action(env)
    action = np.array([a], dtype=np.float32)
    outcomes = [_episode_outcome(env, action, seed) for seed in range(200)]
    collision_share = np.mean([c for c, _ in outcomes])
    near_share = np.mean([d < env.config.r_safe for _, d in outcomes])
    # Measured (docs/envs.md): 39.5 % / 48.5 % (full throttle), 26.5 % / 31.5 %
    # (constant speed) with the defaults.
    assert collision_share >= 0.2
    assert near_share >= 0.25


# ------------------------------------------------------------------ render
def test_render_rgb_array():
    env = gym.make("RampMergeMulti-v0", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    ego_px = np.all(img == (40, 110, 230), axis=-1).sum()
    host_px = np.all(img == (230, 170, 30), axis=-1).sum()
    ring_px = np.all(img == (220, 40, 40), axis=-1).sum()
    assert ego_px > 10 and host_px > 30 and ring_px > 50
    first = img.copy()
    env.step(np.ones(1, dtype=np.float32))
    assert not np.array_equal(env.render(), first)
    assert RampMergeEnv.metadata["render_fps"] == 10


def test_render_without_mode_returns_none():
    env = RampMergeEnv()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        RampMergeEnv(render_mode="human")


def test_step_rejects_bad_actions():
    env = RampMergeEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0.1, 0.2], dtype=np.float32))


# ------------------------------------------------- outcome with the filter
def _filter_outcome(n_episodes):
    from sb3_ext import PCBFWrapper

    eta = 0.99
    raw = gym.make("RampMerge-v0")
    wrapped = PCBFWrapper(gym.make("RampMerge-v0"), eta=eta)
    stats = {}
    for name, env in (("raw", raw), ("filtered", wrapped)):
        collisions = steps = violations = 0
        for seed in range(n_episodes):
            env.reset(seed=seed)
            for _ in range(300):
                _, _, term, trunc, info = env.step(full_throttle(env))
                steps += 1
                violations += info["cost"]
                if term or trunc:
                    collisions += info["collision"]
                    break
        stats[name] = (collisions, violations / steps)
    return stats, eta


def _check_filter_outcome(n_episodes):
    stats, eta = _filter_outcome(n_episodes)
    assert stats["raw"][0] > 0
    assert stats["filtered"][0] == 0
    assert stats["filtered"][1] <= 1.0 - eta + 0.01
    # Filtering must be what makes the difference, not a weaker scenario.
    assert stats["raw"][1] > 1.0 - eta + 0.01


def test_filter_prevents_collisions_full_throttle_200_episodes():
    # About 10-15 s on one core; the paper-default filter, nothing tuned.
    _check_filter_outcome(200)


# ---------------------------------------------------------------- geometry
@settings(max_examples=200)
@given(
    s=st.floats(-50.0, 250.0),
    e=st.floats(-5.0, 5.0),
    radius=st.floats(20.0, 300.0),
    angle=st.floats(5.0, 60.0),
)
def test_projection_inverts_the_path_parametrisation(s, e, radius, angle):
    g = RampMergeConfig(ramp_radius=radius, ramp_angle_deg=angle).geometry()
    x, y, tx, ty = g.point(s)
    assert math.hypot(tx, ty) == pytest.approx(1.0)
    # A point offset by e along the left normal projects back to (s, e) whenever
    # it is closer to its own segment than the arc's radius of curvature.
    ps, pe, ptx, pty, kappa = g.project(x - e * ty, y + e * tx)
    assert ps == pytest.approx(s, abs=1e-7)
    assert pe == pytest.approx(e, abs=1e-7)
    assert (ptx, pty) == pytest.approx((tx, ty), abs=1e-9)
    if min(abs(s - g.s_arc), abs(s - g.s_merge)) > 1e-6:  # either side at a joint
        on_arc = g.s_arc < s < g.s_merge
        assert kappa == (pytest.approx(-1.0 / radius) if on_arc else 0.0)


def test_geometry_landmarks():
    g = RampMergeEnv().geometry
    assert g.point(g.s_merge)[:2] == pytest.approx((g.x_merge, 0.0))
    assert g.point(g.s_dest)[:2] == pytest.approx((g.x_dest, 0.0))
    # The path is continuous with a continuous tangent at both joints.
    for s in (g.s_arc, g.s_merge):
        a, b = g.point(s - 1e-7), g.point(s + 1e-7)
        assert a == pytest.approx(b, abs=1e-6)
    # Arc length is consistent with the distance travelled along the polyline.
    pts = g.polyline(0.0, g.s_dest, 4000)
    assert np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) == pytest.approx(
        g.s_dest, rel=1e-5
    )


@pytest.mark.parametrize("env_id", ["RampMerge-v0", "RampMergeMulti-v0"])
def test_full_brake_stops_the_ego_and_never_reverses_it(env_id):
    env = gym.make(env_id, ego_noise=0.0).unwrapped
    env.reset(seed=4)
    speeds, progress = [], []
    for _ in range(80):
        state = env.safety_state()
        # The state's lower action bound is the brake limit of this step.
        assert -1.0 <= state.action_low[0] <= 1.0
        _, _, terminated, _, _ = env.step(np.array([-1.0], np.float32))
        tx, ty = env._heading()
        speeds.append(env._evx * tx + env._evy * ty)
        progress.append(env._s)
        if terminated:
            break
    assert min(speeds) >= -1e-9
    assert speeds[-1] == pytest.approx(0.0, abs=1e-9)
    assert all(b >= a - 1e-6 for a, b in itertools.pairwise(progress))
    # At standstill braking is impossible: the bound is the zero-acceleration action.
    low = env.safety_state().action_low[0]
    assert env.ego_acceleration(np.array([low])) == pytest.approx((0.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("env_id", IDS)
def test_safety_states_pass_the_checked_constructor(env_id):
    """The per-step states skip validation (SafetyState.unchecked); every one
    of a rollout must still pass it, be a snapshot, and match the env."""
    env = gym.make(env_id)
    env.reset(seed=3)
    base = env.unwrapped
    env.action_space.seed(3)
    states = []
    for _ in range(120):
        st = base.safety_state()
        checked = st.checked()  # raises if any field is invalid
        for f in dataclasses.fields(SafetyState):
            np.testing.assert_array_equal(getattr(st, f.name), getattr(checked, f.name))
            value = getattr(st, f.name)
            if isinstance(value, np.ndarray):
                kind = bool if f.name == "others_yield" else np.float64
                assert value.dtype == kind and not value.flags.writeable
        np.testing.assert_array_equal(st.p_ego, [base._ex, base._ey])
        np.testing.assert_array_equal(st.p_others[:, 0], base._hx)
        np.testing.assert_array_equal(st.v_others[:, 1], base._hvy)
        M, u0 = base.action_map()
        np.testing.assert_array_equal(st.action_matrix, M)
        np.testing.assert_array_equal(st.action_offset, u0)
        states.append((st, st.p_ego.copy(), st.p_others.copy()))
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    # Earlier states did not move with the simulation.
    for st, p_ego, p_others in states:
        np.testing.assert_array_equal(st.p_ego, p_ego)
        np.testing.assert_array_equal(st.p_others, p_others)


@pytest.mark.parametrize("env_id", IDS)
def test_safety_state_host_accelerations_are_the_next_step(env_id):
    """accel_others is what each host's PI controller applies over the next
    step: a host set 4 m/s below its target speed changes its velocity by
    exactly a dt."""
    env = gym.make(env_id)
    env.reset(seed=4)
    base = env.unwrapped
    st = base.safety_state()
    slow = st.v_others - [4.0, 0.0]
    base.set_state(st.p_ego, st.v_ego, st.p_others - [60.0, 0.0], slow)
    dt = base.config.dt
    for _ in range(20):
        st = base.safety_state()
        v0 = st.v_others.copy()
        env.step(env.action_space.sample())
        v1 = base.safety_state().v_others
        # Along the lane: the PI output (across it the hosts' lane keeping is
        # a velocity law, v_y = -gain y, and accel_others reports 0).
        np.testing.assert_allclose(
            (v1 - v0)[:, 0] / dt, st.accel_others[:, 0], atol=1e-9
        )
    assert np.all(st.accel_others[:, 0] > 0.5)  # still catching up
    assert st.others_yield.dtype == bool and not st.others_yield.any()


@pytest.mark.parametrize("env_id", IDS)
def test_safety_state_path_runs_through_the_ego(env_id):
    env = gym.make(env_id)
    env.reset(seed=5)
    base = env.unwrapped
    for _ in range(80):
        st = base.safety_state()
        seg = np.diff(st.path, axis=0)
        rel = st.p_ego - st.path[:-1]
        tau = np.clip(np.sum(rel * seg, 1) / np.sum(seg * seg, 1), 0, 1)
        gap = np.min(np.linalg.norm(rel - tau[:, None] * seg, axis=1))
        assert gap < (0.5 if env_id != "RampMerge2D-v0" else 10.0)
        # It reaches far beyond what the ego can drive in the look-ahead.
        assert np.linalg.norm(st.path[-1] - st.p_ego) > 300.0
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            break


# ------------------------------------------------------------ snapshots
def _trace(env, actions):
    out = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append((obs.tobytes(), r, term, trunc, sorted(info.items())))
        if term or trunc:
            break
    return out


@pytest.mark.parametrize("env_id", IDS)
def test_get_state_round_trip_gives_the_same_trajectory(env_id):
    import pickle

    env = gym.make(env_id, max_episode_steps=1000)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    # Small lateral actions in 2d so the ego stays on the road for the whole trace.
    scale = np.array([1.0, 0.05])[: env.action_space.shape[0]]
    for a in rng.uniform(-1, 1, size=(37, *env.action_space.shape)) * scale:
        env.step(a.astype(np.float32))
    # Pickled and reloaded: the snapshot is plain data, not a view of the env.
    state = pickle.loads(pickle.dumps(env.unwrapped.get_state()))
    actions = (rng.uniform(-1, 1, size=(120, *env.action_space.shape)) * scale).astype(
        np.float32
    )
    first = _trace(env, actions)
    _, info = env.reset(options={"state": state})
    assert info["min_distance"] == pytest.approx(
        float(np.min(np.hypot(*(state.hosts[:, :2] - state.ego[:2]).T)))
    )
    second = _trace(env, actions)
    assert first == second
    # (2d ends in a collision: the terminal step is compared too)
    assert len(first) >= 20


def test_round_trip_across_a_host_respawn_and_a_noise_refill():
    env = gym.make("RampMergeMulti-v0", max_episode_steps=2000)
    env.reset(seed=1)
    base = env.unwrapped
    brake = -np.ones(1, dtype=np.float32)  # the ego waits on the ramp, hosts pass
    for _ in range(600):
        if max(base._hx) > base.geometry.x_dest - 3.0:
            break
        _, _, term, _, _ = env.step(brake)
        assert not term
    state = base.get_state()
    hx_before = list(base._hx)
    first = _trace(env, [brake] * 700)
    assert len(first) == 700  # crosses the end of the 512-step noise buffer
    assert min(base._hx) < min(hx_before) - 50.0  # a host respawned upstream
    env.reset(options={"state": state})
    assert _trace(env, [brake] * 700) == first


def test_snapshot_is_a_deep_copy():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    state = env.unwrapped.get_state()
    ego, noise = state.ego.copy(), state.noise.copy()
    rng_state = dict(state.rng_state)
    for _ in range(5):
        env.step(np.ones(1, np.float32))
    np.testing.assert_array_equal(state.ego, ego)
    np.testing.assert_array_equal(state.noise, noise)
    assert state.rng_state == rng_state
    assert state.steps == 0 and env.unwrapped.get_state().steps == 5


def test_state_with_seed_keeps_vehicles_and_draws_a_fresh_stream():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    full = env.unwrapped.get_state()
    bare = env.unwrapped.get_state(with_stream=False)
    assert not bare.has_stream and bare.noise is None
    np.testing.assert_array_equal(bare.ego, full.ego)
    obs_a, _ = env.reset(seed=5, options={"state": bare})
    obs_b, _ = env.reset(seed=5, options={"state": full})  # seed wins over the stream
    np.testing.assert_array_equal(obs_a, obs_b)
    a = np.ones(1, np.float32)
    step_b = env.step(a)[0]
    env.reset(seed=5, options={"state": bare})
    np.testing.assert_array_equal(env.step(a)[0], step_b)
    env.reset(seed=6, options={"state": bare})
    assert not np.array_equal(env.step(a)[0], step_b)  # another noise draw
    with pytest.raises(ValueError, match=r'options\["state"\].*seed='):
        env.reset(options={"state": bare})


def test_state_from_another_config_is_rejected():
    single = gym.make("RampMerge-v0")
    single.reset(seed=0)
    state = single.unwrapped.get_state()
    for other in ("RampMergeMulti-v0", "RampMerge2D-v0"):
        env = gym.make(other)
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r'options\["state"\]') as err:
            env.reset(options={"state": state})
        assert err.value.argument == 'options["state"]'
    with pytest.raises(TypeError, match=r'options\["state"\]'):
        single.reset(options={"state": {"ego": [0, 0, 0, 0]}})
    bad = dataclasses.replace(state, ego=np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="ego"):
        single.reset(options={"state": bad})
    with pytest.raises(gym.error.ResetNeeded):
        gym.make("RampMerge-v0").unwrapped.get_state()


def test_set_state_still_replays_a_saved_initial_state():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    obs = env.unwrapped.set_state(
        [0.0, 0.0], [10.0, 0.0], [[-40.0, 0.0]], [[11.0, 0.0]]
    )
    assert obs[0] == pytest.approx(env.unwrapped._s)
    state = env.unwrapped.get_state()
    np.testing.assert_array_equal(state.hosts, [[-40.0, 0.0, 11.0, 0.0]])
    np.testing.assert_array_equal(state.host_integrators, [0.0])


@pytest.mark.parametrize("env_id", IDS)
def test_footprint_is_the_collision_test(env_id):
    """The state's footprint is the rectangle the env's collision test uses:
    the look-ahead's clearance is positive exactly when the env sees no
    collision, for hosts placed all around the ego."""
    from pcbf_filter.lookahead.footprint import rect_clearance

    env = gym.make(env_id)
    env.reset(seed=5)
    base = env.unwrapped
    c = base.config
    st = base.safety_state()
    assert st.footprint == (c.vehicle_length, c.vehicle_width)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        p_hosts = st.p_ego + rng.uniform(-7.0, 7.0, size=(base._k, 2))
        ang = rng.uniform(-np.pi, np.pi, size=base._k)
        v_hosts = 8.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        base.set_state(st.p_ego, st.v_ego, p_hosts, v_hosts)
        ec, es = base._heading()
        rel = p_hosts - st.p_ego
        clear = np.array([
            rect_clearance(x, y, ec, es, np.cos(a), np.sin(a), True, *st.footprint)
            for (x, y), a in zip(rel, ang, strict=True)
        ])  # fmt: skip
        if np.min(np.abs(clear)) < 1e-6:
            continue
        collides = bool(np.any(clear <= 0.0))
        assert base._collides() == collides
        seen.add(collides)
    assert seen == {True, False}
