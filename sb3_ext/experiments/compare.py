"""Filtered vs unfiltered comparison: job list, local / Ray backends, resume.

Every (algorithm, training filter, seed) is one independent job that trains
once and evaluates one or more deployments (SAPORM: without and with the
wrapper). A finished job's result is written atomically to
``out/runs/<job>.json``; a rerun skips jobs whose JSON exists with the same
config digest, so an interrupted comparison resumes where it stopped.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError

from .config import EvalConfig, FilterSettings, TrainConfig, algo_spec, check_env_id
from .evaluate import METRICS
from .stats import mean_ci

__all__ = [
    "ROW_FIELDS",
    "WALL_TIME_FIELDS",
    "CompareConfig",
    "CompareResult",
    "Job",
    "aggregate",
    "build_jobs",
    "format_table",
    "run_compare",
    "run_job",
]

WALL_TIME_FIELDS = ("train_wall_time_s", "eval_wall_time_s")
#: Columns of ``results.csv`` (one row per (algo, filter, seed)).
ROW_FIELDS: tuple[str, ...] = (
    "algo",
    "filter",
    "train_filter",
    "seed",
    "env_id",
    "timesteps",
    *METRICS,
    "episodes",
    "steps",
    *WALL_TIME_FIELDS,
)


@dataclass(frozen=True)
class CompareConfig:
    """A whole comparison.

    Parameters
    ----------
    env_id : str
    algos : sequence of str
        Registry keys; each baseline is run unfiltered and filtered, SAPORM is
        trained once per seed and deployed unfiltered and filtered.
    seeds : sequence of int
        Training seeds (the evaluation seeds are shared, see :class:`EvalConfig`).
    timesteps : int
        Training steps per run.
    eval_config : EvalConfig
    env_kwargs : dict
    filter_settings : FilterSettings
    algo_kwargs : dict of str -> dict
        Per-algorithm constructor overrides, e.g. ``{"ppo": {"n_steps": 128}}``.
    policy_kwargs : dict
        Shared ``policy_kwargs`` (e.g. ``{"net_arch": [64, 64]}``).
    """

    env_id: str = "RampMerge-v0"
    algos: Sequence[str] = ("ppo", "sac", "trpo", "ppo-lag", "saporm")
    seeds: Sequence[int] = (0, 1, 2)
    timesteps: int = 10_000
    eval_config: EvalConfig = field(default_factory=EvalConfig)
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    filter_settings: FilterSettings = field(default_factory=FilterSettings)
    algo_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_env_id(self.env_id)
        algos = tuple(algo_spec(a).name for a in self.algos)
        if not algos:
            raise InvalidArgumentError("algos", "must name at least one algorithm")
        if len(set(algos)) != len(algos):
            raise InvalidArgumentError("algos", f"duplicates in {list(algos)}")
        object.__setattr__(self, "algos", algos)
        seeds = tuple(self.seeds)
        if not seeds or any(
            isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds
        ):
            raise InvalidArgumentError("seeds", f"must be ints >= 0, got {list(seeds)}")
        if len(set(seeds)) != len(seeds):
            raise InvalidArgumentError("seeds", f"duplicates in {list(seeds)}")
        object.__setattr__(self, "seeds", seeds)
        unknown = sorted(set(self.algo_kwargs) - set(algos))
        if unknown:
            raise InvalidArgumentError(
                "algo_kwargs", f"keys {unknown} are not among the algos {list(algos)}"
            )
        # Building one TrainConfig per algo validates timesteps and the mappings.
        for a in algos:
            self.train_config(a, filtered=False, seed=seeds[0])

    def train_config(self, algo: str, *, filtered: bool, seed: int) -> TrainConfig:
        return TrainConfig(
            algo=algo,
            env_id=self.env_id,
            filter=filtered,
            seed=seed,
            timesteps=self.timesteps,
            env_kwargs=dict(self.env_kwargs),
            filter_settings=self.filter_settings,
            algo_kwargs=dict(self.algo_kwargs.get(algo, {})),
            policy_kwargs=dict(self.policy_kwargs),
        )


@dataclass(frozen=True)
class Job:
    """One training run and its evaluations.

    Attributes
    ----------
    name : str
        File stem in ``out/runs``.
    train : TrainConfig
    eval_filters : tuple of bool
        Deployments to evaluate (``(False,)``, ``(True,)`` or ``(False, True)``).
    eval_config : EvalConfig
    """

    name: str
    train: TrainConfig
    eval_filters: tuple[bool, ...]
    eval_config: EvalConfig

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "train": self.train.to_dict(),
            "eval_filters": list(self.eval_filters),
            "eval_config": dataclasses.asdict(self.eval_config),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Job:
        return cls(
            name=str(d["name"]),
            train=TrainConfig.from_dict(d["train"]),
            eval_filters=tuple(bool(f) for f in d["eval_filters"]),
            eval_config=EvalConfig.from_dict(d["eval_config"]),
        )

    def digest(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def build_jobs(config: CompareConfig) -> list[Job]:
    """The job list of a comparison, in table order (algo, filter, seed)."""
    jobs = []
    for algo in config.algos:
        spec = algo_spec(algo)
        if spec.filter_in_training:
            for filtered in (False, True):
                tag = "filtered" if filtered else "unfiltered"
                for seed in config.seeds:
                    jobs.append(
                        Job(
                            f"{algo}_{tag}_s{seed}",
                            config.train_config(algo, filtered=filtered, seed=seed),
                            (filtered,),
                            config.eval_config,
                        )
                    )
        else:
            for seed in config.seeds:
                jobs.append(
                    Job(
                        f"{algo}_s{seed}",
                        config.train_config(algo, filtered=False, seed=seed),
                        (False, True),
                        config.eval_config,
                    )
                )
    return jobs


ProgressSink = Callable[[int, int], None] | str | None


def _progress_reporter(sink: ProgressSink) -> Callable[[int, int], None] | None:
    """A training progress callback: the sink itself, or one that writes
    ``{"steps": n, "total": t}`` to the file ``sink`` (read by the parent
    process while a worker trains)."""
    if sink is None or callable(sink):
        return sink
    path = Path(sink)
    broken: list[OSError] = []

    def _write(steps: int, total: int) -> None:
        # Progress is cosmetic: a job never fails over it. After the first
        # failed write the reporter goes quiet instead of retrying every call
        # (the parent then shows no progress for this job).
        if broken:
            return
        try:
            atomic_write(path, json.dumps({"steps": steps, "total": total}))
        except OSError as exc:
            broken.append(exc)

    return _write


def run_job(
    job_dict: Mapping[str, Any],
    tensorboard_dir: str | None = None,
    progress: ProgressSink = None,
) -> dict[str, Any]:
    """Train and evaluate one job; picklable entry point of every backend.

    Parameters
    ----------
    job_dict : dict
        :meth:`Job.to_dict` (plain data, so it crosses process / Ray borders).
    tensorboard_dir : str, optional
        Where the worker writes its tensorboard log.
    progress : callable(steps, total) or str, optional
        Training progress: called in this process, or (a path) written to that
        file for a parent process to read.

    Returns
    -------
    dict
        ``rows`` (one per deployment), ``traces`` per deployment tag,
        ``episodes`` (training log), ``model_zip_b64`` (the saved model) and the
        job's ``digest``.
    """
    from .evaluate import evaluate_agent
    from .train import _zip_bytes, single_thread, train

    job = Job.from_dict(job_dict)
    cfg = job.train
    with single_thread():
        res = train(
            cfg,
            None,
            tensorboard_log=tensorboard_dir,
            run_name=job.name,
            on_progress=_progress_reporter(progress),
        )
        model_b64 = base64.b64encode(_zip_bytes(res.model)).decode("ascii")
        rows: list[dict[str, Any]] = []
        traces: dict[str, list[dict[str, Any]]] = {}
        for filtered in job.eval_filters:
            ev = evaluate_agent(
                res.model,
                cfg.env_id,
                filtered=filtered,
                filter_settings=cfg.filter_settings,
                env_kwargs=cfg.env_kwargs,
                eval_config=job.eval_config,
            )
            row = {
                "algo": cfg.algo,
                "filter": filtered,
                "train_filter": cfg.train_filtered,
                "seed": cfg.seed,
                "env_id": cfg.env_id,
                "timesteps": cfg.timesteps,
                **{k: ev.metrics[k] for k in METRICS},
                "episodes": int(ev.metrics["episodes"]),
                "steps": int(ev.metrics["steps"]),
                "train_wall_time_s": res.wall_time_s,
                "eval_wall_time_s": ev.metrics["eval_wall_time_s"],
            }
            rows.append(row)
            traces["filtered" if filtered else "unfiltered"] = ev.traces
    return {
        "name": job.name,
        "digest": job.digest(),
        "job": job.to_dict(),
        "rows": rows,
        "traces": traces,
        "episodes": res.episodes,
        "model_zip_b64": model_b64,
    }


# ---------------------------------------------------------------------------
# Driver


@dataclass(frozen=True)
class CompareResult:
    """Output of :func:`run_compare`.

    Attributes
    ----------
    rows : pandas.DataFrame
        One row per (algo, filter, seed), columns :data:`ROW_FIELDS`.
    summary : pandas.DataFrame
        Mean and std over seeds per (algo, filter) (see :func:`aggregate`).
    table : str
        The markdown table of ``results.md``.
    computed : tuple of str
        Jobs run by this call (the others were resumed from ``out/runs``).
    paths : dict of str -> Path
        ``results.csv``, ``results.md`` and every plot written.
    """

    rows: Any
    summary: Any
    table: str
    computed: tuple[str, ...]
    paths: dict[str, Path]


def _check_writable(out: Path) -> None:
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out / "runs", prefix=".probe"):
            pass
    except OSError as exc:
        raise PermissionError(
            f"out: cannot write to {str(out)!r} ({exc.strerror})"
        ) from exc


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON ``null``):
    ``json.dumps`` would write ``NaN``, which is not JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        return json_safe(value.item())  # numpy scalars
    return value


def _nan_for_null(value: Any) -> Any:
    """Inverse of :func:`json_safe` for stored rows and traces: null -> NaN in
    numeric lists and metric fields (bools, ints and strings are kept)."""
    if value is None:
        return math.nan
    if isinstance(value, list):
        return [_nan_for_null(v) for v in value]
    return value


def _restore_result(stored: dict[str, Any]) -> dict[str, Any]:
    stored["rows"] = [
        {k: (math.nan if v is None else v) for k, v in row.items()}
        for row in stored.get("rows", [])
    ]
    for traces in stored.get("traces", {}).values():
        for tr in traces:
            for key, val in tr.items():
                if isinstance(val, list):
                    tr[key] = _nan_for_null(val)
    return stored


def dumps_json(value: Any, **kwargs: Any) -> str:
    """Strict JSON text of ``value`` (non-finite floats as null)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)


