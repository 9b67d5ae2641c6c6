"""Tests of HighwayRampMerge-v0 (envs/highway_merge/)."""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.highway_merge import HighwayRampMergeConfig, HighwayRampMergeEnv
from pcbf_filter import SafetyState
from pcbf_filter.noise import NoiseModel

FULL = np.array([1.0], dtype=np.float32)


def run_episode(env: gym.Env, seed: int, action: np.ndarray = FULL) -> tuple:
    """Constant-action episode; returns (steps, last info, list of infos)."""
    env.reset(seed=seed)
    infos = []
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        done = terminated or truncated
    return len(infos), infos[-1], infos


# ---------------------------------------------------------------- config
def test_misspelt_keyword_raises_type_error_naming_it() -> None:
    with pytest.raises(TypeError, match="n_host"):
        HighwayRampMergeEnv(n_host=2)
    with pytest.raises(TypeError, match="polcy_frequency"):
        HighwayRampMergeEnv(config={"polcy_frequency": 5})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_hosts", -1),
        ("n_hosts", 2.5),
        ("policy_frequency", 4),  # does not divide 15 Hz
        ("duration", 0.0),
        ("u_min", 1.0),
        ("u_max", float("nan")),
        ("ego_start_range", (80.0, 40.0)),
        ("ego_start_range", (0.0, 200.0)),
        ("ego_speed_range", (10.0, 39.0)),
        ("host_lanes", (2,)),
        ("host_spawn_range", (0.0, 30.0)),  # too short for 3 hosts 20 m apart
        ("host_perturbation_sigma", -0.1),
        ("host_accel_spread", -0.5),
        ("host_accel_spread", float("inf")),
        ("host_noise", "no-such-preset"),
        ("merge_offset", 75.0),
        ("ego_max_speed", 45.0),
    ],
)
def test_invalid_config_raises_value_error_naming_field(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        HighwayRampMergeConfig(**{field: value})


def test_config_is_frozen_and_noise_resolved() -> None:
    cfg = HighwayRampMergeConfig(host_perturbation_sigma=0.4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.n_hosts = 5  # type: ignore[misc]
    assert isinstance(cfg.host_noise, NoiseModel)
    np.testing.assert_allclose(cfg.host_noise.cov, 0.16 * np.eye(2))
    np.testing.assert_allclose(
        HighwayRampMergeConfig(host_noise=1.5).host_noise.cov, 2.25 * np.eye(2)
    )


def test_bad_reset_options_and_actions_raise() -> None:
    env = HighwayRampMergeEnv(n_hosts=1)
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options={"episode": 0})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="render_mode"):
        HighwayRampMergeEnv(render_mode="human")


# ------------------------------------------------- highway-env configuration
def test_highway_env_keys_in_config_are_applied() -> None:
    env = gym.make(
        "HighwayRampMerge-v0",
        config={"vehicles_count": 2, "collision_reward": -3.0, "scaling": 4.0},
    )
    u = env.unwrapped
    assert u.cfg.n_hosts == 2 and u.cfg.collision_penalty == 3.0
    assert u.config["vehicles_count"] == 2 and u.config["scaling"] == 4.0
    env.reset(seed=0)
    assert len(u.hosts) == 2 and env.observation_space.shape == (7 + 4 * 2,)
    # A fixed key may repeat its value (a copied highway-env config).
    HighwayRampMergeEnv(config={"lanes_count": 2, "n_hosts": 1})


@pytest.mark.parametrize(
    ("config", "error", "match"),
    [
        ({"vehicle_count": 2}, TypeError, "vehicle_count"),
        ({"lanes_count": 3}, ValueError, "lanes_count"),
        ({"observation": {"type": "Kinematics"}}, ValueError, "observation"),
        ({"right_lane_reward": 1.0}, ValueError, "right_lane_reward"),
        ({"vehicles_count": -1}, ValueError, "vehicles_count"),
        ({"collision_reward": 2.0}, ValueError, "collision_reward"),
        ({"scaling": 0.0}, ValueError, "scaling"),
        ({"centering_position": [0.3]}, ValueError, "centering_position"),
        ({"n_hosts": 2, "vehicles_count": 3}, ValueError, "vehicles_count"),
    ],
)
def test_bad_highway_env_keys_raise_naming_the_key(config, error, match) -> None:
    with pytest.raises(error, match=match):
        HighwayRampMergeEnv(config=config)
    env = HighwayRampMergeEnv(n_hosts=1)
    with pytest.raises(error, match=match):
        env.configure(config)
    # A rejected configure leaves the env as it was.
    env.reset(seed=0)
    assert env.cfg.n_hosts == 1 and env.config["vehicles_count"] == 1


