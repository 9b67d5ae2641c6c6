"""Training one SB3 / sb3-contrib / SAPORM agent, optionally through the filter.

A run folder (``out_dir`` of :func:`train`) holds ``model.zip`` and
``model.json`` (the config, so ``pcbf evaluate`` knows the algorithm, and the
zip's sha256, so a mismatched pair is refused: :mod:`.model_files`),
``episodes.csv`` (:data:`EPISODE_FIELDS`), ``monitor.csv`` (SB3 Monitor log
with a per-episode ``cost`` column, :class:`CostMonitor`) and, with
checkpoints, ``checkpoints/`` (:mod:`.checkpoints`).

What a run records and writes lives in :mod:`.monitors`, :mod:`.model_files`
and :mod:`.checkpoints`; the names used through this module are re-exported.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import instance, int_at_least

from .checkpoints import CheckpointCallback, latest_checkpoint, load_checkpoint
from .config import FilterSettings, TrainConfig, check_env_id
from .model_files import load_model, model_card, save_model
from .monitors import (
    EPISODE_FIELDS,
    CostMonitor,
    EpisodeRecorderCallback,
    ProgressCallback,
)

__all__ = [
    "EPISODE_FIELDS",
    "CostMonitor",
    "EpisodeRecorderCallback",
    "TrainResult",
    "load_model",
    "make_env",
    "model_card",
    "save_model",
    "single_thread",
    "train",
    "write_episodes_csv",
]

#: SAPORM's filter keywords -> the :class:`FilterSettings` field each sets
#: (SAPORM's constructor shorthands of ``filter_kwargs``).
_SAPORM_FILTER_KEYWORDS = {
    "alpha": "alpha",
    "eta": "eta",
    "cbf_dt": "dt",
    "r_safe": "r_safe",
}


def make_env(
    env_id: str,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    filtered: bool = False,
    filter_settings: FilterSettings | None = None,
) -> gym.Env:
    """Create ``env_id``, wrapped in :class:`sb3_ext.PCBFWrapper` if ``filtered``.

    Parameters
    ----------
    env_id : str
        Gymnasium id (``"module:Id"`` allowed).
    env_kwargs : dict, optional
        Keywords for :func:`gymnasium.make`.
    filtered : bool
    filter_settings : FilterSettings, optional
        The deployed filter; defaults to ``FilterSettings()`` (the project's
        default filter: order-2 rows and the look-ahead guard).
    """
    check_env_id(env_id)
    env = gym.make(env_id, **dict(env_kwargs or {}))
    if filtered:
        settings = filter_settings or FilterSettings()
        env = settings.wrap(env)
    return env


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch on one thread inside the block (jobs share few cores and
    multi-threaded BLAS makes results depend on the thread count)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` produced.

    Attributes
    ----------
    model : BaseAlgorithm
        The trained model (in memory).
    wall_time_s : float, [s]
        Wall time of ``model.learn`` only.
    episodes : list of dict
        Per-episode training log (see :class:`EpisodeRecorderCallback`).
    model_path : Path or None
        ``out_dir / "model.zip"`` if an output folder was given.
    resumed_from : int
        Environment steps of the checkpoint training resumed from (0: fresh).
    """

    model: Any
    wall_time_s: float
    episodes: list[dict[str, Any]]
    model_path: Path | None
    resumed_from: int = 0


def _policy_kwargs(
    own: Mapping[str, Any] | None, given: Mapping[str, Any]
) -> dict[str, Any]:
    """``algo_kwargs``' own ``policy_kwargs`` merged with ``policy_kwargs``.

    Merged, not replaced (``--net-arch`` beside ``--algo-kwargs
    '{"policy_kwargs": {"log_std_init": -1}}'``): a replacement would drop the
    former without a word; a key set to two values is an error.
    """
    own_policy = dict(own or {})
    for key, value in given.items():
        if key in own_policy and own_policy[key] != value:
            raise InvalidArgumentError(
                "policy_kwargs",
                f"{key!r} = {value!r} disagrees with "
                f"algo_kwargs['policy_kwargs'][{key!r}] = {own_policy[key]!r}",
            )
    return {**own_policy, **given}


