"""Training overhead of the safety filter: PPO wall time bare vs through PCBFWrapper.

PPO (SB3 defaults, ``MlpPolicy``, CPU, one thread, one env) trains for
``--steps`` environment steps on RampMerge-v0 (``--env`` another registered
id) four ways: bare, through
:class:`sb3_ext.PCBFWrapper` with the default :class:`pcbf_filter.FilterConfig`
(order-2 rows, look-ahead guard), and through it with ``lookahead="off"`` and
``lookahead="fallback"`` (the look-ahead only where the QP is infeasible).
The variants run in interleaved rounds (bare, guard, off, fallback, bare, ...)
and each keeps its fastest round, so a slow spell of a shared machine hits
all of them alike. The same seeds in every round: each variant trains the
same run every time.

With ``--profile`` each variant is also run once under cProfile and the
functions with the largest own time are printed. With
``--breakdown`` the default variant is run once more with the look-ahead's
``choose_action`` timed per outcome: kept by the broad phase (no prediction
sampled), kept by the samples, replaced by a recoverable action, or ranked
because no candidate is recoverable (count, mean time inside PPO, share).

Usage: ``python benchmarks/training_overhead.py [--steps 16384] [--rounds 3]
[--profile] [--breakdown] [--env ID]``. Writes
``benchmarks/results/training_overhead.json`` (``training_overhead_<ID>.json``
for another env) and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO

import envs  # noqa: F401  (registers the envs)
from pcbf_filter import FilterConfig
from sb3_ext import PCBFWrapper

from _common import RESULTS, run_meta, table, write_result

ENV_ID = "RampMerge-v0"
VARIANTS = {
    "bare": None,
    "pcbf_guard": FilterConfig(),
    "pcbf_off": FilterConfig(lookahead="off"),
    "pcbf_fallback": FilterConfig(lookahead="fallback"),
}


def make_env(variant: str, env_id: str = ENV_ID) -> gym.Env:
    env = gym.make(env_id)
    config = VARIANTS[variant]
    return env if config is None else PCBFWrapper(env, config)


def train(
    variant: str, steps: int, n_steps: int, seed: int = 0, env_id: str = ENV_ID
) -> float:
    """Wall time [s] of ``PPO.learn(steps)`` (model set-up excluded)."""
    env = make_env(variant, env_id)
    model = PPO("MlpPolicy", env, n_steps=n_steps, seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    env.close()
    return wall


def profile(
    variant: str, steps: int, n_steps: int, top: int = 25, env_id: str = ENV_ID
) -> str:
    pr = cProfile.Profile()
    pr.enable()
    train(variant, steps, n_steps, env_id=env_id)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def breakdown(
    steps: int, n_steps: int, env_id: str = ENV_ID
) -> dict[str, dict[str, float]]:
    """Count and time the look-ahead's outcomes over one guarded PPO run."""
    import pcbf_filter.filter as filter_module
    from pcbf_filter.lookahead import sampled as sampled_check

    # Every margin the look-ahead samples goes through sampled.evaluate.
    choose, evaluate = filter_module.choose_action, sampled_check.evaluate
    sampled = [0]
    stats: dict[str, list[float]] = {}

    def counted(*args, **kwargs):
        sampled[0] += 1
        return evaluate(*args, **kwargs)

    def timed(state, first, **kwargs):
        sampled[0] = 0
        t0 = time.perf_counter()
        choice = choose(state, first, **kwargs)
        wall = time.perf_counter() - t0
        if choice.margin < 0.0:
            key = "no recoverable action (ranked)"
        elif choice.replaced:
            key = "replaced by a recoverable action"
        elif sampled[0] == 0:
            key = "kept by the broad phase"
        else:
            key = "kept by the samples"
        entry = stats.setdefault(key, [0, 0.0])
        entry[0] += 1
        entry[1] += wall
        return choice

    filter_module.choose_action = timed
    sampled_check.evaluate = counted
    try:
        train("pcbf_guard", steps, n_steps, env_id=env_id)
    finally:
        filter_module.choose_action = choose
        sampled_check.evaluate = evaluate
    total = sum(w for _, w in stats.values())
    return {
        key: {
            "steps": int(n),
            "share_of_steps": n / steps,
            "mean_us": w / n * 1e6,
            "share_of_time": w / total,
        }
        for key, (n, w) in sorted(stats.items(), key=lambda kv: -kv[1][1])
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=16384)
    ap.add_argument("--n-steps", type=int, default=2048)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--breakdown", action="store_true")
    ap.add_argument("--env", default=ENV_ID, help="registered env id")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    walls: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for _ in range(args.rounds):
        for variant in VARIANTS:
            walls[variant].append(
                train(variant, args.steps, args.n_steps, env_id=args.env)
            )
    best = {v: min(w) for v, w in walls.items()}
    ratio = {v: best[v] / best["bare"] for v in VARIANTS}
    meta = {
        **run_meta("training_overhead", argv),
        "env": args.env,
        "steps": args.steps,
        "n_steps": args.n_steps,
        "rounds": args.rounds,
        "load_average_at_end": os.getloadavg(),
        "numpy": np.__version__,
        "torch": torch.__version__,
    }
    payload = {"meta": meta, "wall_s": walls, "best_s": best, "ratio_to_bare": ratio}
    if args.breakdown:
        payload["lookahead_breakdown"] = breakdown(args.steps, args.n_steps, args.env)
    name = "training_overhead" + ("" if args.env == ENV_ID else f"_{args.env}")
    write_result(args.out / f"{name}.json", payload)
    print(section(payload))
    if args.profile:
        for v in VARIANTS:
            print(f"\ncProfile, {v} (top own time)\n")
            print(profile(v, args.steps, args.n_steps, env_id=args.env))
    return 0


def section(result: dict[str, Any]) -> str:
    """One run's part of docs/results.md, from its JSON ``result``."""
    meta, best = result["meta"], result["best_s"]
    rows = [
        [
            v,
            f"{best[v] / meta['steps'] * 1e6:.0f}",
            f"{result['ratio_to_bare'][v]:.3f}x",
        ]
        for v in best
    ]
    lines = [
        f"`{meta['command']}`: PPO on {meta['env']}, {meta['steps']} steps, min "
        f"of {meta['rounds']} interleaved rounds.",
        "",
        *table(["variant", "per step [us]", "vs bare"], rows),
        "",
    ]
    if "lookahead_breakdown" in result:
        outcomes = [
            [
                key,
                f"{r['share_of_steps']:.3f}",
                f"{r['mean_us']:.0f}",
                f"{r['share_of_time']:.2f}",
            ]
            for key, r in result["lookahead_breakdown"].items()
        ]
        head = ["look-ahead outcome (pcbf_guard)", "share of steps"]
        lines += [
            *table(
                [*head, "mean inside PPO [us]", "share of look-ahead time"], outcomes
            ),
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