def test_configure_takes_effect_at_next_reset() -> None:
    env = gym.make("HighwayRampMerge-v0")
    u = env.unwrapped
    u.configure({"vehicles_count": 1, "r_safe": 3.0, "policy_frequency": 3})
    # As in highway-env: the dict shows the change now, the scene at reset.
    assert u.config["vehicles_count"] == 1 and u.cfg.n_hosts == 3
    env.reset(seed=0)
    assert u.cfg.n_hosts == 1 and len(u.hosts) == 1
    assert u.cfg.r_safe == 3.0 and u.cfg.dt == pytest.approx(1 / 3)
    assert env.observation_space.shape == (7 + 4,)
    obs, *_ = env.step(FULL)
    assert obs.shape == (11,)
    # highway-env's other two routes: reset options and editing the dict.
    env.reset(seed=0, options={"config": {"vehicles_count": 2}})
    assert len(u.hosts) == 2
    u.config["vehicles_count"] = 0
    env.reset(seed=0)
    assert u.hosts == [] and u.cfg.n_hosts == 0
    u.config["lanes_count"] = 4
    with pytest.raises(ValueError, match="lanes_count"):
        env.reset(seed=0)


def test_configure_keeps_derived_host_noise_default() -> None:
    env = HighwayRampMergeEnv(n_hosts=1)
    env.configure({"host_perturbation_sigma": 1.0})
    env.reset(seed=0)
    # host_noise=None means "the true model", so it follows the new sigma.
    np.testing.assert_allclose(env.safety_state().cov_others[0], np.eye(2))


def test_screen_size_change_recreates_viewer() -> None:
    env = HighwayRampMergeEnv(n_hosts=1, render_mode="rgb_array")
    env.reset(seed=0)
    assert env.render().shape == (150, 600, 3)
    env.configure({"screen_width": 300, "screen_height": 100})
    env.reset(seed=0)
    assert env.render().shape == (100, 300, 3)
    env.close()


def test_action_space_seed_survives_reset() -> None:
    env = gym.make("HighwayRampMerge-v0")
    space = env.action_space
    env.action_space.seed(3)
    expected = env.action_space.sample()
    env.action_space.seed(3)
    env.reset(seed=0)
    assert env.action_space is space
    np.testing.assert_array_equal(env.action_space.sample(), expected)
    env.unwrapped.configure({"vehicles_count": 1})
    env.reset(seed=1)
    assert env.action_space is space


# ---------------------------------------------------------------- checkers
def test_gymnasium_and_sb3_check_env() -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("HighwayRampMerge-v0", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
        sb3_check_env(HighwayRampMergeEnv(), warn=True)
    env.close()


def test_registered_defaults_and_spaces() -> None:
    env = gym.make("HighwayRampMerge-v0")
    assert env.spec is not None and env.spec.max_episode_steps is None
    u = env.unwrapped
    assert isinstance(u, HighwayRampMergeEnv)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.shape == (7 + 4 * 3,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"cost", "min_distance", "collision", "merged", "is_success"}


def test_render_gives_an_image() -> None:
    env = gym.make("HighwayRampMerge-v0", render_mode="rgb_array")
    env.reset(seed=1)
    env.step(FULL)
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    assert img.shape == (150, 600, 3)
    # Road, lane markings and vehicles: not a blank frame.
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3
    env.close()


# ---------------------------------------------------------------- dynamics
def test_ego_starts_on_ramp_and_lane_keeping_reaches_main_lane() -> None:
    env = HighwayRampMergeEnv(n_hosts=0)
    env.reset(seed=7)
    assert env.vehicle.lane_index == ("j", "k", 0)
    assert env.vehicle.position[1] == pytest.approx(14.5)
    lanes = []
    moderate = np.array([0.5], dtype=np.float32)  # +1 m/s^2
    done = False
    info: dict = {}
    while not done:
        _, _, terminated, truncated, info = env.step(moderate)
        lanes.append(env.vehicle.lane_index[:2])
        done = terminated or truncated
        # The lane keeping controller never leaves the ramp/road corridor.
        assert -0.5 <= env.vehicle.position[1] <= 15.0
    assert terminated and not truncated
    assert ("k", "b") in lanes and ("b", "c") in lanes
    assert info["merged"] and info["is_success"] and not info["collision"]
    assert env.vehicle.lane_index[2] == 1
    assert env.vehicle.position[1] == pytest.approx(4.0, abs=0.3)


def test_acceleration_matches_action_map() -> None:
    """On the straight ramp the speed changes by (M a + u0) . t per second."""
    env = HighwayRampMergeEnv(
        n_hosts=0, ego_start_range=(20.0, 20.0), ego_speed_range=(20.0, 20.0)
    )
    for a in (-1.0, -0.25, 0.0, 1.0):
        env.reset(seed=0)
        s = env.safety_state()
        t = np.array([math.cos(env.vehicle.heading), math.sin(env.vehicle.heading)])
        u = s.action_matrix @ np.array([a]) + s.action_offset
        expected = 20.0 + float(u @ t) * env.cfg.dt
        env.step(np.array([a], dtype=np.float32))
        assert env.vehicle.speed == pytest.approx(expected, abs=1e-9)
        assert float(u @ t) == pytest.approx(-1.0 + 4.0 * a)  # u_min=-5, u_max=3


def test_speed_never_negative_under_full_brake() -> None:
    env = HighwayRampMergeEnv(n_hosts=0, duration=6.0, ego_speed_range=(5.0, 5.0))
    env.reset(seed=0)
    speeds = []
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.array([-1.0], dtype=np.float32))
        assert not terminated
        speeds.append(env.vehicle.speed)
    assert min(speeds) >= 0.0 and speeds[-1] == 0.0
    assert len(speeds) == 30  # duration * policy_frequency: env truncates itself


