"""Readers for raw NGSIM I-80 trajectories and for the tidy real sample.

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

import gzip
import hashlib
import json
import os
import re
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._io import atomic_write

__all__ = [
    "FRAME_DT",
    "FT_TO_M",
    "RAW_COLUMNS",
    "NGSIMFormatError",
    "atomic_write",
    "default_cache_dir",
    "find_sample",
    "load_raw",
    "load_raw_many",
    "load_sample",
]

FT_TO_M = 0.3048
"""Exact international foot [m]."""

FRAME_DT = 0.1
"""NGSIM frame period [s]."""

LOADER_VERSION = 1  # bump to invalidate caches when the parsed schema changes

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
_READ_DTYPES: dict[str, str] = {
    c: ("int64" if c in INT_COLUMNS else "float64") for c in RAW_COLUMNS
}
_OUT_DTYPES: dict[str, str] = {
    "vehicle_id": "int32",
    "frame_id": "int32",
    "total_frames": "int32",
    "global_time": "int64",
    "v_class": "int16",
    "lane_id": "int16",
    "preceding": "int32",
    "following": "int32",
}
FEET_COLUMNS = (
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "Space_Headway",
    "v_Vel",  # ft/s
    "v_Acc",  # ft/s^2
)
_LOCAL_UTC_OFFSET_MS = -7 * 3600 * 1000  # PDT on 2005-04-13
_PERIOD_MS = 15 * 60 * 1000
_RUN_GAP_MS = 1000  # a vehicle's frames more than 1 s apart belong to different runs
_PERIOD_IN_NAME = re.compile(r"(\d{4})-(\d{4})")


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


# ----------------------------------------------------------------------------- utils


def default_cache_dir() -> Path:
    """Cache directory: ``$PCBF_CACHE_DIR/ngsim`` or ``~/.cache/pcbf/ngsim``."""
    root = os.environ.get("PCBF_CACHE_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "pcbf"
    return base / "ngsim"


def _atomic_write_parquet(df: pd.DataFrame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: df.to_parquet(p, index=False))


def _open_text(path: Path) -> Any:
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _first_line(path: Path) -> str:
    with _open_text(path) as fh:
        for line in fh:
            if line.strip():
                return line
    return ""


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


def _periods_from_time(vehicle_id: np.ndarray, global_time: np.ndarray) -> np.ndarray:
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


# --------------------------------------------------------------------------- parsing


def _diagnose(path: Path, kind: str, columns: list[str], original: Exception) -> None:
    """Re-read ``path`` as text to name the column and line of the first bad value.

    Always raises :class:`NGSIMFormatError`.
    """
    kwargs: dict[str, Any]
    if kind == "txt":
        kwargs = {"sep": r"\s+", "header": None, "names": list(RAW_COLUMNS)}
        line_offset = 1
    else:
        kwargs = {"sep": ",", "header": 0, "usecols": columns}
        line_offset = 2
    try:
        reader = pd.read_csv(path, dtype=str, chunksize=200_000, **kwargs)
        start = 0
        for chunk in reader:
            for col in RAW_COLUMNS:
                if kind == "csv":
                    src = next(c for c in columns if c.strip().lower() == col.lower())
                else:
                    src = col
                raw = chunk[src]
                num = pd.to_numeric(raw, errors="coerce")
                vals = num.to_numpy(dtype=float, na_value=np.nan)
                bad = ~np.isfinite(vals)
                if col in INT_COLUMNS:
                    info = np.iinfo(_OUT_DTYPES[col.lower()])
                    ok = ~bad
                    bad[ok] |= (
                        (vals[ok] != np.round(vals[ok]))
                        | (vals[ok] < info.min)
                        | (vals[ok] > info.max)
                    )
                if bad.any():
                    i = int(np.flatnonzero(bad)[0])
                    value = raw.iloc[i]
                    raise NGSIMFormatError(
                        path,
                        col,
                        "non-numeric, missing or non-finite value "
                        f"'{_clip(str(value))}'"
                        + (
                            " (integer in range expected)" if col in INT_COLUMNS else ""
                        ),
                        line=start + i + line_offset,
                    ) from original
            start += len(chunk)
    except NGSIMFormatError:
        raise
    except pd.errors.ParserError as exc:
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if m:
            n_exp, line, n_saw = (int(g) for g in m.groups())
            col = (
                RAW_COLUMNS[min(n_exp, len(RAW_COLUMNS) - 1)] if kind == "txt" else None
            )
            raise NGSIMFormatError(
                path,
                col if col is not None else "Time_Headway",
                f"expected {n_exp} fields, saw {n_saw}",
                line=line,
            ) from original
        raise NGSIMFormatError(path, None, f"unparseable: {exc}") from original
    raise NGSIMFormatError(path, None, f"could not parse: {original}") from original


def _iter_chunks(
    path: Path, kind: str, columns: list[str], chunksize: int
) -> Iterator[pd.DataFrame]:
    """Raw chunks with :data:`RAW_COLUMNS` names (CSV: I-80 rows only)."""
    if kind == "txt":
        reader = pd.read_csv(
            path,
            sep=r"\s+",
            header=None,
            names=list(RAW_COLUMNS),
            dtype=_READ_DTYPES,
            chunksize=chunksize,
            engine="c",
        )
        rename: dict[str, str] = {}
    else:
        rename = {}
        for col in (*RAW_COLUMNS, "Location"):
            src = next(c for c in columns if c.strip().lower() == col.lower())
            rename[src] = col
        dtypes: dict[str, Any] = {
            src: _READ_DTYPES.get(dst, str) for src, dst in rename.items()
        }
        dtypes[next(s for s, d in rename.items() if d == "Location")] = "category"
        reader = pd.read_csv(
            path,
            sep=",",
            header=0,
            usecols=list(rename),
            dtype=dtypes,
            chunksize=chunksize,
            engine="c",
        )
    with reader:
        for chunk in reader:
            if rename:
                chunk = chunk.rename(columns=rename)
                loc = chunk["Location"].astype(str).str.strip().str.lower()
                chunk = chunk.loc[loc.to_numpy() == "i-80", list(RAW_COLUMNS)]
            yield chunk


def _detect(path: Path) -> tuple[str, list[str]]:
    """Return ``("txt", [])`` or ``("csv", header_columns)``; raise if neither."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such NGSIM file")
    if path.is_dir():
        raise NGSIMFormatError(path, None, "is a directory, not an NGSIM file")
    try:
        first = _first_line(path)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from exc
    if not first.strip():
        raise NGSIMFormatError(path, "Vehicle_ID", "empty file: no NGSIM rows")
    if "," in first:
        header = [c.strip() for c in first.strip().split(",")]
        lower = {c.lower() for c in header}
        for col in (*RAW_COLUMNS, "Location"):
            if col.lower() not in lower:
                shown = [_clip(c) for c in header[:6]]
                raise NGSIMFormatError(
                    path,
                    col,
                    "missing column in the combined-CSV header "
                    f"(found {shown}{'...' if len(header) > 6 else ''})",
                )
        return "csv", header
    fields = first.split()
    try:
        [float(f) for f in fields]
    except ValueError:
        for name, value in zip(RAW_COLUMNS, fields, strict=False):
            try:
                float(value)
            except ValueError:
                raise NGSIMFormatError(
                    path,
                    name,
                    "not an NGSIM file: first line has non-numeric field "
                    f"'{_clip(value)}' "
                    "and no comma-separated header",
                    line=1,
                ) from None
    if len(fields) != len(RAW_COLUMNS):
        missing = RAW_COLUMNS[min(len(fields), len(RAW_COLUMNS) - 1)]
        raise NGSIMFormatError(
            path,
            missing,
            f"not an NGSIM text file: expected {len(RAW_COLUMNS)} whitespace-"
            f"separated columns, found {len(fields)}",
            line=1,
        )
    return "txt", []


