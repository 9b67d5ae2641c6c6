"""SAPORM update cost vs sb3-contrib TRPO, and learning curves SAPORM / PPO / TRPO.

Part 1 times one ``train()`` (one policy update incl. critic epochs) of SAPORM and
of TRPO on the *same* rollout (SAPORM collects it on RampMerge-v0, the arrays are
copied into TRPO's buffer), same network, same CG settings, side by side in one
run. Target: ratio SAPORM / TRPO <= 1.5.

Part 2 trains SAPORM, PPO and TRPO on RampMerge-v0 with the same budget and
seeds, and records the training return and the R_safe-violation step rate
(``info["cost"]``) per rollout, plus a final deterministic evaluation without any
filter. Writes ``benchmarks/results/saporm_update.json`` and
``docs/figures/saporm_learning_curves.png`` and prints :func:`section`.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/saporm_update.py            # minutes
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/saporm_update.py --budget 200000 \
        --seeds 0 1 2                                                       # longer
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import TRPO
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

import envs  # noqa: F401  (registers RampMerge-v0)
from sb3_ext.saporm import SAPORM

from _common import RESULTS, ROOT, run_meta, table, write_result

ENV_ID = "RampMerge-v0"
#: The arrays of SB3's RolloutBuffer that get() flattens.
SB3_FIELDS = ("observations", "actions", "values", "log_probs", "advantages", "returns")
FIGURE = ROOT / "docs" / "figures" / "saporm_learning_curves.png"


def _make_env() -> gym.Env:
    return gym.make(ENV_ID)


# ----------------------------------------------------------------- part 1
def time_updates(
    n_steps: int, repeats: int, net: list[int], cbf_dt: float
) -> dict[str, Any]:
    """Median wall time of one train() for SAPORM and TRPO on the same rollout."""
    kw = {
        "n_steps": n_steps,
        "batch_size": 128,
        "seed": 0,
        "device": "cpu",
        "policy_kwargs": {"net_arch": {"pi": net, "vf": net}},
    }
    sap = SAPORM("MlpPolicy", _make_env(), cbf_dt=cbf_dt, **kw)
    trpo = TRPO("MlpPolicy", _make_env(), **kw)
    for m in (sap, trpo):
        m.set_logger(configure(None, []))
    trpo.policy.load_state_dict(sap.policy.state_dict())
    # One rollout with SAPORM (it stores the CBF rows too), copied into TRPO.
    _, callback = sap._setup_learn(n_steps, None, reset_num_timesteps=True)
    callback.on_training_start(locals(), globals())
    sap.collect_rollouts(sap.env, callback, sap.rollout_buffer, n_steps)
    src, dst = sap.rollout_buffer, trpo.rollout_buffer
    for name in (*SB3_FIELDS, "rewards", "episode_starts"):
        setattr(dst, name, getattr(src, name).copy())
    dst.full, dst.generator_ready, dst.pos = True, False, src.pos
    snapshot = {k: v.clone() for k, v in sap.policy.state_dict().items()}
    # Each update starts from the same arrays (get() flattens them in place);
    # TRPO's plain RolloutBuffer has SB3's fields only.
    src_arrays = {n: getattr(src, n).copy() for n in (*SB3_FIELDS, *src.EXTRA_FIELDS)}
    dst_arrays = {n: getattr(dst, n).copy() for n in SB3_FIELDS}

    def restore(model, buf, arrays):
        model.policy.load_state_dict(snapshot)
        for n, a in arrays.items():
            setattr(buf, n, a.copy())
        buf.generator_ready = False

    times: dict[str, list[float]] = {"saporm": [], "trpo": []}
    cases = []
    for _ in range(repeats):
        for name, model, buf, arrays in (
            ("saporm", sap, src, src_arrays),
            ("trpo", trpo, dst, dst_arrays),
        ):
            restore(model, buf, arrays)
            th.manual_seed(0)
            t0 = time.perf_counter()
            model.train()
            times[name].append(time.perf_counter() - t0)
            if name == "saporm":
                v = sap.logger.name_to_value
                cases.append(
                    {
                        "optim_case": int(v["train/optim_case"]),
                        "constraints_used": int(
                            2
                            - v["train/constraint_x_dropped"]
                            - v["train/constraint_y_dropped"]
                        ),
                        "constraint_x": float(v["train/constraint_x"]),
                        "constraint_y": float(v["train/constraint_y"]),
                    }
                )
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "rollout_size": n_steps,
        "net_arch": net,
        "repeats": repeats,
        "saporm_s": med["saporm"],
        "trpo_s": med["trpo"],
        "ratio": med["saporm"] / med["trpo"],
        "saporm_update": cases[-1],
        "all_s": times,
    }


# ----------------------------------------------------------------- part 2
class CurveRecorder(BaseCallback):
    """Per-rollout training return and violation step rate (``info["cost"]``)."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[dict[str, float]] = []
        self._cost = 0.0
        self._steps = 0
        self._returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self._cost += float(info.get("cost", 0.0))
            self._steps += 1
            if "episode" in info:
                self._returns.append(float(info["episode"]["r"]))
        return True

    def _on_rollout_end(self) -> None:
        self.rows.append(
            {
                "timesteps": float(self.num_timesteps),
                "violation_rate": self._cost / max(self._steps, 1),
                "ep_return": float(np.mean(self._returns))
                if self._returns
                else float("nan"),
            }
        )
        self._cost, self._steps, self._returns = 0.0, 0, []


