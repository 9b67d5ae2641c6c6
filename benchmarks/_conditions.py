"""The wide conditions of ``benchmarks/filter_safety.py --conditions wide``.

Per env id, a grid of conditions users meet beyond the defaults (:func:`grid`:
host speeds, host counts, SUMO's drivers and flows, denser and lane-changing
highway traffic, an ego starting slower or faster), driven by the
conflict-seeking drivers (:data:`DRIVERS`) unfiltered and behind the default
filter. Every collision behind the filter is replayed and classed avoidable
or not (:func:`classify`); the targets (:func:`check_targets`) count only the
avoidable ones against "no collision", and :func:`section` lists the others
apart.

An env is replayed from its seed: each one here draws everything random (its
start, its hosts' noise, SUMO's ``--seed``, the NGSIM episode) from the
generator ``reset(seed=s)`` seeds, so the same seed and the same actions give
the same episode (the replay checks it: a collision it does not reproduce is
counted avoidable).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from envs import ENV_IDS

from _avoidability import BACKOFFS_S, classify, span_s
from _avoidability import COMMANDS as COMMANDS  # re-exported for the tests
from _avoidability import SWITCHES as SWITCHES
from _common import table

#: The drivers of the wide grid: the conflict-seeking ones of ``envs.drivers``.
DRIVERS = ("full_throttle", "stop_and_go", "uniform_random")
FORMS = ("none", "order2")
#: The env ids with a grid: the project's own (highway-env's ``pcbf/<id>``
#: have none).
ENVS: tuple[str, ...] = ENV_IDS
#: Filtered episodes each env gets by default (``--episodes`` unset).
MIN_FILTERED_EPISODES = 1000

Grid = list[tuple[str, dict[str, Any]]]


def grid(env_id: str) -> Grid:
    """(label, env kwargs) of the wide conditions of ``env_id``: one factor
    away from the env's defaults at a time, and the defaults (labelled so)."""
    if env_id.startswith("RampMerge"):
        return _ramp_grid(3 if env_id == "RampMergeMulti-v0" else 1)
    if env_id == "HighwayRampMerge-v0":
        return [
            ("3 hosts at 22-28 m/s (defaults)", {}),
            ("6 hosts", {"n_hosts": 6}),
            # 9 gaps of 16 m fit the 160 m spawn range; the default 20 m do not.
            ("10 hosts, 16 m apart", {"n_hosts": 10, "host_min_gap": 16.0}),
            ("hosts change lanes (MOBIL)", {"host_lane_change": True}),
            ("6 hosts changing lanes", {"n_hosts": 6, "host_lane_change": True}),
            ("hosts 15-20 m/s", {"host_speed_range": (15.0, 20.0)}),
            ("hosts 28-33 m/s", {"host_speed_range": (28.0, 33.0)}),
            ("ego 10-15 m/s", {"ego_speed_range": (10.0, 15.0)}),
            ("ego 26-32 m/s", {"ego_speed_range": (26.0, 32.0)}),
        ]
    if env_id == "NGSIMMerge-v0":
        # The recorded host is replayed: its speed and count are the data's.
        # The ego's start is the one knob, a zero-mean spread about the
        # recorded state (slower and faster starts alike).
        whole = {"rollout_length": None}
        return [
            ("recorded starts (defaults)", whole),
            ("start speed spread 1.5 m/s", {**whole, "start_spread": (0.0, 1.5)}),
            ("start speed spread 3 m/s", {**whole, "start_spread": (0.0, 3.0)}),
            ("start position spread 5 m", {**whole, "start_spread": (5.0, 0.0)}),
            ("test split", {**whole, "split": "test"}),
        ]
    if env_id == "SumoRampMerge-v0":
        # The flow scale's range (0.75, 1.25) times 0.5, 1 and 2.
        out: Grid = [
            (
                f"{model}, flow x{k:g}"
                + (" (defaults)" if (model, k) == ("Krauss", 1.0) else ""),
                {"car_follow_model": model, "host_flow_scale": (0.75 * k, 1.25 * k)},
            )
            for model in ("Krauss", "IDM")
            for k in (0.5, 1.0, 2.0)
        ]
        return [
            *out,
            ("Krauss, ego 2-6 m/s", {"ego_speed_range": (2.0, 6.0)}),
            ("Krauss, ego 14-20 m/s", {"ego_speed_range": (14.0, 20.0)}),
        ]
    raise ValueError(f"env: no wide conditions for {env_id!r}")


