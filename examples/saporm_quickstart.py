"""SAPORM in a few lines: train, then deploy with and without the PCBF filter.

python examples/saporm_quickstart.py --timesteps 10000
"""

from __future__ import annotations

import argparse

from sb3_ext.experiments.config import EvalConfig, TrainConfig
from sb3_ext.experiments.evaluate import evaluate_agent
from sb3_ext.experiments.plots import plot_episode
from sb3_ext.experiments.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/saporm_quickstart")
    args = parser.parse_args()

    # SAPORM builds the CBF rows itself: it is trained without the wrapper.
    config = TrainConfig(
        algo="saporm",
        env_id="RampMerge-v0",
        seed=args.seed,
        timesteps=args.timesteps,
        policy_kwargs={"net_arch": [64, 64]},
    )
    result = train(config, args.out, progress=True)
    for filtered in (False, True):
        ev = evaluate_agent(
            result.model,
            config.env_id,
            filtered=filtered,
            filter_settings=config.filter_settings,
            eval_config=EvalConfig(episodes=5),
        )
        m = ev.metrics
        tag = "with PCBF" if filtered else "policy only"
        print(
            f"{tag:>12s}: return {m['mean_return']:8.1f}  collisions "
            f"{m['collision_rate']:.2f}  cost rate {m['cost_rate']:.3f}  "
            f"min distance {m['min_distance']:.1f} m  merged {m['success_rate']:.2f}"
        )
        path = plot_episode(
            ev.traces[0], f"{args.out}/episode_{'pcbf' if filtered else 'raw'}.png"
        )
        print(f"{'':>12s}  Fig. 3-style plot: {path}")


if __name__ == "__main__":
    main()