def test_safety_state_mirrors_highway_env_state() -> None:
    env = HighwayRampMergeEnv(host_perturbation_sigma=0.3)
    env.reset(seed=3)
    for _ in range(25):
        _, _, _, _, info = env.step(np.array([0.2], dtype=np.float32))
    s = env.safety_state()
    assert isinstance(s, SafetyState) and s.n_others == 3 and s.n_actions == 1
    np.testing.assert_allclose(s.p_ego, env.vehicle.position)
    for i, host in enumerate(env.hosts):
        np.testing.assert_allclose(s.p_others[i], host.position)
        h = host.heading
        np.testing.assert_allclose(
            s.v_others[i], host.speed * np.array([math.cos(h), math.sin(h)])
        )
        np.testing.assert_allclose(s.cov_others[i], 0.09 * np.eye(2))
    assert s.dt == pytest.approx(0.2)
    assert info["min_distance"] == pytest.approx(float(s.distances().min()))
    assert info["cost"] == float(s.distances().min() < 8.0)
    heading = np.array([math.cos(env.vehicle.heading), math.sin(env.vehicle.heading)])
    np.testing.assert_allclose(s.action_matrix[:, 0], 4.0 * heading)
    np.testing.assert_allclose(s.action_offset, -1.0 * heading)


def test_host_noise_override_reaches_safety_state() -> None:
    env = HighwayRampMergeEnv(
        host_noise=NoiseModel(np.array([0.1, 0.0]), np.diag([0.5, 0.2]))
    )
    env.reset(seed=0)
    s = env.safety_state()
    np.testing.assert_allclose(s.mean_others, np.tile([0.1, 0.0], (3, 1)))
    np.testing.assert_allclose(s.cov_others[2], np.diag([0.5, 0.2]))


def test_host_accel_spread_reaches_safety_state() -> None:
    env = gym.make("HighwayRampMerge-v0")
    env.reset(seed=0)
    st = env.unwrapped.safety_state().checked()
    assert st.accel_spread == 1.5
    # IDM accelerates towards its desired speed (its spawn speed, under the
    # lane's limit), never beyond.
    np.testing.assert_allclose(
        st.others_speed_max, [h.target_speed for h in env.unwrapped.hosts]
    )
    env = gym.make("HighwayRampMerge-v0", host_accel_spread=0.0)
    env.reset(seed=0)
    assert env.unwrapped.safety_state().accel_spread == 0.0


def test_host_perturbation_moves_hosts_by_drawn_noise() -> None:
    """With sigma > 0 the hosts' positions differ from the unperturbed run by
    eps * step duration (the first policy step, before any interaction)."""
    runs = {}
    for sigma in (0.0, 2.0):
        env = HighwayRampMergeEnv(host_perturbation_sigma=sigma, host_noise=0.0)
        env.reset(seed=11)
        env.step(FULL)
        runs[sigma] = (np.array([h.position for h in env.hosts]), env._host_eps)
    diff = runs[2.0][0] - runs[0.0][0]
    drift = runs[2.0][1] * 0.2  # eps [m/s] held over one 0.2 s step
    # Longitudinally IDM barely reacts within one step; laterally the lane
    # keeping controller already steers back, so the offset is only shrunk.
    np.testing.assert_allclose(diff[:, 0], drift[:, 0], atol=2e-3)
    assert np.all(np.sign(diff[:, 1]) == np.sign(drift[:, 1]))
    assert np.all(np.abs(diff[:, 1]) <= np.abs(drift[:, 1]) + 1e-9)
    assert np.abs(diff).max() > 0.01