def _ramp_grid(default_hosts: int) -> Grid:
    """The RampMerge family's grid (hosts at 40 km/h, ego 8-12 m/s by default)."""
    out: Grid = [
        (f"host {s:g} km/h" + (" (defaults)" if s == 40 else ""), {"host_speed_kmh": s})
        for s in (10.0, 25.0, 40.0, 60.0, 80.0, 100.0)
    ]
    out += [
        (f"{n} host" + "s" * (n > 1), {"n_hosts": n})
        for n in (1, 3, 6)
        if n != default_hosts
    ]
    return [
        *out,
        ("ego 2-6 m/s", {"ego_speed_range": (2.0, 6.0)}),
        ("ego 14-20 m/s", {"ego_speed_range": (14.0, 20.0)}),
    ]


def default_episodes(env_id: str, n_drivers: int) -> int:
    """Episodes per (condition, driver, form) that give ``env_id`` at least
    :data:`MIN_FILTERED_EPISODES` filtered episodes."""
    return math.ceil(MIN_FILTERED_EPISODES / (len(grid(env_id)) * n_drivers))


# ------------------------------------------------------------------ a row
def run_row(
    job: dict[str, Any], form: dict[str, Any] | None, seed_base: int
) -> dict[str, Any]:
    """One (env, condition, driver, form) row: the metrics of
    ``sb3_ext.experiments.evaluate_agent`` over seeds ``seed_base + i`` and,
    behind a filter, every collision classed (:func:`classify`).

    1. Run the episodes (a filtered run keeps each one's applied actions).
    2. Replay each collided filtered episode on the bare env and class it.
    """
    from envs.drivers import make_driver
    from sb3_ext.experiments.config import EvalConfig, FilterSettings
    from sb3_ext.experiments.evaluate import _episodes, metrics_from_episodes
    from sb3_ext.experiments.train import make_env

    t0 = time.perf_counter()
    filtered, n = form is not None, job["episodes"]
    env_id, kwargs = job["env_id"], job["env_kwargs"]
    env = make_env(
        env_id,
        env_kwargs=kwargs,
        filtered=filtered,
        filter_settings=None if form is None else FilterSettings(**form),
    )
    cfg = EvalConfig(
        episodes=n, seed_base=seed_base, record_episodes=n if filtered else 0
    )
    stats, traces = _episodes(env, make_driver(job["driver"]), cfg, filtered)
    env.close()
    m = metrics_from_episodes(stats, filtered)
    m["episodes"], m["steps"] = float(n), float(sum(e.steps for e in stats))
    t1 = time.perf_counter()
    cases = []
    if filtered and any(e.collision for e in stats):
        bare = make_env(env_id, env_kwargs=kwargs)
        dtype = bare.action_space.dtype
        for ep, trace in zip(stats, traces, strict=True):
            if ep.collision:
                actions = [np.asarray(a, dtype=dtype) for a in trace["action"]]
                verdict = classify(bare, {"seed": trace["seed"]}, actions)
                cases.append({"seed": trace["seed"], **verdict})
        bare.close()
    return {
        **{k: job[k] for k in ("env_id", "setting", "driver", "form")},
        "collisions": round(m["collision_rate"] * n),
        "collisions_unavoidable": sum(c["verdict"] == "unavoidable" for c in cases),
        "collision_cases": cases,
        **{k: float(v) for k, v in m.items()},
        "wall_s": time.perf_counter() - t0,
        "classify_s": time.perf_counter() - t1,
    }


# --------------------------------------------------------------- targets
def _pairs(rows: list[dict[str, Any]]) -> list[tuple[dict[str, Any], Any]]:
    """Each ``order2`` row with the unfiltered row of its env, condition and
    driver (None without one)."""
    by = {(r["env_id"], r["setting"], r["driver"], r["form"]): r for r in rows}
    return [
        (r, by.get((r["env_id"], r["setting"], r["driver"], "none")))
        for r in rows
        if r["form"] == "order2"
    ]