def _parse(path: Path, chunksize: int) -> pd.DataFrame:
    kind, columns = _detect(path)
    parts: list[pd.DataFrame] = []
    n_raw = 0
    line_offset = 1 if kind == "txt" else 2
    try:
        for chunk in _iter_chunks(path, kind, columns, chunksize):
            n_raw += len(chunk)
            converted = _convert_chunk(chunk)
            _check_speeds(path, converted, chunk.index.to_numpy() + line_offset)
            parts.append(converted)
    except NGSIMFormatError:
        raise
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from exc
    except (ValueError, OverflowError) as exc:
        try:
            _diagnose(path, kind, columns, exc)
        except _READ_ERRORS as exc2:
            raise _unreadable(path, exc2) from exc
    if not parts or sum(len(p) for p in parts) == 0:
        if kind == "csv" and n_raw == 0:
            raise NGSIMFormatError(
                path, "Location", "no I-80 rows (Location == 'i-80')"
            )
        raise NGSIMFormatError(path, "Vehicle_ID", "empty file: no NGSIM rows")
    df = pd.concat(parts, ignore_index=True)
    del parts
    _check_units(path, df)
    n_rows = len(df)
    df = df.drop_duplicates(ignore_index=True)
    n_dup = n_rows - len(df)

    if kind == "txt" and (m := _PERIOD_IN_NAME.search(path.name)):
        period = np.full(len(df), f"{m.group(1)}-{m.group(2)}", dtype=object)
    else:
        period = _periods_from_time(
            df["vehicle_id"].to_numpy(), df["global_time"].to_numpy()
        )
    df.insert(0, "period", pd.Categorical(period))
    df = df.sort_values(["period", "vehicle_id", "frame_id"], ignore_index=True)
    key_dup = df.duplicated(["period", "vehicle_id", "frame_id"])
    n_conflict = int(key_dup.sum())
    if n_conflict:
        df = df.loc[~key_dup.to_numpy()].reset_index(drop=True)
    df.attrs["ngsim"] = {
        "source": str(path),
        "format": kind,
        "rows_read": int(n_rows),
        "duplicates_dropped": int(n_dup),
        "conflicting_rows_dropped": n_conflict,
        "periods": sorted(str(p) for p in df["period"].cat.categories),
    }
    return df