def _save_result(out: Path, result: dict[str, Any]) -> None:
    """Model and training log first, the JSON last: its presence marks the job done."""
    from .train import model_card, write_episodes_csv

    run_dir = out / "runs" / result["name"]
    run_dir.mkdir(parents=True, exist_ok=True)
    blob = base64.b64decode(result["model_zip_b64"])
    model = run_dir / "model.zip"
    atomic_write(model, blob)
    job = Job.from_dict(result["job"])
    card = model_card(job.train, blob)
    atomic_write(run_dir / "model.json", json.dumps(card, indent=2, sort_keys=True))
    write_episodes_csv(run_dir / "episodes.csv", result["episodes"])
    stored = {k: v for k, v in result.items() if k != "model_zip_b64"}
    stored["model"] = str(model.relative_to(out))
    atomic_write(out / "runs" / f"{result['name']}.json", dumps_json(stored))


def load_finished(out: Path, job: Job) -> dict[str, Any] | None:
    """The stored result of ``job`` if it finished with the same config, else None."""
    path = out / "runs" / f"{job.name}.json"
    if not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(stored, dict) or stored.get("digest") != job.digest():
        return None
    return _restore_result(stored)


def _progress_file(out: Path, name: str) -> Path:
    return out / "runs" / f".{name}.progress"


