"""The comparison's jobs: its config, the job list and one job's run.

Every (algorithm, training filter, seed) is one independent job that trains
once and evaluates one or more deployments (SAPORM: without and with the
wrapper); :func:`run_job` is the picklable entry point every backend runs.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import int_at_least

from .config import EvalConfig, FilterSettings, TrainConfig, algo_spec, check_env_id
from .evaluate import METRICS

__all__ = [
    "ROW_FIELDS",
    "WALL_TIME_FIELDS",
    "CompareConfig",
    "Job",
    "ProgressSink",
    "build_jobs",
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


def _distinct(argument: str, values: tuple[Any, ...], what: str) -> tuple[Any, ...]:
    """``values`` if there is one at least and no duplicate."""
    if not values:
        raise InvalidArgumentError(argument, f"must name at least one {what}")
    if len(set(values)) != len(values):
        raise InvalidArgumentError(argument, f"duplicates in {list(values)}")
    return values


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
        object.__setattr__(self, "algos", _distinct("algos", algos, "algorithm"))
        seeds = tuple(int_at_least("seeds", s, 0) for s in self.seeds)
        object.__setattr__(self, "seeds", _distinct("seeds", seeds, "seed"))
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
        if not algo_spec(algo).filter_in_training:
            # trained once, unwrapped; deployed without and with the wrapper
            jobs += [
                Job(
                    f"{algo}_s{seed}",
                    config.train_config(algo, filtered=False, seed=seed),
                    (False, True),
                    config.eval_config,
                )
                for seed in config.seeds
            ]
            continue
        for filtered in (False, True):
            tag = "filtered" if filtered else "unfiltered"
            jobs += [
                Job(
                    f"{algo}_{tag}_s{seed}",
                    config.train_config(algo, filtered=filtered, seed=seed),
                    (filtered,),
                    config.eval_config,
                )
                for seed in config.seeds
            ]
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


def _result_row(
    cfg: TrainConfig, filtered: bool, metrics: Mapping[str, float], train_s: float
) -> dict[str, Any]:
    """One ``results.csv`` row (:data:`ROW_FIELDS`) of a deployment."""
    return {
        "algo": cfg.algo,
        "filter": filtered,
        "train_filter": cfg.train_filtered,
        "seed": cfg.seed,
        "env_id": cfg.env_id,
        "timesteps": cfg.timesteps,
        **{k: metrics[k] for k in METRICS},
        "episodes": int(metrics["episodes"]),
        "steps": int(metrics["steps"]),
        "train_wall_time_s": train_s,
        "eval_wall_time_s": metrics["eval_wall_time_s"],
    }


def _evaluate_deployments(
    job: Job, model: Any, train_s: float
) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    """Evaluate ``model`` in each deployment of ``job``: one row each and the
    traces by deployment tag (``"filtered"`` / ``"unfiltered"``)."""
    from .evaluate import evaluate_agent

    cfg = job.train
    rows: list[dict[str, Any]] = []
    traces: dict[str, list[dict[str, Any]]] = {}
    for filtered in job.eval_filters:
        ev = evaluate_agent(
            model,
            cfg.env_id,
            filtered=filtered,
            filter_settings=cfg.filter_settings,
            env_kwargs=cfg.env_kwargs,
            eval_config=job.eval_config,
        )
        rows.append(_result_row(cfg, filtered, ev.metrics, train_s))
        traces["filtered" if filtered else "unfiltered"] = ev.traces
    return rows, traces


def run_job(
    job_dict: Mapping[str, Any],
    tensorboard_dir: str | None = None,
    progress: ProgressSink = None,
) -> dict[str, Any]:
    """Train and evaluate one job; picklable entry point of every backend.

    1. Train ``job.train`` (no output folder) on one torch thread.
    2. Evaluate each deployment of ``job.eval_filters`` on the shared seeds.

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
    from .model_files import model_bytes
    from .train import single_thread, train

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
        model_b64 = base64.b64encode(model_bytes(res.model)).decode("ascii")
        rows, traces = _evaluate_deployments(job, res.model, res.wall_time_s)
    return {
        "name": job.name,
        "digest": job.digest(),
        "job": job.to_dict(),
        "rows": rows,
        "traces": traces,
        "episodes": res.episodes,
        "model_zip_b64": model_b64,
    }