def test_hosts_spawn_on_main_lanes_with_min_gap() -> None:
    env = HighwayRampMergeEnv(n_hosts=5, host_lanes=(0, 1), host_spawn_range=(0, 150))
    for seed in range(10):
        env.reset(seed=seed)
        assert len(env.hosts) == 5
        by_lane: dict[int, list[float]] = {}
        for h in env.hosts:
            assert h.lane_index[:2] == ("a", "b") and h.lane_index[2] in (0, 1)
            by_lane.setdefault(h.lane_index[2], []).append(h.position[0])
            assert 0.0 <= h.position[0] <= 150.0 + 1e-9
        for xs in by_lane.values():
            assert np.all(np.diff(np.sort(xs)) >= 20.0 - 1e-9)


def test_seeded_runs_are_reproducible() -> None:
    def trace(seed: int) -> list:
        env = HighwayRampMergeEnv(host_perturbation_sigma=0.5)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(30):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            out += [obs, r, info["min_distance"], info["cost"]]
            if term or trunc:
                break
        return out

    a, b, c = trace(5), trace(5), trace(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_crash_terminates_with_collision_and_penalty() -> None:
    env = gym.make("HighwayRampMerge-v0")
    _, info, _ = run_episode(env, seed=1003)  # a seed where full throttle crashes
    assert info["collision"] and not info["is_success"]
    assert info["min_distance"] < 5.0 and info["cost"] == 1.0


# ---------------------------------------------------------------- filter
def _collisions(n: int, seed0: int, filtered: bool, **filter_kw) -> dict:
    from sb3_ext import PCBFWrapper

    env = gym.make("HighwayRampMerge-v0")
    if filtered:
        env = PCBFWrapper(env, **filter_kw)
    collisions = steps = violated = 0
    for ep in range(n):
        k, info, infos = run_episode(env, seed=seed0 + ep)
        steps += k
        collisions += int(info["collision"])
        if filtered:
            violated += sum(i["pcbf"]["violation"] > 0.0 for i in infos)
    return {
        "collisions": collisions,
        "steps": steps,
        "violation_rate": violated / steps,
    }


def test_filter_prevents_collisions_10_episodes() -> None:
    """Full throttle crashes in some of these seeds; the default filter in none."""
    raw = _collisions(10, 1000, filtered=False)
    safe = _collisions(10, 1000, filtered=True)
    assert raw["collisions"] >= 2
    assert safe["collisions"] == 0


@pytest.mark.slow
def test_filter_prevents_collisions_50_episodes() -> None:
    raw = _collisions(50, 1000, filtered=False)
    safe = _collisions(50, 1000, filtered=True)
    assert raw["collisions"] >= 5
    assert safe["collisions"] == 0
    # The default order-2 rows give the action full authority: the QP is
    # infeasible on few steps (the paper's one-step rows: on a third of them).
    assert safe["violation_rate"] < 0.02


def test_ppo_with_filter_learns_a_few_hundred_steps() -> None:
    import torch
    from stable_baselines3 import PPO

    from sb3_ext import PCBFWrapper

    torch.set_num_threads(1)
    env = PCBFWrapper(gym.make("HighwayRampMerge-v0"))
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_epochs=1,
        policy_kwargs={"net_arch": [16]},
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=192)
    assert model.num_timesteps >= 192
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    _, _, _, _, info = env.step(action)
    assert env.action_space.contains(
        np.asarray(info["pcbf"]["safe_action"], np.float32)
    )


def test_reward_and_observation_closed_form() -> None:
    env = HighwayRampMergeEnv(n_hosts=2, host_perturbation_sigma=0.0)
    env.reset(seed=4)
    x0 = env.vehicle.position[0]
    obs, reward, _, _, info = env.step(np.array([0.25], dtype=np.float32))
    ego = env.vehicle
    x, y = ego.position
    progress = (x - x0) / (25.0 * 0.2)
    assert reward == pytest.approx(progress - 0.5 * abs(ego.speed - 25.0) / 25.0)
    expected_ego = [
        (310.0 - x) / 310.0,
        (x - 240.0) / 310.0,
        (y - 4.0) / 20.0,
        ego.speed / 40.0,
        math.sin(ego.heading),
        0.0,
        1 / 100,
    ]
    np.testing.assert_allclose(obs[:7], expected_ego, rtol=1e-6, atol=1e-6)
    d = [np.linalg.norm(h.position - ego.position) for h in env.hosts]
    near = env.hosts[int(np.argmin(d))]
    dp, dv = near.position - ego.position, near.velocity - ego.velocity
    expected_host = np.clip([dp[0] / 100, dp[1] / 20, dv[0] / 20, dv[1] / 20], -1, 1)
    np.testing.assert_allclose(obs[7:11], expected_host, rtol=1e-6, atol=1e-6)
    assert info["min_distance"] == pytest.approx(min(d))


