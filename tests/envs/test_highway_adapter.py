"""Tests of the highway-env adapter (envs/highway_adapter/): the safety state
from highway-env's own envs, the lane keeping, the errors."""

from __future__ import annotations

import math
import os
import warnings

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import envs
from envs.highway_adapter import (
    LONGITUDINAL_ACTION,
    SUPPORTED,
    HighwayEnvAdapter,
    LaneKeptEgo,
)
from envs.highway_adapter.path import BEHIND
from pcbf_filter import InvalidArgumentError, InvalidTypeError, UnknownKeyError

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


THROTTLE_ONLY = {"action": dict(LONGITUDINAL_ACTION)}


def adapted(env_id: str, config: dict | None = None, **kwargs) -> HighwayEnvAdapter:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = gym.make(env_id, config={**THROTTLE_ONLY, **(config or {})})
    return HighwayEnvAdapter(base, **kwargs)


def _path_length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum())


def _distance_to_path(p: np.ndarray, path: np.ndarray) -> float:
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    return float(np.hypot(*(a + t[:, None] * ab - p).T).min())


# ------------------------------------------------------- every supported env
@pytest.mark.parametrize("env_id", SUPPORTED)
def test_state_of_every_supported_env(env_id):
    """A few steps of each env: the state passes SafetyState's checks, its
    path starts at the ego and covers the horizon, dt is the policy step."""
    env = adapted(env_id)
    env.reset(seed=3)
    cfg = env.unwrapped.config
    for _ in range(3):
        s = env.safety_state()
        s.checked()
        assert s.dt == pytest.approx(1.0 / cfg["policy_frequency"])
        assert np.linalg.norm(s.path[0] - s.p_ego) <= BEHIND + 0.5
        assert _distance_to_path(s.p_ego, s.path) < 0.5
        ahead = _path_length(s.path) - BEHIND
        assert ahead >= env.cfg.path_time * s.speed_max - 1e-6
        assert s.speed_max == env.unwrapped.vehicle.MAX_SPEED
        assert isinstance(env.unwrapped.vehicle, LaneKeptEgo)
        _, _, terminated, truncated, info = env.step(np.array([0.0], np.float32))
        assert {"cost", "min_distance", "collision"} <= set(info)
        if terminated or truncated:
            break


def test_registered_ids_make_the_adapted_env():
    assert {f"pcbf/{e}" for e in SUPPORTED} <= set(gym.registry)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("pcbf/merge-v0", sensor_range=30.0)
    env.reset(seed=0)
    assert env.unwrapped.config["action"]["lateral"] is False
    assert env.get_wrapper_attr("cfg").sensor_range == 30.0
    # The project's tools read the state on the base env.
    assert env.unwrapped.safety_state().n_others >= 0


# ------------------------------------------------------------ the action map
def test_one_step_action_map_is_exact():
    """The speed after a step is speed + (M a + u0) . t dt exactly: the
    acceleration is held over highway-env's frames."""
    env = adapted("highway-fast-v0", {"vehicles_count": 0})
    env.reset(seed=0)
    for a in (0.7, -0.4, 0.0, 0.3):
        s = env.safety_state()
        t = s.v_ego / np.linalg.norm(s.v_ego)
        u = s.action_matrix @ [a] + s.action_offset
        speed = float(np.linalg.norm(s.v_ego))
        env.step(np.array([a], np.float32))
        after = float(env.unwrapped.vehicle.speed)
        assert after == pytest.approx(speed + float(u @ t) * s.dt, abs=1e-9)
    lo, hi = env.unwrapped.action_type.acceleration_range
    assert np.allclose(s.action_matrix[:, 0], t * (hi - lo) / 2)


def test_speed_stays_in_zero_to_max_no_reverse():
    env = adapted("highway-fast-v0", {"vehicles_count": 0})
    env.reset(seed=0)
    for _ in range(12):
        env.step(np.array([-1.0], np.float32))
        assert env.unwrapped.vehicle.speed >= 0.0
    assert env.unwrapped.vehicle.speed == 0.0
    assert env.unwrapped.vehicle.position[0] > 0  # stopped, not rolled back
    x = float(env.unwrapped.vehicle.position[0])
    env.step(np.array([-1.0], np.float32))
    assert float(env.unwrapped.vehicle.position[0]) == pytest.approx(x)


def test_speed_range_caps_the_ego_and_the_state():
    cfg = {"action": {**LONGITUDINAL_ACTION, "speed_range": [0, 28]}}
    env = adapted("highway-fast-v0", {**cfg, "vehicles_count": 0})
    env.reset(seed=0)
    for _ in range(6):
        env.step(np.array([1.0], np.float32))
    assert env.unwrapped.vehicle.speed == pytest.approx(28.0)
    assert env.safety_state().speed_max == 28.0