def _saporm_filter_defaults(kwargs: dict[str, Any], fs: FilterSettings) -> None:
    """Give SAPORM the deployed filter's parameters (in place in ``kwargs``).

    SAPORM builds the same CBF rows as the wrapper: each parameter it has a
    keyword for is set from ``fs`` unless the caller set it, as a keyword or
    in ``filter_kwargs`` (SAPORM rejects a field given both ways); an explicit
    filter setting that disagrees with ``filter_kwargs`` is an error.
    """
    own = kwargs.get("filter_kwargs") or {}
    default = FilterSettings()
    for key, field in _SAPORM_FILTER_KEYWORDS.items():
        value = getattr(fs, field)
        if field not in own:
            kwargs.setdefault(key, value)
        elif value != getattr(default, field) and value != own[field]:
            raise InvalidArgumentError(
                field,
                f"filter setting {value!r} disagrees with "
                f"algo_kwargs['filter_kwargs'][{field!r}] = {own[field]!r}",
            )


def _build_model(
    config: TrainConfig, venv: Any, tensorboard_log: str | None, verbose: int
) -> Any:
    """A fresh model of ``config``: the registry defaults, then ``algo_kwargs``,
    ``policy_kwargs`` and (SAPORM) the filter's parameters."""
    spec = config.spec
    cls = spec.load()
    kwargs: dict[str, Any] = {**spec.defaults, **config.algo_kwargs}
    if config.policy_kwargs:
        kwargs["policy_kwargs"] = _policy_kwargs(
            kwargs.get("policy_kwargs"), config.policy_kwargs
        )
    if spec.name == "saporm":
        _saporm_filter_defaults(kwargs, config.filter_settings)
    return cls(
        "MlpPolicy",
        venv,
        seed=config.seed,
        verbose=verbose,
        device="cpu",
        tensorboard_log=tensorboard_log,
        **kwargs,
    )


def _start_sampler(config: TrainConfig) -> tuple[Any, int | None]:
    """The sampler of the training episodes' starts (None: the env's reset)
    and the episode limit it imposes (a preset's ``trajectory_length``)."""
    if config.preset is not None:
        from sb3_ext.presets import preset

        protocol = preset(
            config.preset,
            config.env_id,
            host_speed_kmh=float(config.env_kwargs.get("host_speed_kmh", 40.0)),
        )
        return protocol.make_sampler(), protocol.trajectory_length
    if config.start_states is not None:
        from sb3_ext.start_states import StartStateSampler

        return StartStateSampler(**config.start_states), None
    return None, None


def _env_factory(
    config: TrainConfig, out: Path | None, *, fresh: bool
) -> Callable[[], gym.Env]:
    """The training env's constructor (for ``DummyVecEnv``).

    1. Without starts (:func:`_start_sampler`): :func:`make_env`, behind the
       filter if ``config.train_filtered``.
    2. With starts: :class:`~sb3_ext.start_states.SavedStateStarts` (seeded
       by the first reset, i.e. the algorithm's seed) inside the filter; a
       preset's episodes are short, ``start_states``' whole (the env's limit).
    3. Either way inside a :class:`CostMonitor` logging to ``out`` (a new log
       if ``fresh``, else appended to).
    """
    sampler, limit = _start_sampler(config)

    def factory() -> gym.Env:
        if sampler is None:
            env = make_env(
                config.env_id,
                env_kwargs=config.env_kwargs,
                filtered=config.train_filtered,
                filter_settings=config.filter_settings,
            )
        else:
            from sb3_ext.start_states import SavedStateStarts

            kwargs = dict(config.env_kwargs)
            if limit is not None:
                kwargs["max_episode_steps"] = limit
            env = SavedStateStarts(make_env(config.env_id, env_kwargs=kwargs), sampler)
            if config.train_filtered:
                env = config.filter_settings.wrap(env)
        return CostMonitor(
            env, str(out) if out is not None else None, override_existing=fresh
        )

    return factory


def _callbacks(
    config: TrainConfig,
    recorder: EpisodeRecorderCallback,
    ckpt_dir: Path | None,
    checkpoint_every: int | None,
    on_progress: Callable[[int, int], None] | None,
) -> list[Any]:
    """Safety logging, the episode log and, if asked for, checkpoints and
    progress reports."""
    from sb3_ext import SafetyLoggingCallback

    callbacks = [SafetyLoggingCallback(), recorder]
    if checkpoint_every is not None and ckpt_dir is not None:
        checkpoints = CheckpointCallback(ckpt_dir, checkpoint_every, config, recorder)
        callbacks.append(checkpoints)
    if on_progress is not None:
        callbacks.append(ProgressCallback(on_progress, config.timesteps))
    return callbacks


