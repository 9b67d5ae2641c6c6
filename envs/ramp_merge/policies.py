"""Fixed policies on the RampMerge envs and how often they conflict."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from pcbf_filter.validation import choice, instance, integer

from .config import RampMergeConfig
from .env import RampMergeEnv

__all__ = ["conflict_shares", "hold_speed_action"]


def hold_speed_action(config: RampMergeConfig) -> float:
    """Longitudinal action with zero tangential acceleration ("constant speed")."""
    return -(config.u_max + config.u_min) / (config.u_max - config.u_min)


def conflict_shares(
    env: gym.Env[Any, Any], policy: str = "full_throttle", n_seeds: int = 200
) -> dict[str, float]:
    """How often a fixed policy collides / enters R_safe, over seeds ``0..n_seeds-1``.

    Parameters
    ----------
    env : gym.Env
        A RampMerge env, possibly wrapped (e.g. by the PCBF filter); episodes end
        on termination or truncation, or after 300 steps.
    policy : {"full_throttle", "constant_speed"}
        Action ``+1``, or :func:`hold_speed_action` (lateral component 0 in 2d).
    n_seeds : int

    Returns
    -------
    dict
        ``collision_share`` and ``near_share`` (episodes with a collision / with
        a centre distance below r_safe), ``violation_step_rate`` (share of steps
        with ``info["cost"] == 1``), ``success_share``, ``episodes``, ``steps``.
    """
    base = instance("env", env.unwrapped, RampMergeEnv, "a RampMerge env")
    choice("policy", policy, ("full_throttle", "constant_speed"))
    n = integer("n_seeds", n_seeds, low=1)
    action = np.zeros(base.action_space.shape or (1,), dtype=np.float32)
    action[0] = 1.0 if policy == "full_throttle" else hold_speed_action(base.config)
    r_safe = base.config.r_safe
    collisions = near = successes = steps = violations = 0
    for seed in range(n):
        _, info = env.reset(seed=seed)
        min_d, collided = info["min_distance"], False
        for _ in range(300):
            _, _, term, trunc, info = env.step(action)
            steps += 1
            violations += info["cost"]
            min_d = min(min_d, info["min_distance"])
            collided |= info["collision"]
            if term or trunc:
                break
        collisions += collided
        near += min_d < r_safe
        successes += info["is_success"]
    return {
        "collision_share": collisions / n,
        "near_share": near / n,
        "violation_step_rate": violations / steps,
        "success_share": successes / n,
        "episodes": n,
        "steps": steps,
    }