# ------------------------------------------------------------- lane keeping
@pytest.mark.parametrize(
    ("env_id", "tol"), [("roundabout-v0", 1.5), ("racetrack-v0", 1.0)]
)
def test_lane_keeping_follows_curved_roads(env_id, tol):
    """The lane-kept ego stays near its path on curves; highway-env's own
    throttle-only ego (zero steering) leaves its lane."""

    def worst(env, state_of):
        env.reset(seed=1)
        off = 0.0
        for _ in range(25):
            p = state_of()
            _, _, term, trunc, _ = env.step(np.array([0.0], np.float32))
            off = max(off, p())
            if term or trunc:
                break
        return off

    env = adapted(env_id, {"other_vehicles": 0, "vehicles_count": 0})

    def path_offset():
        path = env.safety_state().path
        return lambda: _distance_to_path(env.unwrapped.vehicle.position, path)

    assert worst(env, path_offset) < tol
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = gym.make(env_id, config=THROTTLE_ONLY)

    def lane_offset():
        v = raw.unwrapped.vehicle
        return lambda: abs(v.lane.local_coordinates(v.position)[1])

    assert worst(raw, lane_offset) > 2.0


def test_path_shows_the_lanes_the_ego_then_takes():
    """The route planned into the path is the one the lane keeping drives."""
    env = adapted("roundabout-v0")
    env.reset(seed=2)
    path = env.safety_state().path
    for _ in range(6):
        _, _, term, trunc, _ = env.step(np.array([-0.2], np.float32))
        assert _distance_to_path(env.unwrapped.vehicle.position, path) < 1.5
        if term or trunc:
            break


# ----------------------------------------------------- varying vehicle count
def test_vehicle_count_varies_and_the_filter_follows():
    from sb3_ext import PCBFWrapper

    env = PCBFWrapper(adapted("highway-fast-v0", sensor_range=40.0))
    env.reset(seed=4)
    counts = set()
    for _ in range(20):
        counts.add(env.unwrapped.safety_state().n_others)
        _, _, term, trunc, info = env.step(np.array([1.0], np.float32))
        assert info["pcbf"]["status"]
        if term or trunc:
            break
    assert len(counts) > 1


def test_cost_is_the_footprint_clearance_below_cost_clearance():
    env = adapted("highway-fast-v0", cost_clearance=1.5)
    env.reset(seed=0)
    seen = set()
    for _ in range(30):
        _, _, term, trunc, info = env.step(np.array([1.0], np.float32))
        assert info["cost"] == float(info["min_distance"] < 1.5)
        seen.add(info["cost"])
        if term or trunc:
            break
    assert info["collision"] and info["min_distance"] <= 0.0
    assert seen == {0.0, 1.0}


def test_seeded_reproducibility():
    def states(seed):
        env = adapted("merge-v0")
        env.reset(seed=seed)
        out = []
        for a in (1.0, 0.2, -0.5, 0.8):
            s = env.safety_state()
            out.append(np.concatenate([s.p_ego, s.v_ego, s.p_others.ravel()]))
            env.step(np.array([a], np.float32))
        return out

    a, b = states(7), states(7)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(
        x.shape == y.shape and np.array_equal(x, y)
        for x, y in zip(a, states(8), strict=True)
    )


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({}, "DiscreteMetaAction is discrete.*ContinuousAction"),
        ({"action": {"type": "DiscreteAction"}}, "discrete.*ContinuousAction"),
        ({"action": {"type": "ContinuousAction"}}, "steering.*lateral"),
        (
            {"action": {"type": "ContinuousAction", "longitudinal": False}},
            "steers only",
        ),
        ({"action": {**LONGITUDINAL_ACTION, "dynamical": True}}, "dynamic bicycle"),
    ],
)
def test_actions_it_cannot_filter_raise_naming_what_to_use(config, match):
    from sb3_ext import PCBFWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = gym.make("highway-fast-v0", config=config)
    with pytest.raises(InvalidTypeError, match=match) as err:
        PCBFWrapper(base)
    assert err.value.argument == "env.action_space"


def test_several_controlled_vehicles_raise():
    with pytest.raises(InvalidTypeError, match="2 controlled vehicles"):
        adapted("highway-fast-v0", {"controlled_vehicles": 2})


def test_goal_envs_and_other_envs_raise():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parking = gym.make("parking-v0")
    with pytest.raises(InvalidTypeError, match="goal-conditioned"):
        HighwayEnvAdapter(parking)
    with pytest.raises(InvalidTypeError, match="highway-env env"):
        HighwayEnvAdapter(gym.make("RampMerge-v0"))


