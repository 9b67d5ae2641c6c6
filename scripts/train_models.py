"""Train the shipped models in ``models/`` and write their JSON cards.

Each model is one :func:`sb3_ext.experiments.train.train` run (the same code as
``pcbf train``) on RampMerge-v0 with hosts at the model's speed, then evaluated
**unfiltered** on ``--episodes`` deterministic episodes from the env's ordinary
reset (env seeds 10000+). ``models/<name>.zip`` is the SB3 zip, loadable with
``SAPORM.load`` / ``PPO.load``; ``models/<name>.json`` is ``pcbf train``'s
``model.json`` (training config and the zip's sha256) plus a ``card``: the
command, commit, wall time and the evaluation figures, with the ``pcbf
evaluate`` command that reproduces them.

The ``saporm_distilled_*`` models are not trained: each is the shipped
``saporm_*`` model of its speed with the filter distilled into it
(``sb3_ext.distill_filter`` with ``sb3_ext.distill.RECIPE``; the card's ``distilled``
entry says how, ``train_wall_s`` is the distillation's wall time), so the
source must be in ``--out`` first.

Usage::

    python scripts/train_models.py [--only saporm_rampmerge_40kmh,...]
        [--timesteps 200000] [--episodes 200] [--out models]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

ENV_ID = "RampMerge-v0"
NET = {"net_arch": {"pi": [256, 256], "vf": [256]}}
#: SAPORM's recipe of docs/results.md ("SAPO-RM without the filter", variant
#: ``recipe`` of benchmarks/saporm_alone.py): order-2 rows on the Euclidean
#: barrier with gains 2 /s, the CPO cost constraint, whole episodes, 2000-step
#: rollouts.
SAPORM_RECIPE: dict[str, Any] = {
    "n_steps": 2000,
    "filter_kwargs": {"order": 2, "mode": "coupled", "alpha1": 2.0, "alpha2": 2.0},
    "cost_limit": 0.2,
}
PPO_RECIPE: dict[str, Any] = {"n_steps": 2000, "batch_size": 100}
#: name -> (algo, host speed [km/h], algorithm keywords)
MODELS: dict[str, tuple[str, float, dict[str, Any]]] = {
    "saporm_rampmerge_20kmh": ("saporm", 20.0, SAPORM_RECIPE),
    "saporm_rampmerge_30kmh": ("saporm", 30.0, SAPORM_RECIPE),
    "saporm_rampmerge_40kmh": ("saporm", 40.0, SAPORM_RECIPE),
    "ppo_rampmerge_40kmh": ("ppo", 40.0, PPO_RECIPE),
    "saporm_distilled_rampmerge_20kmh": ("saporm", 20.0, SAPORM_RECIPE),
    "saporm_distilled_rampmerge_30kmh": ("saporm", 30.0, SAPORM_RECIPE),
    "saporm_distilled_rampmerge_40kmh": ("saporm", 40.0, SAPORM_RECIPE),
}
#: Models that are not trained but distilled (``sb3_ext.distill_filter``) from
#: another shipped one: name -> source name (docs/saporm.md, "Beyond the paper").
DISTILLED_FROM = {
    f"saporm_distilled_rampmerge_{s}kmh": f"saporm_rampmerge_{s}kmh"
    for s in (20, 30, 40)
}
CARD_METRICS = (
    "mean_return",
    "collision_rate",
    "cost_rate",
    "min_distance",
    "success_rate",
    "time_to_merge_s",
    "mean_speed",
)


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def train_one(
    name: str,
    timesteps: int,
    episodes: int,
    out: Path,
    seed: int = 0,
    reuse: bool = False,
) -> dict[str, Any]:
    """Train, evaluate and ship model ``name``; returns its card."""
    import torch

    torch.set_num_threads(1)
    from envs._io import atomic_write
    from sb3_ext.experiments.compare import dumps_json
    from sb3_ext.experiments.config import EvalConfig, TrainConfig
    from sb3_ext.experiments.evaluate import evaluate_agent
    from sb3_ext.experiments.train import load_model, model_card, save_model, train

    algo, host_kmh, algo_kwargs = MODELS[name]
    cfg = TrainConfig(
        algo=algo,
        env_id=ENV_ID,
        filter=False,
        seed=seed,
        timesteps=timesteps,
        env_kwargs={"host_speed_kmh": host_kmh, "desired_speed_kmh": 35.0},
        algo_kwargs=json.loads(json.dumps(algo_kwargs)),
        policy_kwargs=NET,
    )
    zip_path = out / f"{name}.zip"
    wall: float | None = None
    distill: dict[str, Any] | None = None
    if name in DISTILLED_FROM and not (reuse and zip_path.is_file()):
        import gymnasium as gym

        import envs  # noqa: F401  (registers the ids)
        from sb3_ext import PCBFWrapper
        from sb3_ext.distill import RECIPE, TEACHER_R_SAFE, distill_filter

        source, _ = load_model(out / f"{DISTILLED_FROM[name]}.zip")
        teacher = PCBFWrapper(gym.make(ENV_ID, **cfg.env_kwargs), r_safe=TEACHER_R_SAFE)
        t0 = time.perf_counter()
        report = distill_filter(source, teacher, **RECIPE)
        wall = time.perf_counter() - t0
        save_model(source, zip_path, cfg)
        distill = {
            "source": f"{out.name}/{DISTILLED_FROM[name]}.zip",
            "teacher_r_safe": TEACHER_R_SAFE,
            **RECIPE,
            "env_steps": report.env_steps,
        }
    elif not (reuse and zip_path.is_file()):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = train(cfg, Path(tmp) / "run")
            wall = time.perf_counter() - t0
            shutil.copyfile(res.model_path, zip_path)
    # pcbf train's model.json: the config and the zip's hash (what load_model checks).
    model_json = model_card(cfg, zip_path.read_bytes())
    atomic_write(out / f"{name}.json", dumps_json(model_json, indent=2, sort_keys=True))
    model, _ = load_model(zip_path)  # the shipped file, checked against its hash
    ev = evaluate_agent(
        model,
        ENV_ID,
        env_kwargs=dict(cfg.env_kwargs),
        eval_config=EvalConfig(episodes=episodes, record_episodes=0),
    )
    card = {
        **model_json,
        "card": {
            "command": "python scripts/train_models.py "
            f"--only {name} --timesteps {timesteps} --episodes {episodes}",
            "commit": _commit(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{platform.machine()} {platform.system()}, "
            f"Python {platform.python_version()}, torch {torch.__version__}",
            # None: the zip came from an earlier run of the same command (--reuse).
            "train_wall_s": None if wall is None else round(wall, 1),
            **({} if distill is None else {"distilled": distill}),
            "evaluate_command": f"pcbf evaluate {out.name}/{name}.zip "
            f"--episodes {episodes}",
            "evaluation": {
                "filtered": False,
                "episodes": episodes,
                "seed_base": EvalConfig().seed_base,
                **{k: ev.metrics[k] for k in CARD_METRICS},
            },
        },
    }
    atomic_write(out / f"{name}.json", dumps_json(card, indent=2, sort_keys=True))
    return card


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", help="comma-separated model names (default: all)")
    p.add_argument("--timesteps", type=int, default=200_000)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--out", default="models")
    p.add_argument(
        "--reuse",
        action="store_true",
        help="keep a models/<name>.zip already there (re-evaluate, rewrite the card)",
    )
    args = p.parse_args(argv)
    names = list(MODELS) if not args.only else args.only.split(",")
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        p.error(f"--only: unknown {unknown}; choose from {', '.join(MODELS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        card = train_one(name, args.timesteps, args.episodes, out, reuse=args.reuse)
        ev = card["card"]["evaluation"]
        print(
            f"{name}: return {ev['mean_return']:.1f}, collisions "
            f"{ev['collision_rate']:.3f}, violation {ev['cost_rate']:.4f}, "
            f"success {ev['success_rate']:.3f}, "
            f"train {card['card']['train_wall_s']} s",
            file=sys.stdout,
        )


if __name__ == "__main__":
    main()
