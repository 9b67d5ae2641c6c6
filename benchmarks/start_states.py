"""How often a 20-step rollout meets a host: ordinary reset vs merge-region starts.

For each RampMerge id, start source (the env's ordinary reset, and
``StartStateSampler.region_state`` through ``SavedStateStarts``) and fixed policy
(full throttle, constant speed, full brake), runs ``--episodes`` rollouts of
``--steps`` steps (seeds ``0..N-1``) and reports the share of episodes whose
closest ego-host centre distance fell below 8 m (R_safe) and 12 m, and the
collision share. The last column: starts where *every* policy entered R_safe /
collided (violations no constant action avoids). Quoted in docs/saporm.md.

Usage::

    python benchmarks/start_states.py [--episodes 200] [--steps 20]

Writes ``benchmarks/results/start_states.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from envs.ramp_merge import hold_speed_action
from sb3_ext.start_states import SavedStateStarts, StartStateSampler

IDS = ("RampMerge-v0", "RampMerge2D-v0", "RampMergeMulti-v0")


def rollouts(env: gym.Env, action: np.ndarray, episodes: int, steps: int):
    closest, collided = [], []
    for seed in range(episodes):
        _, info = env.reset(seed=seed)
        d, hit = info["min_distance"], False
        for _ in range(steps):
            _, _, term, trunc, info = env.step(action)
            d, hit = min(d, info["min_distance"]), hit or info["collision"]
            if term or trunc:
                break
        closest.append(d)
        collided.append(hit)
    return np.array(closest), np.array(collided)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    lines = [
        f"# Host encounters in {args.steps}-step rollouts ({args.episodes} seeds)",
        "",
        "| env | starts | policy | < 8 m | < 12 m | collision |",
        "|---|---|---|---:|---:|---:|",
    ]
    for env_id in IDS:
        for source in ("reset", "region"):
            env = gym.make(env_id, max_episode_steps=args.steps)
            if source == "region":
                sampler = StartStateSampler(p_saved=0.0, p_reset=0.0)
                env = SavedStateStarts(env, sampler, save_every=0)
            config = env.unwrapped.config
            r_safe = config.r_safe
            near_all = np.ones(args.episodes, bool)
            hit_all = np.ones(args.episodes, bool)
            for name, a0 in (
                ("full throttle", 1.0),
                ("constant speed", hold_speed_action(config)),
                ("full brake", -1.0),
            ):
                action = np.zeros(env.action_space.shape, np.float32)
                action[0] = a0
                d, hit = rollouts(env, action, args.episodes, args.steps)
                near_all &= d < r_safe
                hit_all &= hit
                lines.append(
                    f"| {env_id} | {source} | {name} | {np.mean(d < r_safe):.2f} | "
                    f"{np.mean(d < r_safe + 4):.2f} | {np.mean(hit):.2f} |"
                )
            lines.append(
                f"| {env_id} | {source} | all three | {near_all.mean():.2f} | | "
                f"{hit_all.mean():.2f} |"
            )
    text = "\n".join(lines) + "\n"
    out = Path(__file__).parent / "results" / "start_states.md"
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
