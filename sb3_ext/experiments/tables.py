"""A comparison's tables: seeds aggregated per (algo, filter), the markdown."""

from __future__ import annotations

import json
import math
from typing import Any

from .evaluate import METRICS
from .jobs import WALL_TIME_FIELDS, CompareConfig
from .stats import mean_ci

__all__ = ["aggregate", "format_table", "results_markdown"]


def aggregate(rows: Any) -> Any:
    """Mean, sample std (ddof=1; 0 for a single seed) and 95 % confidence
    half-width (Student t, :func:`~sb3_ext.experiments.stats.mean_ci`; NaN for a
    single seed) over seeds.

    NaN entries (``time_to_merge_s`` of a seed that never merged, filter rates
    of unfiltered runs) are skipped; ``<metric>_n`` counts the seeds used.

    Returns
    -------
    pandas.DataFrame
        Index (algo, filter); columns ``<metric>_mean``, ``<metric>_std``,
        ``<metric>_ci95``, ``<metric>_n`` for each metric and wall-time
        column, and ``seeds``.
    """
    import pandas as pd

    cols = [*METRICS, *WALL_TIME_FIELDS]
    out = []
    for (algo, filt), grp in rows.groupby(["algo", "filter"], sort=False):
        rec: dict[str, Any] = {"algo": algo, "filter": bool(filt), "seeds": len(grp)}
        for c in cols:
            vals = pd.to_numeric(grp[c], errors="coerce").dropna()
            rec[f"{c}_n"] = len(vals)
            rec[f"{c}_mean"] = float(vals.mean()) if len(vals) else math.nan
            rec[f"{c}_std"] = (
                float(vals.std(ddof=1))
                if len(vals) > 1
                else (0.0 if len(vals) else math.nan)
            )
            rec[f"{c}_ci95"] = mean_ci(vals)[1]
        out.append(rec)
    return pd.DataFrame(out).set_index(["algo", "filter"])


_TABLE_COLUMNS = (
    ("mean_return", "return", 2),
    ("collision_rate", "collision", 3),
    ("cost_rate", "cost rate", 3),
    ("min_distance", "min dist [m]", 2),
    ("success_rate", "merge success", 3),
    ("time_to_merge_s", "t merge [s]", 2),
    ("mean_speed", "speed [m/s]", 2),
    ("intervention_rate", "interventions", 3),
    ("qp_infeasible_rate", "QP infeasible", 3),
    ("train_wall_time_s", "train [s]", 1),
)


def format_table(summary: Any) -> str:
    """Markdown table of :func:`aggregate`'s output: ``mean ± h`` per cell with
    ``h`` the 95 % confidence half-width over seeds (Student t), ``(n=k)`` when
    only k seeds have a value, ``n/a`` when none has."""
    header = ["algo", "filter", "seeds", *[c[1] for c in _TABLE_COLUMNS]]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * 3 + ["---:"] * len(_TABLE_COLUMNS)) + "|",
    ]
    for (algo, filt), rec in summary.iterrows():
        cells = [str(algo), "PCBF" if filt else "none", str(int(rec["seeds"]))]
        seeds = int(rec["seeds"])
        for key, _, digits in _TABLE_COLUMNS:
            m, s, n = rec[f"{key}_mean"], rec[f"{key}_ci95"], int(rec[f"{key}_n"])
            if math.isnan(m):
                cells.append("n/a")
                continue
            cell = f"{m:.{digits}f} ± {s:.{digits}f}" if n > 1 else f"{m:.{digits}f}"
            # e.g. time to merge when only some seeds merged at all
            cells.append(cell if n == seeds else f"{cell} (n={n})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def results_markdown(table: str, config: CompareConfig) -> str:
    """``results.md``: what was compared and how, then ``table``."""
    ev = config.eval_config
    seeds = ", ".join(str(s) for s in config.seeds)
    notes = [
        f"# Comparison on {config.env_id}",
        "",
        f"- algorithms: {', '.join(config.algos)}; training seeds: {seeds}; "
        f"{config.timesteps} training steps per run",
        f"- evaluation: {ev.episodes} episodes per run, env seeds "
        f"{ev.seed_base}..{ev.seed_base + ev.episodes - 1} (shared by every run), "
        f"{'deterministic' if ev.deterministic else 'stochastic'} actions",
        f"- filter: PCBFWrapper {json.dumps(config.filter_settings.as_kwargs())}; "
        "'PCBF' rows of baselines were also trained through it, SAPORM is trained "
        "once per seed and deployed with and without it",
        "- cells: mean ± 95 % confidence half-width over seeds (Student t: "
        "t_{0.975, n-1} s / sqrt(n), about 2.5 std with 3 seeds); (n=k): only "
        "k seeds have a value (e.g. time to merge when some seeds never "
        "merged); n/a: no value (no merge, or no filter to intervene)",
        "",
        table,
        "",
    ]
    return "\n".join(notes)
