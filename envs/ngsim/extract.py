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

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pcbf_filter.errors import InvalidArgumentError, InvalidTypeError
from pcbf_filter.validation import instance

from .config import ExtractConfig
from .episodes import SPLITS, MergeDataset, MergeEpisode
from .loader import FRAME_DT
from .storage import load_dataset, save_dataset
from .tracks import track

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


_COUNTS = (
    "ramp_starters",
    "candidates",
    "excluded_direct_to_5",
    "excluded_other_change",
    "never_left_ramp",
    "no_host",
    "too_short",
    "episodes",
)
_KEY = ["period", "vehicle_id"]


def extract_merges(
    df: pd.DataFrame, config: ExtractConfig | None = None, **kwargs: Any
) -> tuple[list[MergeEpisode], dict[str, int]]:
    """Extract one-on-one merge episodes from loaded rows (rules: module docstring).

    1. Keep the needed columns, sorted by period, vehicle and frame.
    2. Ego candidates (rule 1): :func:`_candidates`.
    3. Their hosts at the merge frame (rules 2 and 3): :func:`_hosts`.
    4. The windows around the merge frames (rule 4): :func:`_episodes`.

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
            raise InvalidArgumentError(
                "df", f"missing column {col!r}; load it with envs.ngsim.loader"
            )
    data = df[list(required)].copy()
    data["period"] = data["period"].astype(str)
    data = data.sort_values(["period", "vehicle_id", "frame_id"], ignore_index=True)
    counts = dict.fromkeys(_COUNTS, 0)
    cands = _candidates(data, cfg, counts)
    if cands is None:
        return [], counts
    hosts = _hosts(data, cands, cfg)
    counts["no_host"] = counts["candidates"] - len(hosts)
    episodes = _episodes(data, hosts, cfg, counts)
    counts["episodes"] = len(episodes)
    return episodes, counts


def _candidates(
    data: pd.DataFrame, cfg: ExtractConfig, counts: dict[str, int]
) -> pd.DataFrame | None:
    """Rule 1: the vehicles that start in the ramp lane and whose first lane
    change is into the auxiliary lane, with the frame they enter it
    (``enter_frame``); None if there are none. Fills the ramp counts."""
    first_lane = data.groupby(_KEY, sort=False)["lane_id"].transform("first").to_numpy()
    starters = data.loc[first_lane == cfg.ramp_lane]
    if starters.empty:
        return None
    s_lane = starters["lane_id"].to_numpy()
    counts["ramp_starters"] = starters.groupby(_KEY, sort=False).ngroups
    # the first row that is not in the ramp lane, per vehicle
    off = starters.loc[s_lane != cfg.ramp_lane]
    first_off = off.groupby(_KEY, sort=False).head(1)
    counts["never_left_ramp"] = counts["ramp_starters"] - len(first_off)
    to_aux = first_off["lane_id"].to_numpy() == cfg.aux_lane
    to_5 = first_off["lane_id"].to_numpy() == cfg.aux_lane - 1
    counts["excluded_direct_to_5"] = int(to_5.sum())
    counts["excluded_other_change"] = int((~to_aux & ~to_5).sum())
    cands = first_off.loc[to_aux, ["period", "vehicle_id", "frame_id"]]
    counts["candidates"] = len(cands)
    if cands.empty:
        return None
    return cands.rename(columns={"frame_id": "enter_frame"})


def _hosts(data: pd.DataFrame, cands: pd.DataFrame, cfg: ExtractConfig) -> pd.DataFrame:
    """Rules 2 and 3: per candidate, the first frame of its first stay in the
    auxiliary lane where another vehicle of that lane is within
    ``host_distance``, and the closest such vehicle (ties: lower id), as rows
    ``period, vehicle_id, frame_id, vehicle_id_h``."""
    # the ego's first stay in the auxiliary lane: from entry until it leaves lane 6
    ego_rows = data.merge(cands, on=_KEY, how="inner")
    ego_rows = ego_rows.loc[ego_rows["frame_id"] >= ego_rows["enter_frame"]]
    in_aux = ego_rows["lane_id"].to_numpy() == cfg.aux_lane
    left = (~in_aux).astype(np.int64)
    left_cum = (
        pd.Series(left)
        .groupby([ego_rows["period"].to_numpy(), ego_rows["vehicle_id"].to_numpy()])
        .cumsum()
        .to_numpy()
    )
    cols = ["period", "vehicle_id", "frame_id", "local_x", "local_y"]
    stint = ego_rows.loc[in_aux & (left_cum == 0), cols]
    aux = data.loc[data["lane_id"].to_numpy() == cfg.aux_lane, cols]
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
    return pairs.groupby(_KEY, sort=False).head(1)


def _episodes(
    data: pd.DataFrame,
    hosts: pd.DataFrame,
    cfg: ExtractConfig,
    counts: dict[str, int],
) -> list[MergeEpisode]:
    """Rule 4: each ego/host pair on the frames ``[merge - before, merge +
    after]`` where both are recorded; windows shorter than ``min_duration``
    (or 2 frames) are dropped and counted as ``too_short``."""
    by_vehicle = {k: g for k, g in data.groupby(_KEY, sort=False)}
    before = round(cfg.before / FRAME_DT)
    after = round(cfg.after / FRAME_DT)
    min_steps = round(cfg.min_duration / FRAME_DT) + 1
    episodes: list[MergeEpisode] = []
    for row in hosts.sort_values(_KEY).itertuples(index=False):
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
        e = track(ego, grid, cfg.smooth_window)
        h = track(host, grid, cfg.smooth_window)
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
    return episodes


def _config(config: ExtractConfig | None, kwargs: dict[str, Any]) -> ExtractConfig:
    if config is not None and kwargs:
        raise InvalidTypeError(
            "config", "pass either config or keyword fields, not both"
        )
    if config is None:
        return ExtractConfig.from_dict(kwargs)
    return instance("config", config, ExtractConfig, "an ExtractConfig")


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

    cfg = ExtractConfig() if config is None else config
    instance("config", cfg, ExtractConfig, "an ExtractConfig")
    paths = [Path(p) for p in raw_paths]
    df = load_raw_many(paths, cache=cache, cache_dir=cache_dir)
    episodes, counts = extract_merges(df, cfg)
    if not episodes and not force:
        _nothing_found(paths, cfg, counts, out_dir)
    episodes = split_episodes(episodes, seed=cfg.seed, fractions=cfg.split_fractions)
    manifest: dict[str, Any] = {
        "sources": _sources(paths, df.attrs["ngsim"]["sources"]),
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


def _nothing_found(
    paths: list[Path],
    cfg: ExtractConfig,
    counts: dict[str, int],
    out_dir: str | os.PathLike[str],
) -> None:
    """Raise the ``ValueError`` of :func:`build_dataset` that found no merge,
    saying at which rule the raw files stopped."""
    names = ", ".join(p.name for p in paths)
    if counts["ramp_starters"] == 0:
        why = f"no vehicle starts in the ramp lane (Lane_ID {cfg.ramp_lane})"
    elif counts["candidates"] == 0:
        why = (
            f"no ramp vehicle's first lane change is {cfg.ramp_lane} -> {cfg.aux_lane}"
        )
    else:
        why = f"counts {counts}"
    raise ValueError(
        f"raw_paths: no merge episodes in {names}: {why}; nothing written "
        f"to {out_dir} (force=True / --force writes an empty dataset)"
    )


def _sources(paths: list[Path], metas: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The manifest's description of each raw file."""
    sources = []
    for p, meta in zip(paths, metas, strict=True):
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
    return sources
