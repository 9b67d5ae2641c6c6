"""``pcbf train | evaluate | compare | demo``.

Heavy imports (torch, SB3) happen inside the command functions so that
``pcbf --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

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


def _error(message: str) -> Exception:
    from sb3_ext.cli import CLIError

    return CLIError(message)


#: Library argument names -> the option that sets them.
_FLAGS = {
    "algo": "--algo",
    "algos": "--algos",
    "env": "--env",
    "seed": "--seed",
    "seeds": "--seeds",
    "timesteps": "--timesteps",
    "episodes": "--episodes",
    "seed_base": "--seed-base",
    "algo_kwargs": "--algo-kwargs",
    "start_states": "--start-states",
    "env_kwargs": "--env-kwargs",
    "policy_kwargs": "--net-arch",
    "checkpoint_every": "--checkpoint-every",
    "resume": "--resume",
    "model": "MODEL",
    "alpha": "--alpha",
    "alpha1": "--alpha1",
    "alpha2": "--alpha2",
    "eta": "--eta",
    "dt": "--filter-dt",
    "r_safe": "--r-safe",
    "order": "--filter-order",
    "lookahead": "--lookahead",
}


@contextlib.contextmanager
def _options(**rename: str) -> Any:
    """Turn a library's InvalidArgumentError into a CLIError naming the option
    (``rename`` overrides :data:`_FLAGS`, e.g. ``algo="--algos"``)."""
    from pcbf_filter.errors import InvalidArgumentError

    try:
        yield
    except InvalidArgumentError as exc:
        flag = rename.get(exc.argument) or _FLAGS.get(exc.argument, exc.argument)
        text = str(exc)
        prefix = f"{exc.argument}: "
        text = text[len(prefix) :] if text.startswith(prefix) else text
        raise _error(f"{flag}: {text}") from exc


def _json_option(name: str, text: str | None) -> dict[str, Any]:
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _error(f"{name}: not valid JSON ({exc.msg} at char {exc.pos})") from exc
    if not isinstance(value, dict):
        raise _error(f"{name}: expected a JSON object, got {type(value).__name__}")
    return value


def _net_arch(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as exc:
        raise _error(
            f"--net-arch: expected comma-separated ints, got {text!r}"
        ) from exc
    if not sizes or any(s <= 0 for s in sizes):
        raise _error(f"--net-arch: expected positive layer sizes, got {text!r}")
    return {"net_arch": sizes}


def _seeds(text: str) -> tuple[int, ...]:
    try:
        if "," in text:
            seeds = tuple(int(s) for s in text.split(",") if s.strip())
        else:
            n = int(text)
            if n <= 0:
                raise _error(f"--seeds: expected a positive count, got {text!r}")
            seeds = tuple(range(n))
    except ValueError as exc:
        raise _error(
            f"--seeds: expected a count N or a list a,b,c; got {text!r}"
        ) from exc
    return seeds


def _filter_settings(args: argparse.Namespace, base: Any = None) -> Any:
    """Filter settings from the options; unset options keep ``base``'s values
    (the defaults, or what a saved model was trained with)."""
    import dataclasses

    from sb3_ext.experiments.config import FilterSettings

    chosen = {
        key: value
        for key, value in (
            ("alpha", args.alpha),
            ("eta", args.eta),
            ("dt", args.filter_dt),
            ("r_safe", args.r_safe),
            ("order", args.filter_order),
            ("alpha1", args.alpha1),
            ("alpha2", args.alpha2),
            ("lookahead", args.lookahead),
        )
        if value is not None
    }
    return dataclasses.replace(base or FilterSettings(), **chosen)


def describe_filter(settings: Any) -> str:
    """One line naming the filter's form and parameters."""
    s = settings
    rows = (
        f"order-1 rows (alpha={s.alpha:g}, dt={s.dt:g})"
        if s.order == 1
        else f"order-2 rows (alpha1={s.alpha1:g}, alpha2={s.alpha2:g})"
    )
    return f"PCBF ({rows}, eta={s.eta:g}, look-ahead {s.lookahead})"


