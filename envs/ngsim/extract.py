"""One-on-one ramp-merge episodes from loaded NGSIM I-80 rows (paper app. D).

Rules
-----
1. **Ego candidates** start in lane 7 (the on-ramp) and their first lane change is
   7 -> 6 (into the auxiliary lane). Vehicles whose first change is 7 -> 5 (or to any
   other lane) are excluded; vehicles that never leave lane 7 are not candidates.
2. **Merge frame.** The ego's frames are sorted; during its first stay in lane 6 the
   merge condition is "another vehicle is in lane 6 at the same frame within
   ``host_distance`` (|Local_Y difference| by default)". The first frame where it
   holds is the merge frame; freeway oscillations make the condition hold on and
   off later, which is ignored.
3. **Host** is the closest such vehicle at the merge frame (ties: lower id). Egos for
   which the condition never holds are dropped, so every episode is one-on-one.
4. **Window.** Frames ``[merge - before, merge + after]`` where both vehicles are
   recorded, on the common 0.1 s frame grid (gaps interpolated linearly); windows
   shorter than ``min_duration`` are dropped.

Frame convention: ``x = Local_Y`` (longitudinal, downstream positive) and
``y = Local_X`` (lateral, increasing away from the median, i.e. towards the ramp),
in metres. This frame is left-handed; headings ``psi = atan2(dy, dx)`` are measured
in it, so a merge (ramp -> auxiliary lane, decreasing Local_X) has ``psi < 0``.
Velocities are the derivative of the smoothed path, so ``p' = v`` holds on the grid.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pcbf_filter.validation import check_config_keys

from .loader import FRAME_DT, atomic_write

__all__ = [
    "SPLITS",
    "ExtractConfig",
    "MergeDataset",
    "MergeEpisode",
    "build_dataset",
    "extract_merges",
    "load_dataset",
    "save_dataset",
    "split_episodes",
]

SPLITS: tuple[str, ...] = ("train", "val", "test")
DATASET_VERSION = 1
#: The files of a dataset directory; ``manifest.json`` holds the others' sha256.
DATASET_FILES: tuple[str, ...] = ("episodes.parquet", "steps.parquet", "manifest.json")


@dataclass(frozen=True)
class ExtractConfig:
    """Parameters of the merge extraction.

    Parameters
    ----------
    host_distance : float, default 12.0
        Merge-condition distance [m] (paper app. D).
    before, after : float, default 5.0
        Window around the merge frame [s].
    seed : int, default 0
        Seed of the train/val/test split.
    ramp_lane, aux_lane : int, default 7, 6
        Lane_ID of the on-ramp and of the auxiliary lane.
    distance_metric : {"longitudinal", "euclidean"}, default "longitudinal"
        ``|dLocal_Y|`` or the centre distance.
    smooth_window : int, default 5
        Odd moving-average length [frames] applied to positions before deriving
        heading and velocity; 1 disables smoothing.
    min_duration : float, default 1.0
        Shortest accepted window [s].
    split_fractions : tuple of 3 floats, default (0.8, 0.1, 0.1)
    """

    host_distance: float = 12.0
    before: float = 5.0
    after: float = 5.0
    seed: int = 0
    ramp_lane: int = 7
    aux_lane: int = 6
    distance_metric: str = "longitudinal"
    smooth_window: int = 5
    min_duration: float = 1.0
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def __post_init__(self) -> None:
        for name in ("host_distance", "before", "after", "min_duration"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not np.isfinite(v)
            ):
                raise ValueError(f"{name}: must be a finite number, got {v!r}")
            if v < 0 or (name == "host_distance" and v == 0):
                raise ValueError(
                    f"{name}: must be "
                    f"{'> 0' if name == 'host_distance' else '>= 0'}, got {v!r}"
                )
            object.__setattr__(self, name, float(v))
        for name in ("seed", "ramp_lane", "aux_lane", "smooth_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name}: must be an int, got {type(v).__name__}")
        if self.ramp_lane == self.aux_lane:
            raise ValueError("aux_lane: must differ from ramp_lane")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError(
                f"smooth_window: must be an odd int >= 1, got {self.smooth_window}"
            )
        if self.distance_metric not in ("longitudinal", "euclidean"):
            raise ValueError(
                "distance_metric: must be 'longitudinal' or 'euclidean', "
                f"got {self.distance_metric!r}"
            )
        fr = tuple(float(f) for f in self.split_fractions)
        if len(fr) != 3 or any(f < 0 for f in fr) or abs(sum(fr) - 1.0) > 1e-9:
            raise ValueError(
                f"split_fractions: three non-negative numbers summing to 1, got {fr}"
            )
        object.__setattr__(self, "split_fractions", fr)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ExtractConfig:
        """Build from a mapping; unknown (misspelt) keys raise
        :class:`pcbf_filter.UnknownKeyError` (a ``ValueError``)."""
        check_config_keys(cls, values)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["split_fractions"] = list(self.split_fractions)
        return d


def _ro(a: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class MergeEpisode:
    """One ego/host pair around a merge, on a common 0.1 s grid of ``T`` steps.

    Attributes
    ----------
    episode_id : str
        ``"<period>:<ego_id>"``.
    period : str
    ego_id, host_id : int
        Vehicle_IDs (unique within the period).
    merge_frame : int
        Frame_ID where the merge condition first holds.
    split : str
        ``"train"``, ``"val"``, ``"test"`` or ``""`` (not split yet).
    t : ndarray, shape (T,), [s]
        Time relative to the merge frame.
    frame : ndarray of int, shape (T,)
    ego_p, host_p : ndarray, shape (T, 2), [m]
        ``(Local_Y, Local_X)`` positions.
    ego_v, host_v : ndarray, shape (T, 2), [m/s]
        Path-derived velocities.
    ego_psi, host_psi : ndarray, shape (T,), [rad]
        Headings ``atan2`` of the smoothed displacement.
    ego_lane, host_lane : ndarray of int, shape (T,)
    """

    episode_id: str
    period: str
    ego_id: int
    host_id: int
    merge_frame: int
    t: np.ndarray
    frame: np.ndarray
    ego_p: np.ndarray
    ego_v: np.ndarray
    ego_psi: np.ndarray
    ego_lane: np.ndarray
    host_p: np.ndarray
    host_v: np.ndarray
    host_psi: np.ndarray
    host_lane: np.ndarray
    split: str = ""

    def __post_init__(self) -> None:
        n = len(self.t)
        if n < 2:
            raise ValueError(f"t: an episode needs at least 2 steps, got {n}")
        for name in ("t", "ego_psi", "host_psi"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        for name in ("frame", "ego_lane", "host_lane"):
            object.__setattr__(self, name, _ro(getattr(self, name), np.int64))
        for name in ("ego_p", "ego_v", "host_p", "host_v"):
            arr = _ro(getattr(self, name))
            if arr.shape != (n, 2):
                raise ValueError(f"{name}: expected shape ({n}, 2), got {arr.shape}")
            object.__setattr__(self, name, arr)
        for name in ("ego_psi", "host_psi", "frame", "ego_lane", "host_lane"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},)")
        if self.split not in ("", *SPLITS):
            raise ValueError(
                f"split: must be one of {SPLITS} or '', got {self.split!r}"
            )

    @property
    def n_steps(self) -> int:
        return len(self.t)

    @property
    def merge_index(self) -> int:
        """Index of ``t == 0`` (the merge frame) in the grid."""
        return int(np.argmin(np.abs(self.t)))

    def distance(self) -> np.ndarray:
        """Ego-host centre distance per step, shape (T,), [m]."""
        return np.linalg.norm(self.host_p - self.ego_p, axis=1)


@dataclass(frozen=True)
class MergeDataset:
    """Episodes plus the manifest describing how they were made."""

    episodes: tuple[MergeEpisode, ...]
    manifest: dict[str, Any] = field(default_factory=dict)

    def split(self, name: str) -> tuple[MergeEpisode, ...]:
        """Episodes of split ``name`` (``"train"``, ``"val"``, ``"test"``)."""
        if name not in SPLITS:
            raise ValueError(f"split: must be one of {SPLITS}, got {name!r}")
        return tuple(e for e in self.episodes if e.split == name)

    def __len__(self) -> int:
        return len(self.episodes)


# ------------------------------------------------------------------------ extraction


def _smooth(a: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average whose window shrinks symmetrically at the ends.

    A symmetric window keeps straight constant-speed motion exact up to the
    boundary (edge padding would bias the end speeds towards zero).
    """
    n = len(a)
    if w == 1 or n < 3:
        return a.copy()
    idx = np.arange(n)
    hw = np.minimum(w // 2, np.minimum(idx, n - 1 - idx))
    c = np.vstack([np.zeros((1, a.shape[1])), np.cumsum(a, axis=0)])
    return (c[idx + hw + 1] - c[idx - hw]) / (2 * hw + 1)[:, None]


def _kinematics(p: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (T,2) [m/s] and heading (T,) [rad] from positions (T,2)."""
    s = _smooth(p, w)
    d = np.gradient(s, axis=0)
    v = d / FRAME_DT
    moving = np.linalg.norm(d, axis=1) > 1e-4  # below 1 mm/frame the angle is noise
    psi = np.arctan2(d[:, 1], d[:, 0])
    if not moving.all():
        idx = np.where(moving, np.arange(len(psi)), -1)
        idx = np.maximum.accumulate(idx)
        first = int(np.argmax(moving)) if moving.any() else -1
        idx[idx < 0] = first
        psi = np.where(idx >= 0, psi[np.maximum(idx, 0)], 0.0)
    return v, psi


def _track(rows: pd.DataFrame, grid: np.ndarray, w: int) -> dict[str, np.ndarray]:
    f = rows["frame_id"].to_numpy()
    # derive kinematics on a grid extended by the smoothing half-width (where the
    # vehicle is recorded), so the window's end points are interior points
    margin = w // 2 + 1
    lo = max(int(grid[0]) - margin, int(f[0]))
    hi = min(int(grid[-1]) + margin, int(f[-1]))
    ext = np.arange(lo, hi + 1)
    x = np.interp(ext, f, rows["local_y"].to_numpy())
    y = np.interp(ext, f, rows["local_x"].to_numpy())
    v, psi = _kinematics(np.column_stack([x, y]), w)
    sel = slice(int(grid[0]) - lo, int(grid[0]) - lo + len(grid))
    lanes = rows["lane_id"].to_numpy()
    lane = lanes[np.clip(np.searchsorted(f, grid, side="right") - 1, 0, len(f) - 1)]
    return {
        "p": np.column_stack([x, y])[sel],
        "v": v[sel],
        "psi": psi[sel],
        "lane": lane,
    }


def extract_merges(
    df: pd.DataFrame, config: ExtractConfig | None = None, **kwargs: Any
) -> tuple[list[MergeEpisode], dict[str, int]]:
    """Extract one-on-one merge episodes from loaded rows.

    Parameters
    ----------
    df : pandas.DataFrame
        Output of :func:`envs.ngsim.loader.load_raw` / ``load_raw_many``.
    config : ExtractConfig, optional
        Or its fields as keywords (misspelt keys raise).

    Returns
    -------
    episodes : list of MergeEpisode
        Sorted by ``(period, ego_id)``, unsplit (``split == ""``).
    counts : dict
        ``ramp_starters``, ``candidates`` (first change 7 -> 6),
        ``excluded_direct_to_5``, ``excluded_other_change``, ``never_left_ramp``,
        ``no_host``, ``too_short``, ``episodes``.
    """
    cfg = _config(config, kwargs)
    required = ("period", "vehicle_id", "frame_id", "local_x", "local_y", "lane_id")
    for col in required:
        if col not in df.columns:
            raise ValueError(
                f"df: missing column {col!r}; load it with envs.ngsim.loader"
            )
    data = df[list(required)].copy()
    data["period"] = data["period"].astype(str)
    data = data.sort_values(["period", "vehicle_id", "frame_id"], ignore_index=True)
    counts = dict.fromkeys(
        (
            "ramp_starters",
            "candidates",
            "excluded_direct_to_5",
            "excluded_other_change",
            "never_left_ramp",
            "no_host",
            "too_short",
            "episodes",
        ),
        0,
    )
    key = ["period", "vehicle_id"]
    lane = data["lane_id"].to_numpy()
    first_lane = data.groupby(key, sort=False)["lane_id"].transform("first").to_numpy()
    starters = data.loc[first_lane == cfg.ramp_lane]
    if starters.empty:
        return [], counts
    s_lane = starters["lane_id"].to_numpy()
    s_groups = starters.groupby(key, sort=False)
    counts["ramp_starters"] = s_groups.ngroups
    # the first row that is not in the ramp lane, per vehicle
    off = starters.loc[s_lane != cfg.ramp_lane]
    first_off = off.groupby(key, sort=False).head(1)
    counts["never_left_ramp"] = counts["ramp_starters"] - len(first_off)
    to_aux = first_off["lane_id"].to_numpy() == cfg.aux_lane
    to_5 = first_off["lane_id"].to_numpy() == cfg.aux_lane - 1
    counts["excluded_direct_to_5"] = int(to_5.sum())
    counts["excluded_other_change"] = int((~to_aux & ~to_5).sum())
    cands = first_off.loc[to_aux, ["period", "vehicle_id", "frame_id"]]
    counts["candidates"] = len(cands)
    if cands.empty:
        return [], counts
    cands = cands.rename(columns={"frame_id": "enter_frame"})
    # the ego's first stay in the auxiliary lane: from entry until it leaves lane 6
    ego_rows = data.merge(cands, on=key, how="inner")
    ego_rows = ego_rows.loc[ego_rows["frame_id"] >= ego_rows["enter_frame"]]
    in_aux = ego_rows["lane_id"].to_numpy() == cfg.aux_lane
    left = (~in_aux).astype(np.int64)
    left_cum = (
        pd.Series(left)
        .groupby([ego_rows["period"].to_numpy(), ego_rows["vehicle_id"].to_numpy()])
        .cumsum()
        .to_numpy()
    )
    stint = ego_rows.loc[
        in_aux & (left_cum == 0),
        ["period", "vehicle_id", "frame_id", "local_x", "local_y"],
    ]
    aux = data.loc[
        lane == cfg.aux_lane, ["period", "vehicle_id", "frame_id", "local_x", "local_y"]
    ]
    pairs = stint.merge(aux, on=["period", "frame_id"], suffixes=("", "_h"))
    pairs = pairs.loc[pairs["vehicle_id"] != pairs["vehicle_id_h"]]
    dy = (pairs["local_y_h"] - pairs["local_y"]).to_numpy()
    if cfg.distance_metric == "longitudinal":
        dist = np.abs(dy)
    else:
        dist = np.hypot(dy, (pairs["local_x_h"] - pairs["local_x"]).to_numpy())
    pairs = pairs.assign(dist=dist).loc[dist < cfg.host_distance]
    pairs = pairs.sort_values(
        ["period", "vehicle_id", "frame_id", "dist", "vehicle_id_h"]
    )
    hosts = pairs.groupby(key, sort=False).head(1)
    counts["no_host"] = counts["candidates"] - len(hosts)

    by_vehicle = {k: g for k, g in data.groupby(key, sort=False)}
    before = round(cfg.before / FRAME_DT)
    after = round(cfg.after / FRAME_DT)
    min_steps = round(cfg.min_duration / FRAME_DT) + 1
    episodes: list[MergeEpisode] = []
    for row in hosts.sort_values(key).itertuples(index=False):
        period, ego_id, fm, host_id = (
            row.period,
            int(row.vehicle_id),
            int(row.frame_id),
            int(row.vehicle_id_h),
        )
        ego = by_vehicle[(period, ego_id)]
        host = by_vehicle[(period, host_id)]
        lo = max(
            fm - before, int(ego["frame_id"].iloc[0]), int(host["frame_id"].iloc[0])
        )
        hi = min(
            fm + after, int(ego["frame_id"].iloc[-1]), int(host["frame_id"].iloc[-1])
        )
        if hi - lo + 1 < max(min_steps, 2):
            counts["too_short"] += 1
            continue
        grid = np.arange(lo, hi + 1)
        e = _track(ego, grid, cfg.smooth_window)
        h = _track(host, grid, cfg.smooth_window)
        episodes.append(
            MergeEpisode(
                episode_id=f"{period}:{ego_id}",
                period=period,
                ego_id=ego_id,
                host_id=host_id,
                merge_frame=fm,
                t=(grid - fm) * FRAME_DT,
                frame=grid,
                ego_p=e["p"],
                ego_v=e["v"],
                ego_psi=e["psi"],
                ego_lane=e["lane"],
                host_p=h["p"],
                host_v=h["v"],
                host_psi=h["psi"],
                host_lane=h["lane"],
            )
        )
    counts["episodes"] = len(episodes)
    return episodes, counts


def _config(config: ExtractConfig | None, kwargs: dict[str, Any]) -> ExtractConfig:
    if config is not None and kwargs:
        raise TypeError("pass either config or keyword fields, not both")
    if config is None:
        return ExtractConfig.from_dict(kwargs)
    if not isinstance(config, ExtractConfig):
        raise TypeError(f"config: expected ExtractConfig, got {type(config).__name__}")
    return config


def split_episodes(
    episodes: Sequence[MergeEpisode],
    *,
    seed: int = 0,
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
) -> list[MergeEpisode]:
    """Assign train/val/test by ego, deterministically for a given ``seed``.

    The egos (``(period, ego_id)``) are sorted, permuted with ``seed`` and cut by
    ``fractions`` (rounded; with 3 or more egos val and test get at least one each
    when their fraction is positive). Every ego's episodes land in one split.
    """
    egos = sorted({(e.period, e.ego_id) for e in episodes})
    n = len(egos)
    perm = np.random.default_rng(seed).permutation(n)
    n_val = round(n * fractions[1])
    n_test = round(n * fractions[2])
    if n >= 3:
        n_val = max(n_val, 1 if fractions[1] > 0 else 0)
        n_test = max(n_test, 1 if fractions[2] > 0 else 0)
    n_train = n - n_val - n_test
    which: dict[tuple[str, int], str] = {}
    for rank, i in enumerate(perm):
        which[egos[i]] = (
            "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
        )
    return [dataclasses.replace(e, split=which[(e.period, e.ego_id)]) for e in episodes]


# ----------------------------------------------------------------------------- I/O

_STEP_COLUMNS = (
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
    for name, width in _STEP_COLUMNS:
        for col in (f"{name}_x", f"{name}_y") if width == 2 else (name,):
            cols[col] = []
    for e in episodes:
        cols["episode_id"].append(np.full(e.n_steps, e.episode_id, dtype=object))
        cols["t"].append(e.t)
        cols["frame"].append(e.frame)
        for name, width in _STEP_COLUMNS:
            arr = getattr(e, name)
            if width == 2:
                cols[f"{name}_x"].append(arr[:, 0])
                cols[f"{name}_y"].append(arr[:, 1])
            else:
                cols[name].append(arr)
    return pd.DataFrame(
        {k: np.concatenate(v) if v else np.array([]) for k, v in cols.items()}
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
    ValueError
        If ``episodes`` is empty, ``out_dir`` already holds a dataset and
        ``force`` is False.
    """
    out = Path(out_dir)
    if not episodes and not force and (out / "manifest.json").is_file():
        raise ValueError(
            f"out_dir: refusing to replace the dataset in {out} with an empty one "
            "(no episodes); pass force=True (--force) to do it anyway"
        )
    meta = pd.DataFrame(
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
    steps = _steps_frame(episodes)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{secrets.token_hex(4)}")
    tmp.mkdir(mode=0o777)
    try:
        meta.to_parquet(tmp / "episodes.parquet", index=False)
        steps.to_parquet(tmp / "steps.parquet", index=False, compression="zstd")
        man = dict(manifest)
        man["version"] = DATASET_VERSION
        man["n_episodes"] = len(episodes)
        man["splits"] = {s: sum(e.split == s for e in episodes) for s in SPLITS}
        man["split_egos"] = {
            s: sorted(e.episode_id for e in episodes if e.split == s) for s in SPLITS
        }
        man["steps_sha256"] = _steps_digest(steps)
        man["files"] = {
            name: _file_sha256(tmp / name)
            for name in ("episodes.parquet", "steps.parquet")
        }
        text = json.dumps(man, indent=2, sort_keys=True)
        atomic_write(tmp / "manifest.json", text + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out / "manifest.json"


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
    episodes = []
    groups = {k: g for k, g in steps.groupby("episode_id", sort=False)}
    for m in meta.itertuples(index=False):
        g = groups.get(m.episode_id)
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
                for name, w in _STEP_COLUMNS
            }
            episodes.append(
                MergeEpisode(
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
            )
        except KeyError as exc:
            raise ValueError(f"data_dir: {d}/steps.parquet lacks column {exc}") from exc
    return MergeDataset(episodes=tuple(episodes), manifest=manifest)


def build_dataset(
    raw_paths: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: ExtractConfig | None = None,
    *,
    cache: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    extra_manifest: dict[str, Any] | None = None,
    force: bool = False,
) -> MergeDataset:
    """Load raw files, extract and split the merges, write them to ``out_dir``.

    Parameters
    ----------
    raw_paths : sequence of path-like
        Raw NGSIM files (any mix of text files and combined CSVs).
    out_dir : path-like
        Receives ``episodes.parquet``, ``steps.parquet`` and ``manifest.json``.
    config : ExtractConfig, optional
    cache, cache_dir
        Passed to :func:`envs.ngsim.loader.load_raw`.
    extra_manifest : dict, optional
        Merged into the manifest (e.g. ``{"synthetic": True}``).
    force : bool, default False
        Write a dataset even if no episode was found (replacing ``out_dir``).

    Returns
    -------
    MergeDataset
        The split episodes and the manifest written.

    Raises
    ------
    ValueError
        If no merge episode was found and ``force`` is False (nothing is
        written, so an existing dataset is kept).
    """
    from .loader import load_raw_many

    cfg = config if config is not None else ExtractConfig()
    if not isinstance(cfg, ExtractConfig):
        raise TypeError(f"config: expected ExtractConfig, got {type(cfg).__name__}")
    paths = [Path(p) for p in raw_paths]
    df = load_raw_many(paths, cache=cache, cache_dir=cache_dir)
    episodes, counts = extract_merges(df, cfg)
    if not episodes and not force:
        names = ", ".join(p.name for p in paths)
        if counts["ramp_starters"] == 0:
            why = f"no vehicle starts in the ramp lane (Lane_ID {cfg.ramp_lane})"
        elif counts["candidates"] == 0:
            why = (
                f"no ramp vehicle's first lane change is {cfg.ramp_lane} -> "
                f"{cfg.aux_lane}"
            )
        else:
            why = f"counts {counts}"
        raise ValueError(
            f"raw_paths: no merge episodes in {names}: {why}; nothing written "
            f"to {out_dir} (force=True / --force writes an empty dataset)"
        )
    episodes = split_episodes(episodes, seed=cfg.seed, fractions=cfg.split_fractions)
    sources = []
    for p, meta in zip(paths, df.attrs["ngsim"]["sources"], strict=True):
        st = p.stat()
        sources.append(
            {
                "path": str(p),
                "name": p.name,
                "size": st.st_size,
                "mtime_ns": st.st_mtime_ns,
                "format": meta.get("format"),
                "rows_read": meta.get("rows_read"),
                "duplicates_dropped": meta.get("duplicates_dropped"),
                "periods": meta.get("periods"),
            }
        )
    manifest: dict[str, Any] = {
        "sources": sources,
        "rows": len(df),
        "periods": sorted(str(p) for p in df["period"].unique()),
        "counts": counts,
        "parameters": cfg.to_dict(),
        "frame": {"x": "Local_Y [m]", "y": "Local_X [m]", "dt": FRAME_DT},
        "synthetic": False,
    }
    del df
    manifest.update(extra_manifest or {})
    save_dataset(episodes, out_dir, manifest=manifest, force=force)
    return load_dataset(out_dir)
