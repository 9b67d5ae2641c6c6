"""Dataset directories of NGSIM merge episodes: write, read and verify them.

A dataset directory holds ``episodes.parquet`` (one row per episode),
``steps.parquet`` (one row per step) and ``manifest.json`` (provenance and the
sha256 of the two parquet files). :func:`save_dataset` replaces a directory
in one step; :func:`load_dataset` checks the hashes.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pcbf_filter.errors import InvalidArgumentError

from .._io import atomic_write
from .episodes import SPLITS, MergeDataset, MergeEpisode

__all__ = ["DATASET_FILES", "DATASET_VERSION", "load_dataset", "save_dataset"]

DATASET_VERSION = 1
#: The files of a dataset directory; ``manifest.json`` holds the others' sha256.
DATASET_FILES: tuple[str, ...] = ("episodes.parquet", "steps.parquet", "manifest.json")
#: The per-step arrays of a MergeEpisode and their widths (2: an ``_x`` and a
#: ``_y`` column).
STEP_COLUMNS = (
    ("ego_p", 2),
    ("ego_v", 2),
    ("ego_psi", 1),
    ("ego_lane", 1),
    ("host_p", 2),
    ("host_v", 2),
    ("host_psi", 1),
    ("host_lane", 1),
)


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns False where the call is unavailable (other OSes, old kernels or
    file systems), so the caller falls back to two renames.
    """
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: not supported here
        return False
    raise OSError(err, os.strerror(err), str(b))


def _replace_dir(new: Path, out: Path) -> None:
    """Put the complete directory ``new`` at ``out`` in one step.

    A reader sees the old dataset or the new one, never a mix. Files in ``out``
    that are not dataset files (notes, plots) are carried over.
    """
    if not out.exists():
        os.rename(new, out)
        return
    if not out.is_dir():
        raise NotADirectoryError(20, "Not a directory", str(out))
    if not _exchange(new, out):
        old = out.with_name(f".{out.name}.old-{secrets.token_hex(4)}")
        os.rename(out, old)
        os.rename(new, out)
        new = old
    # ``new`` now holds the previous contents
    for entry in new.iterdir():
        if entry.name not in DATASET_FILES and not (out / entry.name).exists():
            os.rename(entry, out / entry.name)
    shutil.rmtree(new, ignore_errors=True)


def _steps_frame(episodes: Sequence[MergeEpisode]) -> pd.DataFrame:
    cols: dict[str, list[np.ndarray]] = {"episode_id": [], "t": [], "frame": []}
    for name, width in STEP_COLUMNS:
        for col in (f"{name}_x", f"{name}_y") if width == 2 else (name,):
            cols[col] = []
    for e in episodes:
        cols["episode_id"].append(np.full(e.n_steps, e.episode_id, dtype=object))
        cols["t"].append(e.t)
        cols["frame"].append(e.frame)
        for name, width in STEP_COLUMNS:
            arr = getattr(e, name)
            if width == 2:
                cols[f"{name}_x"].append(arr[:, 0])
                cols[f"{name}_y"].append(arr[:, 1])
            else:
                cols[name].append(arr)
    return pd.DataFrame(
        {k: np.concatenate(v) if v else np.array([]) for k, v in cols.items()}
    )


def _episodes_frame(episodes: Sequence[MergeEpisode]) -> pd.DataFrame:
    """One row per episode: ids, merge frame, split, length."""
    return pd.DataFrame(
        {
            "episode_id": [e.episode_id for e in episodes],
            "period": [e.period for e in episodes],
            "ego_id": np.array([e.ego_id for e in episodes], dtype=np.int64),
            "host_id": np.array([e.host_id for e in episodes], dtype=np.int64),
            "merge_frame": np.array([e.merge_frame for e in episodes], dtype=np.int64),
            "split": [e.split for e in episodes],
            "n_steps": np.array([e.n_steps for e in episodes], dtype=np.int64),
        }
    )


