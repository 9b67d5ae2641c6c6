"""Filtered vs unfiltered comparison: :func:`run_compare`, the driver.

Every (algorithm, training filter, seed) is one independent job
(:mod:`.jobs`) that trains once and evaluates one or more deployments
(SAPORM: without and with the wrapper), run here, in a process pool or on Ray
(:mod:`.backends`). A finished job's result is stored atomically in
``out/runs`` (:mod:`.store`); a rerun skips jobs stored with the same config
digest, so an interrupted comparison resumes where it stopped. The rows are
then aggregated over seeds into ``results.csv`` / ``results.md``
(:mod:`.tables`) and drawn (:mod:`.plots`).

The names of those modules used through this one are re-exported.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import choice, instance, int_at_least

from .backends import run_local, run_ray
from .jobs import (
    ROW_FIELDS,
    WALL_TIME_FIELDS,
    CompareConfig,
    Job,
    build_jobs,
    run_job,
)
from .store import dumps_json, json_safe, load_finished, save_result
from .tables import aggregate, format_table, results_markdown

__all__ = [
    "ROW_FIELDS",
    "WALL_TIME_FIELDS",
    "CompareConfig",
    "CompareResult",
    "Job",
    "aggregate",
    "build_jobs",
    "dumps_json",
    "format_table",
    "json_safe",
    "load_finished",
    "run_compare",
    "run_job",
]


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


def _writable(out: Path) -> Path:
    """``out`` with its ``runs/`` folder created, checked writable."""
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out / "runs", prefix=".probe"):
            pass
    except OSError as exc:
        raise PermissionError(
            f"out: cannot write to {str(out)!r} ({exc.strerror})"
        ) from exc
    return out


def _check_run_options(
    config: CompareConfig, jobs: int, backend: str, ray_address: str | None
) -> None:
    instance("config", config, CompareConfig, "a CompareConfig")
    int_at_least("jobs", jobs, 1)
    choice("backend", backend, ("local", "ray"))
    if ray_address is not None and backend != "ray":
        raise InvalidArgumentError("ray_address", "only valid with backend='ray'")


def _write_results(
    out: Path,
    config: CompareConfig,
    all_jobs: list[Job],
    results: dict[str, dict[str, Any]],
    plots: bool,
) -> tuple[Any, Any, str, dict[str, Path]]:
    """``results.csv``, ``results.md`` and (``plots``) the figures of the
    finished ``results``; returns the rows, their summary, the table and the
    paths written."""
    import pandas as pd

    rows = [row for job in all_jobs for row in results[job.name]["rows"]]
    df = pd.DataFrame(rows, columns=list(ROW_FIELDS))
    summary = aggregate(df)
    table = format_table(summary)
    paths = {"results.csv": out / "results.csv", "results.md": out / "results.md"}
    atomic_write(paths["results.csv"], df.to_csv(index=False))
    atomic_write(paths["results.md"], results_markdown(table, config))
    if plots:
        from .plots import compare_plots

        paths.update(compare_plots(out, config, all_jobs, results))
    return df, summary, table, paths


def _resumed(
    out: Path, all_jobs: list[Job], on_job_done: Callable[[str, bool], None] | None
) -> tuple[dict[str, dict[str, Any]], list[Job]]:
    """The jobs stored in ``out/runs`` with the same config (by name) and the
    pending others; ``on_job_done(name, True)`` for each stored one."""
    results: dict[str, dict[str, Any]] = {}
    pending: list[Job] = []
    for job in all_jobs:
        stored = load_finished(out, job)
        if stored is None:
            pending.append(job)
            continue
        results[job.name] = stored
        if on_job_done is not None:
            on_job_done(job.name, True)
    return results, pending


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

    1. Check the options and that ``out_dir`` is writable.
    2. Take the jobs stored with the same config from ``out_dir/runs``.
    3. Run the others on ``backend``, storing each as it finishes.
    4. Write the tables and (``plots``) the figures.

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
        An existing Ray cluster (``backend="ray"`` only; its workers need
        pcbf-sb3 installed); without it a local instance of ``jobs`` CPUs is
        started and shut down. Results come back to this process either way.
    plots, tensorboard : bool
        Also write the figures (:mod:`sb3_ext.experiments.plots`), the
        tensorboard logs (``out_dir/tb``).
    on_job_done : callable(name, resumed), optional
        Called after each job is stored or found already finished.
    on_progress : callable(name, steps, total), optional
        Training progress of running jobs (local backend), about twice a
        second; from worker processes through ``out_dir/runs/.<job>.progress``.
    """
    _check_run_options(config, jobs, backend, ray_address)
    out = _writable(Path(out_dir))
    all_jobs = build_jobs(config)
    results, pending = _resumed(out, all_jobs, on_job_done)
    computed: list[str] = []

    def _done(result: dict[str, Any]) -> None:
        save_result(out, result)
        result = {k: v for k, v in result.items() if k != "model_zip_b64"}
        results[result["name"]] = result
        computed.append(result["name"])
        if on_job_done is not None:
            on_job_done(result["name"], False)

    tb = str((out / "tb").resolve()) if tensorboard else None
    if pending and backend == "local":
        run_local(run_job, pending, jobs, tb, _done, out, on_progress)
    elif pending:
        run_ray(run_job, pending, jobs, tb, ray_address, _done)
    df, summary, table, paths = _write_results(out, config, all_jobs, results, plots)
    return CompareResult(df, summary, table, tuple(computed), paths)
