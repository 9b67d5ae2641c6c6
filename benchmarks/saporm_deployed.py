"""How far is a trained SAPORM policy's deployed action from what it explored?

SB3 deploys ``predict(obs, deterministic=True)``: the Gaussian's mean, clipped
to the action box. Training saw clipped *samples*; with a standard deviation
near 1 on a ``[-1, 1]`` box their mean is much milder than the clipped mean.
For each model, along its own deterministic episodes on RampMerge-v0 (the
evaluation seeds 10000+), this prints the policy's std, the mean deployed
action ``clip(mu)`` and the mean of the clipped samples ``E[clip(N(mu,
sigma))]`` (closed form), and evaluates the policy acting with the latter
instead (a diagnostic, not a change of the policy): collisions, violation
rate, success and return over the same episodes.

Usage::

    python benchmarks/saporm_deployed.py MODEL.zip [MODEL.zip ...] \\
        [--episodes 200] [--trace-episodes 20] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch as th
from scipy.stats import norm

import envs  # noqa: F401  (registers the ids)
from sb3_ext.saporm import SAPORM

ROOT = Path(__file__).resolve().parent.parent
SEED_BASE = 10_000  # the evaluation seeds of docs/results.md


def clipped_mean(mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """``E[clip(X, -1, 1)]`` for ``X ~ N(mu, sigma^2)`` (elementwise)."""
    lo, hi = (-1.0 - mu) / sigma, (1.0 - mu) / sigma
    inside = mu * (norm.cdf(hi) - norm.cdf(lo)) + sigma * (norm.pdf(lo) - norm.pdf(hi))
    return -norm.cdf(lo) + norm.sf(hi) + inside


def _mean_action(model: SAPORM, obs: np.ndarray) -> np.ndarray:
    with th.no_grad():
        dist = model.policy.get_distribution(th.as_tensor(obs[None]))
        return dist.mode().numpy()[0]


def measure(path: Path, episodes: int, trace_episodes: int) -> dict[str, Any]:
    model = SAPORM.load(path, device="cpu")
    sigma = th.exp(model.policy.log_std).detach().numpy()
    env = gym.make("RampMerge-v0")
    deployed, sampled = [], []
    for k in range(trace_episodes):
        obs, _ = env.reset(seed=SEED_BASE + k)
        done = False
        while not done:
            mu = _mean_action(model, obs)
            deployed.append(np.clip(mu, -1.0, 1.0))
            sampled.append(clipped_mean(mu, sigma))
            obs, _, term, trunc, _ = env.step(np.clip(mu, -1.0, 1.0))
            done = term or trunc
    collisions = successes = inside = steps = 0
    ret = 0.0
    for k in range(episodes):
        obs, _ = env.reset(seed=SEED_BASE + k)
        done = False
        info: dict[str, Any] = {}
        while not done:
            action = clipped_mean(_mean_action(model, obs), sigma)
            obs, reward, term, trunc, info = env.step(action.astype(np.float32))
            done = term or trunc
            ret += float(reward)
            inside += info["cost"] > 0
            steps += 1
        collisions += bool(info["collision"])
        successes += bool(info["is_success"])
    env.close()
    return {
        "model": str(path),
        "std": float(sigma.mean()),
        "deployed_action_mean": float(np.mean(deployed)),
        "sampled_action_mean": float(np.mean(sampled)),
        "clipped_mean_policy": {
            "collisions": collisions,
            "episodes": episodes,
            "violation_rate": inside / steps,
            "success_rate": successes / episodes,
            "mean_return": ret / episodes,
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("models", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--trace-episodes", type=int, default=20)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    rows = [measure(m, args.episodes, args.trace_episodes) for m in args.models]
    lines = [
        "# SAPORM: deployed action against the explored one",
        "",
        f"`python benchmarks/saporm_deployed.py ... --episodes {args.episodes} "
        f"--trace-episodes {args.trace_episodes}` ({time.strftime('%Y-%m-%d')}, "
        f"{(time.perf_counter() - t0) / 60:.1f} min). Actions in the box's units "
        "(-1 .. 1); the mean over the first trace episodes' deterministic steps.",
        "",
        "| model | std | deployed clip(mu) | E[clip(sample)] | acting with "
        "E[clip(sample)]: collisions / violation / success / return |",
        "|---|---:|---:|---:|---|",
    ]
    for r in rows:
        c = r["clipped_mean_policy"]
        lines.append(
            f"| {r['model']} | {r['std']:.2f} | {r['deployed_action_mean']:.2f} | "
            f"{r['sampled_action_mean']:.2f} | {c['collisions']}/{c['episodes']} / "
            f"{c['violation_rate']:.4f} / {c['success_rate']:.3f} / "
            f"{c['mean_return']:.1f} |"
        )
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "saporm_deployed.md").write_text(text)
    (args.out / "saporm_deployed.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
