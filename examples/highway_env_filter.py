"""PPO on highway-env's highway-v0, trained behind the PCBF filter and without.

highway-env's own env, throttle only (``ContinuousAction(lateral=False)``),
behind :class:`envs.highway_adapter.HighwayEnvAdapter`: ``pcbf/highway-v0``
unfiltered, the same env behind :class:`sb3_ext.PCBFWrapper` filtered (the
wrapper would add the adapter by itself to ``gym.make("highway-v0",
config=...)``; the registered id gives both runs the same lane-kept ego).
A short run: each PPO trains ``--timesteps`` steps, then both are evaluated on
the same seeds, each deployed as it was trained::

    python examples/highway_env_filter.py --timesteps 2000 --episodes 10

``--vehicles`` thins highway-env's traffic (50 vehicles by default; its
collision checks make a step cost about the square of it).
"""

from __future__ import annotations

import argparse

from sb3_ext.experiments.config import EvalConfig, TrainConfig
from sb3_ext.experiments.evaluate import evaluate_agent
from sb3_ext.experiments.train import train

ENV_ID = "pcbf/highway-v0"
SHOWN = (
    "collision_rate",
    "cost_rate",
    "mean_speed",
    "mean_return",
    "qp_infeasible_rate",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--vehicles", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/highway_env_filter")
    args = parser.parse_args()

    env_kwargs = {"config": {"vehicles_count": args.vehicles}}
    rows = {}
    for filtered in (False, True):
        config = TrainConfig(
            algo="ppo",
            env_id=ENV_ID,
            filter=filtered,
            seed=args.seed,
            timesteps=args.timesteps,
            env_kwargs=env_kwargs,
            algo_kwargs={"n_steps": 256, "batch_size": 64},
            policy_kwargs={"net_arch": [64, 64]},
        )
        name = "PCBF" if filtered else "none"
        result = train(config, f"{args.out}/{name}", tensorboard_log=None)
        evaluation = evaluate_agent(
            result.model,
            ENV_ID,
            filtered=filtered,
            filter_settings=config.filter_settings,
            env_kwargs=env_kwargs,
            eval_config=EvalConfig(episodes=args.episodes),
        )
        rows[name] = evaluation.metrics
        print(f"trained with filter {name}: {result.wall_time_s:.0f} s")
    print("| filter | " + " | ".join(SHOWN) + " |")
    print("|---|" + "---:|" * len(SHOWN))
    for name, m in rows.items():
        print(f"| {name} | " + " | ".join(f"{m[k]:.3g}" for k in SHOWN) + " |")


if __name__ == "__main__":
    main()