# Compressed-stream failures: gzip.BadGzipFile is an OSError, a truncated
# stream raises EOFError, a corrupt one zlib.error; none names the file.
_READ_ERRORS = (OSError, EOFError, zlib.error)

#: Plausible ranges after the ft -> m conversion. NGSIM I-80 covers ~500 m of
#: road and ~6 lanes; v_Vel is a speed (>= 0), a car ~4-5 m long and ~1.8 m wide.
MAX_SPEED = 60.0  # [m/s], 216 km/h: nothing on I-80 goes faster
MAX_LOCAL = 5_000.0  # [m], |Local_X| and |Local_Y| (the study area is ~500 m)
VEHICLE_LENGTH_RANGE = (2.5, 30.0)  # [m], median v_Length of a file
VEHICLE_WIDTH_RANGE = (1.0, 4.0)  # [m], median v_Width of a file


def _clip(text: str, n: int = 40) -> str:
    """Bytes of a foreign file, shortened and with non-printables escaped."""
    text = text[:n] + ("..." if len(text) > n else "")
    return "".join(
        c if c.isprintable() and c != "\ufffd" else ascii(c)[1:-1] for c in text
    )


def _unreadable(path: Path, exc: BaseException) -> NGSIMFormatError:
    gz = path.suffix == ".gz"
    what = "corrupt or truncated compressed file" if gz else "unreadable"
    return NGSIMFormatError(path, None, f"{what} ({type(exc).__name__}: {exc})")


def _check_speeds(path: Path, frame: pd.DataFrame, lines: np.ndarray) -> None:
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


def _check_units(path: Path, df: pd.DataFrame) -> None:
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


