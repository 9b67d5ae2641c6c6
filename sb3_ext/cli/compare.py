"""``pcbf compare | demo``: filtered vs unfiltered agents over seeds.

Heavy imports (torch, SB3) happen inside the command functions so that
``pcbf --help`` stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from . import CLIError
from .options import (
    add_filter_args,
    add_model_args,
    check_algo,
    check_env,
    check_out,
    filter_settings,
    json_option,
    net_arch,
    options,
    seeds,
)

__all__ = ["DEMO", "register"]

#: The ``pcbf demo`` preset: a small but real comparison on RampMerge-v0 that
#: finishes in about five minutes on two cores (see docs/results.md).
DEMO: dict[str, Any] = {
    "env_id": "RampMerge-v0",
    "algos": ("ppo", "saporm"),
    "seeds": (0, 1, 2),
    "timesteps": 60_000,
    "episodes": 10,
    "net_arch": (64, 64),
    "jobs": 2,
}


class _Progress:
    """Per-job progress of a running comparison, on stderr.

    On a terminal: a rich progress display (one bar per running job and one
    for the whole comparison). Otherwise one line per job start and finish and
    at most one line every ``every`` seconds per running job.
    """

    def __init__(self, total: int, quiet: bool, every: float = 30.0) -> None:
        self.total = total
        self.quiet = quiet
        self.every = every
        self.count = 0
        self.t0 = time.perf_counter()
        self._printed: dict[str, float] = {}
        self._finished: set[str] = set()
        self._live: Any = None
        self._tasks: dict[str, Any] = {}
        if not quiet and sys.stderr.isatty():
            self._start_live()

    def _start_live(self) -> None:
        try:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )
        except ImportError:  # pragma: no cover - rich comes with SB3[extra]
            return
        self._live = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=Console(file=sys.stderr),
            transient=True,
        )
        self._overall = self._live.add_task("jobs", total=self.total)

    def __enter__(self) -> _Progress:
        if self._live is not None:
            self._live.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.stop()

    def _line(self, text: str) -> None:
        if self._live is not None:
            self._live.console.print(text, highlight=False)
        elif not self.quiet:
            print(text, file=sys.stderr, flush=True)

    def step(self, name: str, steps: int, total: int) -> None:
        # a worker's last report can be read after its job was stored
        if self.quiet or name in self._finished:
            return
        if self._live is not None:
            if name not in self._tasks:
                self._tasks[name] = self._live.add_task(name, total=total)
            self._live.update(self._tasks[name], completed=steps)
            return
        now = time.perf_counter()
        last = self._printed.get(name)
        if last is None or (now - last >= self.every and steps < total):
            self._printed[name] = now
            verb = "training" if last is None else "at"
            self._line(f"{name}: {verb} {steps}/{total} steps")

    def done(self, name: str, resumed: bool) -> None:
        self.count += 1
        self._finished.add(name)
        if self._live is not None:
            task = self._tasks.pop(name, None)
            if task is not None:
                self._live.remove_task(task)
            self._live.update(self._overall, completed=self.count)
        what = (
            "resumed" if resumed else f"done at {time.perf_counter() - self.t0:.0f} s"
        )
        self._line(f"[{self.count}/{self.total}] {name} {what}")


def _compare_config(
    *,
    env_id: str,
    algos: tuple[str, ...],
    seeds: tuple[int, ...],
    timesteps: int,
    episodes: int,
    filter_settings: Any,
    env_kwargs: dict[str, Any],
    algo_kwargs: dict[str, Any],
    policy_kwargs: dict[str, Any],
) -> Any:
    from sb3_ext.experiments.compare import CompareConfig
    from sb3_ext.experiments.config import EvalConfig

    with options(algo="--algos"):
        return CompareConfig(
            env_id=env_id,
            algos=algos,
            seeds=seeds,
            timesteps=timesteps,
            eval_config=EvalConfig(episodes=episodes),
            env_kwargs=env_kwargs,
            filter_settings=filter_settings,
            algo_kwargs=algo_kwargs,
            policy_kwargs=policy_kwargs,
        )


def _run_compare(
    config: Any,
    *,
    out: Path,
    jobs: int,
    backend: str,
    ray_address: str | None,
    plots: bool,
    quiet: bool,
) -> Any:
    from sb3_ext.experiments.compare import build_jobs, run_compare

    with _Progress(len(build_jobs(config)), quiet) as progress, options():
        return run_compare(
            config,
            out,
            jobs=jobs,
            backend=backend,
            ray_address=ray_address,
            plots=plots,
            on_job_done=progress.done,
            on_progress=progress.step,
        )


def _check_jobs(jobs: int | None) -> None:
    if jobs is not None:
        from pcbf_filter.validation import int_at_least

        with options():
            int_at_least("jobs", jobs, 1)


def _cmd_compare(args: argparse.Namespace) -> int:
    env_id = check_env(args.env)
    algos = tuple(check_algo(a, "--algos") for a in args.algos.split(",") if a.strip())
    if not algos:
        raise CLIError("--algos: name at least one algorithm")
    if args.ray_address and args.backend != "ray":
        raise CLIError("--ray-address: only valid with --backend ray")
    _check_jobs(args.jobs)
    with options():
        settings = filter_settings(args)
    config = _compare_config(
        env_id=env_id,
        algos=algos,
        seeds=seeds(args.seeds),
        timesteps=args.timesteps,
        episodes=args.episodes,
        filter_settings=settings,
        env_kwargs=json_option("--env-kwargs", args.env_kwargs),
        algo_kwargs=json_option("--algo-kwargs", args.algo_kwargs),
        policy_kwargs=net_arch(args.net_arch),
    )
    out = check_out(Path(args.out))  # only once every option is valid
    t0 = time.perf_counter()
    res = _run_compare(
        config,
        out=out,
        jobs=args.jobs or (os.cpu_count() or 1),
        backend=args.backend,
        ray_address=args.ray_address,
        plots=not args.no_plots,
        quiet=args.quiet,
    )
    print(res.table)
    if not args.quiet:
        print(
            f"\n{len(res.rows)} rows -> {out / 'results.csv'}, {out / 'results.md'}; "
            f"{sum(p.suffix == '.png' for p in res.paths.values())} plots; "
            f"wall time {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from sb3_ext.experiments.config import FilterSettings

    _check_jobs(args.jobs)
    config = _compare_config(
        env_id=DEMO["env_id"],
        algos=DEMO["algos"],
        seeds=DEMO["seeds"],
        timesteps=DEMO["timesteps"],
        episodes=DEMO["episodes"],
        filter_settings=FilterSettings(),
        env_kwargs={},
        algo_kwargs={},
        policy_kwargs={"net_arch": list(DEMO["net_arch"])},
    )
    out = check_out(Path(args.out))
    t0 = time.perf_counter()
    res = _run_compare(
        config,
        out=out,
        jobs=args.jobs or DEMO["jobs"],
        backend="local",
        ray_address=None,
        plots=True,
        quiet=args.quiet,
    )
    wall = time.perf_counter() - t0
    print(
        f"pcbf demo: {', '.join(DEMO['algos'])} on {DEMO['env_id']}, seeds "
        f"{list(DEMO['seeds'])}, {DEMO['timesteps']} training steps per run, "
        f"{DEMO['episodes']} evaluation episodes (env seeds 10000..."
        f"{10_000 + DEMO['episodes'] - 1}); wall time {wall:.0f} s\n"
    )
    print(res.table)
    print(f"\nresults: {out / 'results.csv'}, {out / 'results.md'}, plots in {out}")
    return 0


def _register_compare(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "compare", help="filtered vs unfiltered baselines and SAPORM over seeds"
    )
    p.add_argument("--env", default="RampMerge-v0")
    p.add_argument("--algos", default="ppo,sac,trpo,saporm")
    p.add_argument("--seeds", default="3", help="count N (seeds 0..N-1) or list a,b,c")
    p.add_argument("--timesteps", type=int, default=10_000)
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    p.add_argument("--out", default="out/compare")
    p.add_argument("--jobs", type=int, help="parallel jobs (default: CPU count)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", help="existing Ray cluster (--backend ray)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    p.add_argument(
        "--algo-kwargs", help='JSON per algo, e.g. {"ppo": {"n_steps": 256}}'
    )
    add_model_args(p)
    add_filter_args(p)
    p.set_defaults(func=_cmd_compare)


def _register_demo(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo", help="a small real compare on RampMerge-v0 (minutes on 2 cores)"
    )
    p.add_argument("--out", default="out/demo")
    p.add_argument("--jobs", type=int, help=f"parallel jobs (default {DEMO['jobs']})")
    p.add_argument("--quiet", action="store_true", help="no per-job progress lines")
    p.set_defaults(func=_cmd_demo)


def register(subparsers: Any) -> None:
    """Add ``compare`` and ``demo`` to the ``pcbf`` parser."""
    _register_compare(subparsers)
    _register_demo(subparsers)