def evaluate(model: Any, n_episodes: int, seed: int) -> dict[str, float]:
    """Deterministic policy, no filter: return and R_safe-violation step rate."""
    env = _make_env()
    steps, cost, returns, collisions = 0, 0.0, [], 0
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(action)
            steps += 1
            ret += float(r)
            cost += float(info["cost"])
            collisions += int(bool(info.get("collision", False)))
            done = term or trunc
        returns.append(ret)
    return {
        "eval_return": float(np.mean(returns)),
        "eval_violation_rate": cost / steps,
        "eval_collisions": collisions,
    }


def learning_curves(
    budget: int, seeds: list[int], n_steps: int, cbf_dt: float, n_eval: int
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for algo in ("saporm", "ppo", "trpo"):
        runs = []
        for seed in seeds:
            kw = {"n_steps": n_steps, "seed": seed, "device": "cpu"}
            if algo == "saporm":
                model = SAPORM("MlpPolicy", _make_env(), cbf_dt=cbf_dt, **kw)
            elif algo == "ppo":
                model = PPO("MlpPolicy", _make_env(), **kw)
            else:
                model = TRPO("MlpPolicy", _make_env(), **kw)
            model.set_logger(configure(None, []))
            rec = CurveRecorder()
            t0 = time.perf_counter()
            model.learn(budget, callback=rec)
            wall = time.perf_counter() - t0
            runs.append(
                {
                    "seed": seed,
                    "wall_s": wall,
                    "curve": rec.rows,
                    **evaluate(model, n_eval, seed=1000 + seed),
                }
            )
        out[algo] = runs
    return out


def _plot(curves: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for algo, runs in curves.items():
        t = np.array([r["timesteps"] for r in runs[0]["curve"]])
        ret = np.nanmean(
            [[r["ep_return"] for r in run["curve"]] for run in runs], axis=0
        )
        vio = np.mean(
            [[r["violation_rate"] for r in run["curve"]] for run in runs], axis=0
        )
        axes[0].plot(t, ret, label=algo.upper())
        axes[1].plot(t, vio, label=algo.upper())
    axes[0].set(xlabel="env steps", ylabel="training episode return", title=ENV_ID)
    axes[1].set(
        xlabel="env steps",
        ylabel="R_safe violation step rate",
        title="info['cost'] per step",
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollout", type=int, default=2048, help="rollout size for timing")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--net", type=int, nargs="+", default=[64, 64])
    ap.add_argument("--budget", type=int, default=20_000, help="env steps per run")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--n-steps", type=int, default=1024, help="rollout per update")
    ap.add_argument(
        "--cbf-dt",
        type=float,
        default=0.2,
        help="SAPORM FilterConfig dt (look-ahead) used in the constraints",
    )
    ap.add_argument("--n-eval", type=int, default=5)
    ap.add_argument("--skip-curves", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results directory")
    args = ap.parse_args(argv)
    th.set_num_threads(1)

    result: dict[str, Any] = {
        "meta": {**run_meta("saporm_update", argv), "env": ENV_ID},
        "update_timing": time_updates(
            args.rollout, args.repeats, args.net, args.cbf_dt
        ),
    }
    if not args.skip_curves:
        result["learning_curves"] = learning_curves(
            args.budget, args.seeds, args.n_steps, args.cbf_dt, args.n_eval
        )
        # The docs' figure, unless the results go elsewhere (then beside them).
        figure = FIGURE if args.out == RESULTS else args.out / FIGURE.name
        _plot(result["learning_curves"], figure)
    write_result(args.out / "saporm_update.json", result)
    print(section(result))
    return 0


def _curve_row(algo: str, runs: list[dict[str, Any]]) -> list[str]:
    """Training figures of the last quarter of each run, the final evaluation."""
    tail_v, tail_r = [], []
    for run in runs:
        c = run["curve"]
        tail = c[-max(1, len(c) // 4) :]
        tail_v += [r["violation_rate"] for r in tail]
        tail_r += [r["ep_return"] for r in tail if np.isfinite(r["ep_return"])]
    ev = np.mean([r["eval_violation_rate"] for r in runs])
    er = np.mean([r["eval_return"] for r in runs])
    wall = np.mean([r["wall_s"] for r in runs])
    tr = np.mean(tail_r) if tail_r else float("nan")
    return [
        algo.upper(),
        f"{np.mean(tail_v):.4f}",
        f"{tr:.1f}",
        f"{ev:.4f}",
        f"{er:.1f}",
        f"{wall:.0f}",
    ]


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    t = result["update_timing"]
    lines = [
        f"`{result['meta']['command']}`: one `train()` of each on the same "
        f"{t['rollout_size']}-step rollout ({result['meta']['env']}, one torch "
        "thread), median of the repeats:",
        "",
        *table(
            ["algorithm", "median [s]", "ratio to TRPO"],
            [["SAPORM", f"{t['saporm_s']:.3f}", f"{t['ratio']:.2f}"],
             ["TRPO", f"{t['trpo_s']:.3f}", "1.00"]],
        ),
        "",
        f"SAPORM's update case there: {t['saporm_update']}.",
        "",
    ]  # fmt: skip
    curves = result.get("learning_curves")
    if curves:
        head = ["algorithm", "train violation (last 25 %)", "train return (last 25 %)"]
        head += ["eval violation", "eval return", "wall [s]"]
        rows = [_curve_row(algo, runs) for algo, runs in curves.items()]
        lines += [
            "Learning curves at equal steps (evaluation: deterministic, unfiltered):",
            "",
            *table(head, rows),
            "",
            "![learning curves](figures/saporm_learning_curves.png)",
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
