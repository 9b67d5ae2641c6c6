"""Training one SB3 / sb3-contrib / SAPORM agent, optionally through the filter."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError

from .config import FilterSettings, TrainConfig, check_env_id

__all__ = [
    "EPISODE_FIELDS",
    "CostMonitor",
    "EpisodeRecorderCallback",
    "TrainResult",
    "load_model",
    "make_env",
    "single_thread",
    "train",
]

#: Columns of the per-episode training log (``episodes.csv``).
EPISODE_FIELDS = (
    "timesteps",
    "episode",
    "return",
    "cost",
    "length",
    "collision",
    "success",
)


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


def _monitor_base() -> type:
    from stable_baselines3.common.monitor import Monitor

    return Monitor


class _EpisodeCostTotal(gym.Wrapper):  # type: ignore[type-arg]
    """Hands :class:`CostMonitor` the episode's summed ``info["cost"]``.

    At the last step of an episode the info it returns is a copy whose ``cost``
    is the episode total; the per-step value is kept in ``last_step_cost`` so
    :class:`CostMonitor` can put it back before anything else sees the info.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.total = 0.0
        self.last_step_cost = 0.0

    def reset(self, **kwargs: Any) -> Any:
        self.total = 0.0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.last_step_cost = float(info.get("cost", 0.0))
        self.total += self.last_step_cost
        if terminated or truncated:
            info = {**info, "cost": self.total}
        return obs, reward, terminated, truncated, info


