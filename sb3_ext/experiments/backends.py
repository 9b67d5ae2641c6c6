"""Where a comparison's jobs run: this process, a process pool, or Ray.

Each backend calls ``run(job_dict, tensorboard_dir, progress)`` (a picklable
function, :func:`sb3_ext.experiments.jobs.run_job`) once per pending job and
hands every result to ``on_done`` in this process as it arrives.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pcbf_filter.errors import InvalidArgumentError

from .jobs import Job

__all__ = ["progress_file", "run_local", "run_ray"]

RunJob = Callable[..., dict[str, Any]]


def progress_file(out: Path, name: str) -> Path:
    """Where a worker reports the training progress of job ``name``."""
    return out / "runs" / f".{name}.progress"


def _ignore_sigint() -> None:
    """Pool worker initializer: Ctrl-C goes to the parent, which stops the
    workers itself (otherwise every worker prints its own traceback)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(
    run: RunJob,
    pending: list[Job],
    n_jobs: int,
    tb: str | None,
    on_done: Callable[[dict[str, Any]], None],
    out: Path | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> None:
    """Run ``pending`` in this process (``n_jobs <= 1`` or one job) or in a
    pool of ``n_jobs`` processes (at most the CPU count); ``on_progress(name,
    steps, total)`` reports training progress (in a pool through
    :func:`progress_file` files under ``out``)."""
    if n_jobs <= 1 or len(pending) <= 1:
        _run_here(run, pending, tb, on_done, on_progress)
    else:
        _run_pool(run, pending, n_jobs, tb, on_done, out, on_progress)


def _run_here(
    run: RunJob,
    pending: list[Job],
    tb: str | None,
    on_done: Callable[[dict[str, Any]], None],
    on_progress: Callable[[str, int, int], None] | None,
) -> None:
    for job in pending:
        hook = None
        if on_progress is not None:
            name = job.name

            def hook(steps: int, total: int, name: str = name) -> None:
                on_progress(name, steps, total)

        on_done(run(job.to_dict(), tb, hook))


def _run_pool(
    run: RunJob,
    pending: list[Job],
    n_jobs: int,
    tb: str | None,
    on_done: Callable[[dict[str, Any]], None],
    out: Path | None,
    on_progress: Callable[[str, int, int], None] | None,
) -> None:
    """The pool of :func:`run_local`.

    1. Start the pool (forkserver or spawn: fork would copy the parent's
       torch thread pools and locks; spawn-like starts give each job a clean
       interpreter), one future per job.
    2. Hand each finished result to ``on_done``; between, poll the progress
       files (every 0.5 s when tracking progress).
    3. On an interrupt or a failed job: cancel the queued jobs, stop the
       running workers and re-raise. The progress files are removed either
       way.
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    workers = min(n_jobs, len(pending), os.cpu_count() or 1)
    track = on_progress is not None and out is not None
    files = (
        {job.name: progress_file(out, job.name) for job in pending}
        if track and out is not None
        else {}
    )
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_ignore_sigint
    )
    seen: dict[str, tuple[int, int]] = {}
    try:
        futures = {
            pool.submit(run, job.to_dict(), tb, str(files[job.name]) if track else None)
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
        _stop(pool)
        raise
    finally:
        for f in files.values():
            f.unlink(missing_ok=True)
    pool.shutdown(wait=True)


def _stop(pool: Any) -> None:
    """Drop the queued jobs and stop the running ones now (finished jobs are
    already stored: a rerun resumes). The process table must be read before
    ``shutdown()``, which clears it."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=5)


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


def run_ray(
    run: RunJob,
    pending: list[Job],
    n_jobs: int,
    tb: str | None,
    address: str | None,
    on_done: Callable[[dict[str, Any]], None],
) -> None:
    """Run ``pending`` as Ray tasks of one CPU each: on the cluster at
    ``address``, or on a local instance of ``n_jobs`` CPUs started (and shut
    down) here, whose workers see this process's import path."""
    try:
        import ray
    except ImportError as exc:
        raise InvalidArgumentError(
            "backend",
            "ray is not installed (pip install -c constraints.txt 'pcbf-sb3[ray]')",
        ) from exc
    started = False
    if not ray.is_initialized():
        ray.init(**_ray_init_kwargs(n_jobs, address))
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run)
        refs = [remote.remote(job.to_dict(), tb) for job in pending]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            on_done(ray.get(done[0]))
    finally:
        if started:
            ray.shutdown()


def _ray_init_kwargs(n_jobs: int, address: str | None) -> dict[str, Any]:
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
    return {"runtime_env": {"env_vars": env_vars}, **kwargs}