def _ignore_sigint() -> None:
    """Pool worker initializer: Ctrl-C goes to the parent, which stops the
    workers itself (otherwise every worker prints its own traceback)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_local(
    pending: list[Job],
    n_jobs: int,
    tb: str | None,
    on_done: Callable[[dict[str, Any]], None],
    out: Path | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> None:
    if n_jobs <= 1 or len(pending) <= 1:
        for job in pending:
            hook = None
            if on_progress is not None:
                name = job.name

                def hook(steps: int, total: int, name: str = name) -> None:
                    on_progress(name, steps, total)

            on_done(run_job(job.to_dict(), tb, hook))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    methods = mp.get_all_start_methods()
    # fork would copy the parent's torch thread pools and locks; spawn-like
    # starts give each job a clean interpreter.
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    workers = min(n_jobs, len(pending), os.cpu_count() or 1)
    track = on_progress is not None and out is not None
    files = (
        {job.name: _progress_file(out, job.name) for job in pending}
        if track and out is not None
        else {}
    )
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_ignore_sigint
    )
    seen: dict[str, tuple[int, int]] = {}
    try:
        futures = {
            pool.submit(
                run_job, job.to_dict(), tb, str(files[job.name]) if track else None
            )
            for job in pending
        }
        while futures:
            done, futures = wait(
                futures, timeout=0.5 if track else None, return_when=FIRST_COMPLETED
            )
            for fut in done:
                on_done(fut.result())
            if track and on_progress is not None:
                _poll_progress(files, seen, on_progress)
    except BaseException:
        # Interrupted (or a job failed): drop queued jobs and stop the running
        # ones now; finished jobs are already stored, a rerun resumes. The
        # process table must be read before shutdown(), which clears it.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(timeout=5)
        raise
    finally:
        for f in files.values():
            f.unlink(missing_ok=True)
    pool.shutdown(wait=True)


def _poll_progress(
    files: Mapping[str, Path],
    seen: dict[str, tuple[int, int]],
    on_progress: Callable[[str, int, int], None],
) -> None:
    for name, path in files.items():
        try:
            d = json.loads(path.read_text())
            state = (int(d["steps"]), int(d["total"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not started yet, or being replaced
        if seen.get(name) != state:
            seen[name] = state
            on_progress(name, *state)


def _run_ray(
    pending: list[Job],
    n_jobs: int,
    tb: str | None,
    address: str | None,
    on_done: Callable[[dict[str, Any]], None],
) -> None:
    try:
        import ray
    except ImportError as exc:
        raise InvalidArgumentError(
            "backend",
            "ray is not installed (pip install -c constraints.txt 'pcbf-sb3[ray]')",
        ) from exc
    started = False
    if not ray.is_initialized():
        env_vars = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": "ERROR",
            "configure_logging": True,
        }
        if address is None:
            # A local instance: workers see the driver's import path (so
            # "module:Env" ids defined next to the caller resolve).
            path = os.pathsep.join([os.getcwd(), *[p for p in sys.path if p]])
            env_vars["PYTHONPATH"] = path
            kwargs["num_cpus"] = max(1, n_jobs)
        else:
            kwargs["address"] = address
        ray.init(runtime_env={"env_vars": env_vars}, **kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_job)
        refs = [remote.remote(job.to_dict(), tb) for job in pending]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            on_done(ray.get(done[0]))
    finally:
        if started:
            ray.shutdown()


def run_compare(
    config: CompareConfig,
    out_dir: str | os.PathLike[str],
    *,
    jobs: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
    plots: bool = True,
    tensorboard: bool = True,
    on_job_done: Callable[[str, bool], None] | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> CompareResult:
    """Run (or resume) a comparison and write its results.

    Parameters
    ----------
    config : CompareConfig
    out_dir : path
        Receives ``runs/`` (per-job JSON, model, training log), ``tb/``,
        ``results.csv``, ``results.md`` and the PNG plots.
    jobs : int
        Parallel jobs (local: processes, bounded by the CPU count; ray: CPUs of
        the local instance). ``1`` runs in this process.
    backend : {"local", "ray"}
    ray_address : str, optional
        Address of an existing Ray cluster (``backend="ray"`` only); its workers
        need pcbf-sb3 installed. Without it a local Ray instance with ``jobs``
        CPUs is started (and shut down after). Either way results and models
        come back to this process, which writes ``out_dir``.
    plots : bool
        Also write the figures (see :mod:`sb3_ext.experiments.plots`).
    tensorboard : bool
        Write tensorboard logs to ``out_dir/tb``.
    on_job_done : callable(name, resumed), optional
        Called after each job is stored or found already finished.
    on_progress : callable(name, steps, total), optional
        Training progress of running jobs (local backend), about twice a
        second; from worker processes through ``out_dir/runs/.<job>.progress``.

    Returns
    -------
    CompareResult
    """
    if not isinstance(config, CompareConfig):
        raise TypeError(f"config: expected CompareConfig, got {type(config).__name__}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InvalidArgumentError("jobs", f"must be a positive integer, got {jobs!r}")
    if backend not in ("local", "ray"):
        raise InvalidArgumentError(
            "backend", f"must be 'local' or 'ray', got {backend!r}"
        )
    if ray_address is not None and backend != "ray":
        raise InvalidArgumentError("ray_address", "only valid with backend='ray'")
    out = Path(out_dir)
    _check_writable(out)
    all_jobs = build_jobs(config)
    results: dict[str, dict[str, Any]] = {}
    pending: list[Job] = []
    for job in all_jobs:
        stored = load_finished(out, job)
        if stored is None:
            pending.append(job)
        else:
            results[job.name] = stored
            if on_job_done is not None:
                on_job_done(job.name, True)
    computed: list[str] = []

    def _done(result: dict[str, Any]) -> None:
        _save_result(out, result)
        result = {k: v for k, v in result.items() if k != "model_zip_b64"}
        results[result["name"]] = result
        computed.append(result["name"])
        if on_job_done is not None:
            on_job_done(result["name"], False)

    tb = str((out / "tb").resolve()) if tensorboard else None
    if pending:
        if backend == "local":
            _run_local(pending, jobs, tb, _done, out, on_progress)
        else:
            _run_ray(pending, jobs, tb, ray_address, _done)

    import pandas as pd

    rows = [row for job in all_jobs for row in results[job.name]["rows"]]
    df = pd.DataFrame(rows, columns=list(ROW_FIELDS))
    summary = aggregate(df)
    table = format_table(summary, config)
    paths = {"results.csv": out / "results.csv", "results.md": out / "results.md"}
    atomic_write(paths["results.csv"], df.to_csv(index=False))
    atomic_write(paths["results.md"], _results_markdown(table, config))
    if plots:
        from .plots import compare_plots

        paths.update(compare_plots(out, config, all_jobs, results))
    return CompareResult(df, summary, table, tuple(computed), paths)


def aggregate(rows: Any) -> Any:
    """Mean, sample std (ddof=1; 0 for a single seed) and 95 % confidence
    half-width (Student t, :func:`~sb3_ext.experiments.stats.mean_ci`; NaN for a
    single seed) over seeds.

    NaN entries (``time_to_merge_s`` of a seed that never merged, filter rates
    of unfiltered runs) are skipped; ``<metric>_n`` counts the seeds used.

    Returns
    -------
    pandas.DataFrame
        Index (algo, filter); columns ``<metric>_mean``, ``<metric>_std``,
        ``<metric>_ci95``, ``<metric>_n`` for each metric and wall-time
        column, and ``seeds``.
    """
    import pandas as pd

    cols = [*METRICS, *WALL_TIME_FIELDS]
    out = []
    for (algo, filt), grp in rows.groupby(["algo", "filter"], sort=False):
        rec: dict[str, Any] = {"algo": algo, "filter": bool(filt), "seeds": len(grp)}
        for c in cols:
            vals = pd.to_numeric(grp[c], errors="coerce").dropna()
            rec[f"{c}_n"] = len(vals)
            rec[f"{c}_mean"] = float(vals.mean()) if len(vals) else math.nan
            rec[f"{c}_std"] = (
                float(vals.std(ddof=1))
                if len(vals) > 1
                else (0.0 if len(vals) else math.nan)
            )
            rec[f"{c}_ci95"] = mean_ci(vals)[1]
        out.append(rec)
    return pd.DataFrame(out).set_index(["algo", "filter"])


_TABLE_COLUMNS = (
    ("mean_return", "return", 2),
    ("collision_rate", "collision", 3),
    ("cost_rate", "cost rate", 3),
    ("min_distance", "min dist [m]", 2),
    ("success_rate", "merge success", 3),
    ("time_to_merge_s", "t merge [s]", 2),
    ("mean_speed", "speed [m/s]", 2),
    ("intervention_rate", "interventions", 3),
    ("qp_infeasible_rate", "QP infeasible", 3),
    ("train_wall_time_s", "train [s]", 1),
)


def format_table(summary: Any, config: CompareConfig | None = None) -> str:
    """Markdown table of :func:`aggregate`'s output: ``mean ± h`` per cell with
    ``h`` the 95 % confidence half-width over seeds (Student t), ``(n=k)`` when
    only k seeds have a value, ``n/a`` when none has."""
    header = ["algo", "filter", "seeds", *[c[1] for c in _TABLE_COLUMNS]]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * 3 + ["---:"] * len(_TABLE_COLUMNS)) + "|",
    ]
    for (algo, filt), rec in summary.iterrows():
        cells = [str(algo), "PCBF" if filt else "none", str(int(rec["seeds"]))]
        seeds = int(rec["seeds"])
        for key, _, digits in _TABLE_COLUMNS:
            m, s, n = rec[f"{key}_mean"], rec[f"{key}_ci95"], int(rec[f"{key}_n"])
            if math.isnan(m):
                cells.append("n/a")
                continue
            cell = f"{m:.{digits}f} ± {s:.{digits}f}" if n > 1 else f"{m:.{digits}f}"
            # e.g. time to merge when only some seeds merged at all
            cells.append(cell if n == seeds else f"{cell} (n={n})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _results_markdown(table: str, config: CompareConfig) -> str:
    ev = config.eval_config
    seeds = ", ".join(str(s) for s in config.seeds)
    notes = [
        f"# Comparison on {config.env_id}",
        "",
        f"- algorithms: {', '.join(config.algos)}; training seeds: {seeds}; "
        f"{config.timesteps} training steps per run",
        f"- evaluation: {ev.episodes} episodes per run, env seeds "
        f"{ev.seed_base}..{ev.seed_base + ev.episodes - 1} (shared by every run), "
        f"{'deterministic' if ev.deterministic else 'stochastic'} actions",
        f"- filter: PCBFWrapper {json.dumps(config.filter_settings.as_kwargs())}; "
        "'PCBF' rows of baselines were also trained through it, SAPORM is trained "
        "once per seed and deployed with and without it",
        "- cells: mean ± 95 % confidence half-width over seeds (Student t: "
        "t_{0.975, n-1} s / sqrt(n), about 2.5 std with 3 seeds); (n=k): only "
        "k seeds have a value (e.g. time to merge when some seeds never "
        "merged); n/a: no value (no merge, or no filter to intervene)",
        "",
        table,
        "",
    ]
    return "\n".join(notes)
