"""The scripted drivers the filter is checked on (envs/drivers.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.drivers import DRIVERS, make_driver
from pcbf_filter import InvalidArgumentError

IDS = ["RampMerge-v0", "RampMerge2D-v0", "HighwayRampMerge-v0", "NGSIMMerge-v0"]


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("name", sorted(DRIVERS))
def test_drivers_give_valid_actions(env_id, name):
    env = gym.make(env_id)
    driver = make_driver(name)
    env.reset(seed=0)
    driver.reset(seed=0)
    for _ in range(15):
        a = driver(env.unwrapped.safety_state())
        assert a.dtype == np.float32 and a.shape == env.action_space.shape
        assert env.action_space.contains(a)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break


def _speeds(env_id, name, steps, **kw):
    env = gym.make(env_id, **kw)
    driver = make_driver(name)
    env.reset(seed=3)
    driver.reset(seed=3)
    out = []
    for _ in range(steps):
        env.step(driver(env.unwrapped.safety_state()))
        out.append(float(np.linalg.norm(env.unwrapped.safety_state().v_ego)))
    return np.array(out)


@pytest.mark.parametrize("env_id", ["RampMerge-v0", "RampMerge2D-v0"])
def test_full_brake_stops_and_creep_holds_two_metres_per_second(env_id):
    # Stopped, not reversing (what is left is the path follower's lateral creep).
    assert _speeds(env_id, "full_brake", 40)[-1] < 0.05
    v = _speeds(env_id, "slow_creep", 150)
    assert abs(v[-50:].mean() - 2.0) < 0.2


def test_levels_are_the_one_d_action_and_stop_and_go_alternates():
    env = gym.make("RampMerge-v0")
    env.reset(seed=1)
    st = env.unwrapped.safety_state()
    assert make_driver("coast")(st)[0] == pytest.approx(0.0, abs=1e-6)
    assert make_driver("throttle_0.6")(st)[0] == pytest.approx(0.6, abs=1e-6)
    assert make_driver("full_throttle")(st)[0] == pytest.approx(1.0, abs=1e-6)
    hold = make_driver("hold_speed")(st)[0]
    assert hold == pytest.approx(1.0 / 3.0, abs=1e-6)  # RampMerge's zero acceleration
    sg = make_driver("stop_and_go")
    acts = [float(sg(st)[0]) for _ in range(80)]  # 0.1 s steps: 2 s phases
    assert acts[0] == pytest.approx(1.0) and acts[25] == pytest.approx(-1.0)
    assert acts[45] == pytest.approx(1.0)


def test_random_driver_is_seeded_and_unknown_names_raise():
    env = gym.make("RampMerge-v0")
    env.reset(seed=0)
    st = env.unwrapped.safety_state()
    a, b = make_driver("uniform_random"), make_driver("uniform_random")
    a.reset(seed=9)
    b.reset(seed=9)
    assert [a(st)[0] for _ in range(5)] == [b(st)[0] for _ in range(5)]
    with pytest.raises(InvalidArgumentError) as info:
        make_driver("full-throttle")
    assert info.value.argument == "name"
