"""Is the filter safe for every policy? Scripted drivers and a trained PPO,
unfiltered and behind each barrier form, on every env id and host speed.

For each env id x host-speed setting x policy x filter form it runs the same
seeded episodes (seeds ``5000 + i``) and reports collisions, the R_safe
violation-step rate (``info["cost"]``), the QP-infeasible, intervention and
look-ahead-fallback rates, merge success, time to merge and mean speed. Forms:

``none``
    unfiltered;
``paper``
    the paper's one-step rows (Eq. 3, ``order=1``, alpha 0.75, dt 0.01) with the
    first release's least-violation fallback (``lookahead="off"``);
``order2``
    the default filter: order-2 rows and the look-ahead guard.

``--forms`` also takes ablations: ``order2-off`` (order-2 rows, least
violation), ``order2-fallback`` (look-ahead only when the QP is infeasible),
``paper-guard`` (one-step rows with the guard).

The targets are checked for ``order2`` in every row: no collision;
violation-step rate <= 1 - eta and <= the unfiltered run's; QP infeasible on
<= 1 % of steps; for policies that merge safely unfiltered (no collision, no
violation, some success) time to merge within 15 % of unfiltered.

Usage::

    python benchmarks/filter_safety.py [--episodes 100] [--jobs 2]
        [--envs RampMerge-v0,...] [--drivers full_brake,...] [--forms none,...]
        [--ppo-steps 50000] [--quick] [--name filter_safety]
    python benchmarks/filter_safety.py --conditions wide [--jobs 2]

highway-env's own envs (``pcbf/<id>``, :data:`HIGHWAY_ENVS`) run their
scripted drivers only, with a crash with a vehicle changing into the ego's
lane counted apart; their rows go in ``--name filter_safety_highway_env``.

``--conditions wide`` runs instead, per env id, the grid of conditions of
``benchmarks/_conditions.py`` (host speeds, host counts, SUMO's drivers and
flows, denser and lane-changing highway traffic, slower and faster ego
starts) with the conflict-seeking drivers, unfiltered and behind ``order2``;
each collision behind the filter is replayed and classed avoidable or not,
and only the avoidable ones count against "no collision". Its rows go in
``--name filter_safety_wide``; ``--episodes`` (per condition, driver and
form) defaults to enough for 1,000 filtered episodes per env.

Writes ``benchmarks/results/filter_safety.json`` (``NAME.json``) and
``docs/figures/filter_safety_violation.png``, prints the tables; ``python
benchmarks/report.py`` puts them in docs/results.md (:func:`section`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

import _conditions

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FIGURE = ROOT / "docs" / "figures" / "filter_safety_violation.png"
SEED_BASE = 5000

FORMS: dict[str, dict[str, Any] | None] = {
    "none": None,
    "paper": {"order": 1, "alpha": 0.75, "dt": 0.01, "lookahead": "off"},
    "order2": {},
    "order2-off": {"lookahead": "off"},
    "order2-fallback": {"lookahead": "fallback"},
    "paper-guard": {"order": 1, "alpha": 0.75, "dt": 0.01},
}

DRIVERS = (
    "full_brake",
    "coast",
    "hold_speed",
    "throttle_0.3",
    "throttle_0.6",
    "full_throttle",
    "slow_creep",
    "stop_and_go",
    "uniform_random",
    "ppo",
)

KMH = 1.0 / 3.6


def settings(env_id: str) -> list[tuple[str, dict[str, Any]]]:
    """(label, env kwargs) of the host-speed settings of one env id."""
    if env_id.startswith("RampMerge"):
        return [
            (f"host {s} km/h", {"host_speed_kmh": float(s)}) for s in (20, 30, 40, 60)
        ]
    if env_id == "HighwayRampMerge-v0":
        return [
            ("hosts 15-20 m/s", {"host_speed_range": (15.0, 20.0)}),
            ("hosts 22-28 m/s", {}),
            ("hosts 28-30 m/s", {"host_speed_range": (28.0, 30.0)}),
            ("hosts 22-28 m/s, MOBIL", {"host_lane_change": True}),
        ]
    if env_id == "NGSIMMerge-v0":
        return [("I-80 episodes (shipped data), whole", {"rollout_length": None})]
    if env_id == "SumoRampMerge-v0":
        return [("Krauss hosts, default flow", {})]
    if env_id == "pcbf/racetrack-v0":
        # highway-env's 300 s (1500 steps at 5 Hz) cut to 30 s.
        return [("highway-env defaults, 30 s episodes", {"config": {"duration": 30}})]
    if env_id == "pcbf/merge-v0":
        # highway-env's 1 Hz policy step, and the filter deciding at 5 Hz.
        return [
            ("highway-env defaults, throttle only", {}),
            ("policy_frequency 5 Hz", {"config": {"policy_frequency": 5}}),
        ]
    if env_id in HIGHWAY_ENVS:
        return [("highway-env defaults, throttle only", {})]
    raise ValueError(f"env: no settings for {env_id!r}")


#: highway-env's own envs behind the adapter (envs.highway_adapter): the
#: unfiltered rows drive the same lane-kept ego.
HIGHWAY_ENVS = (
    "pcbf/highway-v0",
    "pcbf/highway-fast-v0",
    "pcbf/merge-v0",
    "pcbf/roundabout-v0",
    "pcbf/intersection-v0",
    "pcbf/racetrack-v0",
    "pcbf/exit-v0",
)

ENVS = (
    "RampMerge-v0",
    "RampMerge2D-v0",
    "RampMergeMulti-v0",
    "HighwayRampMerge-v0",
    "NGSIMMerge-v0",
    "SumoRampMerge-v0",
    *HIGHWAY_ENVS,
)


def _ppo_path(cache: Path, env_id: str, steps: int) -> Path:
    return cache / f"ppo_{env_id}_{steps}.zip"


def train_ppo(env_id: str, steps: int, cache: Path) -> Path:
    """An unfiltered PPO on the env's default setting (seed 0), cached."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    import envs  # noqa: F401

    path = _ppo_path(cache, env_id, steps)
    if not path.exists():
        cache.mkdir(parents=True, exist_ok=True)
        kwargs = {"rollout_length": None} if env_id == "NGSIMMerge-v0" else {}
        model = PPO("MlpPolicy", gym.make(env_id, **kwargs), seed=0, verbose=0)
        model.learn(steps)
        model.save(path)
    return path


