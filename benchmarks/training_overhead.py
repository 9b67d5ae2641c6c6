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
functions with the largest own time are written next to the results. With
``--breakdown`` the default variant is run once more with the look-ahead's
``choose_action`` timed per outcome: kept by the broad phase (no prediction
sampled), kept by the samples, replaced by a recoverable action, or ranked
because no candidate is recoverable (count, mean time inside PPO, share).

Usage: ``python benchmarks/training_overhead.py [--steps 16384] [--rounds 3]
[--out benchmarks/results] [--profile] [--breakdown] [--env ID]``. Writes
``training_overhead.json`` and ``training_overhead.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO

import envs  # noqa: F401  (registers the envs)
from pcbf_filter import FilterConfig
from sb3_ext import PCBFWrapper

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
    from pcbf_filter import lookahead

    choose, evaluate = filter_module.choose_action, lookahead._Prediction.evaluate
    sampled = [0]
    stats: dict[str, list[float]] = {}

    def counted(self, *args, **kwargs):
        sampled[0] += 1
        return evaluate(self, *args, **kwargs)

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
    lookahead._Prediction.evaluate = counted
    try:
        train("pcbf_guard", steps, n_steps, env_id=env_id)
    finally:
        filter_module.choose_action = choose
        lookahead._Prediction.evaluate = evaluate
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
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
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
        "env": args.env,
        "steps": args.steps,
        "n_steps": args.n_steps,
        "rounds": args.rounds,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
    }
    payload = {"meta": meta, "wall_s": walls, "best_s": best, "ratio_to_bare": ratio}
    if args.breakdown:
        payload["lookahead_breakdown"] = breakdown(args.steps, args.n_steps, args.env)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "training_overhead.json").write_text(json.dumps(payload, indent=2))
    lines = [
        f"PPO on {args.env}, {args.steps} steps (n_steps={args.n_steps}), "
        f"min of {args.rounds} interleaved rounds",
        "",
        "| variant | best wall [s] | per step [us] | vs bare | rounds [s] |",
        "|---|---|---|---|---|",
    ]
    for v in VARIANTS:
        rounds = ", ".join(f"{w:.2f}" for w in walls[v])
        lines.append(
            f"| {v} | {best[v]:.2f} | {best[v] / args.steps * 1e6:.0f} | "
            f"{ratio[v]:.3f}x | {rounds} |"
        )
    md = "\n".join(lines) + "\n"
    if args.breakdown:
        md += (
            "\n## The look-ahead per outcome (pcbf_guard, one more run)\n\n"
            "| outcome | steps | share of steps | mean inside PPO [us] "
            "| share of look-ahead time |\n|---|---:|---:|---:|---:|\n"
        )
        for key, row in payload["lookahead_breakdown"].items():
            md += (
                f"| {key} | {row['steps']} | {row['share_of_steps']:.3f} | "
                f"{row['mean_us']:.0f} | {row['share_of_time']:.2f} |\n"
            )
    if args.profile:
        for v in VARIANTS:
            md += f"\n## cProfile, {v} (top own time)\n\n```\n"
            md += profile(v, args.steps, args.n_steps, env_id=args.env) + "```\n"
    (args.out / "training_overhead.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
