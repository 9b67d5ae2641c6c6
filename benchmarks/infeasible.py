"""Why is the QP infeasible? The infeasible steps of the rows that miss the
"QP infeasible <= 1 %" target, classed by where the nearest vehicle is.

The CBF rows keep the centre distance at least ``r_safe``. A vehicle whose
heading line passes the ego closer than ``r_safe`` (the next lane of a road
whose lanes are closer than ``r_safe``) comes inside it while it passes
whatever the ego does along its path, unless the ego is far enough ahead or
behind by then; when it is not, no action meets its row.

1. The rows: each ``order2`` row of ``--rows`` (the wide run's JSON) whose
   QP-infeasible rate after the first clear step is over 1 %, with its
   condition's env keywords (``_conditions.grid``).
2. Its first ``--episodes`` episodes, as the wide run drives them (seeds
   5000+, the scripted driver reset with the seed, the default filter).
3. Each step after the first clear one whose QP is infeasible (its relaxed
   solution applied), classed by the vehicle nearest the ego in the state the
   filter saw: *beside* when its heading line passes the ego within
   ``r_safe`` (the lateral offset ``|(p_e - p_o) x h_o|``, ``h_o`` its
   heading, the ego's for one standing), *unrecoverable* when the look-ahead
   found no action that keeps ``R_safe`` either (``backup_margin < 0``),
   *standing* when the ego is slower than 0.5 m/s.

Usage::

    python benchmarks/infeasible.py [--episodes 20] [--rows PATH] [--out DIR]

Writes ``infeasible.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, run_meta, table, write_result

SEED_BASE = 5000  # the wide run's seeds
TARGET = 0.01  # the QP-infeasible target the rows miss
STANDING = 0.5  # [m/s] an ego slower than this stands


def missed_rows(wide: dict[str, Any]) -> list[dict[str, Any]]:
    """Step 1: the ``order2`` rows of ``wide`` over :data:`TARGET`, each with
    ``env_kwargs`` from its condition."""
    import _conditions

    out = []
    for r in wide["rows"]:
        if r["form"] != "order2" or r["qp_infeasible_rate_after_clear"] <= TARGET:
            continue
        kwargs = dict(_conditions.grid(r["env_id"]))[r["setting"]]
        out.append({**{k: r[k] for k in ("env_id", "setting", "driver")},
                    "env_kwargs": kwargs})  # fmt: skip
    return out


def lateral_offset(state: Any, j: int) -> float:
    """[m] How far from the ego vehicle ``j``'s heading line passes: the
    ego's heading stands in for the heading of a vehicle that stands."""
    v = state.v_others[j]
    speed = math.hypot(*v.tolist())
    if speed > STANDING:
        h = v / speed
    else:
        ve = state.v_ego
        ego_speed = math.hypot(*ve.tolist())
        h = ve / ego_speed if ego_speed > 0.0 else np.array([1.0, 0.0])
    rel = state.p_ego - state.p_others[j]
    return abs(float(rel[0] * h[1] - rel[1] * h[0]))


def classify_step(state: Any, pcbf: dict[str, Any], r_safe: float) -> dict[str, Any]:
    """Step 3 for one infeasible step: the nearest vehicle's lateral offset
    and the step's classes."""
    j = int(np.argmin(np.linalg.norm(state.p_others - state.p_ego, axis=1)))
    lat = lateral_offset(state, j)
    return {
        "lateral_m": lat,
        "beside": lat < r_safe,
        "unrecoverable": pcbf["backup_margin"] < 0.0,
        "standing": math.hypot(*state.v_ego.tolist()) < STANDING,
    }