def _highway_episodes(
    policy: Any, job: dict[str, Any], form: dict[str, Any] | None
) -> tuple[dict[str, float], int]:
    """The metrics of ``job``'s episodes on a highway-env env (as
    ``evaluate_agent`` computes them, from its per-episode statistics) and
    how many ended in a crash with a vehicle changing into the ego's lane
    (``info["collision_lane_change"]``)."""
    from envs.highway_adapter.state import restore_idm_defaults
    from sb3_ext.experiments.config import FilterSettings
    from sb3_ext.experiments.evaluate import _EpisodeStats, metrics_from_episodes
    from sb3_ext.experiments.train import make_env

    filtered = form is not None
    # intersection-v0 changes IDMVehicle's class parameters for the process.
    restore_idm_defaults()
    env = make_env(
        job["env_id"],
        env_kwargs=job["env_kwargs"],
        filtered=filtered,
        filter_settings=None if form is None else FilterSettings(**form),
    )
    stats, lane_change = [], 0
    for i in range(job["episodes"]):
        _, info = env.reset(seed=SEED_BASE + i)
        policy.reset(seed=SEED_BASE + i)
        ep = _EpisodeStats(clear=float(info.get("cost", 0.0)) == 0.0)
        done = False
        while not done:
            action = policy(env.unwrapped.safety_state())
            _, reward, terminated, truncated, info = env.step(action)
            done = bool(terminated or truncated)
            ep.add_step(env.unwrapped.safety_state(), reward, info, filtered)
        stats.append(ep)
        lane_change += bool(info.get("collision_lane_change", False))
    env.close()
    metrics = metrics_from_episodes(stats, filtered)
    metrics["episodes"] = float(job["episodes"])
    metrics["steps"] = float(sum(e.steps for e in stats))
    return metrics, lane_change


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """One (env, setting, driver, form) row."""
    if job.get("conditions") == "wide":
        return _conditions.run_row(job, FORMS[job["form"]], SEED_BASE)
    import envs  # noqa: F401
    from envs.drivers import make_driver
    from sb3_ext.experiments.config import EvalConfig, FilterSettings
    from sb3_ext.experiments.evaluate import evaluate_agent

    if job["env_id"] in HIGHWAY_ENVS:
        t0 = time.perf_counter()
        m, lane_change = _highway_episodes(
            make_driver(job["driver"]), job, FORMS[job["form"]]
        )
        return {
            **{k: job[k] for k in ("env_id", "setting", "driver", "form")},
            "collisions": round(m["collision_rate"] * m["episodes"]),
            "collisions_lane_change": lane_change,
            **{k: float(v) for k, v in m.items()},
            "wall_s": time.perf_counter() - t0,
        }
    if job["driver"] == "ppo":
        from stable_baselines3 import PPO

        policy: Any = PPO.load(job["ppo_path"], device="cpu")
    else:
        policy = make_driver(job["driver"])
    form = FORMS[job["form"]]
    t0 = time.perf_counter()
    res = evaluate_agent(
        policy,
        job["env_id"],
        filtered=form is not None,
        filter_settings=None if form is None else FilterSettings(**form),
        env_kwargs=job["env_kwargs"],
        eval_config=EvalConfig(
            episodes=job["episodes"],
            seed_base=SEED_BASE,
            deterministic=True,
            record_episodes=0,
        ),
    )
    m = res.metrics
    return {
        **{k: job[k] for k in ("env_id", "setting", "driver", "form")},
        "collisions": round(m["collision_rate"] * m["episodes"]),
        **{k: float(v) for k, v in m.items()},
        "wall_s": time.perf_counter() - t0,
    }