def _learn(
    config: TrainConfig,
    factory: Callable[[], gym.Env],
    start: Path | None,
    recorder: EpisodeRecorderCallback,
    callbacks: list[Any],
    tb: str | None,
    verbose: int,
    progress: bool,
    name: str,
) -> tuple[Any, int, float]:
    """Seed, build the model (or load the checkpoint ``start``, its log into
    ``recorder``) on ``factory``'s env and learn up to ``config.timesteps``.

    Returns the model, the steps it resumed at and the wall time of ``learn``
    [s]; ``tb`` (tensorboard folder), ``verbose``, ``progress`` (bar) and
    ``name`` (tensorboard run) go to SB3.
    """
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv

    set_random_seed(config.seed)
    venv = DummyVecEnv([factory])
    if start is None:
        model, done = _build_model(config, venv, tb, verbose), 0
    else:
        model, done, rows = load_checkpoint(start, config, venv, tb, verbose)
        recorder.rows.extend(rows)
    t0 = time.perf_counter()
    model.learn(
        total_timesteps=max(config.timesteps - done, 0),
        callback=CallbackList(callbacks),
        progress_bar=progress,
        tb_log_name=name,
        reset_num_timesteps=start is None,
    )
    wall = time.perf_counter() - t0
    venv.close()
    return model, done, wall


def _run_folder(
    config: TrainConfig,
    out_dir: str | os.PathLike[str] | None,
    checkpoint_every: int | None,
    resume: bool,
) -> tuple[Path | None, Path | None, Path | None]:
    """The run folder (created; None without ``out_dir``), its checkpoint
    folder and the checkpoint to resume from (None: a fresh run)."""
    if checkpoint_every is not None:
        int_at_least("checkpoint_every", checkpoint_every, 1)
    if out_dir is None:
        if resume or checkpoint_every is not None:
            raise InvalidArgumentError(
                "out_dir", "checkpoints and resume need an output folder"
            )
        return None, None, None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir = out / "checkpoints"
    return out, ckpt_dir, latest_checkpoint(ckpt_dir, config) if resume else None


def train(
    config: TrainConfig,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    progress: bool = False,
    tensorboard_log: str | os.PathLike[str] | None = None,
    verbose: int = 0,
    run_name: str | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train one agent.

    1. Check the arguments; create ``out_dir``; find the checkpoint to resume.
    2. Seed with ``config.seed``, build the model (or load the checkpoint) on
       the training env (:func:`_env_factory`) and learn on one torch thread.
    3. Write the run folder (see the module docstring) if ``out_dir`` is given.

    Parameters
    ----------
    config : TrainConfig
    out_dir : path, optional
        The run folder; nothing is written without one.
    progress, verbose : bool, int
        SB3's progress bar and verbosity.
    tensorboard_log, run_name : path, str, optional
        Tensorboard folder (no log if None) and run name (default
        ``"<algo>_<filtered|unfiltered>_s<seed>"``).
    checkpoint_every : int, optional
        Save a resumable checkpoint to ``out_dir/checkpoints`` every this many
        environment steps (needs ``out_dir``).
    resume : bool
        Continue from the newest complete checkpoint in ``out_dir/checkpoints``
        (its config must equal ``config``) up to ``config.timesteps``; a fresh
        run if there is none. Not bit-identical to an uninterrupted run: the
        environment restarts at a reset and RNG states are not saved.
    on_progress : callable(steps, total), optional
        Called about twice a second during training.

    Raises
    ------
    InvalidArgumentError
        For a bad ``checkpoint_every``, ``resume``/``checkpoint_every`` without
        ``out_dir``, or a checkpoint of a different config.
    """
    instance("config", config, TrainConfig, "a TrainConfig")
    out, ckpt_dir, start = _run_folder(config, out_dir, checkpoint_every, resume)
    factory = _env_factory(config, out, fresh=start is None)
    recorder = EpisodeRecorderCallback()
    callbacks = _callbacks(config, recorder, ckpt_dir, checkpoint_every, on_progress)
    tb = str(tensorboard_log) if tensorboard_log is not None else None
    filtered = "filtered" if config.train_filtered else "unfiltered"
    name = run_name or f"{config.algo}_{filtered}_s{config.seed}"
    with single_thread():
        model, done, wall = _learn(
            config, factory, start, recorder, callbacks, tb, verbose, progress, name
        )
    model_path = None
    if out is not None:
        model_path = save_model(model, out / "model.zip", config)
        write_episodes_csv(out / "episodes.csv", recorder.rows)
    return TrainResult(model, wall, recorder.rows, model_path, done)


def write_episodes_csv(
    path: str | os.PathLike[str], rows: list[dict[str, Any]]
) -> None:
    """Write the per-episode training log (columns :data:`EPISODE_FIELDS`)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=EPISODE_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(Path(path), buf.getvalue())
