"""Is SAPORM safe without the run-time filter? Ablation from the paper's protocol.

Trains each variant below for ``--steps`` environment steps on RampMerge-v0
(hosts at ``--host-kmh``, ego desired speed 35 km/h, actor 256-256, critic 256,
rollouts of 2000 steps per update) with seeds ``--seeds``, then evaluates every
policy **unfiltered** from the env's ordinary reset on ``--episodes``
deterministic episodes (env seeds 10000+, the same for every row). PPO at the
same steps and networks is the reference return.

Variants (each row adds one thing to the one above it):

``paper``
    The paper as printed: one-step decoupled rows (Eq. 3, alpha 0.75, dt 0.01,
    eta 0.99, R_safe 8 m), rollouts of 100 trajectories x 20 steps from saved /
    merge-region start states (``sb3_ext.presets.paper_preset``).
``paper+order2``
    The same protocol with the order-2 decoupled rows (full authority,
    alpha1 = alpha2 = 6 /s).
``paper+order2+coupled``
    Order-2 rows on the Euclidean barrier ``|dp|^2 - R_safe^2`` (one
    constraint) instead of the split ``h_x``, ``h_y``.
``order2+coupled+episodes``
    The same rows, rollouts of whole episodes from the ordinary reset
    (20 x 100 steps become 2000 steps of full episodes).
``order1+episodes``
    The paper's rows on whole episodes (which of the two changes matters).
``order2+coupled+episodes+cost0.2``, ``...+cost1``
    ``order2+coupled+episodes`` plus CPO's constraint on the expected episode
    cost ``E[sum info["cost"]] <= 0.2`` (or 1), with a cost critic
    (``SAPORM(cost_limit=...)``): a cost-to-go for what the rows cannot see.
``recipe``
    ``...+cost0.2`` with the rows' gains ``alpha1 = alpha2 = 2 /s`` instead of
    the filter's 6 /s: the barrier binds earlier, the policy keeps more room
    (the recipe of ``scripts/train_models.py``).
``recipe+cost0.05``
    The recipe with a four times smaller cost limit.
``ppo``
    SB3 PPO, ordinary reset, same networks and rollout size.
``recipe+distill``, ``ppo+distill``
    The trained model, then the filter distilled into it
    (``sb3_ext.distill_filter``, ``sb3_ext.distill.RECIPE``: 12 DAgger iterations
    of 40 episodes, the default filter with R_safe 9 m as the teacher). Their
    ``env_steps`` count the distillation's steps too.

Usage::

    python benchmarks/saporm_alone.py [--steps 200000] [--seeds 0,1,2]
        [--episodes 200] [--jobs 2] [--variants paper,...]

Writes ``benchmarks/results/saporm_alone.json`` (every run also to
``saporm_alone_runs.jsonl`` as it ends) and prints :func:`section`. Runs
``--jobs`` trainings at a time, one torch thread each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from _common import table, write_result

ENV_ID = "RampMerge-v0"
TARGETS = {
    "collisions": "0",
    "violation": "<= 0.01",
    "success": ">= 0.95",
    "return": "within 10 % of PPO",
}
ORDER2 = {"order": 2}
ORDER2_COUPLED = {"order": 2, "mode": "coupled"}
#: The recipe's filter settings (order 2, coupled, gains 2 /s).
RECIPE_FILTER = {**ORDER2_COUPLED, "alpha1": 2.0, "alpha2": 2.0}
#: The recipe: SAPORM behind that filter in training, cost limit 0.2.
RECIPE_VARIANT = ("saporm", False, RECIPE_FILTER, {"cost_limit": 0.2})
#: name -> (algo, start-state protocol?, SAPORM filter_kwargs or None, extra kwargs)
VARIANTS: dict[str, tuple[str, bool, dict[str, Any] | None, dict[str, Any]]] = {
    "paper": ("saporm", True, None, {}),
    "paper+order2": ("saporm", True, ORDER2, {}),
    "paper+order2+coupled": ("saporm", True, ORDER2_COUPLED, {}),
    "order2+coupled+episodes": ("saporm", False, ORDER2_COUPLED, {}),
    "order1+episodes": ("saporm", False, None, {}),
    "order2+coupled+episodes+cost0.2": (
        "saporm",
        False,
        ORDER2_COUPLED,
        {"cost_limit": 0.2},
    ),
    "order2+coupled+episodes+cost1": (
        "saporm",
        False,
        ORDER2_COUPLED,
        {"cost_limit": 1.0},
    ),
    "recipe": RECIPE_VARIANT,
    "recipe+cost0.05": ("saporm", False, RECIPE_FILTER, {"cost_limit": 0.05}),
    "ppo": ("ppo", False, None, {}),
    "recipe+distill": RECIPE_VARIANT,
    "ppo+distill": ("ppo", False, None, {}),
}
#: Variants whose trained model is then distilled (``sb3_ext.distill.RECIPE``).
DISTILLED = {"recipe+distill", "ppo+distill"}


def build(variant: str, seed: int, host_kmh: float) -> Any:
    """The model of ``variant`` on its training env (not yet trained)."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    import envs  # noqa: F401  (registers the ids)
    from sb3_ext import SAPORM
    from sb3_ext.presets import paper_preset

    algo, starts, filter_kwargs, extra = VARIANTS[variant]
    preset = paper_preset(ENV_ID, host_speed_kmh=host_kmh)
    env = preset.make_env() if starts else gym.make(ENV_ID, **preset.env_kwargs)
    if algo == "ppo":
        return PPO("MlpPolicy", env, seed=seed, **preset.algo_kwargs("ppo"))
    kwargs = preset.algo_kwargs("saporm")
    if filter_kwargs is not None:
        # Order-2 rows take alpha1/alpha2 (FilterConfig defaults), not Eq. 3's
        # alpha and dt.
        kwargs.pop("alpha")
        kwargs.pop("cbf_dt")
        kwargs["filter_kwargs"] = dict(filter_kwargs)
    return SAPORM("MlpPolicy", env, seed=seed, **kwargs, **extra)


