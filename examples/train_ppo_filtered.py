"""Train PPO on RampMerge-v0 through the PCBF safety filter, then evaluate it.

The same code path as ``pcbf train --algo ppo --filter`` followed by
``pcbf evaluate MODEL --filter``::

    python examples/train_ppo_filtered.py --timesteps 20000 --out runs/ppo_pcbf
"""

from __future__ import annotations

import argparse

from sb3_ext.experiments.config import EvalConfig, TrainConfig
from sb3_ext.experiments.evaluate import METRICS, evaluate_agent
from sb3_ext.experiments.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--out", default="runs/ppo_pcbf")
    args = parser.parse_args()

    config = TrainConfig(
        algo="ppo",
        env_id="RampMerge-v0",
        filter=True,
        seed=args.seed,
        timesteps=args.timesteps,
        policy_kwargs={"net_arch": [64, 64]},
    )
    result = train(config, args.out, progress=True, tensorboard_log=f"{args.out}/tb")
    print(f"model: {result.model_path} ({result.wall_time_s:.0f} s of training)")
    evaluation = evaluate_agent(
        result.model,
        config.env_id,
        filtered=True,
        filter_settings=config.filter_settings,
        eval_config=EvalConfig(episodes=args.episodes),
    )
    for key in METRICS:
        print(f"{key:>20s}: {evaluation.metrics[key]:.4g}")


if __name__ == "__main__":
    main()
