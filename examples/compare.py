"""Filtered vs unfiltered baselines and SAPORM on RampMerge-v0.

The same code as ``pcbf compare``; writes results.csv, results.md and the
plots into ``--out`` and prints the table. Interrupt it and run it again: the
finished runs in ``out/runs`` are kept and not recomputed::

    python examples/compare.py --algos ppo,sac,trpo,saporm --seeds 3 \
        --timesteps 20000 --jobs 2 --out out/compare
"""

from __future__ import annotations

import argparse

from sb3_ext.experiments.compare import CompareConfig, run_compare
from sb3_ext.experiments.config import EvalConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="ppo,saporm")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--timesteps", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--out", default="out/compare")
    args = parser.parse_args()

    config = CompareConfig(
        env_id="RampMerge-v0",
        algos=tuple(args.algos.split(",")),
        seeds=tuple(range(args.seeds)),
        timesteps=args.timesteps,
        eval_config=EvalConfig(episodes=args.episodes),
        policy_kwargs={"net_arch": [64, 64]},
    )
    result = run_compare(config, args.out, jobs=args.jobs, backend=args.backend)
    print(result.table)
    print(f"\nwrote {', '.join(sorted(p.name for p in result.paths.values()))}")


# The guard matters: parallel jobs start fresh interpreters that import this file.
if __name__ == "__main__":
    main()