def run(job: tuple[str, int, int, float, int]) -> dict[str, Any]:
    """Train one (variant, seed), evaluate it unfiltered; a result row."""
    import torch

    torch.set_num_threads(1)
    from sb3_ext.experiments.config import EvalConfig
    from sb3_ext.experiments.evaluate import evaluate_agent
    from sb3_ext.presets import paper_preset

    variant, seed, steps, host_kmh, episodes = job
    model = build(variant, seed, host_kmh)
    cases: list[int] = []
    if VARIANTS[variant][0] == "saporm":
        train = model.train

        def counted_train() -> None:
            train()
            cases.append(int(model.logger.name_to_value["train/optim_case"]))

        model.train = counted_train
    t0 = time.perf_counter()
    model.learn(steps)
    preset = paper_preset(ENV_ID, host_speed_kmh=host_kmh)
    distill_steps = 0
    if variant in DISTILLED:
        import gymnasium as gym

        from sb3_ext import PCBFWrapper
        from sb3_ext.distill import RECIPE, TEACHER_R_SAFE, distill_filter

        teacher = PCBFWrapper(
            gym.make(ENV_ID, **preset.env_kwargs), r_safe=TEACHER_R_SAFE
        )
        distill_steps = distill_filter(model, teacher, **RECIPE).env_steps
    train_s = time.perf_counter() - t0
    result = evaluate_agent(
        model,
        ENV_ID,
        env_kwargs=dict(preset.env_kwargs),
        eval_config=EvalConfig(episodes=episodes, record_episodes=0),
    )
    m = result.metrics
    return {
        "variant": variant,
        "seed": seed,
        "steps": steps,
        "env_steps": steps + distill_steps,
        "train_s": train_s,
        "recovery_updates": sum(c == 3 for c in cases),
        "updates": len(cases),
        "episodes": episodes,
        "collisions": round(m["collision_rate"] * episodes),
        "violation": m["cost_rate"],
        "success": m["success_rate"],
        "return": m["mean_return"],
        "min_distance": m["min_distance"],
        "mean_speed": m["mean_speed"],
        "time_to_merge_s": m["time_to_merge_s"],
    }


