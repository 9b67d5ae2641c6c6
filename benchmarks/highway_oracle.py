"""Could any simple plan have kept R_safe where the default filter did not?

HighwayRampMerge-v0's three rows that missed the filter targets before the
hosts' unpredicted-acceleration bound (docs/filter_safety.md; ``--host-accel-spread
0`` is that filter) are hosts passing in the next lane. Are those steps
inside R_safe unavoidable, or could the ego have kept clear by acting earlier?
For each episode of ``benchmarks/filter_safety.py`` (same seeds, default
filter) with a step inside R_safe, the env is deep-copied ``lead`` seconds
before that first step and every *two-phase plan* is driven from the copy to
the episode's end, closed loop (highway-env's IDM hosts react as they would):
action ``a1`` for ``t1`` seconds, then ``a2``, with ``a1, a2`` in {-1, -0.5,
0, 0.5, 1} and ``t1`` in {1, 2, 4} s. The plan with the fewest steps inside
R_safe (and no collision) is reported beside the filter's own count over the
same steps. This oracle knows the future (it tries each plan on the real
env); a plan that keeps clear shows the steps were avoidable, not that a
causal filter could have known how.

Usage::

    python benchmarks/highway_oracle.py [--episodes 30] [--leads 1,3] [--jobs 2]
        [--host-accel-spread A]
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from envs.drivers import make_driver
from sb3_ext import PCBFWrapper

ROOT = Path(__file__).resolve().parent.parent
SEED_BASE = 5000  # benchmarks/filter_safety.py's episode seeds
# The rows that missed a target before the hosts' unpredicted-acceleration
# bound (--host-accel-spread 0 replays that filter).
ROWS = (
    ("hosts 15-20 m/s", {"host_speed_range": (15.0, 20.0)}, "uniform_random"),
    ("hosts 22-28 m/s", {}, "coast"),
    ("hosts 22-28 m/s", {}, "uniform_random"),
)
LEVELS = (-1.0, -0.5, 0.0, 0.5, 1.0)
SWITCH_S = (1.0, 2.0, 4.0)
MAX_STEPS = 400  # a plan is driven to the episode's end, at most this far


def plans(dt: float) -> list[tuple[float, int, float]]:
    """``(a1, steps of a1, a2)``; a plan with ``a1 == a2`` once."""
    out = [(a, 0, a) for a in LEVELS]
    for a1, t1, a2 in itertools.product(LEVELS, SWITCH_S, LEVELS):
        if a1 != a2:
            out.append((a1, round(t1 / dt), a2))
    return out


def drive(snapshot: Any, plan: tuple[float, int, float]) -> tuple[int, bool]:
    """Steps inside R_safe and whether it collided, driving ``plan`` from a
    copy of the env ``snapshot`` to the episode's end."""
    env = copy.deepcopy(snapshot)
    a1, n1, a2 = plan
    inside = 0
    for i in range(MAX_STEPS):
        action = np.array([a1 if i < n1 else a2], dtype=np.float32)
        _, _, term, trunc, info = env.step(action)
        inside += info["cost"] > 0
        if info["collision"]:
            return inside, True
        if term or trunc:
            break
    return inside, False


