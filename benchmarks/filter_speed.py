"""Filter speed: microseconds per filtered action, alternatives side by side.

(a) a naive per-step ``qpsolvers.solve_qp(..., solver="osqp")`` (new OSQP set-up
    every call), (b) our OSQP workspace (set up once, update + warm start),
(c) our exact path on one problem, (d) our exact path batched over 1024 problems,
(e) the floor of (b): OSQP's public ``update`` + ``solve`` alone on a set-up
    workspace of the same pattern, with none of (b)'s checks or bookkeeping
    (what any workspace on OSQP's public calls costs at least).
All problems have an unsafe nominal action, so every call really solves a QP.

Two more parts, printed and written beside the table:

(f) the **worst case**: whole filter calls (rows, QP, look-ahead) at crowded
    states, 8 vehicles ringing the ego 6-12 m away with random velocities,
    accelerations, yielding flags, footprints and an unpredicted-acceleration
    bound (``--worst`` seeded states per action dimension, each timed as its
    fastest of ``--rounds`` calls): the slowest, the 99th percentile and the
    median [ms];
(g) the **compile cost** of the numba kernels: a fresh process's first
    filtered step on RampMerge-v0 and its first conflict (the sampled check),
    with an empty kernel cache (cold) and again with the cache that run left
    (warm), and the first vector step of a ``SubprocVecEnv`` of two filtered
    envs started after that (its workers load the cache) [s].
The five are timed in interleaved rounds and each keeps its best round, so a
slow spell of a shared machine hits them alike rather than one of them.

Usage: ``python benchmarks/filter_speed.py [--problems 300] [--rounds 5]
[--worst 100]``
Writes ``benchmarks/results/filter_speed.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import osqp
import qpsolvers
import scipy.sparse as sp

from pcbf_filter import CBFQP

from _common import RESULTS, run_meta, table, write_result


def make_problems(rng, n, m, count):
    """Feasible problems whose nominal action violates at least one row."""
    out = []
    while len(out) < count:
        x0 = rng.uniform(-0.8, 0.8, n)
        A = rng.normal(size=(m, n))
        b = A @ x0 + rng.exponential(0.2, m)
        a_nom = rng.uniform(-1.0, 1.0, n)
        if np.any(A @ a_nom > b):
            out.append((a_nom, A, b))
    return out


def per_call_us(fn, items):
    """Microseconds per call of ``fn`` over ``items``, one pass."""
    t0 = time.perf_counter()
    for it in items:
        fn(*it)
    return (time.perf_counter() - t0) / len(items) * 1e6


def per_action_batch_us(solve_batch, an, A, b):
    """Microseconds per action of one batched call."""
    t0 = time.perf_counter()
    solve_batch(an, A, b)
    return (time.perf_counter() - t0) / len(an) * 1e6


def naive(a_nom, A, b):
    n = a_nom.size
    return qpsolvers.solve_qp(
        2.0 * np.eye(n),
        -2.0 * a_nom,
        A,
        b,
        lb=-np.ones(n),
        ub=np.ones(n),
        solver="osqp",
        verbose=False,
    )


def osqp_floor(n, m):
    """(e): ``f(a_nom, A, b)`` doing only OSQP's public ``update`` and ``solve``
    on one set-up workspace (dense pattern [A; I], as (b) uses)."""
    solver = osqp.OSQP()
    C = np.vstack([np.ones((m, n)), np.eye(n)])
    big = float(osqp.constant("OSQP_INFTY"))
    lower = np.concatenate([np.full(m, -big), -np.ones(n)])
    upper = np.ones(m + n)
    # Every entry stored, zeros too: value updates must keep the pattern.
    rows, cols = C.shape
    dense_pattern = sp.csc_matrix(
        (
            C.T.reshape(-1).copy(),
            np.tile(np.arange(rows), cols),
            np.arange(0, rows * cols + 1, rows),
        ),
        shape=C.shape,
    )
    solver.setup(
        P=sp.csc_matrix(2.0 * np.eye(n)),
        q=np.zeros(n),
        A=dense_pattern,
        l=lower,
        u=upper,
        verbose=False,
        eps_abs=1e-6,
        eps_rel=1e-6,
        polishing=True,
        scaling=0,
    )
    CT = np.ascontiguousarray(C.T)

    def solve(a_nom, A, b):
        CT[:, :m] = A.T
        upper[:m] = b
        solver.update(q=-2.0 * a_nom, l=lower, u=upper, Ax=CT.reshape(-1))
        return solver.solve(raise_error=False).x

    return solve


def crowded_state(seed: int, n_a: int, k: int = 8) -> Any:
    """A state with ``k`` vehicles ringing the ego 6-12 m away (seeded)."""
    from pcbf_filter import SafetyState

    r = np.random.default_rng(seed)
    ang = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False) + r.uniform(0.0, 0.3, k)
    rad = r.uniform(6.0, 12.0, k)
    two_d = n_a == 2
    return SafetyState(
        p_ego=[0.0, 0.0],
        v_ego=[15.0, 0.0],
        p_others=np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1),
        v_others=np.stack([r.uniform(5.0, 25.0, k), r.uniform(-1.0, 1.0, k)], axis=1),
        action_matrix=[[3.0, 0.0], [0.0, 2.0]] if two_d else [[4.5], [0.0]],
        action_offset=[0.0, 0.0] if two_d else [-1.5, 0.0],
        action_low=[-1.0] * n_a,
        action_high=[1.0] * n_a,
        dt=0.1,
        accel_others=r.normal(0.0, 1.0, (k, 2)),
        path=[[-50.0, 0.0], [0.0, 0.0], [60.0, 5.0], [400.0, 5.0]],
        speed_max=30.0,
        others_yield=r.uniform(size=k) < 0.5,
        footprint=(4.5, 1.8),
        accel_spread=1.5,
        others_speed_max=np.full(k, 30.0),
    )


def worst_case(n_states: int, rounds: int) -> list[dict[str, Any]]:
    """Part (f): per action dimension, the filter call at crowded states."""
    from pcbf_filter import FilterConfig, SafetyFilter

    rows = []
    for n_a in (1, 2):
        filt = SafetyFilter(FilterConfig(), CBFQP(n_a, -1.0, 1.0))
        ms, infeasible = [], 0
        for seed in range(n_states):
            state, action = crowded_state(seed, n_a), [1.0] * n_a
            res = filt.filter(state, action)
            infeasible += res.status.value != "optimal"
            best = np.inf
            for _ in range(rounds):
                t0 = time.perf_counter()
                filt.filter(state, action)
                best = min(best, time.perf_counter() - t0)
            ms.append(best * 1e3)
        rows.append(
            {
                "n_a": n_a,
                "states": n_states,
                "infeasible_share": infeasible / n_states,
                "max_ms": float(np.max(ms)),
                "p99_ms": float(np.percentile(ms, 99)),
                "median_ms": float(np.median(ms)),
            }
        )
    return rows


_FIRST_STEPS = """
import time, numpy as np
t0 = time.perf_counter()
import gymnasium as gym, envs
from sb3_ext import PCBFWrapper
from pcbf_filter import FilterConfig, SafetyFilter, CBFQP
t1 = time.perf_counter()
env = PCBFWrapper(gym.make("RampMerge-v0")); env.reset(seed=0)
env.step(np.zeros(1, np.float32))
t2 = time.perf_counter()
SafetyFilter(FilterConfig(), CBFQP(1, -1.0, 1.0)).filter(STATE, [1.0])
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2)
"""

_SUBPROC = """
import time, numpy as np, gymnasium as gym, envs
from stable_baselines3.common.vec_env import SubprocVecEnv
from sb3_ext import PCBFWrapper
def make():
    return PCBFWrapper(gym.make("RampMerge-v0"))