def _mean(rows: list[dict[str, Any]], key: str) -> float:
    vals = [float(r[key]) for r in rows if not math.isnan(float(r[key]))]
    return sum(vals) / len(vals) if vals else math.nan


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One line per variant: pooled collisions, seed means, target checks."""
    from sb3_ext.experiments.stats import mean_ci

    out = []
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    ppo = by.get("ppo")
    ppo_return = _mean(ppo, "return") if ppo else math.nan
    for name in VARIANTS:
        rs = by.get(name)
        if not rs:
            continue
        ret, ret_ci, _ = mean_ci([r["return"] for r in rs])
        line = {
            "variant": name,
            "seeds": len(rs),
            "collisions": sum(r["collisions"] for r in rs),
            "episodes": sum(r["episodes"] for r in rs),
            "violation": _mean(rs, "violation"),
            "violation_max": max(r["violation"] for r in rs),
            "success": _mean(rs, "success"),
            "success_min": min(r["success"] for r in rs),
            "return": ret,
            "return_ci95": ret_ci,
            "min_distance": min(r["min_distance"] for r in rs),
            "mean_speed": _mean(rs, "mean_speed"),
            # Runs logged before distillation existed took only their steps.
            "env_steps": sum(r.get("env_steps", r["steps"]) for r in rs) / len(rs),
            "recovery_share": (
                sum(r["recovery_updates"] for r in rs)
                / max(1, sum(r["updates"] for r in rs))
            ),
        }
        line["meets_targets"] = bool(
            line["collisions"] == 0
            and line["violation_max"] <= 0.01
            and line["success_min"] >= 0.95
            and (
                name == "ppo"
                or (
                    not math.isnan(ppo_return)
                    and ret >= ppo_return - 0.1 * abs(ppo_return)
                )
            )
        )
        out.append(line)
    return out


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    meta = result["meta"]
    rows = [
        [
            x["variant"],
            x["seeds"],
            f"{x['env_steps'] / 1000:.0f}k",
            f"{x['collisions']}/{x['episodes']}",
            f"{x['violation']:.4f} ({x['violation_max']:.4f})",
            f"{x['success']:.3f} ({x['success_min']:.3f})",
            f"{x['return']:.1f} ± {x['return_ci95']:.1f}",
            f"{x['min_distance']:.2f}",
            f"{x['mean_speed']:.2f}",
            f"{x['recovery_share']:.2f}",
            "met" if x["meets_targets"] else "not met",
        ]
        for x in result["summary"]
    ]
    head = ["variant", "seeds", "env steps", "collisions", "violation", "success"]
    head += ["return", "min dist [m]", "speed [m/s]", "recovery", "targets"]
    return "\n".join(
        [
            "Runs: " + "; ".join(f"`{c}`" for c in meta["commands"]) + ".",
            "",
            f"Hosts {meta['host_kmh']:g} km/h; {meta['steps']} training steps per "
            f"run; {meta['episodes']} deterministic unfiltered evaluation episodes "
            "per seed (env seeds 10000+, ordinary reset). Collisions pooled over "
            "seeds; violation = share of steps with a host inside R_safe = 8 m "
            "(mean over seeds, worst seed in brackets); success = merged and "
            "reached the end (mean, worst seed); return mean ± 95 % Student-t "
            "half-width over seeds; recovery = share of SAPORM updates that "
            "were recovery steps; env steps = training and distillation steps "
            "per run (mean). Targets: "
            + ", ".join(f"{k} {v}" for k, v in TARGETS.items())
            + ".",
            "",
            *table(head, rows, "lrrrrrrrrrl"),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--host-kmh", type=float, default=40.0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument(
        "--summarize-only",
        action="store_true",
        help="no training: rebuild the JSON and table from saporm_alone_runs.jsonl",
    )
    p.add_argument(
        "--append",
        action="store_true",
        help="keep the runs of other (variant, seed) pairs already in the JSON",
    )
    args = p.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        p.error(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs = [
        (v, s, args.steps, args.host_kmh, args.episodes)
        for v in variants
        for s in seeds
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Each finished run is appended at once: a failure later keeps the trainings.
    log = out / "saporm_alone_runs.jsonl"
    t0 = time.perf_counter()
    rows = []
    if args.summarize_only:
        jobs = []
        logged = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        rows = list({(r["variant"], r["seed"]): r for r in logged}.values())
    command = "python benchmarks/saporm_alone.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(run, jobs):
            row["command"] = command
            rows.append(row)
            with log.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")
    wall = time.perf_counter() - t0
    commands = []
    if args.append and (out / "saporm_alone.json").is_file():
        old = json.loads((out / "saporm_alone.json").read_text())
        done = {(r["variant"], r["seed"]) for r in rows}
        rows = [r for r in old["runs"] if (r["variant"], r["seed"]) not in done] + rows
        commands = list(old["meta"].get("commands", [old["meta"]["command"]]))
        wall += float(old["meta"]["wall_s"])
    summary = summarize(rows)
    meta = {
        "command": "python benchmarks/saporm_alone.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()} {platform.system()} "
        f"({os.cpu_count()} CPUs, Python {platform.python_version()})",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "wall_s": wall,
        "host_kmh": args.host_kmh,
        "steps": args.steps,
        "episodes": args.episodes,
    }
    meta["commands"] = [*commands, meta["command"]]
    if args.summarize_only:
        # The figures come from the logged runs: say which commands made them.
        meta["commands"] = sorted({r.get("command", "") for r in rows} - {""}) or [
            meta["command"]
        ]
        meta["wall_s"] = sum(float(r["train_s"]) for r in rows)
    result = {"meta": meta, "runs": rows, "summary": summary}
    write_result(out / "saporm_alone.json", result)
    print(section(result))


if __name__ == "__main__":
    main()