def episode(job: dict[str, Any]) -> dict[str, Any] | None:
    """The filter's and the best plan's steps inside R_safe for one episode
    (``None`` if the filter kept R_safe throughout)."""
    env = PCBFWrapper(gym.make("HighwayRampMerge-v0", **job["kwargs"]))
    base = env.unwrapped
    driver = make_driver(job["driver"])
    seed = job["seed"]
    env.reset(seed=seed)
    driver.reset(seed=seed)
    snapshots, inside = [], []
    done = False
    while not done:
        snapshots.append(copy.deepcopy(base))
        _, _, term, trunc, info = env.step(driver(base.safety_state()))
        inside.append(info["cost"] > 0)
        done = term or trunc
    env.close()
    cost = np.array(inside)
    if not cost.any():
        return None
    first = int(np.argmax(cost))
    dt = base.cfg.dt
    out: dict[str, Any] = {"seed": seed, "first_inside_step": first, "leads": []}
    for lead in job["leads"]:
        t0 = max(first - round(lead / dt), 0)
        best: tuple[int, tuple[float, int, float]] | None = None
        for plan in plans(dt):
            n, collided = drive(snapshots[t0], plan)
            if not collided and (best is None or n < best[0]):
                best = (n, plan)
        out["leads"].append(
            {
                "lead_s": lead,
                "filter_inside": int(cost[t0:].sum()),
                "best_inside": None if best is None else best[0],
                "best_plan": None
                if best is None
                else {"a1": best[1][0], "t1_s": best[1][1] * dt, "a2": best[1][2]},
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--leads", default="1,3", help="[s] comma-separated")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument(
        "--host-accel-spread",
        type=float,
        default=None,
        help="[m/s^2] the env's host_accel_spread (default: the env's); 0 is "
        "the filter before the hosts' unpredicted-acceleration bound",
    )
    args = p.parse_args(argv)
    extra = (
        {}
        if args.host_accel_spread is None
        else {"host_accel_spread": args.host_accel_spread}
    )
    leads = [float(x) for x in args.leads.split(",")]
    t_start = time.perf_counter()
    jobs = [
        {
            "row": i,
            "kwargs": {**kw, **extra},
            "driver": d,
            "seed": SEED_BASE + e,
            "leads": leads,
        }
        for i, (_, kw, d) in enumerate(ROWS)
        for e in range(args.episodes)
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(episode, jobs))
    rows = []
    for i, (label, _, driver) in enumerate(ROWS):
        eps = [r for j, r in zip(jobs, results, strict=True) if j["row"] == i and r]
        per_lead = []
        for k, lead in enumerate(leads):
            entries = [e["leads"][k] for e in eps]
            clear = [x for x in entries if x["best_inside"] == 0]
            braking = [x for x in clear if x["best_plan"]["a1"] < 0]
            per_lead.append(
                {
                    "lead_s": lead,
                    "filter_inside": sum(x["filter_inside"] for x in entries),
                    "best_inside": sum(x["best_inside"] or 0 for x in entries),
                    "episodes_kept_clear": len(clear),
                    "of_them_braking_first": len(braking),
                }
            )
        rows.append(
            {
                "setting": label,
                "driver": driver,
                "episodes": args.episodes,
                "episodes_inside": len(eps),
                "per_lead": per_lead,
                "details": eps,
            }
        )
    minutes = (time.perf_counter() - t_start) / 60
    lines = [
        "# HighwayRampMerge-v0: could a plan with foresight have kept R_safe?",
        "",
        f"`python benchmarks/highway_oracle.py --episodes {args.episodes} "
        f"--leads {args.leads} --jobs {args.jobs}"
        + (
            ""
            if args.host_accel_spread is None
            else f" --host-accel-spread {args.host_accel_spread:g}"
        )
        + f"` ({time.strftime('%Y-%m-%d')}, "
        f"{minutes:.1f} min); default filter, seeds {SEED_BASE}+; from *lead* "
        "seconds before an episode's first step inside R_safe, the best of "
        f"{len(plans(0.2))} two-phase plans (a1 for t1, then a2) driven on "
        "copies of the env to the episode's end.",
        "",
        "| setting | driver | episodes with steps inside R_safe | lead [s] | "
        "filter: steps inside | best plan: steps inside | episodes a plan keeps "
        "clear | of them braking first |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        for x in r["per_lead"]:
            lines.append(
                f"| {r['setting']} | {r['driver']} | {r['episodes_inside']} / "
                f"{r['episodes']} | {x['lead_s']:g} | {x['filter_inside']} | "
                f"{x['best_inside']} | {x['episodes_kept_clear']} | "
                f"{x['of_them_braking_first']} |"
            )
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "highway_oracle.md").write_text(text)
    meta = {"episodes": args.episodes, "leads_s": leads, "levels": LEVELS}
    meta["switch_s"] = SWITCH_S
    (args.out / "highway_oracle.json").write_text(
        json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n"
    )
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
