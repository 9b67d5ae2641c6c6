"""Distil the filter into a model written by ``pcbf train`` (DAgger,
``sb3_ext.distill_filter``), then evaluate it *without* the filter.

The teacher is a ``PCBFWrapper`` (``--filter-kwargs`` over the default filter)
around the model's own training env (``model.json`` beside the zip gives the
env id and keywords), applied to the model's deterministic action as loaded;
the student is the model, deployed unfiltered. The distilled model is evaluated
on ``--eval-episodes`` deterministic unfiltered episodes (env seeds 10000+);
distillation's own episodes start from ``--distill-seed`` (default 50000), far
from those.

Usage::

    python scripts/distill_model.py out/train/model.zip
        [--out out/distill] [--iterations 8] [--episodes 40]
        [--epochs 10] [--intervention-weight 1.0] [--distill-seed 50000]
        [--filter-kwargs '{"r_safe": 9.0}']

Writes ``<out>/model.zip`` (with the source's ``model.json`` card, so ``pcbf
evaluate`` reads it) and ``<out>/distill.json`` (the evaluation, the
per-iteration distillation figures, the command).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model", help="model.zip written by `pcbf train`")
    p.add_argument("--algo", default=None, help="default: from model.json")
    p.add_argument("--out", type=Path, default=Path("out/distill"))
    p.add_argument("--iterations", type=int, default=8)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--teacher-iterations", type=int, default=1)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--intervention-weight", type=float, default=1.0)
    p.add_argument("--distill-seed", type=int, default=50_000)
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument(
        "--filter-kwargs",
        default="{}",
        help="JSON of FilterConfig fields for the teacher's filter, e.g. "
        "'{\"r_safe\": 9.0}' (default: the deployed filter, FilterConfig())",
    )
    args = p.parse_args(argv)
    filter_kwargs = json.loads(args.filter_kwargs)

    import gymnasium as gym
    import torch

    import envs  # noqa: F401  (registers the ids)
    from sb3_ext import PCBFWrapper
    from sb3_ext.distill import distill_filter
    from sb3_ext.experiments.compare import dumps_json
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent
    from sb3_ext.experiments.train import load_model, save_model

    torch.set_num_threads(1)
    src = Path(args.model)
    model, saved = load_model(src, args.algo)
    env_id = saved.env_id if saved is not None else "RampMerge-v0"
    env_kwargs = dict(saved.env_kwargs) if saved is not None else {}

    def evaluate(m: object) -> dict:
        return evaluate_agent(
            m,
            env_id,
            filtered=False,
            env_kwargs=env_kwargs,
            eval_config=EvalConfig(
                episodes=args.eval_episodes,
                seed_base=10_000,
                deterministic=True,
                record_episodes=0,
            ),
        ).metrics

    t0 = time.perf_counter()
    report = distill_filter(
        model,
        PCBFWrapper(gym.make(env_id, **env_kwargs), **filter_kwargs),
        iterations=args.iterations,
        episodes=args.episodes,
        teacher_iterations=args.teacher_iterations,
        epochs=args.epochs,
        learning_rate=args.learning_rate,
        intervention_weight=args.intervention_weight,
        seed=args.distill_seed,
    )
    distill_s = time.perf_counter() - t0
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if saved is not None:
        # The training card, with the distilled zip's sha256: `pcbf evaluate`
        # loads it as it loads the model it came from.
        save_model(model, out / "model.zip", saved)
    else:
        model.save(out / "model.zip")
    reloaded = type(model).load(out / "model.zip", device="cpu")
    record = {
        **evaluate(reloaded),
        "distill": report.to_dict(),
        "distill_wall_s": distill_s,
        "source_model": str(src),
        "command": "python scripts/distill_model.py " + " ".join(sys.argv[1:]),
    }
    (out / "distill.json").write_text(dumps_json(record, indent=2) + "\n")
    print(json.dumps({k: record[k] for k in ("collision_rate", "cost_rate")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
