"""Generator of raw NGSIM-format I-80 files with planted ramp merges.

The real raw I-80 files cannot be fetched here, so the loader and the extractor are
tested on files written in the raw format (feet, ft/s, 0.1 s frames) whose merges
are known exactly. Every scenario lives in its own time slot, so vehicles of
different scenarios never share a frame and the expected extraction is exact:

==================  =============================================================
``merge``           ego 7 -> 6 at frame ``fc``; one lane-6 host at a constant gap
                    below 12 m -> one episode, merge frame ``fc``
``two_hosts``       two lane-6 vehicles within 12 m; the closer one is the host
``late``            host 20.25 m behind, closing at 5 m/s: the condition first
                    holds 17 frames after the lane change
``merge_then_5``    ego 7 -> 6 -> 5: still a 7 -> 6 merge
``short_host``      the host is recorded only from 2 s before ``fc``: the episode
                    window is cut to the overlap
``near_miss``       host at 12.5 m (and a lane-5 vehicle at 5 m): dropped
``direct_to_5``     ego 7 -> 5 with a lane-6 vehicle at 5 m: excluded
``ramp_only``       stays in lane 7 next to a lane-6 vehicle: not a candidate
``lane6_through``   starts in lane 6, changes to 5: not a candidate
==================  =============================================================

plus straight background traffic in lanes 1-5 over the whole period, exact
duplicate rows, and Vehicle_IDs that restart at 1 in every period.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import choice

from .._io import atomic_write
from .raw import COMBINED_EXTRA, RAW_COLUMNS
from .scenarios import (
    EXCLUDED,
    PERIOD_START_MS,
    Builder,
    PlantedMerge,
    plant,
    schedule,
)

__all__ = [
    "PERIOD_START_MS",
    "PlantedMerge",
    "SyntheticTruth",
    "generate_period",
    "generate_raw",
    "write_combined_csv",
    "write_txt",
]


@dataclass(frozen=True)
class SyntheticTruth:
    """What was planted in the generated files.

    Attributes
    ----------
    files : tuple of str
        Files written.
    merges : tuple of PlantedMerge
        Merges that must become episodes.
    near_misses, direct_to_5, ramp_only : tuple of (period, vehicle_id)
        Egos that must not become episodes, by reason.
    n_duplicates : int
        Exact duplicate rows inserted per period and format.
    periods : tuple of str
    rows : dict
        I-80 rows written per period (duplicates included).
    """

    files: tuple[str, ...]
    merges: tuple[PlantedMerge, ...]
    near_misses: tuple[tuple[str, int], ...]
    direct_to_5: tuple[tuple[str, int], ...]
    ramp_only: tuple[tuple[str, int], ...]
    n_duplicates: int
    periods: tuple[str, ...]
    rows: dict[str, int] = field(default_factory=dict)


def generate_period(
    period: str,
    rng: np.random.Generator,
    *,
    n_merges: int = 6,
    n_near_miss: int = 2,
    n_direct_to_5: int = 2,
    n_ramp_only: int = 2,
    n_background: int = 40,
    special: bool = True,
) -> tuple[pd.DataFrame, list[PlantedMerge], dict[str, list[int]]]:
    """Generate one 15-minute period in raw NGSIM columns (feet).

    1. The scenarios (module docstring) in a random order, one per
       200-frame slot.
    2. Background vehicles at random times, lanes and speeds
       (:func:`.scenarios.schedule`).
    3. Every vehicle in order of its first frame, so the Vehicle_IDs
       interleave as in real data (:func:`.scenarios.plant`).

    Parameters
    ----------
    period : str
        A key of :data:`PERIOD_START_MS`.
    rng : numpy.random.Generator
    n_merges, n_near_miss, n_direct_to_5, n_ramp_only : int
        Scenario counts (see the module docstring).
    n_background : int
        Straight lane 1-5 vehicles spread over the period.
    special : bool, default True
        Also plant one each of ``two_hosts``, ``late``, ``merge_then_5``,
        ``short_host`` and ``lane6_through``.

    Returns
    -------
    df : pandas.DataFrame
        Raw rows (no duplicates yet), sorted by Vehicle_ID then Frame_ID.
    merges : list of PlantedMerge
    excluded : dict
        ``{"near_miss": [...], "direct_to_5": [...], "ramp_only": [...]}`` ids.
    """
    choice("period", period, tuple(sorted(PERIOD_START_MS)))
    kinds = ["merge"] * n_merges
    if special:
        kinds += ["two_hosts", "late", "merge_then_5", "short_host", "lane6_through"]
    kinds += ["near_miss"] * n_near_miss + ["direct_to_5"] * n_direct_to_5
    kinds += ["ramp_only"] * n_ramp_only
    kinds = [kinds[i] for i in rng.permutation(len(kinds))]
    b = Builder(period, rng)
    merges: list[PlantedMerge] = []
    excluded: dict[str, list[int]] = {key: [] for key in EXCLUDED}
    items = schedule(rng, kinds, n_background)
    for _, what, spec in items:
        if what == "bg":
            f0, dur, lane, v = spec
            frames = np.arange(f0, f0 + dur)
            y = float(rng.uniform(0, 300)) + v * 0.1 * (frames - f0)
            b.vehicle(frames, y, np.full(dur, lane))
        else:
            plant(b, *spec, merges, excluded)
    df = b.frame().sort_values(["Vehicle_ID", "Frame_ID"], ignore_index=True)
    return df, merges, excluded


def _with_duplicates(
    df: pd.DataFrame, n: int, rng: np.random.Generator
) -> pd.DataFrame:
    if n <= 0:
        return df
    idx = rng.choice(len(df), size=n, replace=False)
    return (
        pd.concat([df, df.iloc[idx]]).sort_index(kind="stable").reset_index(drop=True)
    )


def _atomic_text(path: Path, text_writer: Callable[[Path], object]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, text_writer)


def write_txt(df: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    """Write raw rows as an NGSIM per-period text file (no header)."""
    _atomic_text(
        Path(path),
        lambda p: df[list(RAW_COLUMNS)].to_csv(
            p, sep=" ", header=False, index=False, float_format="%.3f"
        ),
    )


def write_combined_csv(
    parts: Sequence[tuple[pd.DataFrame, str]], path: str | os.PathLike[str]
) -> None:
    """Write the US DOT combined CSV from ``(raw rows, location)`` parts.

    The column order and spelling (``v_length``) follow the published file.
    """
    frames = []
    for df, location in parts:
        out = df[list(RAW_COLUMNS)].copy()
        for col in COMBINED_EXTRA[:-1]:  # the zone/section columns, not Location
            out[col] = np.nan
        out["Location"] = location
        frames.append(out)
    full = pd.concat(frames, ignore_index=True)
    # The combined file's order: zone/section columns sit between Lane_ID and
    # Preceding, Location last.
    cols = [*RAW_COLUMNS[:14], *COMBINED_EXTRA[:-1], *RAW_COLUMNS[14:], "Location"]
    full = full[cols].rename(columns={"v_Length": "v_length"})
    _atomic_text(Path(path), lambda p: full.to_csv(p, index=False, float_format="%.3f"))


def generate_raw(
    out_dir: str | os.PathLike[str],
    *,
    seed: int = 0,
    periods: Sequence[str] = ("0400-0415", "0500-0515"),
    formats: Sequence[str] = ("txt", "csv"),
    n_duplicates: int = 25,
    **period_kwargs: int | bool,
) -> SyntheticTruth:
    """Write raw NGSIM files with planted merges and return what was planted.

    Parameters
    ----------
    out_dir : path-like
        Created if needed. Writes ``trajectories-<period>.txt`` per period
        (``"txt"``) and/or ``ngsim_combined.csv`` (``"csv"``), which also holds a
        ``"us-101"`` block with its own merges that must be ignored.
    seed : int
        Everything generated is a function of it.
    periods : sequence of str
        Keys of :data:`PERIOD_START_MS`; Vehicle_IDs restart in each.
    formats : sequence of {"txt", "csv"}
    n_duplicates : int
        Exact duplicate rows inserted per period (and per file).
    **period_kwargs
        Passed to :func:`generate_period`.
    """
    _check_outputs(periods, formats)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    files: list[str] = []
    merges: list[PlantedMerge] = []
    excl: dict[str, list[tuple[str, int]]] = {key: [] for key in EXCLUDED}
    csv_parts: list[tuple[pd.DataFrame, str]] = []  # (rows, location)
    rows: dict[str, int] = {}
    for period in periods:
        df, m, ex = generate_period(period, rng, **period_kwargs)  # type: ignore[arg-type]
        merges += m
        for key, ids in ex.items():
            excl[key] += [(period, i) for i in ids]
        df = _with_duplicates(df, n_duplicates, rng)
        rows[period] = len(df)
        if "txt" in formats:
            files.append(str(out / f"trajectories-{period}.txt"))
            write_txt(df, files[-1])
        csv_parts.append((df, "i-80"))
    if "csv" in formats:
        # Another location recorded at the same time, with its own ids and merges.
        other, _, _ = generate_period(periods[0], rng, **period_kwargs)  # type: ignore[arg-type]
        files.append(str(out / "ngsim_combined.csv"))
        write_combined_csv([*csv_parts, (other, "us-101")], files[-1])
    return SyntheticTruth(
        files=tuple(files),
        merges=tuple(merges),
        near_misses=tuple(excl["near_miss"]),
        direct_to_5=tuple(excl["direct_to_5"]),
        ramp_only=tuple(excl["ramp_only"]),
        n_duplicates=n_duplicates,
        periods=tuple(periods),
        rows=rows,
    )


def _check_outputs(periods: Sequence[str], formats: Sequence[str]) -> None:
    """``formats`` a non-empty subset of txt/csv, ``periods`` distinct."""
    if not formats or set(formats) - {"txt", "csv"}:
        raise InvalidArgumentError(
            "formats", f"must be a non-empty subset of ['csv', 'txt'], got {formats!r}"
        )
    if len(set(periods)) != len(periods) or not periods:
        raise InvalidArgumentError(
            "periods", f"must be distinct and non-empty, got {periods!r}"
        )
