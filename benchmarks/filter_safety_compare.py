"""Rows of a filter variant against the default filter's, with issue 12's targets.

``benchmarks/filter_safety.py --forms <variant> --out DIR`` writes a variant's
rows (e.g. ``order2-margin3``); this sets them beside the default filter's
(``order2``) and the unfiltered rows of the main results, checks both against
the targets (:func:`filter_safety.check_targets`) and writes a markdown table.

Usage::

    python benchmarks/filter_safety_compare.py DIR/filter_safety.json \\
        [--base benchmarks/results/filter_safety.json] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def _bench() -> Any:
    spec = importlib.util.spec_from_file_location(
        "filter_safety", ROOT / "benchmarks" / "filter_safety.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rate(r: dict[str, Any], key: str) -> float:
    v = r.get(key)
    return 0.0 if v is None or v != v else float(v)


def compare(base: list[dict[str, Any]], variant: list[dict[str, Any]]) -> str:
    bench = _bench()
    form = variant[0]["form"]
    envs = sorted({r["env_id"] for r in variant})
    lines = [
        f"# `{form}` against the default filter (`order2`)",
        "",
        "Per row: collisions, violation after the first clear step, QP "
        "infeasible, merge success, time to merge [s] (unfiltered's), default "
        "-> variant; *targets*: met by the default / by the variant.",
        "",
    ]
    for env in envs:
        none = [r for r in base if r["env_id"] == env and r["form"] == "none"]
        old = [r for r in base if r["env_id"] == env and r["form"] == "order2"]
        new = [
            {**r, "form": "order2"}
            for r in variant
            if r["env_id"] == env and r["form"] == form
        ]
        t_old = {
            (t["setting"], t["driver"]): t for t in bench.check_targets(none + old)
        }
        t_new = {
            (t["setting"], t["driver"]): t for t in bench.check_targets(none + new)
        }
        unf = {(r["setting"], r["driver"]): r for r in none}
        by_old = {(r["setting"], r["driver"]): r for r in old}
        lines += [
            f"## {env}: targets met {sum(t['met'] for t in t_old.values())} -> "
            f"{sum(t['met'] for t in t_new.values())} of {len(t_new)} rows",
            "",
            "| setting | driver | collisions | violation | QP infeasible | merged "
            "| time to merge (unfiltered) | targets | variant misses |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in new:
            k = (r["setting"], r["driver"])
            o, u = by_old[k], unf.get(k, {})
            misses = [c for c, ok in t_new[k]["checks"].items() if not ok]
            lines.append(
                f"| {k[0]} | {k[1]} | {o['collisions']} -> {r['collisions']} | "
                f"{_rate(o, 'cost_rate_after_clear'):.4f} -> "
                f"{_rate(r, 'cost_rate_after_clear'):.4f} | "
                f"{_rate(o, 'qp_infeasible_rate'):.4f} -> "
                f"{_rate(r, 'qp_infeasible_rate'):.4f} | "
                f"{o['success_rate']:.2f} -> {r['success_rate']:.2f} | "
                f"{_rate(o, 'time_to_merge_s'):.1f} -> "
                f"{_rate(r, 'time_to_merge_s'):.1f} "
                f"({_rate(u, 'time_to_merge_s'):.1f}) | "
                f"{'yes' if t_old[k]['met'] else 'no'} / "
                f"{'yes' if t_new[k]['met'] else 'no'} | {', '.join(misses)} |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("variant", type=Path)
    p.add_argument(
        "--base",
        type=Path,
        default=ROOT / "benchmarks" / "results" / "filter_safety.json",
    )
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    base = json.loads(args.base.read_text())["rows"]
    variant = json.loads(args.variant.read_text())["rows"]
    text = compare(base, variant)
    if args.out is not None:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
