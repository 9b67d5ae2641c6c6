"""The raw NGSIM I-80 trajectory format: columns, units, periods, plausibility.

Two raw formats are understood:

- the per-period text files (``trajectories-0400-0415.txt``): 18 whitespace
  separated numeric columns, no header (:data:`RAW_COLUMNS`);
- the US DOT combined CSV: a header row with the same 18 columns plus
  ``Location``, ``O_Zone``, ``D_Zone``, ``Int_ID``, ``Section_ID``,
  ``Direction`` and ``Movement``; only rows with ``Location == "i-80"`` are kept.

Files are streamed in chunks with explicit dtypes, converted to SI units at the
boundary (ft -> m, ft/s -> m/s, ft/s^2 -> m/s^2; exact factor 0.3048), exact
duplicate rows are dropped and every row gets a ``period`` label, because
Vehicle_ID restarts in each 15-minute period: a vehicle is keyed by
``(period, vehicle_id)``. The parsed table is cached as parquet, keyed by the
file's absolute path, size and modification time.

Period labels follow the file names, ``"HHMM-HHMM"`` on the 12-hour clock of the
recording (``"0400-0415"`` is 16:00-16:15 local time). A text file takes its label
from its name; otherwise (and always for the combined CSV) it comes from the
15-minute bin of ``Global_Time`` in local time (UTC-7, the I-80 recording day was
in daylight-saving time), with each vehicle's contiguous run of frames kept in the
bin where it starts so a vehicle is never split across two labels.
"""

from __future__ import annotations

import os
import re
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = [
    "COMBINED_EXTRA",
    "FEET_COLUMNS",
    "FRAME_DT",
    "FT_TO_M",
    "INT_COLUMNS",
    "RAW_COLUMNS",
    "NGSIMFormatError",
    "periods_from_time",
]

FT_TO_M = 0.3048
"""Exact international foot [m]."""

FRAME_DT = 0.1
"""NGSIM frame period [s]."""

RAW_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
COMBINED_EXTRA: tuple[str, ...] = (
    "O_Zone",
    "D_Zone",
    "Int_ID",
    "Section_ID",
    "Direction",
    "Movement",
    "Location",
)

# Integer columns are read as int64 then narrowed: reading straight into int32 would
# turn an out-of-range value into a parser error without a column name.
INT_COLUMNS = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "v_Class",
    "Lane_ID",
    "Preceding",
    "Following",
)
READ_DTYPES: dict[str, str] = {
    c: ("int64" if c in INT_COLUMNS else "float64") for c in RAW_COLUMNS
}
OUT_DTYPES: dict[str, str] = {
    "vehicle_id": "int32",
    "frame_id": "int32",
    "total_frames": "int32",
    "global_time": "int64",
    "v_class": "int16",
    "lane_id": "int16",
    "preceding": "int32",
    "following": "int32",
}
# Lengths [ft] (Local_X .. v_Width and the headway), speed [ft/s], acceleration
# [ft/s^2]: converted to SI units on reading.
FEET_COLUMNS = (*RAW_COLUMNS[4:10], "Space_Headway", "v_Vel", "v_Acc")
_LOCAL_UTC_OFFSET_MS = -7 * 3600 * 1000  # PDT on 2005-04-13
_PERIOD_MS = 15 * 60 * 1000
_RUN_GAP_MS = 1000  # a vehicle's frames more than 1 s apart belong to different runs
PERIOD_IN_NAME = re.compile(r"(\d{4})-(\d{4})")


