"""The scenarios planted in synthetic raw NGSIM files (see
:mod:`envs.ngsim.synthetic` for the table): each vehicle in raw columns and
feet, each scenario in its own time slot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from .raw import FEET_COLUMNS, FT_TO_M, INT_COLUMNS, RAW_COLUMNS

__all__ = [
    "EXCLUDED",
    "PERIOD_START_MS",
    "Builder",
    "PlantedMerge",
    "plant",
    "schedule",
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
#: The scenarios whose ego must not become an episode.
EXCLUDED = ("near_miss", "direct_to_5", "ramp_only")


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


class Builder:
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


def schedule(
    rng: np.random.Generator, kinds: list[str], n_background: int
) -> list[tuple[int, str, tuple[Any, ...]]]:
    """The vehicles of a period by first frame: ``(f0, "bg", (f0, duration,
    lane, speed))`` for background traffic (drawn here, over the whole
    period), ``(f0, "ev", (fc, kind))`` for the scenario of slot ``k`` with
    its lane change at ``fc``."""
    n_frames_total = (len(kinds) + 1) * _SLOT
    # Background first so that IDs interleave with the scenarios as in real data.
    bg_specs = []
    for _ in range(n_background):
        dur = int(rng.integers(100, 300))
        f0 = int(rng.integers(1, max(2, n_frames_total - dur)))
        bg_specs.append((f0, dur, int(rng.integers(1, 6)), float(rng.uniform(20, 50))))
    events = [(k * _SLOT + _SLOT // 2 + _HALF, kind) for k, kind in enumerate(kinds)]
    items: list[tuple[int, str, tuple[Any, ...]]] = [
        (f0, "bg", spec) for spec in bg_specs for f0 in [spec[0]]
    ]
    items += [(fc - _HALF, "ev", (fc, kind)) for fc, kind in events]
    items.sort(key=lambda it: (it[0], it[1]))
    return items


def plant(
    b: Builder,
    fc: int,
    kind: str,
    merges: list[PlantedMerge],
    excluded: dict[str, list[int]],
) -> None:
    """Plant one scenario ``kind`` (module docstring) around lane-change frame
    ``fc``: its ego and the vehicles it meets; a merge the extractor must find
    goes to ``merges``, an ego it must drop to ``excluded``."""
    rng = b.rng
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
        return
    elif kind == "merge_then_5":
        changes = [(fc, 7, 6), (fc + 40, 6, 5)]
    else:
        changes = [(fc, 7, 6)]
    ego = b.vehicle(frames, y_e, _lanes(frames, 7, changes), changes)
    lane6 = np.full(len(frames), 6)
    if kind in ("merge", "merge_then_5"):
        gap = float(rng.uniform(3.0, 11.5)) * float(rng.choice([-1.0, 1.0]))
        host = b.vehicle(frames, y_e + gap * _M, lane6)
        merges.append(PlantedMerge(b.period, ego, host, fc, kind, 101))
    elif kind == "two_hosts":
        b.vehicle(frames, y_e + 9.0 * _M, lane6)
        host = b.vehicle(frames, y_e - 5.0 * _M, lane6)
        merges.append(PlantedMerge(b.period, ego, host, fc, kind, 101))
    elif kind == "late":
        gap_m = np.maximum(20.25 - 0.5 * k, 6.0)
        host = b.vehicle(frames, y_e - gap_m * _M, lane6)
        # window [fc+17-50, fc+17+50] lies inside the recorded [fc-70, fc+70]
        merges.append(PlantedMerge(b.period, ego, host, fc + 17, kind, 101))
    elif kind == "short_host":
        sel = frames >= fc - 20
        host = b.vehicle(frames[sel], (y_e + 7.0 * _M)[sel], lane6[sel])
        merges.append(PlantedMerge(b.period, ego, host, fc, kind, 71))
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
