"""Training one SB3 / sb3-contrib / SAPORM agent, optionally through the filter."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .config import FilterSettings, TrainConfig, check_env_id

__all__ = [
    "EPISODE_FIELDS",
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
        Wrapper keywords; defaults to the paper's (alpha 0.75, eta 0.99, dt 0.01).
    """
    check_env_id(env_id)
    env = gym.make(env_id, **dict(env_kwargs or {}))
    if filtered:
        from sb3_ext import PCBFWrapper

        settings = filter_settings or FilterSettings()
        env = PCBFWrapper(env, **settings.as_kwargs())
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
    """

    model: Any
    wall_time_s: float
    episodes: list[dict[str, Any]]
    model_path: Path | None


def _build_model(
    config: TrainConfig, venv: Any, tensorboard_log: str | None, verbose: int
):
    spec = config.spec
    cls = spec.load()
    kwargs: dict[str, Any] = {**spec.defaults, **config.algo_kwargs}
    if config.policy_kwargs:
        kwargs["policy_kwargs"] = dict(config.policy_kwargs)
    if spec.name == "saporm":
        # SAPORM builds the same CBF rows as the wrapper; give it the same
        # paper parameters unless the caller set them explicitly.
        fs = config.filter_settings
        for key, value in (
            ("alpha", fs.alpha),
            ("eta", fs.eta),
            ("cbf_dt", fs.dt),
            ("r_safe", fs.r_safe),
        ):
            kwargs.setdefault(key, value)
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
) -> TrainResult:
    """Train one agent.

    Parameters
    ----------
    config : TrainConfig
    out_dir : path, optional
        If given: ``model.zip``, ``model.json`` (the config, so ``pcbf evaluate``
        knows the algorithm) and ``episodes.csv`` are written there.
    progress : bool
        Show SB3's progress bar.
    tensorboard_log : path, optional
        Tensorboard folder (no log if None).
    verbose : int
        SB3 verbosity.
    run_name : str, optional
        Tensorboard run name (default ``"<algo>_<filtered|unfiltered>_s<seed>"``).

    Returns
    -------
    TrainResult
    """
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_ext import SafetyLoggingCallback

    if not isinstance(config, TrainConfig):
        raise TypeError(f"config: expected TrainConfig, got {type(config).__name__}")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    name = run_name or (
        f"{config.algo}_{'filtered' if config.train_filtered else 'unfiltered'}"
        f"_s{config.seed}"
    )

    def _factory() -> gym.Env:
        return Monitor(
            make_env(
                config.env_id,
                env_kwargs=config.env_kwargs,
                filtered=config.train_filtered,
                filter_settings=config.filter_settings,
            )
        )

    with single_thread():
        set_random_seed(config.seed)
        venv = DummyVecEnv([_factory])
        tb = str(tensorboard_log) if tensorboard_log is not None else None
        model = _build_model(config, venv, tb, verbose)
        recorder = EpisodeRecorderCallback()
        callbacks = CallbackList([SafetyLoggingCallback(), recorder])
        t0 = time.perf_counter()
        model.learn(
            total_timesteps=config.timesteps,
            callback=callbacks,
            progress_bar=progress,
            tb_log_name=name,
        )
        wall = time.perf_counter() - t0
        venv.close()

    model_path = None
    if out is not None:
        model_path = out / "model.zip"
        model.save(model_path)
        _atomic_write_text(
            out / "model.json", json.dumps(config.to_dict(), indent=2, sort_keys=True)
        )
        write_episodes_csv(out / "episodes.csv", recorder.rows)
    return TrainResult(model, wall, recorder.rows, model_path)


def write_episodes_csv(
    path: str | os.PathLike[str], rows: list[dict[str, Any]]
) -> None:
    """Write the per-episode training log (columns :data:`EPISODE_FIELDS`)."""
    tmp = Path(f"{path}.tmp")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=EPISODE_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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
        If the algorithm is unknown or cannot be determined.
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
        config = TrainConfig.from_dict(json.loads(sidecar.read_text()))
    name = algo or (config.algo if config is not None else None)
    if name is None:
        raise InvalidArgumentError(
            "algo",
            f"cannot tell the algorithm of {str(p)!r} (no model.json); pass --algo",
        )
    cls = algo_spec(name).load()
    return cls.load(p, device="cpu"), config