def save_dataset(
    episodes: Sequence[MergeEpisode],
    out_dir: str | os.PathLike[str],
    *,
    manifest: dict[str, Any],
    force: bool = False,
) -> Path:
    """Write ``episodes.parquet``, ``steps.parquet`` and ``manifest.json``.

    The three files are written into a temporary sibling directory which then
    replaces ``out_dir`` in one rename, so a failure part-way leaves the previous
    dataset intact; ``manifest.json`` records the sha256 of the two parquet
    files, which :func:`load_dataset` checks.

    Parameters
    ----------
    episodes : sequence of MergeEpisode
    out_dir : path-like
    manifest : dict
        Provenance; ``version``, counts, splits and hashes are added.
    force : bool, default False
        Allow replacing an existing dataset with an empty one.

    Returns
    -------
    Path
        The manifest path.

    Raises
    ------
    pcbf_filter.errors.InvalidArgumentError
        (a ``ValueError``) if ``episodes`` is empty, ``out_dir`` already holds
        a dataset and ``force`` is False.
    """
    out = Path(out_dir)
    if not episodes and not force and (out / "manifest.json").is_file():
        raise InvalidArgumentError(
            "out_dir",
            f"refusing to replace the dataset in {out} with an empty one "
            "(no episodes); pass force=True (--force) to do it anyway",
        )
    meta = _episodes_frame(episodes)
    steps = _steps_frame(episodes)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{secrets.token_hex(4)}")
    tmp.mkdir(mode=0o777)
    try:
        meta.to_parquet(tmp / "episodes.parquet", index=False)
        steps.to_parquet(tmp / "steps.parquet", index=False, compression="zstd")
        text = json.dumps(
            _manifest(manifest, episodes, steps, tmp), indent=2, sort_keys=True
        )
        atomic_write(tmp / "manifest.json", text + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out / "manifest.json"


def _manifest(
    given: dict[str, Any],
    episodes: Sequence[MergeEpisode],
    steps: pd.DataFrame,
    tmp: Path,
) -> dict[str, Any]:
    """``given`` plus the version, counts, splits and the hashes of the
    parquet files written to ``tmp``."""
    man = dict(given)
    man["version"] = DATASET_VERSION
    man["n_episodes"] = len(episodes)
    man["splits"] = {s: sum(e.split == s for e in episodes) for s in SPLITS}
    man["split_egos"] = {
        s: sorted(e.episode_id for e in episodes if e.split == s) for s in SPLITS
    }
    man["steps_sha256"] = _steps_digest(steps)
    man["files"] = {
        name: _file_sha256(tmp / name) for name in ("episodes.parquet", "steps.parquet")
    }
    return man


def _steps_digest(steps: pd.DataFrame) -> str:
    """Content hash of the step table (independent of the parquet encoding)."""
    return hashlib.sha256(
        pd.util.hash_pandas_object(steps, index=False).to_numpy().tobytes()
    ).hexdigest()


def load_dataset(data_dir: str | os.PathLike[str]) -> MergeDataset:
    """Read a directory written by :func:`save_dataset`.

    Raises
    ------
    FileNotFoundError
        If ``data_dir`` or one of its files does not exist.
    ValueError
        If the files are inconsistent (naming ``data_dir`` and the file).
    """
    d = Path(data_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"data_dir: {d} is not a directory")
    paths = {n: d / n for n in ("manifest.json", "episodes.parquet", "steps.parquet")}
    for name, p in paths.items():
        if not p.is_file():
            raise FileNotFoundError(
                f"data_dir: {d} has no {name} (write it with `pcbf ngsim extract`)"
            )
    manifest, meta, steps = _read_files(d, paths)
    need = {
        "episode_id",
        "period",
        "ego_id",
        "host_id",
        "merge_frame",
        "split",
        "n_steps",
    }
    if not need <= set(meta.columns):
        raise ValueError(
            f"data_dir: {d}/episodes.parquet lacks {sorted(need - set(meta.columns))}"
        )
    groups = {k: g for k, g in steps.groupby("episode_id", sort=False)}
    episodes = [
        _episode(d, m, groups.get(m.episode_id)) for m in meta.itertuples(index=False)
    ]
    return MergeDataset(episodes=tuple(episodes), manifest=manifest)


def _read_files(
    d: Path, paths: dict[str, Path]
) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame]:
    """The manifest and the two tables, their hashes checked against it."""
    try:
        manifest = json.loads(paths["manifest.json"].read_text())
        if not isinstance(manifest, dict):
            raise ValueError("manifest.json is not a JSON object")
        # Written by save_dataset; datasets from before it have none.
        for name, digest in dict(manifest.get("files", {})).items():
            if name in paths and _file_sha256(paths[name]) != digest:
                raise ValueError(
                    f"{name} does not match manifest.json (sha256 differs): a mixed "
                    "or damaged dataset; write it again with `pcbf ngsim extract`"
                )
        meta = pd.read_parquet(paths["episodes.parquet"])
        steps = pd.read_parquet(paths["steps.parquet"])
    except Exception as exc:
        raise ValueError(f"data_dir: {d}: unreadable dataset ({exc})") from exc
    if "files" not in manifest and "steps_sha256" in manifest:
        if _steps_digest(steps) != manifest["steps_sha256"]:
            raise ValueError(
                f"data_dir: {d}/steps.parquet does not match manifest.json "
                "(steps_sha256 differs): a mixed or damaged dataset"
            )
    return manifest, meta, steps


def _episode(d: Path, m: Any, g: pd.DataFrame | None) -> MergeEpisode:
    """The episode of ``episodes.parquet`` row ``m`` from its steps ``g``."""
    if g is None or len(g) != m.n_steps:
        raise ValueError(
            f"data_dir: {d}/steps.parquet: episode {m.episode_id!r} "
            "missing or truncated"
        )
    try:
        kw = {
            name: (
                g[[f"{name}_x", f"{name}_y"]].to_numpy()
                if w == 2
                else g[name].to_numpy()
            )
            for name, w in STEP_COLUMNS
        }
        return MergeEpisode(
            episode_id=m.episode_id,
            period=str(m.period),
            ego_id=int(m.ego_id),
            host_id=int(m.host_id),
            merge_frame=int(m.merge_frame),
            split=str(m.split),
            t=g["t"].to_numpy(),
            frame=g["frame"].to_numpy(),
            **kw,
        )
    except KeyError as exc:
        raise ValueError(f"data_dir: {d}/steps.parquet lacks column {exc}") from exc