class NGSIMFormatError(ValueError):
    """A file is not a readable NGSIM trajectory file.

    Attributes
    ----------
    path : str
        The offending file.
    column : str or None
        The missing or malformed column (``None`` only when the file as a whole is
        unreadable, e.g. empty).
    line : int or None
        1-based line number of the first bad value, when known.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        column: str | None,
        message: str,
        line: int | None = None,
    ) -> None:
        self.path = str(path)
        self.column = column
        self.line = line
        where = f", column {column!r}" if column is not None else ""
        at = f", line {line}" if line is not None else ""
        super().__init__(f"{self.path}{where}{at}: {message}")


def _period_label_from_start(start_local_ms: np.ndarray) -> np.ndarray:
    """``"HHMM-HHMM"`` (12-hour clock) labels for local bin starts [ms]."""
    minutes = (start_local_ms // 60000) % (24 * 60)
    out = np.empty(minutes.shape, dtype=object)
    for m in np.unique(minutes):
        h0, m0 = divmod(int(m), 60)
        h1, m1 = divmod(int(m) + 15, 60)
        out[minutes == m] = (
            f"{(h0 - 1) % 12 + 1:02d}{m0:02d}-{(h1 - 1) % 12 + 1:02d}{m1:02d}"
        )
    return out


def periods_from_time(vehicle_id: np.ndarray, global_time: np.ndarray) -> np.ndarray:
    """Period labels from ``Global_Time`` [ms since epoch, UTC]."""
    order = np.lexsort((global_time, vehicle_id))
    vid = vehicle_id[order]
    gt = global_time[order]
    new_run = np.ones(len(order), dtype=bool)
    new_run[1:] = (vid[1:] != vid[:-1]) | (np.diff(gt) > _RUN_GAP_MS)
    run = np.cumsum(new_run) - 1
    run_start = gt[new_run]
    local = run_start[run] + _LOCAL_UTC_OFFSET_MS
    bin_start = (local // _PERIOD_MS) * _PERIOD_MS
    labels_sorted = _period_label_from_start(bin_start)
    labels = np.empty(len(order), dtype=object)
    labels[order] = labels_sorted
    return labels


# Compressed-stream failures: gzip.BadGzipFile is an OSError, a truncated
# stream raises EOFError, a corrupt one zlib.error; none names the file.
READ_ERRORS = (OSError, EOFError, zlib.error)

#: Plausible ranges after the ft -> m conversion. NGSIM I-80 covers ~500 m of
#: road and ~6 lanes; v_Vel is a speed (>= 0), a car ~4-5 m long and ~1.8 m wide.
MAX_SPEED = 60.0  # [m/s], 216 km/h: nothing on I-80 goes faster
MAX_LOCAL = 5_000.0  # [m], |Local_X| and |Local_Y| (the study area is ~500 m)
VEHICLE_LENGTH_RANGE = (2.5, 30.0)  # [m], median v_Length of a file
VEHICLE_WIDTH_RANGE = (1.0, 4.0)  # [m], median v_Width of a file


def clip_text(text: str, n: int = 40) -> str:
    """Bytes of a foreign file, shortened and with non-printables escaped."""
    text = text[:n] + ("..." if len(text) > n else "")
    return "".join(
        c if c.isprintable() and c != "\ufffd" else ascii(c)[1:-1] for c in text
    )


def unreadable(path: Path, exc: BaseException) -> NGSIMFormatError:
    gz = path.suffix == ".gz"
    what = "corrupt or truncated compressed file" if gz else "unreadable"
    return NGSIMFormatError(path, None, f"{what} ({type(exc).__name__}: {exc})")


def check_speeds(path: Path, frame: pd.DataFrame, lines: np.ndarray) -> None:
    """Reject a physically impossible speed, naming its line."""
    v = frame["v_vel"].to_numpy()
    bad = (v < 0.0) | (v > MAX_SPEED)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise NGSIMFormatError(
            path,
            "v_Vel",
            f"implausible speed {v[i] / FT_TO_M:.6g} ft/s ({v[i]:.6g} m/s; "
            f"expected 0..{MAX_SPEED / FT_TO_M:.0f} ft/s)",
            line=int(lines[i]),
        )


def check_units(path: Path, df: pd.DataFrame) -> None:
    """Reject a file whose lengths are not in feet (scaled, or already metric)."""
    for col, bound in (("local_x", MAX_LOCAL), ("local_y", MAX_LOCAL)):
        worst = float(np.abs(df[col].to_numpy()).max())
        if worst > bound:
            raise NGSIMFormatError(
                path,
                RAW_COLUMNS[[c.lower() for c in RAW_COLUMNS].index(col)],
                f"implausible position {worst:.6g} m after ft -> m (expected "
                f"|value| <= {bound:g} m); are the values in feet?",
            )
    for col, (lo, hi) in (
        ("v_length", VEHICLE_LENGTH_RANGE),
        ("v_width", VEHICLE_WIDTH_RANGE),
    ):
        med = float(np.median(df[col].to_numpy()))
        if not lo <= med <= hi:
            hint = (
                "the file looks already metric; NGSIM raw files are in feet"
                if lo * FT_TO_M <= med < lo
                else "are the values in feet?"
            )
            raise NGSIMFormatError(
                path,
                "v_Length" if col == "v_length" else "v_Width",
                f"median vehicle {col[2:]} {med:.4g} m after ft -> m is "
                f"implausible (expected {lo:g}..{hi:g} m): {hint}",
            )


def convert_chunk(chunk: pd.DataFrame) -> pd.DataFrame:
    out = {}
    for col in RAW_COLUMNS:
        s = chunk[col]
        if col in FEET_COLUMNS:
            s = s * FT_TO_M
        name = col.lower()
        if name in OUT_DTYPES:
            info = np.iinfo(OUT_DTYPES[name])
            vals = s.to_numpy()
            if vals.size and (vals.min() < info.min or vals.max() > info.max):
                raise OverflowError(f"{col} out of range")
            s = s.astype(OUT_DTYPES[name])
        out[name] = s.to_numpy()
    frame = pd.DataFrame(out)
    for col in frame.columns:
        # NaN (an empty CSV field) or inf would pass a float dtype silently
        if (
            frame[col].dtype.kind == "f"
            and not np.isfinite(frame[col].to_numpy()).all()
        ):
            raise ValueError(f"non-finite {col}")
    return frame