def check_targets(
    rows: list[dict[str, Any]], eta: float = 0.99
) -> list[dict[str, Any]]:
    """Per (env, setting, driver): the order-2 row against the targets."""
    by = {(r["env_id"], r["setting"], r["driver"], r["form"]): r for r in rows}
    out = []
    for (env_id, setting, driver, form), r in by.items():
        if form != "order2":
            continue
        u = by.get((env_id, setting, driver, "none"))
        # Steps of an episode that starts inside R_safe, until it first clears,
        # are out of any filter's reach (NGSIM's recorded starts): the
        # violation checks count the rest (both rates are reported).
        viol = r["cost_rate_after_clear"]
        # A vehicle changing into the ego's lane: counted apart (shown in
        # the tables), out of reach of longitudinal control when the ego is
        # slow or beside it.
        checks = {
            "no collision": r["collisions"] - r.get("collisions_lane_change", 0) == 0,
            "violation <= 1 - eta": viol <= 1.0 - eta + 1e-12,
            "QP infeasible <= 1 %": r.get(
                "qp_infeasible_rate_after_clear", r["qp_infeasible_rate"]
            )
            <= 0.01,
        }
        if u is not None:
            checks["violation <= unfiltered"] = (
                viol <= u["cost_rate_after_clear"] + 1e-12
            )
            safe_merge = (
                u["collisions"] == 0 and u["cost_rate"] == 0 and u["success_rate"] > 0
            )
            if safe_merge and np.isfinite(u["time_to_merge_s"]):
                checks["time to merge <= 1.15 x"] = bool(
                    r["time_to_merge_s"] <= 1.15 * u["time_to_merge_s"]
                )
        out.append(
            {
                "env_id": env_id,
                "setting": setting,
                "driver": driver,
                "checks": checks,
                "met": all(checks.values()),
            }
        )
    return out


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def _order2_cell(r: dict[str, Any], u: dict[str, Any] | None) -> str:
    def both(key: str, digits: int) -> str:
        other = _fmt(u[key], digits) if u else "-"
        return f"{_fmt(r[key], digits)} ({other})"

    return (
        f"{_fmt(r['intervention_rate'], 2)} / {both('success_rate', 2)} / "
        f"{both('time_to_merge_s', 1)} / {both('mean_speed', 1)}"
    )


def _target_cell(t: dict[str, Any]) -> str:
    if t["met"]:
        return "yes"
    return "no: " + ", ".join(n for n, ok in t["checks"].items() if not ok)


