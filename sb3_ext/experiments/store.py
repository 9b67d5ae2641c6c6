"""A comparison's stored jobs: ``out/runs/<job>.json`` and ``out/runs/<job>/``.

A finished job's result is written atomically, model and training log first
and its JSON last, so the JSON marks the job done; a rerun skips jobs whose
JSON exists with the same config digest (:func:`load_finished`), so an
interrupted comparison resumes where it stopped. The JSON is strict: a
non-finite float is stored as ``null`` and read back as NaN.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from envs._io import atomic_write

from .jobs import Job

__all__ = ["dumps_json", "json_safe", "load_finished", "save_result"]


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


def dumps_json(value: Any, **kwargs: Any) -> str:
    """Strict JSON text of ``value`` (non-finite floats as null)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)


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


def save_result(out: Path, result: dict[str, Any]) -> None:
    """Store :func:`~sb3_ext.experiments.jobs.run_job`'s ``result``.

    1. ``runs/<job>/model.zip`` (decoded from ``model_zip_b64``), its
       ``model.json`` card and ``episodes.csv``.
    2. ``runs/<job>.json``: the result without the zip, pointing at it; its
       presence marks the job done.
    """
    from .model_files import model_card
    from .train import write_episodes_csv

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
