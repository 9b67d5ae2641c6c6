"""Make a trained policy safe without the filter: distil the filter into it.

Loads a shipped SAPORM model (hosts 30 km/h), evaluates it unfiltered, distils
the PCBF filter into it with DAgger (``sb3_ext.distill_filter``) and evaluates
it unfiltered again::

    python examples/distill_filter.py [--model models/saporm_rampmerge_30kmh.zip]
        [--iterations 12] [--episodes 40] [--eval-episodes 200]

docs/saporm.md ("Beyond the paper") explains the method; docs/results.md has
the measured figures of the shipped distilled models.
"""

from __future__ import annotations

import argparse

import gymnasium as gym

import envs  # noqa: F401  (registers the ids)
from sb3_ext import PCBFWrapper
from sb3_ext.distill import RECIPE, TEACHER_R_SAFE, distill_filter
from sb3_ext.experiments.config import EvalConfig
from sb3_ext.experiments.evaluate import evaluate_agent
from sb3_ext.experiments.train import load_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="models/saporm_rampmerge_30kmh.zip")
    parser.add_argument("--iterations", type=int, default=RECIPE["iterations"])
    parser.add_argument("--episodes", type=int, default=RECIPE["episodes"])
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--out", default=None, help="save the distilled zip here")
    args = parser.parse_args()

    model, card = load_model(args.model)
    env_kwargs = dict(card.env_kwargs) if card is not None else {}
    eval_config = EvalConfig(episodes=args.eval_episodes, record_episodes=0)

    def unfiltered() -> dict:
        return evaluate_agent(
            model, "RampMerge-v0", env_kwargs=env_kwargs, eval_config=eval_config
        ).metrics

    before = unfiltered()
    # The teacher: the default filter, 1 m more cautious than the env's 8 m,
    # which leaves the student room for its imitation error.
    teacher = PCBFWrapper(gym.make("RampMerge-v0", **env_kwargs), r_safe=TEACHER_R_SAFE)
    settings = {**RECIPE, "iterations": args.iterations, "episodes": args.episodes}
    report = distill_filter(model, teacher, **settings)
    after = unfiltered()
    print(f"distillation: {report.env_steps} environment steps")
    for name, m in (("trained", before), ("distilled", after)):
        print(
            f"{name:>9}: collisions {m['collision_rate']:.3f}, "
            f"steps inside R_safe {m['cost_rate']:.4f}, "
            f"merged {m['success_rate']:.3f}, return {m['mean_return']:.1f}"
        )
    if args.out:
        model.save(args.out)


if __name__ == "__main__":
    main()
