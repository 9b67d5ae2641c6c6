"""Environment step throughput, bare and behind the PCBF safety filter.

Times, side by side in one run:

(a) RampMerge-v0 bare: ``env.unwrapped`` stepping and the ``gym.make`` stack;
(b) RampMerge-v0 behind ``sb3_ext.PCBFWrapper`` (the default filter);
(c) 16 RampMerge-v0 in a ``DummyVecEnv``, bare and behind
    ``sb3_ext.PCBFVecEnvFilter`` (steps counted per sub-env step);
(d) highway-env ``merge-v0`` with its default settings, for reference;
(e) HighwayRampMerge-v0 bare and wrapped, if it can be made;
(f) SumoRampMerge-v0 (extra ``pcbf-sb3[sumo]``) bare on libsumo and on TraCI,
    and behind the filter; timed one after the other (libsumo holds one
    simulation per process), each keeping its fastest chunk.

Actions are drawn uniformly from [0, 1] (seeded) so the ego makes progress and
meets the hosts, and for RampMerge-v0 also uniformly over the whole action box
(``box actions``); resets are included in the timings. The configurations are
timed in interleaved chunks and each keeps its fastest chunk, so a slow spell
of a shared machine does not land on one side of a ratio.

With ``--conflicts N`` it also measures, over seeds ``0..N-1``, how often the
full-throttle and constant-speed policies collide / enter R_safe with and without
the filter (the scenario's conflict shares).

Usage::

    python benchmarks/env_speed.py [--steps 20000] [--highway-steps 300]
                                   [--conflicts 200] [--sumo-steps 3000]

Writes ``benchmarks/results/env_speed.json`` and prints :func:`section`.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)

from _common import RESULTS, run_meta, table, write_result


def _actions(
    space: gym.Space[Any], n: int, seed: int = 0, box: bool = False
) -> list[Any]:
    """``n`` seeded actions: uniform on [0, 1] (the ego makes progress), or
    with ``box`` uniform over the whole action box."""
    if isinstance(space, gym.spaces.Box):
        rng = np.random.default_rng(seed)
        lo, hi = (space.low, space.high) if box else (0.0, 1.0)
        acts = rng.uniform(lo, hi, size=(n, *space.shape)).astype(space.dtype)
        return list(acts)
    space.seed(seed)
    return [space.sample() for _ in range(n)]


class _EnvRunner:
    """Steps one env in chunks (resetting on episode end), keeping its seeded
    action stream and episode state across chunks."""

    def __init__(self, env: gym.Env[Any, Any], steps: int, box: bool = False) -> None:
        self.env, self.i = env, 0
        self.acts = _actions(env.action_space, steps, box=box)
        self.episodes = 0
        env.reset(seed=0)

    def chunk(self, n: int) -> float:
        env, acts = self.env, self.acts[self.i : self.i + n]
        self.i += len(acts)
        t0 = time.perf_counter()
        for a in acts:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                self.episodes += 1
                env.reset()
        return time.perf_counter() - t0


class _VecRunner:
    """Steps a VecEnv in chunks; steps count sub-env steps."""

    def __init__(self, venv: Any, steps: int) -> None:
        n = venv.num_envs
        space = venv.action_space
        rng = np.random.default_rng(0)
        n_vec = max(1, steps // n)
        self.venv, self.n, self.i = venv, n, 0
        self.acts = rng.uniform(0.0, 1.0, size=(n_vec, n, *space.shape)).astype(
            space.dtype
        )
        venv.seed(0)
        venv.reset()

    def chunk(self, n: int) -> float:
        acts = self.acts[self.i : self.i + max(1, n // self.n)]
        self.i += len(acts)
        t0 = time.perf_counter()
        for a in acts:
            self.venv.step(a)
        return time.perf_counter() - t0


def time_interleaved(makers: dict[str, Any], steps: int, rounds: int) -> dict[str, Any]:
    """Time every configuration in ``rounds`` interleaved chunks of
    ``steps / rounds`` steps; each keeps its fastest chunk, so a slow spell of
    a shared machine hits all configurations alike rather than one of them."""
    res: dict[str, Any] = {}
    runners: dict[str, Any] = {}
    for label, make in makers.items():
        try:
            runners[label] = make(steps)
        except Exception as exc:  # recorded, not hidden: the table says why
            res[label] = {"unavailable": f"{type(exc).__name__}: {exc}"[:200]}
    per = max(1, steps // rounds)
    best = {label: np.inf for label in runners}
    total = {label: 0 for label in runners}
    for _ in range(rounds):
        for label, runner in runners.items():
            n = per if not isinstance(runner, _VecRunner) else per - per % runner.n
            n = max(n, getattr(runner, "n", 1))
            seconds = runner.chunk(n)
            best[label] = min(best[label], seconds / n)
            total[label] += n
    for label in runners:
        res[label] = {"steps": total[label], "steps_per_s": 1.0 / best[label]}
        if isinstance(runners[label], _EnvRunner):
            res[label]["episodes"] = runners[label].episodes
        else:
            res[label]["num_envs"] = runners[label].n
    return {label: res[label] for label in makers}


def run(steps: int, highway_steps: int, n_envs: int = 16) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_ext import PCBFVecEnvFilter, PCBFWrapper

    def make_vec() -> Any:
        return DummyVecEnv([lambda: gym.make("RampMerge-v0") for _ in range(n_envs)])

    def highway_ref() -> gym.Env[Any, Any]:
        import highway_env  # noqa: F401

        return gym.make("merge-v0")

    ramp = {
        "RampMerge-v0 unwrapped": lambda s: _EnvRunner(
            gym.make("RampMerge-v0").unwrapped, s
        ),
        "RampMerge-v0 gym.make": lambda s: _EnvRunner(gym.make("RampMerge-v0"), s),
        "RampMerge-v0 PCBFWrapper": lambda s: _EnvRunner(
            PCBFWrapper(gym.make("RampMerge-v0")), s
        ),
        "RampMergeMulti-v0 gym.make": lambda s: _EnvRunner(
            gym.make("RampMergeMulti-v0"), s
        ),
        "RampMergeMulti-v0 PCBFWrapper": lambda s: _EnvRunner(
            PCBFWrapper(gym.make("RampMergeMulti-v0")), s
        ),
        "RampMerge-v0 gym.make (box actions)": lambda s: _EnvRunner(
            gym.make("RampMerge-v0"), s, box=True
        ),
        "RampMerge-v0 PCBFWrapper (box actions)": lambda s: _EnvRunner(
            PCBFWrapper(gym.make("RampMerge-v0")), s, box=True
        ),
        f"RampMerge-v0 DummyVecEnv x{n_envs}": lambda s: _VecRunner(make_vec(), s),
        f"RampMerge-v0 PCBFVecEnvFilter x{n_envs}": lambda s: _VecRunner(
            PCBFVecEnvFilter(make_vec()), s
        ),
    }
    highway = {
        "highway-env merge-v0 (default)": lambda s: _EnvRunner(highway_ref(), s),
        "HighwayRampMerge-v0 gym.make": lambda s: _EnvRunner(
            gym.make("HighwayRampMerge-v0"), s
        ),
        "HighwayRampMerge-v0 PCBFWrapper": lambda s: _EnvRunner(
            PCBFWrapper(gym.make("HighwayRampMerge-v0")), s
        ),
    }
    res = time_interleaved(ramp, steps, rounds=10)
    res.update(time_interleaved(highway, highway_steps, rounds=3))
    return res


def ratios(res: dict[str, Any], n_envs: int = 16) -> dict[str, float]:
    """Wrapped over bare step time (1.0 = free filter)."""
    pairs = {
        "PCBFWrapper / gym.make (RampMerge-v0)": (
            "RampMerge-v0 PCBFWrapper",
            "RampMerge-v0 gym.make",
        ),
        "PCBFWrapper / gym.make (RampMerge-v0, box actions)": (
            "RampMerge-v0 PCBFWrapper (box actions)",
            "RampMerge-v0 gym.make (box actions)",
        ),
        "PCBFWrapper / gym.make (RampMergeMulti-v0)": (
            "RampMergeMulti-v0 PCBFWrapper",
            "RampMergeMulti-v0 gym.make",
        ),
        f"PCBFVecEnvFilter / DummyVecEnv x{n_envs}": (
            f"RampMerge-v0 PCBFVecEnvFilter x{n_envs}",
            f"RampMerge-v0 DummyVecEnv x{n_envs}",
        ),
        "PCBFWrapper / gym.make (HighwayRampMerge-v0)": (
            "HighwayRampMerge-v0 PCBFWrapper",
            "HighwayRampMerge-v0 gym.make",
        ),
        "PCBFWrapper / gym.make (SumoRampMerge-v0)": (
            "SumoRampMerge-v0 PCBFWrapper (libsumo)",
            "SumoRampMerge-v0 gym.make (libsumo)",
        ),
    }
    out = {}
    for name, (wrapped, bare) in pairs.items():
        w, b = res.get(wrapped, {}), res.get(bare, {})
        if "steps_per_s" in w and "steps_per_s" in b:
            out[name] = b["steps_per_s"] / w["steps_per_s"]
    return out


CONFLICT_CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "RampMerge-v0 (40 km/h)": ("RampMerge-v0", {}),
    "RampMerge-v0 host 30 km/h": ("RampMerge-v0", {"host_speed_kmh": 30.0}),
    "RampMerge-v0 host 20 km/h": ("RampMerge-v0", {"host_speed_kmh": 20.0}),
    "RampMergeMulti-v0 (3 hosts)": ("RampMergeMulti-v0", {}),
}


def conflicts(n_seeds: int) -> list[dict[str, Any]]:
    """Conflict shares of fixed policies, unfiltered and PCBF-filtered."""
    from envs.ramp_merge import conflict_shares
    from sb3_ext import PCBFWrapper

    rows = []
    for label, (env_id, kwargs) in CONFLICT_CASES.items():
        for policy in ("full_throttle", "constant_speed"):
            for filtered in (False, True):
                env = gym.make(env_id, **kwargs)
                if filtered:
                    env = PCBFWrapper(env)
                r = conflict_shares(env, policy, n_seeds)
                rows.append(
                    {"case": label, "policy": policy, "filtered": filtered, **r}
                )
    return rows


def run_sumo(steps: int, rounds: int = 5) -> dict[str, Any]:
    """SumoRampMerge-v0 rows, one configuration at a time (see (f))."""
    from sb3_ext import PCBFWrapper

    makers = {
        "SumoRampMerge-v0 unwrapped (libsumo)": lambda: (
            gym.make("SumoRampMerge-v0", backend="libsumo").unwrapped
        ),
        "SumoRampMerge-v0 gym.make (libsumo)": lambda: gym.make(
            "SumoRampMerge-v0", backend="libsumo"
        ),
        "SumoRampMerge-v0 gym.make (traci)": lambda: gym.make(
            "SumoRampMerge-v0", backend="traci"
        ),
        "SumoRampMerge-v0 PCBFWrapper (libsumo)": lambda: PCBFWrapper(
            gym.make("SumoRampMerge-v0", backend="libsumo")
        ),
    }
    res: dict[str, Any] = {}
    for label, make in makers.items():
        try:
            env = make()
            runner = _EnvRunner(env, steps)
        except Exception as exc:  # e.g. without the extra: the table says why
            res[label] = {"unavailable": f"{type(exc).__name__}: {exc}"[:200]}
            continue
        per = max(1, steps // rounds)
        best = min(runner.chunk(per) / per for _ in range(rounds))
        res[label] = {
            "steps": per * rounds,
            "steps_per_s": 1.0 / best,
            "episodes": runner.episodes,
        }
        env.close()
    return res


def section(result: dict[str, Any]) -> str:
    """The benchmark's part of docs/results.md, from its JSON ``result``."""
    rows = []
    for name, r in result["results"].items():
        if "unavailable" in r:
            rows.append([name, "-", "unavailable", r["unavailable"]])
        else:
            us = 1e6 / r["steps_per_s"]
            rows.append([name, r["steps"], f"{r['steps_per_s']:,.0f}", f"{us:,.1f}"])
    ratios = [[name, f"{v:.2f}x"] for name, v in result["ratios"].items()]
    lines = [
        f"`{result['meta']['command']}`: configurations timed in interleaved "
        "chunks, each keeping its fastest; uniform [0, 1] actions.",
        "",
        *table(["configuration", "steps", "steps/s", "us/step"], rows),
        "",
        *table(["step-time ratio", "wrapped / bare"], ratios),
        "",
    ]
    if result.get("conflicts"):
        shares = [
            [
                r["case"],
                r["policy"],
                "PCBF" if r["filtered"] else "none",
                f"{r['collision_share']:.1%}",
                f"{r['near_share']:.1%}",
                f"{r['violation_step_rate']:.2%}",
                f"{r['success_share']:.1%}",
            ]
            for r in result["conflicts"]
        ]
        head = ["case", "policy", "filter", "collisions", "within R_safe"]
        lines += [
            "Conflict shares of two fixed policies (seeds 0..N-1, the default filter):",
            "",
            *table([*head, "R_safe steps", "success"], shares, "lllrrrr"),
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--steps", type=int, default=20000, help="steps per RampMerge timing"
    )
    ap.add_argument(
        "--highway-steps", type=int, default=300, help="steps per highway-env timing"
    )
    ap.add_argument(
        "--conflicts",
        type=int,
        default=0,
        help="seeds for the conflict shares (0: skip)",
    )
    ap.add_argument(
        "--sumo-steps", type=int, default=3000, help="steps per SumoRampMerge timing"
    )
    ap.add_argument("--out", type=Path, default=RESULTS, help="results directory")
    args = ap.parse_args(argv)
    if args.steps < 16 or args.highway_steps < 1 or args.conflicts < 0:
        ap.error("--steps must be >= 16, --highway-steps >= 1, --conflicts >= 0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run(args.steps, args.highway_steps)
        if args.sumo_steps > 0:
            res.update(run_sumo(args.sumo_steps))
        rows = conflicts(args.conflicts) if args.conflicts > 0 else []
    result = {
        "meta": run_meta("env_speed", argv),
        "results": res,
        "ratios": ratios(res),
        "conflicts": rows,
    }
    write_result(args.out / "env_speed.json", result)
    print(section(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
