"""The paper's per-case figures, retrained per case, SAPORM deployed without the filter.

``--cases``  Figs. 5-6: the shipped SAPORM models for hosts at 20, 30 and
             40 km/h (``models/saporm_rampmerge_*kmh.zip``, one training per
             speed), one unfiltered episode each at its own speed ->
             ``docs/figures/saporm_host_speeds.png``.
``--alpha``  Fig. 7: SAPORM retrained with the rows' first gain 0.75 and 15
             (hosts 20 km/h, the recipe of ``scripts/train_models.py``
             otherwise) -> ``docs/figures/saporm_alpha_study.png``.

The offline NGSIM experiment (Figs. 4, 7, 8) is ``benchmarks/ngsim_offline.py``.

Every part also writes its figures' numbers to
``benchmarks/results/paper_figures.json`` (merged with the parts not rerun).

Usage::

    python scripts/paper_figures.py [--cases] [--alpha]
        [--timesteps 200000] [--episodes 200]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")


ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
RESULTS = ROOT / "benchmarks" / "results" / "paper_figures.json"
ENV_ID = "RampMerge-v0"
SPEEDS = (20.0, 30.0, 40.0)
ALPHAS = (0.75, 15.0)
EVAL_SEED = 10_000


def _recipe() -> tuple[dict[str, Any], dict[str, Any]]:
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_models", ROOT / "scripts" / "train_models.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return json.loads(json.dumps(mod.SAPORM_RECIPE)), mod.NET


def _trace(model: Any, env_id: str, env_kwargs: dict[str, Any], seed: int) -> dict:
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent

    ev = evaluate_agent(
        model,
        env_id,
        env_kwargs=env_kwargs,
        eval_config=EvalConfig(episodes=1, seed_base=seed, record_episodes=1),
    )
    return ev.traces[0]


def _metrics(model: Any, env_kwargs: dict[str, Any], episodes: int) -> dict:
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent

    ev = evaluate_agent(
        model,
        ENV_ID,
        env_kwargs=env_kwargs,
        eval_config=EvalConfig(episodes=episodes, record_episodes=0),
    )
    keep = ("mean_return", "collision_rate", "cost_rate", "min_distance")
    return {k: ev.metrics[k] for k in (*keep, "success_rate", "time_to_merge_s")}


def cases(episodes: int) -> dict[str, Any]:
    from sb3_ext import SAPORM
    from sb3_ext.experiments.plots import plot_case_panels

    traces, table = {}, {}
    for v in SPEEDS:
        name = f"saporm_rampmerge_{v:.0f}kmh"
        card = json.loads((ROOT / "models" / f"{name}.json").read_text())
        model = SAPORM.load(ROOT / "models" / f"{name}.zip", device="cpu")
        kw = dict(card["env_kwargs"])
        label = f"host {v:g} km/h, SAPORM trained at {v:g} km/h, no filter"
        traces[label] = _trace(model, ENV_ID, kw, EVAL_SEED)
        table[f"{v:g}"] = _metrics(model, kw, episodes)
    plot_case_panels(traces, FIGURES / "saporm_host_speeds.png")
    return {"cases": table}


def alpha(timesteps: int, episodes: int) -> dict[str, Any]:
    from sb3_ext import SAPORM
    from sb3_ext.experiments.plots import merge_order, plot_case_panels

    recipe, net = _recipe()
    import gymnasium as gym
    import torch

    import envs  # noqa: F401

    torch.set_num_threads(1)
    kw = {"host_speed_kmh": 20.0, "desired_speed_kmh": 35.0}
    traces, table = {}, {}
    for a in ALPHAS:
        fk = dict(recipe["filter_kwargs"])
        gain = "alpha1" if fk.get("order", 1) == 2 else "alpha"
        fk[gain] = a
        t0 = time.perf_counter()
        model = SAPORM(
            "MlpPolicy",
            gym.make(ENV_ID, **kw),
            seed=0,
            policy_kwargs=net,
            **{**recipe, "filter_kwargs": fk},
        )
        model.learn(timesteps)
        tr = _trace(model, ENV_ID, kw, EVAL_SEED)
        order = merge_order(tr)
        outcome = order if order == "no merge" else f"merges {order} the host"
        traces[f"{gain} = {a:g} in training: {outcome}"] = tr
        row = _metrics(model, kw, episodes)
        row["train_s"] = time.perf_counter() - t0
        row["merge_order_seed_10000"] = merge_order(tr)
        table[f"{a:g}"] = row
    plot_case_panels(traces, FIGURES / "saporm_alpha_study.png")
    return {"alpha": {"gain": gain, "timesteps": timesteps, "rows": table}}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", action="store_true")
    p.add_argument("--alpha", action="store_true")
    p.add_argument("--timesteps", type=int, default=200_000)
    p.add_argument("--episodes", type=int, default=200)
    args = p.parse_args(argv)
    if not (args.cases or args.alpha):
        p.error("choose at least one of --cases, --alpha")
    from envs._io import atomic_write
    from sb3_ext.experiments.compare import dumps_json

    results: dict[str, Any] = {}
    if RESULTS.is_file():
        results = json.loads(RESULTS.read_text())
    if args.cases:
        results.update(cases(args.episodes))
    if args.alpha:
        results.update(alpha(args.timesteps, args.episodes))
    results.setdefault("commands", {})
    for part in ("cases", "alpha"):
        if getattr(args, part):
            results["commands"][part] = "python scripts/paper_figures.py " + " ".join(
                argv if argv is not None else __import__("sys").argv[1:]
            )
    atomic_write(RESULTS, dumps_json(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2, default=str)[:4000])


if __name__ == "__main__":
    main()
