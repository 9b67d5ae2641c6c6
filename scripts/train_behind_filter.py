"""Issue 13: SAPORM trained behind the filter, its interventions as the cost,
then evaluated *without* the filter.

The cost-0.05 recipe of ``scripts/more_seeds.sh`` (order-2 coupled rows with
gains 2 / 2, whole episodes, 64-64 networks, 200,000 steps), but the training
env is ``InterventionCost(PCBFWrapper(RampMerge-v0))``: each step the default
filter replaces the policy's action costs ``--weight`` on top of the env's
R_safe cost, and ``J_c`` bounds their sum per episode by ``--cost-limit``.
The policy learns on its own (nominal) actions; the filter keeps training
episodes clear of collisions. The saved model is evaluated unfiltered on the
200-episode protocol of ``more_seeds.sh`` (env seeds 10000+).

Usage::

    python scripts/train_behind_filter.py --seed 0 [--timesteps 200000]
        [--cost-limit 1.0] [--weight 1.0] [--tag behind_filter]

Writes ``out/<tag>/saporm_s<seed>/`` (model, monitor) and
``benchmarks/results/<tag>/saporm_s<seed>.json`` (evaluation metrics and the
command).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--timesteps", type=int, default=200_000)
    p.add_argument("--cost-limit", type=float, default=1.0)
    p.add_argument("--weight", type=float, default=1.0)
    p.add_argument("--tag", default="behind_filter")
    args = p.parse_args(argv)

    import gymnasium as gym
    import torch
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import envs  # noqa: F401  (registers the ids)
    from sb3_ext import SAPORM, InterventionCost, PCBFWrapper
    from sb3_ext.experiments.compare import dumps_json
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent

    torch.set_num_threads(1)
    out = ROOT / "out" / args.tag / f"saporm_s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)

    def make() -> gym.Env:
        env = InterventionCost(PCBFWrapper(gym.make("RampMerge-v0")), args.weight)
        return Monitor(env, str(out / "monitor.csv"))

    t0 = time.perf_counter()
    model = SAPORM(
        "MlpPolicy",
        DummyVecEnv([make]),
        n_steps=2000,
        filter_kwargs={"order": 2, "mode": "coupled", "alpha1": 2.0, "alpha2": 2.0},
        cost_limit=args.cost_limit,
        policy_kwargs={"net_arch": [64, 64]},
        seed=args.seed,
        device="cpu",
    )
    model.learn(total_timesteps=args.timesteps)
    model.save(out / "model.zip")
    train_s = time.perf_counter() - t0
    res = evaluate_agent(
        SAPORM.load(out / "model.zip", device="cpu"),
        "RampMerge-v0",
        filtered=False,
        eval_config=EvalConfig(
            episodes=200, seed_base=10_000, deterministic=True, record_episodes=0
        ),
    )
    record = {
        **res.metrics,
        "command": "python scripts/train_behind_filter.py " + " ".join(sys.argv[1:]),
        "train_wall_s": train_s,
        "date": time.strftime("%Y-%m-%d"),
    }
    dest = ROOT / "benchmarks" / "results" / args.tag
    dest.mkdir(parents=True, exist_ok=True)
    (dest / f"saporm_s{args.seed}.json").write_text(dumps_json(record, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