class CostMonitor(_monitor_base()):  # type: ignore[misc]
    """SB3's :class:`~stable_baselines3.common.monitor.Monitor` whose ``cost``
    column is the episode's summed ``info["cost"]`` (steps inside R_safe).

    ``Monitor(info_keywords=("cost",))`` alone would log the *last* step's cost.
    Here an inner wrapper gives Monitor the episode total at the episode's last
    step; the info returned to the agent keeps the per-step ``cost`` (so
    callbacks that sum it per step are unaffected) and
    ``info["episode"]["cost"]`` holds the total. The CSV is what
    :func:`stable_baselines3.common.monitor.load_results` reads (column
    ``cost``).

    Parameters
    ----------
    env : gymnasium.Env
    filename : str, optional
        As for Monitor (a directory gets ``monitor.csv``).
    info_keywords : tuple of str
        Further per-episode keys, logged as Monitor does (last step's value).
    **kwargs
        Other Monitor keywords (``override_existing``, ...).
    """

    def __init__(
        self,
        env: gym.Env,
        filename: str | None = None,
        info_keywords: tuple[str, ...] = (),
        **kwargs: Any,
    ) -> None:
        self._cost_total = _EpisodeCostTotal(env)
        keys = ("cost", *(k for k in info_keywords if k != "cost"))
        super().__init__(self._cost_total, filename, info_keywords=keys, **kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = super().step(action)
        if terminated or truncated:
            info["cost"] = self._cost_total.last_step_cost
        return obs, reward, terminated, truncated, info


def _callback_base() -> type:
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


class EpisodeRecorderCallback(_callback_base()):  # type: ignore[misc]
    """Records return and safety cost of every finished training episode.

    Works for on- and off-policy algorithms: both expose ``rewards``, ``dones``
    and ``infos`` in the rollout locals. ``rows`` holds one dict per episode
    with the keys of :data:`EPISODE_FIELDS`; the cost is the episode sum of
    ``info["cost"]`` (steps inside R_safe).
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.rows: list[dict[str, Any]] = []
        self._ret: np.ndarray | None = None
        self._cost: np.ndarray | None = None
        self._len: np.ndarray | None = None
        self._hit: np.ndarray | None = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._ret = np.zeros(n)
        self._cost = np.zeros(n)
        self._len = np.zeros(n, dtype=np.int64)
        self._hit = np.zeros(n, dtype=bool)

    def _on_step(self) -> bool:
        assert self._ret is not None and self._cost is not None
        assert self._len is not None and self._hit is not None
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64).reshape(-1)
        dones = np.asarray(self.locals["dones"], dtype=bool).reshape(-1)
        infos = self.locals["infos"]
        for i, info in enumerate(infos):
            self._ret[i] += rewards[i]
            self._cost[i] += float(info.get("cost", 0.0))
            self._len[i] += 1
            self._hit[i] |= bool(info.get("collision", False))
            if dones[i]:
                self.rows.append(
                    {
                        "timesteps": int(self.num_timesteps),
                        "episode": len(self.rows),
                        "return": float(self._ret[i]),
                        "cost": float(self._cost[i]),
                        "length": int(self._len[i]),
                        "collision": bool(self._hit[i]),
                        "success": bool(info.get("is_success", False)),
                    }
                )
                self._ret[i] = self._cost[i] = 0.0
                self._len[i] = 0
                self._hit[i] = False
        return True


class _ProgressCallback(_callback_base()):  # type: ignore[misc]
    """Calls ``report(num_timesteps, total)`` at most every ``interval`` s."""

    def __init__(
        self, report: Callable[[int, int], None], total: int, interval: float = 0.5
    ) -> None:
        super().__init__(0)
        self.report = report
        self.total = total
        self.interval = interval
        self._last = -float("inf")

    def _on_step(self) -> bool:
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self.report(int(self.num_timesteps), self.total)
        return True

    def _on_training_end(self) -> None:
        self.report(int(self.num_timesteps), self.total)


class _CheckpointCallback(_callback_base()):  # type: ignore[misc]
    """Saves a resumable checkpoint every ``every`` environment steps.

    A checkpoint is ``step_<n>.zip`` (the model), ``step_<n>.replay.pkl``
    (off-policy replay buffer) and ``step_<n>.json`` (config, step count, the
    training log so far and the zip's sha256), the JSON written last; older
    checkpoints are removed once a newer one is complete.
    """

    def __init__(
        self,
        folder: Path,
        every: int,
        config: TrainConfig,
        recorder: EpisodeRecorderCallback,
    ) -> None:
        super().__init__(0)
        self.folder = folder
        self.every = every
        self.config = config
        self.recorder = recorder
        self._next = every

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            save_checkpoint(self.model, self.folder, self.config, self.recorder.rows)
            self._next = (self.num_timesteps // self.every + 1) * self.every
        return True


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


def _build_model(
    config: TrainConfig, venv: Any, tensorboard_log: str | None, verbose: int
):
    spec = config.spec
    cls = spec.load()
    kwargs: dict[str, Any] = {**spec.defaults, **config.algo_kwargs}
    if config.policy_kwargs:
        # Merged with algo_kwargs' own policy_kwargs (``--net-arch`` beside
        # ``--algo-kwargs '{"policy_kwargs": {"log_std_init": -1}}'``): a
        # replacement would drop the latter without a word.
        own_policy = dict(kwargs.get("policy_kwargs") or {})
        for key, value in config.policy_kwargs.items():
            if key in own_policy and own_policy[key] != value:
                raise InvalidArgumentError(
                    "policy_kwargs",
                    f"{key!r} = {value!r} disagrees with "
                    f"algo_kwargs['policy_kwargs'][{key!r}] = {own_policy[key]!r}",
                )
        kwargs["policy_kwargs"] = {**own_policy, **config.policy_kwargs}
    if spec.name == "saporm":
        # SAPORM builds the same CBF rows as the wrapper; give it the same
        # paper parameters unless the caller set them explicitly, as a keyword
        # or in ``filter_kwargs`` (SAPORM rejects a field given both ways); an
        # explicit filter setting that disagrees with the latter is an error.
        from sb3_ext.saporm.saporm import _SHORTHANDS

        fs = config.filter_settings
        own = kwargs.get("filter_kwargs") or {}
        default = FilterSettings()
        for key in ("alpha", "eta", "cbf_dt", "r_safe"):
            field = _SHORTHANDS[key]
            value = getattr(fs, field)
            if field not in own:
                kwargs.setdefault(key, value)
            elif value != getattr(default, field) and value != own[field]:
                raise InvalidArgumentError(
                    field,
                    f"filter setting {value!r} disagrees with "
                    f"algo_kwargs['filter_kwargs'][{field!r}] = {own[field]!r}",
                )
    return cls(
        "MlpPolicy",
        venv,
        seed=config.seed,
        verbose=verbose,
        device="cpu",
        tensorboard_log=tensorboard_log,
        **kwargs,
    )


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

    Parameters
    ----------
    config : TrainConfig
    out_dir : path, optional
        If given: ``model.zip`` and ``model.json`` (the config, so ``pcbf
        evaluate`` knows the algorithm, and the zip's sha256, so a mismatched
        pair is refused), ``episodes.csv`` and ``monitor.csv`` (SB3 Monitor log
        with a per-episode ``cost`` column, see :class:`CostMonitor`).
    progress : bool
        Show SB3's progress bar.
    tensorboard_log : path, optional
        Tensorboard folder (no log if None).
    verbose : int
        SB3 verbosity.
    run_name : str, optional
        Tensorboard run name (default ``"<algo>_<filtered|unfiltered>_s<seed>"``).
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

    Returns
    -------
    TrainResult

    Raises
    ------
    InvalidArgumentError
        For a bad ``checkpoint_every``, ``resume``/``checkpoint_every`` without
        ``out_dir``, or a checkpoint of a different config.
    """
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_ext import SafetyLoggingCallback

    if not isinstance(config, TrainConfig):
        raise TypeError(f"config: expected TrainConfig, got {type(config).__name__}")
    if checkpoint_every is not None and (
        isinstance(checkpoint_every, bool)
        or not isinstance(checkpoint_every, int)
        or checkpoint_every <= 0
    ):
        raise InvalidArgumentError(
            "checkpoint_every", f"must be a positive integer, got {checkpoint_every!r}"
        )
    out = Path(out_dir) if out_dir is not None else None
    if out is None and (resume or checkpoint_every is not None):
        raise InvalidArgumentError(
            "out_dir", "checkpoints and resume need an output folder"
        )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    name = run_name or (
        f"{config.algo}_{'filtered' if config.train_filtered else 'unfiltered'}"
        f"_s{config.seed}"
    )
    ckpt_dir = out / "checkpoints" if out is not None else None
    start = latest_checkpoint(ckpt_dir, config) if resume and ckpt_dir else None

    sampler = None
    if config.preset is not None:
        from sb3_ext.presets import preset

        protocol = preset(
            config.preset,
            config.env_id,
            host_speed_kmh=float(config.env_kwargs.get("host_speed_kmh", 40.0)),
        )
        sampler = protocol.make_sampler()
    elif config.start_states is not None:
        from sb3_ext.start_states import StartStateSampler

        sampler = StartStateSampler(**config.start_states)

    def _factory() -> gym.Env:
        if sampler is None:
            env = make_env(
                config.env_id,
                env_kwargs=config.env_kwargs,
                filtered=config.train_filtered,
                filter_settings=config.filter_settings,
            )
        else:
            from sb3_ext.start_states import SavedStateStarts

            # Episodes from the sampler's starts (seeded by the first reset,
            # i.e. the algorithm's seed): a preset's are short, start_states'
            # whole (the env's own limit).
            kwargs = dict(config.env_kwargs)
            if config.preset is not None:
                kwargs["max_episode_steps"] = protocol.trajectory_length
            env = SavedStateStarts(make_env(config.env_id, env_kwargs=kwargs), sampler)
            if config.train_filtered:
                env = config.filter_settings.wrap(env)
        return CostMonitor(
            env,
            str(out) if out is not None else None,
            override_existing=start is None,
        )

    with single_thread():
        set_random_seed(config.seed)
        venv = DummyVecEnv([_factory])
        tb = str(tensorboard_log) if tensorboard_log is not None else None
        recorder = EpisodeRecorderCallback()
        if start is None:
            model = _build_model(config, venv, tb, verbose)
            done = 0
        else:
            model, done, rows = _load_checkpoint(start, config, venv, tb, verbose)
            recorder.rows.extend(rows)
        callbacks = [SafetyLoggingCallback(), recorder]
        if checkpoint_every is not None and ckpt_dir is not None:
            callbacks.append(
                _CheckpointCallback(ckpt_dir, checkpoint_every, config, recorder)
            )
        if on_progress is not None:
            callbacks.append(_ProgressCallback(on_progress, config.timesteps))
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

    model_path = None
    if out is not None:
        model_path = save_model(model, out / "model.zip", config)
        write_episodes_csv(out / "episodes.csv", recorder.rows)
    return TrainResult(model, wall, recorder.rows, model_path, done)


def _zip_bytes(model: Any) -> bytes:
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


def save_model(model: Any, path: str | os.PathLike[str], config: TrainConfig) -> Path:
    """Write ``model.zip`` and its ``model.json`` card as a checked pair.

    Each file is written atomically, the zip first; the card records the zip's
    sha256, so a zip and card from different runs (a failure between the two
    writes) are refused by :func:`load_model` instead of being run.

    Returns
    -------
    Path
        The zip's path.
    """
    zip_path = Path(path)
    blob = _zip_bytes(model)
    atomic_write(zip_path, blob)
    atomic_write(
        zip_path.with_suffix(".json"),
        json.dumps(model_card(config, blob), indent=2, sort_keys=True),
    )
    return zip_path


def model_card(config: TrainConfig, blob: bytes) -> dict[str, Any]:
    """``model.json``: the training config and the sha256 of the zip ``blob``
    (what :func:`load_model` checks the pair by)."""
    return {**config.to_dict(), "model_sha256": hashlib.sha256(blob).hexdigest()}


def write_episodes_csv(
    path: str | os.PathLike[str], rows: list[dict[str, Any]]
) -> None:
    """Write the per-episode training log (columns :data:`EPISODE_FIELDS`)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=EPISODE_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(Path(path), buf.getvalue())


def save_checkpoint(
    model: Any, folder: Path, config: TrainConfig, rows: list[dict[str, Any]]
) -> Path:
    """Write one checkpoint (see :class:`_CheckpointCallback`); returns its JSON."""
    folder.mkdir(parents=True, exist_ok=True)
    steps = int(model.num_timesteps)
    stem = folder / f"step_{steps:010d}"
    blob = _zip_bytes(model)
    atomic_write(stem.with_suffix(".zip"), blob)
    replay = None
    if getattr(model, "replay_buffer", None) is not None:
        replay = stem.with_suffix(".replay.pkl")
        atomic_write(replay, lambda p: model.save_replay_buffer(p))
    card = {
        "config": config.to_dict(),
        "timesteps_done": steps,
        "model_sha256": hashlib.sha256(blob).hexdigest(),
        "replay_buffer": replay.name if replay is not None else None,
        "episodes": rows,
    }
    done = atomic_write(stem.with_suffix(".json"), json.dumps(card))
    for old in folder.glob("step_*"):
        if not old.name.startswith(stem.name):
            old.unlink(missing_ok=True)
    return done


def latest_checkpoint(folder: Path, config: TrainConfig) -> Path | None:
    """The newest complete checkpoint JSON in ``folder`` (None if there is none).

    Raises
    ------
    InvalidArgumentError
        If the newest complete checkpoint was made with a different config.
    """
    for card_path in sorted(folder.glob("step_*.json"), reverse=True):
        try:
            card = json.loads(card_path.read_text())
            blob = card_path.with_suffix(".zip").read_bytes()
        except (OSError, ValueError):
            continue
        if hashlib.sha256(blob).hexdigest() != card.get("model_sha256"):
            continue  # the zip of a newer, unfinished checkpoint
        if card.get("config") != config.to_dict():
            raise InvalidArgumentError(
                "resume",
                f"the checkpoint {str(card_path)!r} was made with a different "
                "config; use the same options or another --out",
            )
        return card_path
    return None


def _load_checkpoint(
    card_path: Path, config: TrainConfig, venv: Any, tb: str | None, verbose: int
) -> tuple[Any, int, list[dict[str, Any]]]:
    card = json.loads(card_path.read_text())
    cls = config.spec.load()
    model = cls.load(
        card_path.with_suffix(".zip"),
        env=venv,
        device="cpu",
        tensorboard_log=tb,
        verbose=verbose,
    )
    if card.get("replay_buffer"):
        model.load_replay_buffer(card_path.parent / card["replay_buffer"])
    return model, int(card["timesteps_done"]), list(card["episodes"])


def load_model(
    path: str | os.PathLike[str], algo: str | None = None
) -> tuple[Any, TrainConfig | None]:
    """Load a saved model.

    Parameters
    ----------
    path : path
        ``model.zip`` written by :func:`train` (or any SB3 zip).
    algo : str, optional
        Algorithm key; if omitted it is read from the ``model.json`` next to the
        zip.

    Returns
    -------
    model, config
        ``config`` is the saved :class:`TrainConfig`, or None if there is no
        ``model.json``.

    Raises
    ------
    FileNotFoundError
        If the model file does not exist.
    InvalidArgumentError
        If the algorithm is unknown or cannot be determined, ``algo`` differs
        from the one in ``model.json``, the zip does not match ``model.json``
        (sha256; e.g. a write interrupted between the two) or it cannot be
        loaded (truncated, not an SB3 zip, another algorithm's model).
    """
    from pcbf_filter.errors import InvalidArgumentError

    from .config import algo_spec

    p = Path(path)
    if not p.is_file() and p.suffix != ".zip" and p.with_suffix(".zip").is_file():
        p = p.with_suffix(".zip")
    if not p.is_file():
        raise FileNotFoundError(f"model: no such file {str(path)!r}")
    sidecar = p.with_suffix(".json")
    config = None
    if sidecar.is_file():
        try:
            card = json.loads(sidecar.read_text())
            if not isinstance(card, dict):
                raise ValueError(f"expected a JSON object, got {type(card).__name__}")
        except (ValueError, UnicodeDecodeError) as exc:
            raise InvalidArgumentError(
                "model", f"{str(sidecar)!r} is not a model card ({exc})"
            ) from exc
        # A shipped model's card also says how it was made and what it scored
        # (models/*.json); only the training config is read back.
        card.pop("card", None)
        digest = card.pop("model_sha256", None)
        if digest is not None and _file_sha256(p) != digest:
            raise InvalidArgumentError(
                "model",
                f"{str(p)!r} does not match {str(sidecar)!r} (sha256 differs): "
                "they come from different runs or a write was interrupted; "
                "train again",
            )
        config = TrainConfig.from_dict(card)
    if algo is not None and config is not None:
        if algo_spec(algo).name != config.algo:
            raise InvalidArgumentError(
                "algo",
                f"{str(p)!r} is a {config.algo} model (model.json), not "
                f"{algo_spec(algo).name}",
            )
    name = algo or (config.algo if config is not None else None)
    if name is None:
        raise InvalidArgumentError(
            "algo",
            f"cannot tell the algorithm of {str(p)!r} (no model.json); pass --algo",
        )
    cls = algo_spec(name).load()
    try:
        model = cls.load(p, device="cpu")
    except Exception as exc:  # SB3 raises anything from AssertionError to KeyError
        first = (str(exc).splitlines() or [""])[0]
        raise InvalidArgumentError(
            "model",
            f"cannot load {str(p)!r} as {algo_spec(name).name} "
            f"({type(exc).__name__}: {first})",
        ) from exc
    return model, config


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