def measure(row: dict[str, Any], episodes: int) -> dict[str, Any]:
    """Steps 2-3 for one row: its steps, infeasible steps and their classes."""
    from envs.drivers import make_driver
    from pcbf_filter import FilterConfig
    from sb3_ext.experiments.train import make_env

    r_safe = FilterConfig().r_safe
    env = make_env(row["env_id"], env_kwargs=row["env_kwargs"], filtered=True)
    base, driver = env.unwrapped, make_driver(row["driver"])
    steps, steps_list = 0, []
    for i in range(episodes):
        _, info = env.reset(seed=SEED_BASE + i)
        driver.reset(seed=SEED_BASE + i)
        # As the wide run's rates: steps taken after the first clear state.
        clear, done = float(info.get("cost", 0.0)) == 0.0, False
        while not done:
            state = base.safety_state()
            _, _, terminated, truncated, info = env.step(driver(state))
            done = bool(terminated or truncated)
            steps += clear
            relaxed = info["pcbf"]["status"] == "infeasible_relaxed"
            if clear and relaxed and state.n_others:
                steps_list.append(classify_step(state, info["pcbf"], r_safe))
            clear = clear or float(info.get("cost", 0.0)) == 0.0
    env.close()
    n = len(steps_list)

    def share(*keys: str) -> float:
        hits = sum(all(c[k] for k in keys) for c in steps_list)
        return hits / n if n else math.nan

    lat = [c["lateral_m"] for c in steps_list]
    return {
        **{k: row[k] for k in ("env_id", "setting", "driver")},
        "episodes": episodes,
        "steps": steps,
        "infeasible": n,
        "beside": share("beside"),
        "beside_unrecoverable": share("beside", "unrecoverable"),
        "unrecoverable": share("unrecoverable"),
        "standing": share("standing"),
        "lateral_median_m": float(np.median(lat)) if lat else math.nan,
    }


def _pooled(rows: list[dict[str, Any]], key: str) -> float:
    n = sum(r["infeasible"] for r in rows)
    return sum(r[key] * r["infeasible"] for r in rows if r["infeasible"]) / n


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    rows = result["rows"]
    body = [
        [r["env_id"], r["setting"], r["driver"],
         f"{r['infeasible'] / r['steps']:.2%}", f"{r['beside']:.0%}",
         f"{r['beside_unrecoverable']:.0%}", f"{r['unrecoverable']:.0%}",
         f"{r['standing']:.0%}", f"{r['lateral_median_m']:.1f}"]
        for r in rows if r["infeasible"]
    ]  # fmt: skip
    head = ["env", "condition", "driver", "QP infeasible", "beside"]
    head += ["beside, unrecoverable", "unrecoverable", "ego standing"]
    head += ["lateral offset, median [m]"]
    pooled = {k: _pooled(rows, k) for k in ("beside", "beside_unrecoverable")}
    return "\n".join(
        [
            f"`{result['meta']['command']}`: the first {rows[0]['episodes']} "
            "episodes of each wide row that misses the QP-infeasible target, "
            "behind the default filter; each infeasible step classed by the "
            f"vehicle nearest the ego: *beside* when its heading line passes "
            f"the ego within `r_safe` = {result['r_safe']:g} m, *unrecoverable* "
            "when the look-ahead found no action that keeps `R_safe` either. "
            f"Pooled, {pooled['beside']:.0%} of the infeasible steps had the "
            f"nearest vehicle passing beside, {pooled['beside_unrecoverable']:.0%} "
            "beside with no recoverable action: a pass inside `R_safe` that no "
            "acceleration along the path avoids.",
            "",
            *table(head, body, "lll" + "r" * 6),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    import json

    from pcbf_filter import FilterConfig
    from pcbf_filter.validation import int_at_least

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--rows", type=Path, default=RESULTS / "filter_safety_wide.json")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    int_at_least("--episodes", args.episodes, 1)
    rows = [
        measure(r, args.episodes)
        for r in missed_rows(json.loads(args.rows.read_text()))
    ]
    result = {
        "meta": run_meta("infeasible", argv),
        "r_safe": FilterConfig().r_safe,
        "rows": rows,
    }
    write_result(args.out / "infeasible.json", result)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