def check_targets(
    rows: list[dict[str, Any]], eta: float = 0.99
) -> list[dict[str, Any]]:
    """Per (env, condition, driver): the ``order2`` row against the targets:
    no avoidable collision; violation-step rate (after the first clear
    step) <= max(1 - eta, unfiltered); QP infeasible (after the first clear
    step) <= 1 %. ``reasons`` says by how much a missed one misses."""
    out = []
    for r, u in _pairs(rows):
        viol, n = r["cost_rate_after_clear"], int(r["episodes"])
        bound = max(1.0 - eta, u["cost_rate_after_clear"] if u else 0.0)
        avoidable = r["collisions"] - r["collisions_unavoidable"]
        infeasible = r["qp_infeasible_rate_after_clear"]
        checks = {
            "no avoidable collision": (
                avoidable == 0,
                f"{avoidable} of {n}{_appeared(r.get('collision_cases', []))}",
            ),
            "violation <= max(1 - eta, unfiltered)": (
                viol <= bound + 1e-12,
                f"{viol:.4f} > {bound:.4f}",
            ),
            "QP infeasible <= 1 %": (infeasible <= 0.01, f"{infeasible:.2%}"),
        }
        out.append(
            {
                **{k: r[k] for k in ("env_id", "setting", "driver")},
                "checks": {k: ok for k, (ok, _) in checks.items()},
                "reasons": [
                    f"{k} ({why})" for k, (ok, why) in checks.items() if not ok
                ],
                "met": all(ok for ok, _ in checks.values()),
            }
        )
    return out


def _appeared(cases: list[dict[str, Any]]) -> str:
    """``"; m with a host that appeared a-b s before contact"`` for the
    avoidable ``cases`` whose vehicle in contact appeared within the
    look-ahead's span before it (none: ``""``)."""
    span = span_s()
    late = [
        c["appeared_s"]
        for c in cases
        if c["verdict"] != "unavoidable"
        and c.get("appeared_s") is not None
        and c["appeared_s"] <= span
    ]
    if not late:
        return ""
    lo, hi = min(late), max(late)
    when = f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"
    return (
        f"; {len(late)} with a host that appeared {when} s before contact, "
        f"within the look-ahead's {span:g} s"
    )


# --------------------------------------------------------------- section
def _rate(sel: list[dict[str, Any]], key: str) -> float:
    steps = sum(r["steps"] for r in sel)
    return sum(r[key] * r["steps"] for r in sel) / steps if steps else math.nan


def _pooled(rows: list[dict[str, Any]], targets: list[dict[str, Any]]) -> list[str]:
    """One line per env: its grid, episodes, collisions, rates, targets met."""
    out = []
    for env_id in [e for e in ENVS if any(r["env_id"] == e for r in rows)]:
        new = [r for r in rows if r["env_id"] == env_id and r["form"] == "order2"]
        none = [r for r in rows if r["env_id"] == env_id and r["form"] == "none"]
        mine = [t for t in targets if t["env_id"] == env_id]
        unav = sum(r["collisions_unavoidable"] for r in new)
        eps = int(sum(r["episodes"] for r in new + none))
        n_sets, n_drivers = ({r[k] for r in new} for k in ("setting", "driver"))
        out.append(
            [
                env_id,
                f"{len(n_sets)} x {len(n_drivers)}",
                f"{eps:,} ({int(sum(r['episodes'] for r in new)):,})",
                f"{sum(r['collisions'] for r in new) - unav} + {unav}",
                str(sum(r["collisions"] for r in none)),
                f"{_rate(new, 'cost_rate_after_clear'):.4f} "
                f"({_rate(none, 'cost_rate_after_clear'):.4f})",
                f"{_rate(new, 'qp_infeasible_rate_after_clear'):.4f}",
                f"{sum(t['met'] for t in mine)} / {len(mine)}",
            ]
        )
    head = ["env", "conditions x drivers", "episodes (filtered)"]
    head += ["order2 collisions: avoidable + unavoidable", "unfiltered collisions"]
    head += ["violation: order2 (unfiltered)", "QP infeasible", "targets met"]
    return table(head, out)


def _both(r: dict[str, Any] | None, u: dict[str, Any] | None, cell: Any) -> str:
    """``cell(row)`` of the order2 row ``r``, the unfiltered ``u``'s in brackets."""
    out = "-" if r is None else cell(r)
    return out if u is None else f"{out} ({cell(u)})"


def _collisions(r: dict[str, Any]) -> str:
    c = f"{r['collisions']}/{int(r['episodes'])}"
    n = r.get("collisions_unavoidable", 0)
    return f"{c}, {n} unavoidable" if n else c


