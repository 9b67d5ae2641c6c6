"""How much harder than they report do SUMO's hosts accelerate?

The look-ahead counts each host up to ``0.5 accel_spread t^2`` further along
its heading than its reported speed and acceleration predict
(:mod:`pcbf_filter.lookahead.prediction`); ``SumoRampMerge-v0`` sets
``accel_spread`` from :data:`envs.sumo.config.MEASURED_ACCEL_SPREAD`, which
this benchmark measures:

1. Drive ``--episodes`` episodes per car-following model and flow factor with
   uniformly random ego actions, recording every host SUMO reports at each step
   (position, speed and acceleration along its heading).
2. For each host and step ``s``, and each ``t`` from 0.5 s to 6 s while the
   host stays recorded, the *required* spread ``2 (x_real - x_pred) / t^2``:
   ``x_real`` its realised advance along its heading at ``s``, ``x_pred`` the
   prediction at its reported speed and acceleration (stopping, not
   reversing); keep the largest over ``t``.
3. Report quantiles of that per model and flow; the 99th percentile, rounded
   up over the flows, is the model's bound.

Usage::

    python benchmarks/sumo_spread.py [--episodes 20] [--flows 0.5,1,2]
        [--models Krauss,IDM] [--out benchmarks/results]

Writes ``sumo_spread.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, run_meta, table, write_result

T_MIN, T_MAX = 0.5, 6.0  # [s] the look-ahead's horizon
QUANTILES = (50, 90, 99, 99.9)
Track = dict[int, tuple[np.ndarray, float, float, np.ndarray]]


def record(env: Any, seed: int, rng: np.random.Generator) -> dict[str, Track]:
    """Step 1: one episode; per host id, per step: centre, speed, acceleration
    along the heading, heading."""
    base = env.unwrapped
    env.reset(seed=seed)
    tracks: dict[str, Track] = {}
    step, done = 0, False
    while not done:
        for i, vid in enumerate(base._hids):
            h = base._hh[i]
            entry = (base._hp[i].copy(), float(base._hv[i] @ h), float(base._ha[i] @ h))
            tracks.setdefault(vid, {})[step] = (*entry, h.copy())
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, size=1))
        done, step = terminated or truncated, step + 1
    return tracks


def required_spread(track: Track, dt: float) -> list[float]:
    """Step 2: per recorded step of one host, the largest required spread."""
    out = []
    lo, hi = round(T_MIN / dt), round(T_MAX / dt)
    for s, (p, speed, acc, h) in track.items():
        best = -np.inf
        for j in range(lo, hi + 1):
            if s + j not in track:
                break
            t = j * dt
            real = float((track[s + j][0] - p) @ h)
            stops = acc < 0.0 and speed + acc * t < 0.0
            pred = (
                speed * speed / (-2.0 * acc) if stops else speed * t + 0.5 * acc * t * t
            )
            best = max(best, 2.0 * (real - pred) / (t * t))
        if np.isfinite(best):
            out.append(best)
    return out


def measure(model: str, flow: float, episodes: int) -> dict[str, Any]:
    """Steps 1-3 for one car-following model and flow factor."""
    import gymnasium as gym

    import envs  # noqa: F401

    kw: dict[str, Any] = {"car_follow_model": model, "host_accel_spread": 0.0}
    kw["host_flow_vph"] = (900.0 * flow, 450.0 * flow)
    env = gym.make("SumoRampMerge-v0", **kw)
    rng = np.random.default_rng(0)
    req: list[float] = []
    for ep in range(episodes):
        for track in record(env, 1000 + ep, rng).values():
            req += required_spread(track, env.unwrapped.config.dt)
    env.close()
    r = np.asarray(req)
    q = {f"q{x:g}": float(np.percentile(r, x)) for x in QUANTILES}
    return {
        "model": model,
        "flow": flow,
        "samples": int(r.size),
        **q,
        "max": float(r.max()),
    }


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    rows = [
        [r["model"], f"x{r['flow']:g}", r["samples"]]
        + [f"{r[f'q{x:g}']:.2f}" for x in QUANTILES]
        + [f"{r['max']:.2f}"]
        for r in result["rows"]
    ]
    head = ["drivers", "flow", "samples", *(f"q{x:g}" for x in QUANTILES), "max"]
    bound = ", ".join(f"{m} {v:.2f}" for m, v in result["bound"].items())
    return "\n".join(
        [
            f"`{result['meta']['command']}`: the spread [m/s^2] each host would "
            f"have needed, `2 (x_real - x_pred) / t^2` over {T_MIN:g}-{T_MAX:g} s "
            "ahead, per host and step, random ego actions. The 99th percentile, "
            f"highest over the flows: {bound} (`MEASURED_ACCEL_SPREAD` rounds it "
            "up).",
            "",
            *table(head, rows),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--flows", default="0.5,1,2")
    p.add_argument("--models", default="Krauss,IDM")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    rows = [
        measure(m, float(f), args.episodes)
        for m in models
        for f in args.flows.split(",")
    ]
    bound = {m: max(r["q99"] for r in rows if r["model"] == m) for m in models}
    result = {"meta": run_meta("sumo_spread", argv), "rows": rows, "bound": bound}
    write_result(args.out / "sumo_spread.json", result)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
