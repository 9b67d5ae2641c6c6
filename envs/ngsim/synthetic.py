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

from .._io import atomic_write
from .loader import (
    COMBINED_EXTRA,
    FEET_COLUMNS,
    FT_TO_M,
    INT_COLUMNS,
    RAW_COLUMNS,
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

# 2005-04-13 16:00 / 17:00 / 17:15 PDT as ms since the epoch (UTC).
PERIOD_START_MS: dict[str, int] = {
    "0400-0415": 1113433200000,
    "0500-0515": 1113436800000,
    "0515-0530": 1113437700000,
}
_LANE_WIDTH_FT = 12.0
_SLOT = 200  # frames per scenario slot
_HALF = 70  # frames recorded either side of the lane change
_LC_FRAMES = 30  # duration of a lateral lane change (3 s)
_M = 1.0 / FT_TO_M  # metres -> feet


def _lane_centre(lane: int) -> float:
    return (lane - 0.5) * _LANE_WIDTH_FT


@dataclass(frozen=True)
class PlantedMerge:
    """One merge the extractor must find (ids are per period)."""

    period: str
    ego_id: int
    host_id: int
    merge_frame: int
    kind: str
    n_steps: int  # episode length with before = after = 5 s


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


class _Builder:
    """Accumulates vehicles of one period, in feet."""

    def __init__(self, period: str, rng: np.random.Generator) -> None:
        self.period = period
        self.rng = rng
        self.rows: list[np.ndarray] = []
        self.next_id = 1

    def vehicle(
        self,
        frames: np.ndarray,
        y_ft: np.ndarray,
        lanes: np.ndarray,
        changes: Sequence[tuple[int, int, int]] = (),
    ) -> int:
        """Add one vehicle; ``changes`` are (frame, from_lane, to_lane)."""
        vid = self.next_id
        self.next_id += 1
        x = np.full(len(frames), _lane_centre(int(lanes[0])), dtype=float)
        for fc, a, b in changes:
            # cosine lateral profile centred on the Lane_ID switch frame
            s = np.clip((frames - (fc - _LC_FRAMES / 2)) / _LC_FRAMES, 0.0, 1.0)
            x += (_lane_centre(b) - _lane_centre(a)) * 0.5 * (1 - np.cos(np.pi * s))
        vel = np.gradient(y_ft, 0.1) if len(frames) > 1 else np.zeros(1)
        acc = np.gradient(vel, 0.1) if len(frames) > 1 else np.zeros(1)
        n = len(frames)
        start = PERIOD_START_MS[self.period]
        length = float(self.rng.uniform(13.0, 17.0))
        block = np.column_stack(
            [
                np.full(n, vid),
                frames,
                np.full(n, n),
                start + 100 * frames.astype(np.int64),
                x,
                y_ft,
                6042000.0 + x,
                2133000.0 + y_ft,
                np.full(n, length),
                np.full(n, 6.0),
                np.full(n, 2),
                vel,
                acc,
                lanes,
                np.zeros(n),
                np.zeros(n),
                np.zeros(n),
                np.zeros(n),
            ]
        )
        self.rows.append(block)
        return vid

    def frame(self) -> pd.DataFrame:
        arr = np.concatenate(self.rows)
        df = pd.DataFrame(arr, columns=list(RAW_COLUMNS))
        for col in INT_COLUMNS:
            df[col] = df[col].astype(np.int64)
        for col in (*FEET_COLUMNS, "Time_Headway"):
            df[col] = df[col].round(3)
        return df


def _lanes(
    frames: np.ndarray, first: int, changes: Sequence[tuple[int, int, int]]
) -> np.ndarray:
    lanes = np.full(len(frames), first, dtype=np.int64)
    for fc, _a, b in changes:
        lanes[frames >= fc] = b
    return lanes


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
    if period not in PERIOD_START_MS:
        raise ValueError(
            f"period: must be one of {sorted(PERIOD_START_MS)}, got {period!r}"
        )
    kinds = ["merge"] * n_merges
    if special:
        kinds += ["two_hosts", "late", "merge_then_5", "short_host", "lane6_through"]
    kinds += ["near_miss"] * n_near_miss + ["direct_to_5"] * n_direct_to_5
    kinds += ["ramp_only"] * n_ramp_only
    order = rng.permutation(len(kinds))
    kinds = [kinds[i] for i in order]
    b = _Builder(period, rng)
    merges: list[PlantedMerge] = []
    excluded: dict[str, list[int]] = {
        "near_miss": [],
        "direct_to_5": [],
        "ramp_only": [],
    }
    n_frames_total = (len(kinds) + 1) * _SLOT
    # Background first so that IDs interleave with the scenarios as in real data.
    bg_specs = []
    for _ in range(n_background):
        dur = int(rng.integers(100, 300))
        f0 = int(rng.integers(1, max(2, n_frames_total - dur)))
        bg_specs.append((f0, dur, int(rng.integers(1, 6)), float(rng.uniform(20, 50))))
    events = [(k * _SLOT + _SLOT // 2 + _HALF, kind) for k, kind in enumerate(kinds)]
    items = [(f0, "bg", spec) for spec in bg_specs for f0 in [spec[0]]]
    items += [(fc - _HALF, "ev", (fc, kind)) for fc, kind in events]
    items.sort(key=lambda it: (it[0], it[1]))
    for _, what, spec in items:
        if what == "bg":
            f0, dur, lane, v = spec
            frames = np.arange(f0, f0 + dur)
            y = float(rng.uniform(0, 300)) + v * 0.1 * (frames - f0)
            b.vehicle(frames, y, np.full(dur, lane))
            continue
        fc, kind = spec
        frames = np.arange(fc - _HALF, fc + _HALF + 1)
        k = frames - fc
        v_e = float(rng.uniform(25.0, 45.0))  # ft/s
        y_e = float(rng.uniform(300.0, 900.0)) + v_e * 0.1 * k
        if kind == "direct_to_5":
            changes = [(fc, 7, 5)]
        elif kind == "ramp_only":
            changes = []
        elif kind == "lane6_through":
            lanes6 = _lanes(frames, 6, [(fc, 6, 5)])
            b.vehicle(frames, y_e, lanes6, [(fc, 6, 5)])
            continue
        elif kind == "merge_then_5":
            changes = [(fc, 7, 6), (fc + 40, 6, 5)]
        else:
            changes = [(fc, 7, 6)]
        ego = b.vehicle(frames, y_e, _lanes(frames, 7, changes), changes)
        lane6 = np.full(len(frames), 6)
        if kind in ("merge", "merge_then_5"):
            gap = float(rng.uniform(3.0, 11.5)) * float(rng.choice([-1.0, 1.0]))
            host = b.vehicle(frames, y_e + gap * _M, lane6)
            merges.append(PlantedMerge(period, ego, host, fc, kind, 101))
        elif kind == "two_hosts":
            b.vehicle(frames, y_e + 9.0 * _M, lane6)
            host = b.vehicle(frames, y_e - 5.0 * _M, lane6)
            merges.append(PlantedMerge(period, ego, host, fc, kind, 101))
        elif kind == "late":
            gap_m = np.maximum(20.25 - 0.5 * k, 6.0)
            host = b.vehicle(frames, y_e - gap_m * _M, lane6)
            # window [fc+17-50, fc+17+50] lies inside the recorded [fc-70, fc+70]
            merges.append(PlantedMerge(period, ego, host, fc + 17, kind, 101))
        elif kind == "short_host":
            sel = frames >= fc - 20
            host = b.vehicle(frames[sel], (y_e + 7.0 * _M)[sel], lane6[sel])
            merges.append(PlantedMerge(period, ego, host, fc, kind, 71))
        elif kind == "near_miss":
            b.vehicle(frames, y_e + 12.5 * _M, lane6)
            b.vehicle(frames, y_e - 5.0 * _M, np.full(len(frames), 5))
            excluded["near_miss"].append(ego)
        elif kind == "direct_to_5":
            b.vehicle(frames, y_e + 5.0 * _M, lane6)
            excluded["direct_to_5"].append(ego)
        elif kind == "ramp_only":
            b.vehicle(frames, y_e + 5.0 * _M, lane6)
            excluded["ramp_only"].append(ego)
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
        for col in (
            "O_Zone",
            "D_Zone",
            "Int_ID",
            "Section_ID",
            "Direction",
            "Movement",
        ):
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
    bad = sorted(set(formats) - {"txt", "csv"})
    if bad or not formats:
        raise ValueError(
            f"formats: must be a non-empty subset of ['csv', 'txt'], got {formats!r}"
        )
    if len(set(periods)) != len(periods) or not periods:
        raise ValueError(f"periods: must be distinct and non-empty, got {periods!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    files: list[str] = []
    merges: list[PlantedMerge] = []
    excl: dict[str, list[tuple[str, int]]] = {
        "near_miss": [],
        "direct_to_5": [],
        "ramp_only": [],
    }
    csv_parts: list[tuple[pd.DataFrame, str]] = []
    rows: dict[str, int] = {}
    for period in periods:
        df, m, ex = generate_period(period, rng, **period_kwargs)  # type: ignore[arg-type]
        merges += m
        for key, ids in ex.items():
            excl[key] += [(period, i) for i in ids]
        df = _with_duplicates(df, n_duplicates, rng)
        rows[period] = len(df)
        if "txt" in formats:
            path = out / f"trajectories-{period}.txt"
            write_txt(df, path)
            files.append(str(path))
        csv_parts.append((df, "i-80"))
    if "csv" in formats:
        # Another location recorded at the same time, with its own ids and merges.
        other, _, _ = generate_period(periods[0], rng, **period_kwargs)  # type: ignore[arg-type]
        csv_parts.append((other, "us-101"))
        path = out / "ngsim_combined.csv"
        write_combined_csv(csv_parts, path)
        files.append(str(path))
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