def _env_table(
    env_id: str, rows: list[dict[str, Any]], targets: list[dict[str, Any]]
) -> list[str]:
    """Every (condition, driver) of ``env_id``: the two forms side by side."""
    mine = [r for r in rows if r["env_id"] == env_id]
    by = {(r["setting"], r["driver"], r["form"]): r for r in mine}
    tmap = {(t["setting"], t["driver"]): t for t in targets if t["env_id"] == env_id}
    body = []
    for setting, driver in dict.fromkeys(k[:2] for k in by):
        r, u = by.get((setting, driver, "order2")), by.get((setting, driver, "none"))
        t = tmap.get((setting, driver))
        body.append(
            [
                setting,
                driver,
                _both(r, u, _collisions),
                _both(r, u, lambda x: f"{x['cost_rate_after_clear']:.4f}"),
                "-" if r is None else f"{r['qp_infeasible_rate_after_clear']:.4f}",
                _both(r, u, lambda x: f"{x['success_rate']:.2f}"),
                "" if t is None else ("yes" if t["met"] else "no"),
            ]
        )
    head = ["condition", "driver", "collisions", "violation", "QP infeasible"]
    return table([*head, "success", "target"], body, "lllrrrl")


def _cases(rows: list[dict[str, Any]], verdict: str) -> list[str]:
    """One bullet per filtered collision of ``verdict``."""
    return [
        f"- {r['env_id']}, {r['setting']}, {r['driver']}, seed {c['seed']}: "
        f"contact at {c['contact_s']:g} s"
        + (f", no plan of {c['plans']} avoids it" if c["plans"] else "")
        for r in rows
        for c in r.get("collision_cases", [])
        if c["verdict"] == verdict
    ]


def _listed(title: str, items: list[str]) -> list[str]:
    return [f"{title}:", "", *items, ""] if items else [f"{title}: none.", ""]


def _method() -> str:
    """How the section's collisions are classed and its rows judged."""
    backoffs = ", ".join(f"{b:g}" for b in BACKOFFS_S)
    switches = sorted({after for *_, after in SWITCHES})
    return (
        "A collision behind the filter is replayed on the bare env from its "
        "seed and counted *unavoidable* when no plan avoids it: each held "
        "along-path command from -1 (full brake) to +1 (full throttle) in "
        f"steps of {COMMANDS[1] - COMMANDS[0]:g}, and full brake and full "
        f"throttle switching after {' or '.join(f'{t:g}' for t in switches)} s, "
        f"driven to the episode's end from {backoffs} s before the contact and "
        "from the episode's start. The replays see the hosts' realised noise "
        "and reactions, so *avoidable* is in hindsight; a missed row says how "
        "many of its avoidable collisions were with a host that appeared (a "
        "respawn) within the look-ahead's span before the contact, a vehicle "
        "no state the filter planned from contained. Targets of each "
        "`order2` row: no avoidable collision; violation-step rate <= max(1 - "
        "eta, unfiltered); QP infeasible <= 1 % (both after an episode's "
        "first clear step)."
    )


def section(result: dict[str, Any]) -> str:
    """The wide run's part of docs/results.md, from its JSON ``result``."""
    rows, targets, meta = result["rows"], result["targets"], result["meta"]
    missed = [
        f"- {t['env_id']}, {t['setting']}, {t['driver']}: " + "; ".join(t["reasons"])
        for t in targets
        if not t["met"]
    ]
    per_env = ", ".join(f"{e} {n}" for e, n in meta["episodes"].items())
    drivers = ", ".join(f"`{d}`" for d in dict.fromkeys(r["driver"] for r in rows))
    lines = [
        f"`{meta['command']}`; episodes per (condition, driver, form): {per_env} "
        f"(seeds {meta['seed_base']}+). Each condition moves one factor away from "
        f"the env's defaults; drivers {drivers} (`envs.drivers`), unfiltered and "
        "behind the default filter (`order2`).",
        "",
        _method(),
        "",
        *_pooled(rows, targets),
        "",
        f"**Targets met in {sum(t['met'] for t in targets)} of {len(targets)} rows.**",
        "",
        *_listed("Rows that miss a target", missed),
        *_listed(
            "Collisions no plan avoids (left out of the collision target)",
            _cases(rows, "unavoidable"),
        ),
    ]
    lost = _cases(rows, "not reproduced")
    if lost:
        lines += _listed(
            "Collisions the replay did not reproduce (counted avoidable)", lost
        )
    lines += [
        "<details><summary>Every row: collisions order2 (unfiltered), violation "
        "and success order2 (unfiltered)</summary>",
        "",
    ]
    for env_id in [e for e in ENVS if any(r["env_id"] == e for r in rows)]:
        lines += [f"**{env_id}**", "", *_env_table(env_id, rows, targets), ""]
    return "\n".join([*lines, "</details>", ""])