def _add_filter_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "PCBF filter (pcbf_filter.FilterConfig; the paper's: --filter-order 1 "
        "--lookahead off)"
    )
    g.add_argument(
        "--filter-order", type=int, choices=(1, 2), help="barrier order (default 2)"
    )
    g.add_argument(
        "--lookahead",
        choices=("off", "fallback", "guard"),
        help="look-ahead backup check (default guard)",
    )
    g.add_argument("--alpha", type=float, help="order-1 CBF gain [1/s] (default 0.75)")
    g.add_argument("--alpha1", type=float, help="order-2 gain [1/s] (default 6)")
    g.add_argument("--alpha2", type=float, help="order-2 gain [1/s] (default 6)")
    g.add_argument("--eta", type=float, help="confidence level (default 0.99)")
    g.add_argument(
        "--filter-dt", type=float, help="order-1 time unit dt [s] (default 0.01)"
    )
    g.add_argument("--r-safe", type=float, help="R_safe [m] (default 8)")


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net-arch", help="hidden layer sizes, e.g. 64,64")
    p.add_argument("--env-kwargs", help="JSON object of gym.make keywords")


def _check_json_path(text: str | None) -> Path | None:
    """``--json FILE``: create its folder now, so a bad path fails before the
    evaluation rather than after it."""
    if text is None:
        return None
    path = Path(text)
    if path.is_dir():
        raise _error(f"--json: {text!r} is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _error(f"--json: cannot write to {text!r} ({exc.strerror})") from exc
    return path


def _check_out(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".pcbf_write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise _error(f"--out: cannot write to {str(path)!r} ({exc.strerror})") from exc
    return path


def _check_env(env_id: str) -> str:
    from sb3_ext.experiments.config import check_env_id

    try:
        return check_env_id(env_id)
    except ValueError as exc:
        raise _error(f"--env: {exc}".replace("--env: env: ", "--env: ")) from exc


def _check_algo(name: str, flag: str = "--algo") -> str:
    from sb3_ext.experiments.config import algo_spec

    with _options(algo=flag):
        return algo_spec(name).name


# ---------------------------------------------------------------------------
# train


def _preset_config(
    args: argparse.Namespace,
    algo: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    algo_kwargs: dict[str, Any],
) -> Any:
    """``--preset NAME``: the preset's run, explicit options on top."""
    import dataclasses

    from sb3_ext.presets import preset

    with _options(preset="--preset", algo="--algo", host_speed_kmh="--env-kwargs"):
        p = preset(
            args.preset,
            env_id,
            host_speed_kmh=float(env_kwargs.get("host_speed_kmh", 40.0)),
        )
        base = p.train_config(
            algo, seed=args.seed, timesteps=args.timesteps, filter=args.filter
        )
    if args.timesteps % p.rollout_steps:
        raise _error(
            f"--timesteps: the {args.preset!r} preset updates every "
            f"{p.rollout_steps} steps; give a multiple of it, got {args.timesteps}"
        )
    return dataclasses.replace(
        base,
        env_kwargs={**base.env_kwargs, **env_kwargs},
        algo_kwargs={**base.algo_kwargs, **algo_kwargs},
        policy_kwargs=_net_arch(args.net_arch) or base.policy_kwargs,
        filter_settings=_filter_settings(args, base.filter_settings),
        preset=p.name,
    )


def _cmd_train(args: argparse.Namespace) -> int:
    algo = _check_algo(args.algo)
    env_id = _check_env(args.env)
    from sb3_ext.experiments.config import TrainConfig
    from sb3_ext.experiments.train import train

    # Every option is checked before --out is created: a rejected command
    # leaves nothing behind.
    with _options():
        env_kwargs = _json_option("--env-kwargs", args.env_kwargs)
        algo_kwargs = _json_option("--algo-kwargs", args.algo_kwargs)
        if args.preset is None:
            cfg = TrainConfig(
                algo=algo,
                env_id=env_id,
                filter=args.filter,
                seed=args.seed,
                timesteps=args.timesteps,
                env_kwargs=env_kwargs,
                filter_settings=_filter_settings(args),
                algo_kwargs=algo_kwargs,
                policy_kwargs=_net_arch(args.net_arch),
                start_states=(
                    None
                    if args.start_states is None
                    else _json_option("--start-states", args.start_states)
                ),
            )
        else:
            if args.start_states is not None:
                raise _error("--start-states: a --preset brings its own start states")
            cfg = _preset_config(args, algo, env_id, env_kwargs, algo_kwargs)
    if args.checkpoint_every is not None and args.checkpoint_every <= 0:
        raise _error(f"--checkpoint-every: must be >= 1, got {args.checkpoint_every}")
    out = _check_out(
        Path(
            args.out
            or f"runs/{algo}_{'filtered' if args.filter else 'unfiltered'}_s{args.seed}"
        )
    )
    with _options():
        res = train(
            cfg,
            out,
            progress=args.progress,
            tensorboard_log=None if args.no_tensorboard else out / "tb",
            verbose=args.verbose,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
        )
    if args.filter and not cfg.train_filtered:
        print(
            f"note: {algo} builds the CBF rows itself and trains without the wrapper; "
            "`pcbf evaluate MODEL` deploys it through the filter (model.json says "
            "--filter)"
        )
    resumed = f", resumed at {res.resumed_from}" if res.resumed_from else ""
    print(
        f"trained {algo} on {env_id} ({'PCBF' if cfg.train_filtered else 'no filter'}, "
        f"seed {cfg.seed}, {cfg.timesteps} steps{resumed}, {res.wall_time_s:.1f} s, "
        f"{len(res.episodes)} episodes) -> {res.model_path}"
    )
    return 0


# ---------------------------------------------------------------------------
# evaluate


def _cmd_evaluate(args: argparse.Namespace) -> int:
    model_path = Path(args.model)
    if model_path.is_dir():
        raise _error(f"MODEL: {args.model!r} is a directory, not a model.zip")
    if not model_path.is_file() and not model_path.with_suffix(".zip").is_file():
        raise FileNotFoundError(f"MODEL: no such file {args.model!r}")
    if args.algo is not None:
        _check_algo(args.algo)
    if args.env is not None:
        _check_env(args.env)
    env_kwargs_opt = _json_option("--env-kwargs", args.env_kwargs)
    with _options():
        from sb3_ext.experiments.config import EvalConfig

        eval_config = EvalConfig(
            episodes=args.episodes,
            seed_base=args.seed_base,
            deterministic=not args.stochastic,
        )
        _filter_settings(args)  # options checked before the model is loaded
    json_path = _check_json_path(args.json)
    from sb3_ext.experiments.compare import dumps_json
    from sb3_ext.experiments.evaluate import METRIC_DESCRIPTIONS, evaluate_agent
    from sb3_ext.experiments.train import load_model

    with _options():
        model, saved = load_model(model_path, args.algo)
    env_id = args.env or (saved.env_id if saved is not None else "RampMerge-v0")
    _check_env(env_id)
    env_kwargs = env_kwargs_opt
    if args.env_kwargs is None and saved is not None and env_id == saved.env_id:
        env_kwargs = dict(saved.env_kwargs)
    with _options():
        settings = _filter_settings(
            args, saved.filter_settings if saved is not None else None
        )
    # Deploy as trained (model.json's --filter) unless --filter/--no-filter.
    filtered = args.filter if args.filter is not None else bool(saved and saved.filter)
    with _single_thread():
        ev = evaluate_agent(
            model,
            env_id,
            filtered=filtered,
            filter_settings=settings,
            env_kwargs=env_kwargs,
            eval_config=eval_config,
        )
    deployment = describe_filter(settings) if filtered else "no filter"
    lines = [
        f"{model_path} on {env_id}, {deployment}, "
        f"{args.episodes} episodes (env seeds {args.seed_base}..."
        f"{args.seed_base + args.episodes - 1}"
        f"{', sampled actions' if args.stochastic else ''})",
        "",
        "| metric | value | meaning |",
        "|---|---:|---|",
    ]
    for key, meaning in METRIC_DESCRIPTIONS.items():
        v = ev.metrics[key]
        lines.append(f"| {key} | {'n/a' if v != v else f'{v:.4g}'} | {meaning} |")
    print("\n".join(lines))
    if json_path is not None:
        from envs._io import atomic_write

        record = {**ev.metrics, "filtered": filtered, "env_id": env_id}
        atomic_write(json_path, dumps_json(record, indent=2) + "\n")
    return 0


def _single_thread() -> Any:
    from sb3_ext.experiments.train import single_thread

    return single_thread()


# ---------------------------------------------------------------------------
# compare / demo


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
            self._overall = self._live.add_task("jobs", total=total)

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

    with _options(algo="--algos"):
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

    with _Progress(len(build_jobs(config)), quiet) as progress, _options():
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


def _cmd_compare(args: argparse.Namespace) -> int:
    env_id = _check_env(args.env)
    algos = tuple(_check_algo(a, "--algos") for a in args.algos.split(",") if a.strip())
    if not algos:
        raise _error("--algos: name at least one algorithm")
    if args.ray_address and args.backend != "ray":
        raise _error("--ray-address: only valid with --backend ray")
    if args.jobs is not None and args.jobs < 1:
        raise _error(f"--jobs: must be >= 1, got {args.jobs}")
    with _options():
        filter_settings = _filter_settings(args)
    config = _compare_config(
        env_id=env_id,
        algos=algos,
        seeds=_seeds(args.seeds),
        timesteps=args.timesteps,
        episodes=args.episodes,
        filter_settings=filter_settings,
        env_kwargs=_json_option("--env-kwargs", args.env_kwargs),
        algo_kwargs=_json_option("--algo-kwargs", args.algo_kwargs),
        policy_kwargs=_net_arch(args.net_arch),
    )
    out = _check_out(Path(args.out))  # only once every option is valid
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

    if args.jobs is not None and args.jobs < 1:
        raise _error(f"--jobs: must be >= 1, got {args.jobs}")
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
    out = _check_out(Path(args.out))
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


# ---------------------------------------------------------------------------


def register(subparsers: Any) -> None:
    """Add ``train``, ``evaluate``, ``compare`` and ``demo`` to the ``pcbf`` parser."""
    p = subparsers.add_parser("train", help="train one agent (optionally through PCBF)")
    p.add_argument("--algo", required=True, help="ppo, a2c, sac, td3, trpo or saporm")
    p.add_argument("--env", default="RampMerge-v0")
    p.add_argument("--filter", action="store_true", help="train through PCBFWrapper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=10_000)
    p.add_argument("--out", help="output folder (default runs/<algo>_<filter>_s<seed>)")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--algo-kwargs", help="JSON object of constructor overrides")
    p.add_argument(
        "--preset",
        help="training protocol: 'paper' = app. C (100 x 20-step rollouts from "
        "saved-state starts, 256-256/256 nets, alpha 0.75, eta 0.99, dt 0.01, "
        "R_safe 8 m, 35 km/h; host speed from --env-kwargs host_speed_kmh, "
        "default 40); explicit options override it (docs/saporm.md)",
    )
    p.add_argument(
        "--start-states",
        help="JSON object of StartStateSampler keywords: whole training episodes "
        'start from its mixture, e.g. {"p_reset": 0.8, "p_saved": 0.1} '
        "(RampMerge family; evaluation keeps the ordinary reset)",
    )
    p.add_argument("--verbose", type=int, default=0, help="SB3 verbosity")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        metavar="N",
        help="save a resumable checkpoint to OUT/checkpoints every N steps",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint in OUT (same options)",
    )
    _add_model_args(p)
    _add_filter_args(p)
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser("evaluate", help="metrics table of a saved model")
    p.add_argument("model", metavar="MODEL", help="model.zip written by pcbf train")
    p.add_argument("--env", help="env id (default: the one it was trained on)")
    p.add_argument("--algo", help="algorithm (default: read from model.json)")
    p.add_argument(
        "--filter",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="deploy through PCBFWrapper, or not (default: as trained, model.json)",
    )
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed-base", type=int, default=10_000, help="episode i: seed+i")
    p.add_argument("--env-kwargs", help="JSON object of gym.make keywords")
    p.add_argument("--json", help="also write the metrics to this JSON file")
    p.add_argument(
        "--stochastic",
        action="store_true",
        help="sample the policy's actions (seeded per episode) instead of "
        "its deterministic action",
    )
    _add_filter_args(p)
    p.set_defaults(func=_cmd_evaluate)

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
    _add_model_args(p)
    _add_filter_args(p)
    p.set_defaults(func=_cmd_compare)

    p = subparsers.add_parser(
        "demo", help="a small real compare on RampMerge-v0 (~5 min on 2 cores)"
    )
    p.add_argument("--out", default="out/demo")
    p.add_argument("--jobs", type=int, help=f"parallel jobs (default {DEMO['jobs']})")
    p.add_argument("--quiet", action="store_true", help="no per-job progress lines")
    p.set_defaults(func=_cmd_demo)
