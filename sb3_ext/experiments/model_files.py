"""A trained model on disk: ``model.zip`` and its ``model.json`` card.

The card records the training config (so ``pcbf evaluate`` knows the
algorithm, env and filter) and the zip's sha256, so a zip and card from
different runs are refused instead of being run.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

from envs._io import atomic_write
from pcbf_filter.errors import InvalidArgumentError

from .config import TrainConfig, algo_spec

__all__ = ["load_model", "model_bytes", "model_card", "save_model"]


def model_bytes(model: Any) -> bytes:
    """The SB3 zip of ``model``, in memory."""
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
    blob = model_bytes(model)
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


def load_model(
    path: str | os.PathLike[str], algo: str | None = None
) -> tuple[Any, TrainConfig | None]:
    """Load a saved model.

    1. ``path`` (or ``path`` with ``.zip`` appended) must be a file.
    2. The ``model.json`` beside it, if any, gives the training config; its
       sha256 must match the zip.
    3. The algorithm is ``algo`` or the card's (they must agree).
    4. The zip is loaded as that algorithm, on the CPU.

    Parameters
    ----------
    path : path
        ``model.zip`` written by :func:`~sb3_ext.experiments.train.train` (or
        any SB3 zip).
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
    p = Path(path)
    if not p.is_file() and p.suffix != ".zip" and p.with_suffix(".zip").is_file():
        p = p.with_suffix(".zip")
    if not p.is_file():
        raise FileNotFoundError(f"model: no such file {str(path)!r}")
    config = _saved_config(p)
    return _load_zip(p, _algo_of(p, algo, config)), config


def _saved_config(zip_path: Path) -> TrainConfig | None:
    """The training config of the card beside ``zip_path`` (None without one)."""
    sidecar = zip_path.with_suffix(".json")
    if not sidecar.is_file():
        return None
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
    if digest is not None and digest != _sha256(zip_path):
        raise InvalidArgumentError(
            "model",
            f"{str(zip_path)!r} does not match {str(sidecar)!r} (sha256 differs): "
            "they come from different runs or a write was interrupted; "
            "train again",
        )
    return TrainConfig.from_dict(card)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _algo_of(zip_path: Path, algo: str | None, config: TrainConfig | None) -> str:
    """The registry key to load ``zip_path`` as: ``algo``, which must agree
    with the card's, or the card's."""
    if algo is not None and config is not None:
        if algo_spec(algo).name != config.algo:
            raise InvalidArgumentError(
                "algo",
                f"{str(zip_path)!r} is a {config.algo} model (model.json), not "
                f"{algo_spec(algo).name}",
            )
    name = algo or (config.algo if config is not None else None)
    if name is None:
        raise InvalidArgumentError(
            "algo",
            f"cannot tell the algorithm of {str(zip_path)!r} (no model.json); "
            "pass --algo",
        )
    return algo_spec(name).name


def _load_zip(zip_path: Path, algo: str) -> Any:
    cls = algo_spec(algo).load()
    try:
        return cls.load(zip_path, device="cpu")
    except Exception as exc:  # SB3 raises anything from AssertionError to KeyError
        first = (str(exc).splitlines() or [""])[0]
        raise InvalidArgumentError(
            "model",
            f"cannot load {str(zip_path)!r} as {algo} ({type(exc).__name__}: {first})",
        ) from exc
