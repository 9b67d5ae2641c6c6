"""Where no filter can keep R_safe: pictures of the two situations, from real
env states (``docs/filter_safety.md``, "Where a violation cannot be avoided").

(a) HighwayRampMerge-v0: the parallel acceleration lane runs 4 m beside the
    right main lane, so a host that passes an ego there comes within 4 m < 8 m
    of it, whatever the ego does; the episode drawn is the one of the benchmark
    (seed, driver) with the most such steps behind the default filter.
(b) NGSIMMerge-v0: recorded episodes that start with the host inside R_safe;
    the distance over time unfiltered and behind the default filter.

Usage::

    python benchmarks/filter_limits.py [--out docs/figures/filter_safety_limits.png]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from envs.drivers import make_driver
from sb3_ext import PCBFWrapper

ROOT = Path(__file__).resolve().parent.parent


def _episode(env_id, driver, seed, filtered, **kw):
    env = gym.make(env_id, **kw)
    if filtered:
        env = PCBFWrapper(env)
    d = make_driver(driver)
    _, info = env.reset(seed=seed)
    d.reset(seed=seed)
    base = env.unwrapped
    rows, done = [], False
    while not done:
        st = base.safety_state()
        _, _, term, trunc, info = env.step(d(st))
        done = term or trunc
        after = base.safety_state()
        rows.append((after.p_ego.copy(), after.p_others.copy(), info["min_distance"]))
    return rows


def _worst_highway(seeds=range(5000, 5030), driver="coast"):
    best = None
    for seed in seeds:
        rows = _episode("HighwayRampMerge-v0", driver, seed, True)
        n = sum(d < 8.0 for _, _, d in rows)
        if best is None or n > best[0]:
            best = (n, seed, rows)
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--out",
        type=Path,
        default=ROOT / "docs" / "figures" / "filter_safety_limits.png",
    )
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    n, seed, rows = _worst_highway()
    k = min(range(len(rows)), key=lambda i: rows[i][2])
    p_e, p_o, d = rows[k]
    for y, label in ((0.0, "left main lane"), (4.0, "right main lane (hosts)")):
        ax1.axhline(y, color="0.6", lw=8, alpha=0.35)
        ax1.text(175, y + 0.4, label, fontsize=8)
    xs = np.linspace(150, 230, 50)
    ax1.plot(
        xs,
        14.5 - 3.25 * (1 - np.cos(np.pi * (xs - 150) / 80)),
        color="0.6",
        lw=8,
        alpha=0.35,
    )
    ax1.plot([230, 310], [8, 8], color="0.6", lw=8, alpha=0.35)
    ax1.text(262, 8.6, "parallel lane (ego)", fontsize=8)
    track = np.array([r[0] for r in rows])
    ax1.plot(track[:, 0], track[:, 1], "g-", lw=1, label="ego path (filtered)")
    ax1.add_patch(
        Circle(p_e, 8.0, fill=False, ls="--", color="g", label="R_safe = 8 m")
    )
    ax1.plot(*p_e, "gs", ms=8, label="ego")
    ax1.plot(p_o[:, 0], p_o[:, 1], "bo", ms=6, label="hosts")
    ax1.annotate(
        f"{d:.1f} m", xy=p_e, xytext=(p_e[0] - 5, p_e[1] + 9),
        arrowprops={"arrowstyle": "-", "color": "k"}, fontsize=9,
    )  # fmt: skip
    ax1.set_xlim(p_e[0] - 45, p_e[0] + 45)
    ax1.set_ylim(-4, 22)
    ax1.set_aspect("equal")
    ax1.set_xlabel("x [m]")
    ax1.set_ylabel("y [m]")
    ax1.set_title(
        f"(a) HighwayRampMerge-v0, coast, seed {seed}: a host passes 4 m beside the "
        f"ego\n({n} steps inside R_safe; lanes 4 m apart < R_safe)",
        fontsize=9,
    )
    ax1.legend(fontsize=7, loc="upper left")

    env_kw = {"rollout_length": None}
    shown = 0
    for seed in range(5000, 5040):
        raw = _episode("NGSIMMerge-v0", "hold_speed", seed, False, **env_kw)
        if raw[0][2] >= 8.0 or shown >= 3:
            continue
        filt = _episode("NGSIMMerge-v0", "hold_speed", seed, True, **env_kw)
        t = np.arange(1, len(raw) + 1) * 0.1
        tf = np.arange(1, len(filt) + 1) * 0.1
        (line,) = ax2.plot(t, [r[2] for r in raw], ":", lw=1.2)
        ax2.plot(tf, [r[2] for r in filt], "-", lw=1.5, color=line.get_color(),
                 label=f"seed {seed}")  # fmt: skip
        shown += 1
    ax2.axhline(8.0, color="k", ls="--", lw=0.8, label="R_safe")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("ego-host distance [m]")
    ax2.set_title(
        "(b) NGSIMMerge-v0, hold speed: recorded starts inside R_safe\n"
        "(dotted unfiltered, solid filtered: it leaves R_safe, then keeps it)",
        fontsize=9,
    )
    ax2.legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