@pytest.mark.parametrize(
    ("action", "name"),
    [
        ({"speed_range": [-5, 30]}, "speed_range"),
        ({"acceleration_range": [1, 5]}, "acceleration_range"),
    ],
)
def test_bad_ranges_raise_naming_them(action, name):
    with pytest.raises(InvalidArgumentError) as err:
        adapted("highway-fast-v0", {"action": {**LONGITUDINAL_ACTION, **action}})
    assert err.value.argument == name


def test_misspelt_adapter_key_and_bad_values_raise():
    with pytest.raises(UnknownKeyError, match="sensr_range"):
        adapted("highway-fast-v0", sensr_range=10.0)
    with pytest.raises(InvalidArgumentError, match="sensor_range"):
        adapted("highway-fast-v0", sensor_range=-1.0)


def test_state_before_reset_and_a_changed_action_raise():
    env = adapted("highway-fast-v0")
    with pytest.raises(ResetNeeded):
        env.safety_state()
    env.reset(seed=0)
    env.unwrapped.configure({"action": {"type": "DiscreteMetaAction"}})
    with pytest.raises(InvalidTypeError, match="discrete"):
        env.reset(seed=1)


def test_lane_change_crash_names_a_cut_in_only():
    from highway_env.vehicle.kinematics import Vehicle

    from envs.highway_adapter.state import lane_change_crash

    env = adapted("highway-fast-v0", {"vehicles_count": 0})
    env.reset(seed=0)
    ego = env.unwrapped.vehicle
    lane = ego.lane
    s0 = lane.local_coordinates(ego.position)[0]
    behind = Vehicle(
        env.unwrapped.road, lane.position(s0 - 5.0, 0.0), lane.heading_at(s0)
    )
    beside = Vehicle(
        env.unwrapped.road, lane.position(s0 + 2.0, 2.5), lane.heading_at(s0) - 0.2
    )
    ego.crashed = behind.crashed = beside.crashed = True
    assert not lane_change_crash(ego, [behind], np.array([0.0]))
    assert lane_change_crash(ego, [beside], np.array([0.0]))
    assert not lane_change_crash(ego, [beside], np.array([3.0]))  # not touching
    ego.crashed = False
    assert not lane_change_crash(ego, [beside], np.array([0.0]))


def test_envs_import_does_not_import_highway_env():
    import subprocess
    import sys

    code = "import sys, envs; print('highway_env' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stderr
    assert envs.HIGHWAY_ENV_IDS == SUPPORTED


# ------------------------------------------------------------ regression
def test_full_throttle_crashes_unfiltered_not_filtered():
    """highway-fast-v0, full throttle: every seed crashes unfiltered; behind
    the default filter none does."""
    from sb3_ext import PCBFWrapper

    def crashed(env, seed):
        env.reset(seed=seed)
        for _ in range(30):
            _, _, term, trunc, info = env.step(np.array([1.0], np.float32))
            if term or trunc:
                break
        return info["collision"]

    seeds = range(5000, 5003)
    assert all(crashed(adapted("highway-fast-v0"), s) for s in seeds)
    assert not any(crashed(PCBFWrapper(adapted("highway-fast-v0")), s) for s in seeds)


def test_speed_is_not_a_nan_when_the_ego_stops():
    env = adapted("highway-fast-v0", {"vehicles_count": 0})
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([-1.0], np.float32))
    s = env.safety_state()
    assert np.all(np.isfinite(s.v_ego)) and math.hypot(*s.v_ego) == 0.0


def test_pcbf_ids_without_a_duration_get_a_time_limit():
    """merge-v0 ends only at the ramp's end or in a crash: a stopped ego
    would never finish; pcbf/merge-v0 truncates after DEFAULT_DURATION."""
    from envs.highway_adapter import DEFAULT_DURATION

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("pcbf/merge-v0")
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.array([-1.0], np.float32))
        steps += 1
        assert not terminated and steps <= DEFAULT_DURATION
    assert steps == DEFAULT_DURATION * env.unwrapped.config["policy_frequency"]


def test_restore_idm_defaults_undoes_intersection_v0():
    from highway_env.vehicle.behavior import IDMVehicle

    from envs.highway_adapter.state import IDM_DEFAULTS, restore_idm_defaults

    adapted("intersection-v0").reset(seed=0)
    assert IDMVehicle.COMFORT_ACC_MIN != IDM_DEFAULTS["COMFORT_ACC_MIN"]
    restore_idm_defaults()
    assert {n: getattr(IDMVehicle, n) for n in IDM_DEFAULTS} == IDM_DEFAULTS
