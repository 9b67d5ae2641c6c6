"""Resumable training checkpoints of :func:`sb3_ext.experiments.train.train`.

A checkpoint is ``step_<n>.zip`` (the model), ``step_<n>.replay.pkl``
(off-policy replay buffer) and ``step_<n>.json`` (config, step count, the
training log so far and the zip's sha256), the JSON written last; older
checkpoints are removed once a newer one is complete.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError

from .config import TrainConfig
from .model_files import model_bytes
from .monitors import EpisodeRecorderCallback, callback_base

__all__ = [
    "CheckpointCallback",
    "latest_checkpoint",
    "load_checkpoint",
    "save_checkpoint",
]


class CheckpointCallback(callback_base()):  # type: ignore[misc]
    """Saves a resumable checkpoint every ``every`` environment steps."""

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


def save_checkpoint(
    model: Any, folder: Path, config: TrainConfig, rows: list[dict[str, Any]]
) -> Path:
    """Write one checkpoint (see the module docstring); returns its JSON.

    1. The model's zip, then (off-policy) its replay buffer, each atomically.
    2. The JSON card with the zip's sha256: its presence marks the checkpoint
       complete.
    3. Every older checkpoint file is removed.
    """
    folder.mkdir(parents=True, exist_ok=True)
    steps = int(model.num_timesteps)
    stem = folder / f"step_{steps:010d}"
    blob = model_bytes(model)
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


def load_checkpoint(
    card_path: Path, config: TrainConfig, venv: Any, tb: str | None, verbose: int
) -> tuple[Any, int, list[dict[str, Any]]]:
    """The model of the checkpoint ``card_path`` on ``venv`` (with its replay
    buffer), the environment steps it had done and its training log."""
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