def summary(rows: list[dict[str, Any]], targets: list[dict[str, Any]]) -> list[str]:
    """Per env id, pooled over its settings and policies: collisions, the
    violation-step rate (after the first clear step), QP-infeasible and
    fallback rates per form, and how many rows meet the targets."""
    forms = [f for f in FORMS if any(r["form"] == f for r in rows)]
    head = ["env", *[f"{f}: coll / viol / infeas" for f in forms], "targets met"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env_id in [e for e in ENVS if any(r["env_id"] == e for r in rows)]:
        cells = [env_id]
        for f in forms:
            sel = [r for r in rows if r["env_id"] == env_id and r["form"] == f]
            steps = sum(r["steps"] for r in sel)
            eps = int(sum(r["episodes"] for r in sel))
            viol = sum(r["cost_rate_after_clear"] * r["steps"] for r in sel) / steps
            cell = f"{sum(r['collisions'] for r in sel)}/{eps}"
            cut_in = sum(r.get("collisions_lane_change", 0) for r in sel)
            cell += f" ({cut_in} cut-in) / {viol:.4f}" if cut_in else f" / {viol:.4f}"
            if f != "none":
                inf = sum(r["qp_infeasible_rate"] * r["steps"] for r in sel) / steps
                cell += f" / {inf:.4f}"
            cells.append(cell)
        mine = [t for t in targets if t["env_id"] == env_id]
        cells.append(f"{sum(t['met'] for t in mine)} / {len(mine)}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _row_tables(rows: list[dict[str, Any]], targets: list[dict[str, Any]]) -> list[str]:
    """One table per (env, setting): each policy's row per form and its target."""
    forms = [f for f in FORMS if any(r["form"] == f for r in rows)]
    tmap = {(t["env_id"], t["setting"], t["driver"]): t for t in targets}
    by = {(r["env_id"], r["setting"], r["driver"], r["form"]): r for r in rows}
    keys = sorted(
        {(r["env_id"], r["setting"], r["driver"]) for r in rows},
        key=lambda k: (
            ENVS.index(k[0]) if k[0] in ENVS else 99,
            k[1],
            DRIVERS.index(k[2]),
        ),
    )
    lines: list[str] = []
    for env_id, setting in dict.fromkeys(k[:2] for k in keys):
        head = ["policy"] + [
            f"{f}: coll / viol" + ("" if f == "none" else " / infeas / fb")
            for f in forms
        ]
        head += ["order2: interv / success / t merge / speed", "target"]
        lines += [f"**{env_id}, {setting}**", ""]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for k in (k for k in keys if k[:2] == (env_id, setting)):
            cells = [k[2]] + [_form_cell(by.get((*k, f)), f) for f in forms]
            r, u = by.get((*k, "order2")), by.get((*k, "none"))
            cells.append("" if r is None else _order2_cell(r, u))
            t = tmap.get(k)
            cells.append("" if t is None else _target_cell(t))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _form_cell(r: dict[str, Any] | None, form: str) -> str:
    if r is None:
        return ""
    c = f"{r['collisions']}/{int(r['episodes'])}"
    if r.get("collisions_lane_change"):
        c += f" ({r['collisions_lane_change']} cut-in)"
    c += f" / {_fmt(r['cost_rate'])}"
    if r["cost_rate"] > r["cost_rate_after_clear"]:
        c += f" ({_fmt(r['cost_rate_after_clear'])})"
    if form != "none":
        c += f" / {_fmt(r['qp_infeasible_rate'])} / {_fmt(r['fallback_rate'])}"
    return c


_HIGHWAY_NOTE = [
    "highway-env's own envs (`pcbf/<id>`: the adapter, throttle only, "
    "highway-env's lane keeping, unfiltered and filtered alike; "
    "docs/highway.md): the violation is a vehicle's footprint within 1.5 m "
    "of the ego's (`cost_clearance`), so traffic keeping its adjacent lane "
    "does not count; a crash with a vehicle changing into the ego's lane "
    "is shown as cut-in and left out of the no-collision target.",
    "",
]


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    if result["meta"].get("conditions") == "wide":
        return _conditions.section(result)
    rows, targets, meta = result["rows"], result["targets"], result["meta"]
    met = sum(t["met"] for t in targets)
    runs = [*meta.get("history", []), meta]
    highway = any(r["env_id"] in HIGHWAY_ENVS for r in rows)
    figure = "filter_safety_highway_env.png" if highway else FIGURE.name
    lines = [
        f"`{meta['command']}`, {meta['episodes']} episodes per row (seeds "
        f"{SEED_BASE}+); rows of earlier runs kept by `--update`: "
        + "; ".join(f"`{h['command']}`" for h in runs[:-1])
        if len(runs) > 1
        else f"`{meta['command']}`, {meta['episodes']} episodes per row "
        f"(seeds {SEED_BASE}+).",
        "",
        "Per form: collisions / episodes, R_safe violation-step rate (in brackets, "
        "without the first steps of episodes that start inside R_safe, which no "
        "filter can act on), then for the filtered forms the QP-infeasible and "
        "look-ahead-fallback step rates; for `order2` also the intervention "
        "rate, merge success, time to merge [s] and mean speed [m/s] (unfiltered "
        "in brackets). Targets of each `order2` row: no collision; violation "
        "<= 1 - eta and <= unfiltered; QP infeasible <= 1 %; time to merge "
        "within 15 % of unfiltered for policies that merge safely unfiltered.",
        "",
        *(_HIGHWAY_NOTE if highway else []),
        "Pooled per env id (violation after the first clear step):",
        "",
        *summary(rows, targets),
        "",
        f"**Targets met in {met} of {len(targets)} rows.**",
        "",
        f"![violation-step rate per policy](figures/{figure})",
        "",
        "<details><summary>Every row</summary>",
        "",
        *_row_tables(rows, targets),
        "</details>",
        "",
    ]
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    forms = [
        f for f in ("none", "paper", "order2") if any(r["form"] == f for r in rows)
    ]
    if not forms:  # only variants (e.g. --forms order2-margin3): no figure
        return
    drivers = [d for d in DRIVERS if any(r["driver"] == d for r in rows)]
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / len(forms)
    labels = {
        "none": "unfiltered",
        "paper": "paper one-step rows",
        "order2": "order-2 rows + look-ahead",
    }
    for i, f in enumerate(forms):
        vals = []
        for d in drivers:
            sel = [r for r in rows if r["driver"] == d and r["form"] == f]
            steps = sum(r["steps"] for r in sel)
            vals.append(
                100 * sum(r["cost_rate"] * r["steps"] for r in sel) / steps
                if steps
                else 0
            )
        ax.bar(
            np.arange(len(drivers)) + (i - (len(forms) - 1) / 2) * width,
            vals,
            width,
            label=labels[f],
        )
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="1 - eta = 1 %")
    ax.set_xticks(np.arange(len(drivers)), drivers, rotation=25, ha="right")
    ax.set_ylabel("steps inside R_safe [%]")
    ax.set_title(
        "R_safe violation-step rate per policy, pooled over every env id and host speed"
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_jobs(
    env_ids: list[str],
    drivers: list[str],
    forms: list[str],
    episodes: dict[str, int],
    *,
    quick: bool = False,
    ppo: dict[str, str] | None = None,
    wide: bool = False,
) -> list[dict[str, Any]]:
    """Every (env, setting, driver, form) job, the slow ones first:
    :func:`settings` per env, or with ``wide`` its grid
    (:func:`_conditions.grid`); ``episodes[env_id]`` per job."""
    ppo = ppo or {}
    jobs = []
    ppo_less = set(HIGHWAY_ENVS)
    for env_id in env_ids:
        sets = _conditions.grid(env_id) if wide else settings(env_id)
        if quick:
            sets = sets[-1:] if env_id.startswith("RampMerge") else sets[:1]
        for label, kwargs in sets:
            # No PPO is trained on highway-env's envs here (their scripted
            # drivers only; examples/highway_env_filter.py trains one).
            for d in (d for d in drivers if d != "ppo" or env_id not in ppo_less):
                for f in forms:
                    jobs.append(
                        {
                            "env_id": env_id,
                            "setting": label,
                            "env_kwargs": kwargs,
                            "driver": d,
                            "form": f,
                            "episodes": episodes[env_id],
                            "ppo_path": ppo.get(env_id),
                        }
                    )
                    if wide:
                        jobs[-1]["conditions"] = "wide"
    # Slow jobs first so the pool stays busy to the end.
    jobs.sort(key=lambda j: (j["env_id"] != "HighwayRampMerge-v0", j["form"] == "none"))
    return jobs


def _names(given: str | None, default: tuple[str, ...]) -> list[str]:
    return [x for x in given.split(",") if x] if given is not None else list(default)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--conditions",
        choices=("default", "wide"),
        default="default",
        help="default: the host-speed settings of settings(); wide: the grid of "
        "benchmarks/_conditions.py, its drivers and forms none,order2",
    )
    p.add_argument(
        "--episodes",
        type=int,
        help="per (env, setting, driver, form); default 100, with --conditions "
        "wide enough for 1,000 filtered episodes per env",
    )
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--envs", help="comma-separated env ids (default: every one)")
    p.add_argument("--drivers", help="comma-separated (default: every one)")
    p.add_argument("--forms", help="comma-separated (default: none,paper,order2)")
    p.add_argument("--ppo-steps", type=int, default=50_000)
    p.add_argument("--cache", type=Path, default=ROOT / "runs" / "filter_safety")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument(
        "--name",
        help="the result file's name in --out (NAME.json; default filter_safety, "
        "filter_safety_wide with --conditions wide), e.g. "
        "filter_safety_highway_env for the highway-env rows",
    )
    p.add_argument(
        "--figure",
        type=Path,
        help=f"default {FIGURE.relative_to(ROOT)}; none with --conditions wide",
    )
    p.add_argument("--quick", action="store_true", help="one setting per env")
    p.add_argument(
        "--update",
        type=Path,
        help="an earlier run's JSON: this run's rows replace its rows of the same "
        "env, setting, driver and form (e.g. rerun one form after a change)",
    )
    return p


def _selection(
    p: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[list[str], list[str], list[str], dict[str, int]]:
    """The env ids, drivers, forms and episodes per row (per env id) of the
    run; ``--conditions wide`` takes envs with a grid and scripted drivers."""
    wide = args.conditions == "wide"
    env_ids = _names(args.envs, _conditions.ENVS if wide else ENVS)
    drivers = _names(args.drivers, _conditions.DRIVERS if wide else DRIVERS)
    default_forms = _conditions.FORMS if wide else ("none", "paper", "order2")
    forms = _names(args.forms, default_forms)
    for f in forms:
        if f not in FORMS:
            p.error(f"--forms: unknown form {f!r}; one of {list(FORMS)}")
    if wide and "ppo" in drivers:
        p.error("--drivers: --conditions wide runs scripted drivers only (no ppo)")
    for e in env_ids if wide else ():
        if e not in _conditions.ENVS:
            p.error(f"--envs: {e!r} has no wide conditions; one of {_conditions.ENVS}")
    episodes = {}
    for e in env_ids:
        if args.episodes is not None:
            episodes[e] = args.episodes
        else:
            episodes[e] = _conditions.default_episodes(e, len(drivers)) if wide else 100
    return env_ids, drivers, forms, episodes


def _updated(
    path: Path, rows: list[dict[str, Any]]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The rows of the earlier run at ``path`` with ``rows`` in place of its
    rows of the same env, setting, driver and form; and the run history."""
    old = json.loads(path.read_text())
    key = ("env_id", "setting", "driver", "form")
    merged = {tuple(r[k] for k in key): r for r in old["rows"]}
    merged.update({tuple(r[k] for k in key): r for r in rows})
    before = {k: old["meta"][k] for k in ("command", "date", "wall_min")}
    return list(merged.values()), [*old["meta"].get("history", []), before]


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    wide = args.conditions == "wide"
    env_ids, drivers, forms, episodes = _selection(p, args)
    t0 = time.perf_counter()
    ppo = {}
    if "ppo" in drivers:
        for env_id in env_ids:
            if env_id not in HIGHWAY_ENVS:
                ppo[env_id] = str(train_ppo(env_id, args.ppo_steps, args.cache))
    jobs = make_jobs(
        env_ids, drivers, forms, episodes, quick=args.quick, ppo=ppo, wide=wide
    )
    for e in env_ids if wide else ():
        n = sum(j["episodes"] for j in jobs if j["env_id"] == e and j["form"] != "none")
        print(f"{e}: {n:,} filtered episodes ({episodes[e]} per row)", flush=True)
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(run_one, jobs))
    else:
        rows = [run_one(j) for j in jobs]
    command = "python benchmarks/filter_safety.py " + " ".join(
        a for a in (argv if argv is not None else os.sys.argv[1:])
    )
    wall_min = (time.perf_counter() - t0) / 60
    history: list[dict[str, Any]] = []
    if args.update is not None:
        rows, history = _updated(args.update, rows)
    targets = _conditions.check_targets(rows) if wide else check_targets(rows)
    per_row = 100 if args.episodes is None else args.episodes
    meta = {
        "command": command,
        "history": history,
        "episodes": episodes if wide else per_row,
        "date": time.strftime("%Y-%m-%d"),
        "wall_min": wall_min,
        "machine": f"{os.cpu_count()} cores, {platform.python_version()}",
        "ppo_steps": args.ppo_steps,
    }
    if wide:
        meta.update(conditions="wide", seed_base=SEED_BASE)
    name = args.name or ("filter_safety_wide" if wide else "filter_safety")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.json").write_text(
        json.dumps(
            {"meta": meta, "rows": rows, "targets": targets}, indent=1, default=float
        )
        + "\n"
    )
    result = {"meta": meta, "rows": rows, "targets": targets}
    figure = args.figure if wide else args.figure or FIGURE
    if figure is not None:
        plot(rows, figure)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