def _convert_chunk(chunk: pd.DataFrame) -> pd.DataFrame:
    out = {}
    for col in RAW_COLUMNS:
        s = chunk[col]
        if col in FEET_COLUMNS:
            s = s * FT_TO_M
        name = col.lower()
        if name in _OUT_DTYPES:
            info = np.iinfo(_OUT_DTYPES[name])
            vals = s.to_numpy()
            if vals.size and (vals.min() < info.min or vals.max() > info.max):
                raise OverflowError(f"{col} out of range")
            s = s.astype(_OUT_DTYPES[name])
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


def _cache_path(path: Path, cache_dir: Path) -> Path:
    st = path.stat()
    key = json.dumps(
        [str(path.resolve()), st.st_size, st.st_mtime_ns, LOADER_VERSION]
    ).encode()
    digest = hashlib.sha1(key).hexdigest()[:16]
    return cache_dir / f"{path.name}.{digest}.parquet"


def load_raw(
    path: str | os.PathLike[str],
    *,
    cache: bool = True,
    cache_dir: str | os.PathLike[str] | None = None,
    chunksize: int = 200_000,
) -> pd.DataFrame:
    """Load one raw NGSIM file (text or combined CSV) in SI units.

    Parameters
    ----------
    path : path-like
        ``trajectories-HHMM-HHMM.txt`` (optionally ``.gz``) or the combined CSV.
    cache : bool, default True
        Read/write the parsed table as parquet in ``cache_dir``.
    cache_dir : path-like, optional
        Defaults to :func:`default_cache_dir`.
    chunksize : int, default 200000
        Rows parsed per chunk; bounds the parser's working memory.

    Returns
    -------
    pandas.DataFrame
        One row per (period, vehicle, frame), sorted that way, columns ``period``
        (categorical label) and the 18 raw columns in lower case: positions,
        lengths and headways [m], ``v_vel`` [m/s], ``v_acc`` [m/s^2],
        ``time_headway`` [s], ``global_time`` [ms]. ``df.attrs["ngsim"]`` holds the
        source, row and duplicate counts and ``from_cache``.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    NGSIMFormatError
        (a ValueError) for an empty, malformed or non-NGSIM file, naming the file
        and the column.
    """
    p = Path(path)
    if not isinstance(chunksize, int) or isinstance(chunksize, bool) or chunksize < 1:
        raise ValueError(f"chunksize: must be a positive int, got {chunksize!r}")
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such NGSIM file")
    cpath = None
    if cache:
        cpath = _cache_path(p, Path(cache_dir) if cache_dir else default_cache_dir())
        if cpath.exists():
            try:
                df = pd.read_parquet(cpath)
            except Exception:  # a corrupt cache is re-parsed, never trusted
                df = None
            if df is not None:
                meta = dict(df.attrs.get("ngsim", {}))
                meta["from_cache"] = True
                df.attrs["ngsim"] = meta
                return df
    df = _parse(p, chunksize)
    if cpath is not None:
        _atomic_write_parquet(df, cpath)
    df.attrs["ngsim"]["from_cache"] = False
    return df


def load_raw_many(
    paths: list[str | os.PathLike[str]] | tuple[str | os.PathLike[str], ...],
    **kwargs: Any,
) -> pd.DataFrame:
    """Load several raw files and concatenate them.

    Rows that appear in more than one file (e.g. the same period as a text file and
    inside the combined CSV) are dropped as exact duplicates. Keyword arguments go
    to :func:`load_raw`.
    """
    if not paths:
        raise ValueError("paths: at least one raw NGSIM file is needed")
    frames = [load_raw(p, **kwargs) for p in paths]
    metas = [f.attrs.get("ngsim", {}) for f in frames]
    for f in frames:
        f["period"] = f["period"].astype(str)
    df = pd.concat(frames, ignore_index=True)
    del frames
    n = len(df)
    df = df.drop_duplicates(["period", "vehicle_id", "frame_id"], ignore_index=True)
    df["period"] = pd.Categorical(df["period"])
    df = df.sort_values(["period", "vehicle_id", "frame_id"], ignore_index=True)
    df.attrs["ngsim"] = {"sources": metas, "cross_file_duplicates": int(n - len(df))}
    return df