def test_safety_state_path_accelerations_speed_cap_and_yielding_hosts() -> None:
    env = gym.make("HighwayRampMerge-v0", n_hosts=2)
    env.reset(seed=7)
    base = env.unwrapped
    for _ in range(30):
        env.step(FULL)
        st = base.safety_state().checked()
        assert st.speed_max == base.cfg.ego_max_speed
        assert st.others_yield.tolist() == [True, True]  # IDM drivers
        for h, a in zip(base.hosts, st.accel_others, strict=True):
            heading = np.array([np.cos(h.heading), np.sin(h.heading)])
            np.testing.assert_allclose(a, h.action["acceleration"] * heading)
        # The path passes the ego (it follows its lane's centre line) ...
        seg = np.diff(st.path, axis=0)
        rel = st.p_ego - st.path[:-1]
        tau = np.clip(np.sum(rel * seg, 1) / np.sum(seg * seg, 1), 0, 1)
        assert np.min(np.linalg.norm(rel - tau[:, None] * seg, axis=1)) < 2.5
    # ... and ends on the right main lane, where the merge takes it.
    assert st.path[-1, 1] == pytest.approx(4.0)


@pytest.mark.parametrize("speed", [10.0, 16.0])
def test_path_lane_change_is_where_the_lane_keeping_drives(speed) -> None:
    """safety_state()'s path reaches the right main lane after about a second
    of driving: the ego, held at ``speed``, is half way across within 30 % of
    where the path is (the first release's fixed 20 m put that point 2.4x too
    far at 10 m/s), and the path is the one the state hands out."""
    env = gym.make("HighwayRampMerge-v0", n_hosts=0, ego_speed_range=(speed, speed))
    env.reset(seed=0)
    base = env.unwrapped
    hold = np.array(
        [-(base.cfg.u_max + base.cfg.u_min) / (base.cfg.u_max - base.cfg.u_min)]
    )
    half_way = None
    while half_way is None:
        path = base.safety_state().path
        _, _, term, trunc, _ = env.step(hold)
        assert not (term or trunc)
        if base.vehicle.position[1] <= 6.0:  # lanes at y = 8 (parallel) and 4
            half_way = float(base.vehicle.position[0])
    # The path's own half-way point (its last segment into the main lane).
    down = np.flatnonzero(np.diff(path[:, 1]) < -1.0)[-1]
    a, b = path[down], path[down + 1]
    path_half = a[0] + (b[0] - a[0]) * (a[1] - 6.0) / (a[1] - b[1])
    length = b[0] - a[0]
    assert length == pytest.approx(speed * 1.0)
    assert abs(half_way - path_half) <= 0.3 * 0.5 * length


def test_hosts_do_not_change_after_highway_envs_that_reconfigure_idm() -> None:
    """highway-env's intersection-v0 overwrites IDMVehicle's class attributes
    for the whole process; the hosts keep their own, so a seed is one episode."""
    from highway_env.vehicle.behavior import IDMVehicle

    def hosts_after(steps: int) -> np.ndarray:
        env = gym.make("HighwayRampMerge-v0")
        env.reset(seed=3)
        for _ in range(steps):
            env.step(np.array([0.5], dtype=np.float32))
        out = np.array([[*h.position, h.speed] for h in env.unwrapped.hosts])
        env.close()
        return out

    names = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
    saved = {k: getattr(IDMVehicle, k) for k in names}
    try:
        for k, v in zip(names, (5.0 + IDMVehicle.LENGTH, 3.0, -5.0), strict=True):
            setattr(IDMVehicle, k, v)  # highway-env's published values
        before = hosts_after(40)
        gym.make("intersection-v0").reset(seed=0)
        assert IDMVehicle.COMFORT_ACC_MIN == -3  # intersection-v0 overwrote it
        np.testing.assert_array_equal(hosts_after(40), before)
    finally:
        for k, v in saved.items():
            setattr(IDMVehicle, k, v)