if __name__ == "__main__":
    venv = SubprocVecEnv([make, make]); venv.reset()
    t0 = time.perf_counter()
    venv.step(np.ones((2, 1), np.float32))
    print(time.perf_counter() - t0)
    venv.close()
"""


def compile_cost() -> dict[str, float]:
    """Part (g): first steps with an empty kernel cache, then a warm one."""
    import os
    import subprocess
    import sys
    import tempfile

    state = "__import__('filter_speed').crowded_state(0, 1)"
    code = _FIRST_STEPS.replace("STATE", state)
    here = str(Path(__file__).resolve().parent)
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": here}
        out: dict[str, float] = {}
        for run in ("cold", "warm"):
            res = subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True,
                text=True, check=True,
            )  # fmt: skip
            imp, step, conflict = map(float, res.stdout.split())
            out[f"{run}_import_s"] = imp
            out[f"{run}_first_step_s"] = step
            out[f"{run}_first_conflict_s"] = conflict
        with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
            f.write(_SUBPROC)
        res = subprocess.run(
            [sys.executable, f.name], env=env, capture_output=True, text=True,
            check=True,
        )  # fmt: skip
        os.unlink(f.name)
        out["subproc_first_vector_step_s"] = float(res.stdout.split()[-1])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=300)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--worst", type=int, default=100, help="crowded states (f)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for n in (1, 2):
        for m in range(1, 6):
            probs = make_problems(rng, n, m, args.problems)
            qp_osqp = CBFQP(n, -1, 1, backend="osqp")
            qp_exact = CBFQP(n, -1, 1, backend="exact")
            floor = osqp_floor(n, m)
            batch = make_problems(rng, n, m, args.batch)
            an = np.stack([p[0] for p in batch])
            A = np.stack([p[1] for p in batch])
            b = np.stack([p[2] for p in batch])
            naive_probs = probs[: max(50, args.problems // 3)]
            t_a = t_b = t_c = t_d = t_e = np.inf
            for _ in range(args.rounds):
                t_a = min(t_a, per_call_us(naive, naive_probs))
                t_b = min(t_b, per_call_us(qp_osqp.solve, probs))
                t_c = min(t_c, per_call_us(qp_exact.solve, probs))
                t_e = min(t_e, per_call_us(floor, probs))
                for _ in range(3):
                    t_d = min(t_d, per_action_batch_us(qp_exact.solve_batch, an, A, b))
            # Same answers (sanity, not timing).
            x_o = np.stack([qp_osqp.solve(*p).action for p in batch[:50]])
            x_e = qp_exact.solve_batch(an[:50], A[:50], b[:50]).action
            agree = float(np.max(np.abs(x_o - x_e)))
            rows.append(
                {
                    "n_a": n,
                    "rows": m,
                    "naive_qpsolvers_us": t_a,
                    "osqp_workspace_us": t_b,
                    "exact_single_us": t_c,
                    "exact_batch1024_us": t_d,
                    "osqp_public_calls_us": t_e,
                    "speedup_b_vs_a": t_a / t_b,
                    "speedup_d_vs_a": t_a / t_d,
                    "speedup_e_vs_a": t_a / t_e,
                    "max_abs_diff_osqp_exact": agree,
                }
            )
    meta = {
        **run_meta("filter_speed", argv),
        "numpy": np.__version__,
        "qpsolvers": qpsolvers.__version__,
        "problems_per_case": args.problems,
        "batch": args.batch,
        "rounds": args.rounds,
    }
    result = {
        "meta": meta,
        "rows": rows,
        "worst_case": worst_case(args.worst, args.rounds),
        "compile": compile_cost(),
    }
    write_result(args.out / "filter_speed.json", result)
    print(section(result))
    return 0


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    head = [
        "n_a",
        "rows",
        "(a) naive qpsolvers [us]",
        "(b) OSQP workspace [us]",
        "(c) exact, one [us]",
        "(d) exact, batch 1024 [us/action]",
        "(e) OSQP update + solve alone [us]",
        "b vs a",
        "d vs a",
        "e vs a",
    ]
    rows = [
        [
            r["n_a"],
            r["rows"],
            f"{r['naive_qpsolvers_us']:.0f}",
            f"{r['osqp_workspace_us']:.1f}",
            f"{r['exact_single_us']:.1f}",
            f"{r['exact_batch1024_us']:.2f}",
            f"{r['osqp_public_calls_us']:.1f}",
            f"{r['speedup_b_vs_a']:.1f}x",
            f"{r['speedup_d_vs_a']:.0f}x",
            f"{r['speedup_e_vs_a']:.1f}x",
        ]
        for r in result["rows"]
    ]
    lines = []
    if "worst_case" in result:
        worst = [
            [
                r["n_a"],
                r["states"],
                f"{r['infeasible_share']:.2f}",
                f"{r['max_ms']:.1f}",
                f"{r['p99_ms']:.1f}",
                f"{r['median_ms']:.1f}",
            ]
            for r in result["worst_case"]
        ]
        c = result["compile"]
        lines += [
            "The worst case: whole filter calls at crowded states (8 vehicles "
            "ringing the ego, footprints, an unpredicted-acceleration bound), "
            "each its fastest call:",
            "",
            *table(
                ["n_a", "states", "QP infeasible", "slowest [ms]", "p99 [ms]",
                 "median [ms]"],
                worst,
            ),
            "",
            "The kernels' compile cost in a fresh process: the first filtered "
            "step and the first conflict, with an empty kernel cache (cold) "
            "and with the cache it left (warm); a `SubprocVecEnv`'s first "
            "vector step after that:",
            "",
            *table(
                ["", "import [s]", "first step [s]", "first conflict [s]"],
                [[run, f"{c[run + '_import_s']:.2f}", f"{c[run + '_first_step_s']:.2f}",
                  f"{c[run + '_first_conflict_s']:.2f}"] for run in ("cold", "warm")],
            ),
            "",
            f"`SubprocVecEnv` (2 workers, warm cache), first vector step: "
            f"{c['subproc_first_vector_step_s']:.2f} s.",
            "",
        ]  # fmt: skip
    return "\n".join(
        [
            f"`{result['meta']['command']}`: microseconds per filtered action, "
            "the five timed in interleaved rounds (best round kept); every "
            "problem has an unsafe nominal action, so every call solves a QP. "
            "(e) is the floor of any workspace on OSQP's public calls: `update` "
            "+ `solve` on a set-up workspace of the same pattern, nothing "
            "checked or converted.",
            "",
            *table(head, rows),
            "",
            *lines,
        ]
    )


if __name__ == "__main__":
    raise SystemExit(main())
