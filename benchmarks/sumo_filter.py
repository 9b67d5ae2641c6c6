"""The filter on SumoRampMerge-v0: scripted egos, unfiltered and behind PCBFWrapper.

For each scripted driver of ``envs.drivers`` it runs the same seeded episodes
(seeds ``5000 + i``, the driver seeded alike) unfiltered and behind
``sb3_ext.PCBFWrapper`` with the default filter (order-2 rows, look-ahead
guard, ``r_safe = 8 m``, ``eta = 0.99``) and reports collisions (the env's:
SUMO's own or the rectangle test, and SUMO's alone), episodes that came within
``r_safe``, the violation-step rate (``info["cost"]``), success, the filter's
intervention and look-ahead fallback rates, and the mean speed; and where the
violation steps happen (the ego's lane; whether the nearest counted host is
beside it, ``|dy| > 2 m``, and behind it, ``dx < 0``).

With ``--residuals N`` it also measures, over seeds ``0..N-1`` (every host
counted, a constant-speed ego, 120 steps), the hosts' one-step prediction error
``eps = (p' - p - v dt - a dt^2 / 2) / dt`` that the reported host noise must
cover, and writes ``sumo_host_residuals.json`` / ``.md``.

Usage::

    python benchmarks/sumo_filter.py --residuals 5 --episodes 0
    python benchmarks/sumo_filter.py [--episodes 30]
        [--drivers full_throttle,uniform_random,throttle_0.6,hold_speed]
        [--env-kwargs '{"safety_hosts": "all"}'] [--tag all]

Writes ``benchmarks/results/sumo_filter[_<tag>].json`` / ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from envs.drivers import make_driver

RESULTS = Path(__file__).resolve().parent / "results"
SEED_BASE = 5000
DRIVERS = ("full_throttle", "uniform_random", "throttle_0.6", "hold_speed")


def run(driver_name: str, filtered: bool, episodes: int, env_kwargs: dict) -> dict:
    """One row: ``episodes`` seeded episodes of one driver."""
    from sb3_ext import PCBFWrapper

    env: gym.Env = gym.make("SumoRampMerge-v0", **env_kwargs)
    if filtered:
        env = PCBFWrapper(env)
    driver = make_driver(driver_name)
    coll = sumo_coll = near = succ = steps = viol = interv = fallback = 0
    speeds = []
    where: dict[str, int] = {}
    beside = behind = 0
    t0 = time.perf_counter()
    for i in range(episodes):
        _, info = env.reset(seed=SEED_BASE + i)
        driver.reset(seed=SEED_BASE + i)
        min_d, hit, hit_sumo = info["min_distance"], False, False
        while True:
            action = driver(env.unwrapped.safety_state())
            _, _, term, trunc, info = env.step(action)
            steps += 1
            viol += info["cost"]
            if info["cost"]:
                base = env.unwrapped
                lane = (
                    base._lane.rsplit("_", 1)[0] if base._lane[0] == ":" else base._lane
                )
                where[lane] = where.get(lane, 0) + 1
                state = base.safety_state()
                dp = state.p_others[0] - state.p_ego
                beside += abs(dp[1]) > 2.0
                behind += dp[0] < 0.0
            min_d = min(min_d, info["min_distance"])
            hit |= info["collision"]
            hit_sumo |= info["sumo_collision"]
            speeds.append(env.unwrapped._v)
            if filtered:
                interv += bool(info["pcbf"]["intervened"])
                fallback += bool(info["pcbf"]["fallback"])
            if term or trunc:
                break
        coll += hit
        sumo_coll += hit_sumo
        near += min_d < env.unwrapped.config.r_safe
        succ += info["is_success"]
    env.close()
    return {
        "driver": driver_name,
        "filter": "PCBF" if filtered else "none",
        "episodes": episodes,
        "steps": steps,
        "collision_share": coll / episodes,
        "sumo_collision_share": sumo_coll / episodes,
        "near_share": near / episodes,
        "violation_step_rate": viol / steps,
        "success_share": succ / episodes,
        "intervention_rate": interv / steps if filtered else None,
        "fallback_rate": fallback / steps if filtered else None,
        "mean_speed": float(np.mean(speeds)),
        "violation_lanes": where,
        "violation_host_beside": beside / max(viol, 1),
        "violation_host_behind": behind / max(viol, 1),
        "seconds": time.perf_counter() - t0,
    }


def host_residuals(n_seeds: int, steps: int = 120) -> dict[str, Any]:
    """Statistics of the hosts' one-step velocity residual (see the docstring)."""
    env = gym.make("SumoRampMerge-v0", safety_hosts="all")
    u = env.unwrapped
    dt = u.config.dt
    res = []
    hold = np.array([1 / 3], dtype=np.float32)
    for seed in range(n_seeds):
        env.reset(seed=seed)
        for _ in range(steps):
            ids, p, v, a = list(u._hids), u._hp.copy(), u._hv.copy(), u._ha.copy()
            _, _, term, trunc, _ = env.step(hold)
            if term or trunc:
                break
            now = {h: j for j, h in enumerate(u._hids)}
            res += [
                (u._hp[now[h]] - p[j] - v[j] * dt - 0.5 * a[j] * dt * dt) / dt
                for j, h in enumerate(ids)
                if h in now
            ]
    env.close()
    r = np.array(res)
    sigma = float(np.sqrt(u.config.host_noise_model.cov[0, 0]))
    return {
        "seeds": n_seeds,
        "host_steps": len(r),
        "std": r.std(axis=0).tolist(),
        "mean": r.mean(axis=0).tolist(),
        "q99_abs": np.quantile(np.abs(r), 0.99, axis=0).tolist(),
        "max_abs": np.abs(r).max(axis=0).tolist(),
        "default_sigma": sigma,
        "share_outside_99_band": np.mean(np.abs(r) > 2.576 * sigma, axis=0).tolist(),
    }


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f}%"  # noqa: E731
    lines = [
        "# The filter on SumoRampMerge-v0",
        "",
        f"`{meta['command']}` ({meta['date']}, {meta['machine']}); seeds "
        f"{SEED_BASE}..{SEED_BASE + rows[0]['episodes'] - 1}; env keywords "
        f"`{json.dumps(meta['env_kwargs'])}`. Filter: PCBFWrapper defaults "
        "(order-2 rows, look-ahead guard, r_safe 8 m, eta 0.99).",
        "",
        "| driver | filter | collisions | SUMO-reported | within R_safe | "
        "R_safe steps | success | interventions | look-ahead fallback | "
        "speed [m/s] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['driver']} | {r['filter']} | {pct(r['collision_share'])} | "
            f"{pct(r['sumo_collision_share'])} | {pct(r['near_share'])} | "
            f"{pct(r['violation_step_rate'])} | {pct(r['success_share'])} | "
            f"{pct(r['intervention_rate'])} | {pct(r['fallback_rate'])} | "
            f"{r['mean_speed']:.2f} |"
        )
    lines += [
        "",
        "Where the violation steps are (the ego's lane; the nearest counted host "
        "beside the ego, |dy| > 2 m, and behind it, dx < 0):",
        "",
        "| driver | filter | violation steps by lane | host beside | host behind |",
        "|---|---|---|---:|---:|",
    ]
    for r in rows:
        lanes = ", ".join(f"{k} {v}" for k, v in r["violation_lanes"].items()) or "-"
        lines.append(
            f"| {r['driver']} | {r['filter']} | {lanes} | "
            f"{pct(r['violation_host_beside'])} | {pct(r['violation_host_behind'])} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--drivers", default=",".join(DRIVERS))
    p.add_argument("--env-kwargs", default="{}", help="JSON of gym.make keywords")
    p.add_argument("--tag", default="", help="suffix of the result files")
    p.add_argument("--residuals", type=int, default=0, help="seeds (0: skip)")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.episodes < 0 or args.residuals < 0:
        p.error("--episodes and --residuals must be >= 0")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.residuals:
        r = host_residuals(args.residuals)
        md = (
            "# Host one-step prediction error on SumoRampMerge-v0\n\n"
            f"`python benchmarks/sumo_filter.py --residuals {args.residuals} "
            f"--episodes 0` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})"
            f": {r['host_steps']} host-steps; (along, across) the road [m/s]\n\n"
            "| statistic | along | across |\n|---|---:|---:|\n"
            + "".join(
                f"| {k} | {r[k][0]:.4f} | {r[k][1]:.4f} |\n"
                for k in ("mean", "std", "q99_abs", "max_abs", "share_outside_99_band")
            )
            + f"\nReported model: isotropic sigma {r['default_sigma']} m/s "
            f"(99 % band +-{2.576 * r['default_sigma']:.3f} m/s).\n"
        )
        print(md)
        (args.out / "sumo_host_residuals.json").write_text(
            json.dumps(r, indent=2) + "\n"
        )
        (args.out / "sumo_host_residuals.md").write_text(md)
    if args.episodes == 0:
        return 0
    env_kwargs = json.loads(args.env_kwargs)
    if not isinstance(env_kwargs, dict):
        p.error("--env-kwargs must be a JSON object")
    drivers = [d.strip() for d in args.drivers.split(",") if d.strip()]
    rows = [
        run(d, filtered, args.episodes, env_kwargs)
        for d in drivers
        for filtered in (False, True)
    ]
    command = f"python benchmarks/sumo_filter.py --episodes {args.episodes} " + (
        f"--drivers {','.join(drivers)}"
    )
    if env_kwargs:
        command += f" --env-kwargs '{json.dumps(env_kwargs)}'"
    if args.tag:
        command += f" --tag {args.tag}"
    meta = {
        "command": command,
        "env_kwargs": env_kwargs,
        "machine": f"{platform.machine()} {platform.system()}, "
        f"Python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    md = markdown(rows, meta)
    print(md)
    name = "sumo_filter" + (f"_{args.tag}" if args.tag else "")
    (args.out / f"{name}.json").write_text(
        json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n"
    )
    (args.out / f"{name}.md").write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