# ---------------------------------------------------------------------- tidy sample

SAMPLE_NAME = "i80_0400_0415_emd_carfollowing_lanes1-3_dev.csv.gz"
SAMPLE_COLUMNS: tuple[str, ...] = (
    "pair_id",
    "time",
    "duration",
    "vehicle_id",
    "frame_id",
    "local_x",
    "local_y",
    "v_length",
    "v_width",
    "v_class",
    "v_vel",
    "v_acc",
    "lane_id",
    "preceding",
    "space_headway",
    "time_headway",
    "preceding_local_y",
    "preceding_length",
    "preceding_width",
    "preceding_class",
    "preceding_vel",
    "preceding_acc",
)


def sample_path(path: str | os.PathLike[str] | None) -> Path:
    """``path``, or the located sample if None; a missing file raises
    ``FileNotFoundError`` naming it."""
    if path is None:
        found = find_sample()
        if found is None:
            raise FileNotFoundError(
                f"{SAMPLE_NAME}: not found (set PCBF_NGSIM_SAMPLE or place it in "
                "../shared/data/ngsim/)"
            )
        path = found
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return p


def find_sample() -> Path | None:
    """Locate the tidy real sample.

    Looks at ``$PCBF_NGSIM_SAMPLE`` first (the file, or a directory holding
    :data:`SAMPLE_NAME`), then ``../shared/data/ngsim/`` next to the repository
    and next to the working directory (and ``/work/shared/data/ngsim/``).
    Returns ``None`` if absent. The project's one lookup of the sample.
    """
    env = os.environ.get("PCBF_NGSIM_SAMPLE")
    if env:
        p = Path(env)
        if p.is_dir():
            p = p / SAMPLE_NAME
        return p if p.is_file() else None
    repo = Path(__file__).resolve().parents[2]
    for base in (
        repo.parent / "shared",
        Path.cwd().parent / "shared",
        Path("/work/shared"),
    ):
        p = base / "data" / "ngsim" / SAMPLE_NAME
        if p.is_file():
            return p
    return None


def load_sample(path: str | os.PathLike[str] | None = None) -> pd.DataFrame:
    """Load the tidy metric car-following sample (see its README).

    Parameters
    ----------
    path : path-like, optional
        Defaults to :func:`find_sample`.

    Returns
    -------
    pandas.DataFrame
        The sample's columns (metres, m/s, m/s^2, s), rows with non-finite
        kinematics dropped, sorted by ``pair_id, vehicle_id, frame_id``.

    Raises
    ------
    FileNotFoundError
        If no path is given and the sample cannot be found.
    NGSIMFormatError
        If a documented column is missing or non-numeric.
    """
    p = sample_path(path)
    try:
        df = pd.read_csv(p)
    except pd.errors.EmptyDataError as exc:
        raise NGSIMFormatError(p, "pair_id", "empty file") from exc
    for col in SAMPLE_COLUMNS:
        if col not in df.columns:
            raise NGSIMFormatError(p, col, "missing column in the tidy sample")
    for col in SAMPLE_COLUMNS[1:]:
        if not pd.api.types.is_numeric_dtype(df[col]):
            conv = pd.to_numeric(df[col], errors="coerce")
            bad = conv.isna() & df[col].notna()
            if bad.any():
                i = int(np.flatnonzero(bad.to_numpy())[0])
                raise NGSIMFormatError(
                    p, col, f"non-numeric value {df[col].iloc[i]!r}", line=i + 2
                )
            df[col] = conv
    kin = ["time", "local_x", "local_y", "v_vel", "v_acc"]
    df = df.loc[np.isfinite(df[kin].to_numpy(dtype=float)).all(axis=1)]
    return df.sort_values(["pair_id", "vehicle_id", "frame_id"], ignore_index=True)
