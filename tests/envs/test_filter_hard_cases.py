"""Episodes of ``benchmarks/filter_safety.py`` that once ended in a collision
behind the default filter, each replayed with its seed: the mechanism named in
each case is what the look-ahead now handles (docs/filter_safety.md)."""

from __future__ import annotations

import gymnasium as gym
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.drivers import make_driver
from sb3_ext import PCBFWrapper

CASES = [
    # A reactive leader's +1.8 m/s^2 counted on for a second; it braked later.
    ("HighwayRampMerge-v0", {}, "full_throttle", 5031),
    # An IDM follower 63 m behind made braking to a stop rank below braking less.
    ("HighwayRampMerge-v0", {}, "full_throttle", 5060),
    ("HighwayRampMerge-v0", {}, "full_throttle", 5075),
    ("HighwayRampMerge-v0", {"host_speed_range": (15.0, 20.0)}, "throttle_0.6", 5088),
    # Sandwiched: the stop plan looked fine until the 4 s tail's end.
    ("RampMergeMulti-v0", {"host_speed_kmh": 40.0}, "full_throttle", 5033),
    ("RampMergeMulti-v0", {"host_speed_kmh": 40.0}, "throttle_0.6", 5033),
    # Entered a bend above its speed limit with a 2-D action box.
    ("RampMerge2D-v0", {"host_speed_kmh": 20.0}, "full_throttle", 5009),
    # A MOBIL host beside the merging ego steers into it 0.4 s before the
    # contact, with nothing in the state announcing it (docs/filter_safety.md,
    # "Where a violation cannot be avoided", panel c). Strict: if it ever stays
    # clear, that section is out of date.
    pytest.param(
        "HighwayRampMerge-v0",
        {"host_lane_change": True},
        "throttle_0.3",
        5043,
        marks=pytest.mark.xfail(
            strict=True, raises=AssertionError, reason="an unannounced cut-in"
        ),
    ),
]


@pytest.mark.parametrize(("env_id", "kwargs", "driver", "seed"), CASES)
def test_once_colliding_episode_stays_clear(env_id, kwargs, driver, seed):
    env = PCBFWrapper(gym.make(env_id, **kwargs))
    base = env.unwrapped
    policy = make_driver(driver)
    env.reset(seed=seed)
    policy.reset(seed=seed)
    done, collided, steps = False, False, 0
    while not done:
        _, _, term, trunc, info = env.step(policy(base.safety_state()))
        collided |= bool(info.get("collision", False))
        done = term or trunc
        steps += 1
    env.close()
    assert not collided
    assert steps > 20  # a real episode, not an early reset
