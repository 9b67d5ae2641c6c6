"""Which of HighwayRampMerge-v0's QP-infeasible and R_safe-violation steps are
hosts passing in another lane (docs/filter_safety.md, "Where a violation cannot
be avoided")?

highway-env's lanes are 4 m apart and R_safe is 8 m, so a host that passes an
ego in the next lane comes inside R_safe whatever the ego does. For each
(setting, driver) row, the episodes of ``benchmarks/filter_safety.py`` (same
seeds, default filter) are replayed, and each step that ends QP-infeasible or
inside R_safe is counted as *beside* when the nearest host is at least
``--beside`` metres to the ego's side (across the lanes, which run along x) after
the step: such a host cannot touch the ego without a lane change, and the
distance to it is set by the lane spacing.

Usage::

    python benchmarks/highway_beside.py [--episodes 100] [--out benchmarks/results]
        [--host-accel-spread A]

``--host-accel-spread 0`` replays the filter before the hosts'
unpredicted-acceleration bound (the committed results).
"""

from __future__ import annotations

import argparse
import json
import os
import time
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
SETTINGS = (  # benchmarks/filter_safety.py's HighwayRampMerge-v0 settings
    ("hosts 15-20 m/s", {"host_speed_range": (15.0, 20.0)}),
    ("hosts 22-28 m/s", {}),
    ("hosts 28-30 m/s", {"host_speed_range": (28.0, 30.0)}),
    ("hosts 22-28 m/s, MOBIL", {"host_lane_change": True}),
)
# The drivers that spend time in the parallel lane beside passing hosts.
DRIVERS = ("coast", "hold_speed", "uniform_random")
ROWS = tuple((label, kw, d) for label, kw in SETTINGS for d in DRIVERS)


def count(kwargs: dict[str, Any], driver: str, episodes: int, beside: float) -> dict:
    """Step counts of one row: all, QP-infeasible, inside R_safe, and of the
    last two those with the nearest host ``beside`` metres or more to the side."""
    env = PCBFWrapper(gym.make("HighwayRampMerge-v0", **kwargs))
    base = env.unwrapped
    policy = make_driver(driver)
    n = {"steps": 0, "infeasible": 0, "infeasible_beside": 0}
    n.update({"violation": 0, "violation_beside": 0})
    for i in range(episodes):
        env.reset(seed=SEED_BASE + i)
        policy.reset(seed=SEED_BASE + i)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(policy(base.safety_state()))
            done = term or trunc
            after = base.safety_state()
            rel = after.p_others - after.p_ego
            j = int(np.argmin(np.hypot(rel[:, 0], rel[:, 1])))
            side = bool(abs(rel[j, 1]) >= beside)
            n["steps"] += 1
            if info["pcbf"]["status"] != "optimal":
                n["infeasible"] += 1
                n["infeasible_beside"] += side
            if info["cost"] > 0:
                n["violation"] += 1
                n["violation_beside"] += side
    env.close()
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--beside", type=float, default=3.0, help="[m] lateral offset")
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
    t0 = time.perf_counter()
    rows = []
    for label, kwargs, driver in ROWS:
        n = count({**kwargs, **extra}, driver, args.episodes, args.beside)
        rows.append({"setting": label, "driver": driver, **n})
    lines = [
        "# HighwayRampMerge-v0: infeasible and violation steps beside the ego",
        "",
        f"`python benchmarks/highway_beside.py --episodes {args.episodes}"
        + (
            ""
            if args.host_accel_spread is None
            else f" --host-accel-spread {args.host_accel_spread:g}"
        )
        + "` "
        f"({time.strftime('%Y-%m-%d')}, {(time.perf_counter() - t0) / 60:.1f} min); "
        f"default filter, seeds {SEED_BASE}+; *beside*: the nearest host at least "
        f"{args.beside} m to the ego's side after the step.",
        "",
        "| setting | driver | steps | QP infeasible | of them beside | infeasible, "
        "others | inside R_safe | of them beside | inside R_safe, others |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        s = r["steps"]
        lines.append(
            f"| {r['setting']} | {r['driver']} | {s} | {r['infeasible'] / s:.4f} | "
            f"{r['infeasible_beside']} / {r['infeasible']} | "
            f"{(r['infeasible'] - r['infeasible_beside']) / s:.4f} | "
            f"{r['violation'] / s:.4f} | {r['violation_beside']} / {r['violation']} | "
            f"{(r['violation'] - r['violation_beside']) / s:.4f} |"
        )
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "highway_beside.md").write_text(text)
    meta = {"episodes": args.episodes, "beside_m": args.beside}
    (args.out / "highway_beside.json").write_text(
        json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n"
    )
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
