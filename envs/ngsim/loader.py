"""Readers for raw NGSIM I-80 trajectory files (the format: :mod:`.raw`).

Files are streamed in chunks with explicit dtypes, converted to SI units at the
boundary, exact duplicate rows are dropped and every row gets a ``period``
label (a vehicle is keyed by ``(period, vehicle_id)``). The parsed table is
cached as parquet, keyed by the file's absolute path, size and modification
time. The tidy real sample's reader is :mod:`.sample` (re-exported here).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import integer

from .._io import atomic_write
from .raw import (
    FRAME_DT,
    FT_TO_M,
    INT_COLUMNS,
    OUT_DTYPES,
    PERIOD_IN_NAME,
    RAW_COLUMNS,
    READ_DTYPES,
    READ_ERRORS,
    NGSIMFormatError,
    check_speeds,
    check_units,
    clip_text,
    convert_chunk,
    periods_from_time,
    unreadable,
)
from .sample import find_sample, load_sample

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

LOADER_VERSION = 1  # bump to invalidate caches when the parsed schema changes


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
                _check_text_column(path, col, chunk[src], start + line_offset, original)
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


def _check_text_column(
    path: Path, col: str, raw: pd.Series, first_line: int, original: Exception
) -> None:
    """Raise :class:`NGSIMFormatError` at the first value of ``raw`` (column
    ``col`` read as text, its first row on line ``first_line``) that is not a
    finite number (for an integer column: an integer in its dtype's range)."""
    num = pd.to_numeric(raw, errors="coerce")
    vals = num.to_numpy(dtype=float, na_value=np.nan)
    bad = ~np.isfinite(vals)
    if col in INT_COLUMNS:
        info = np.iinfo(OUT_DTYPES[col.lower()])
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
            f"'{clip_text(str(value))}'"
            + (" (integer in range expected)" if col in INT_COLUMNS else ""),
            line=first_line + i,
        ) from original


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
            dtype=READ_DTYPES,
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
            src: READ_DTYPES.get(dst, str) for src, dst in rename.items()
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
    except READ_ERRORS as exc:
        raise unreadable(path, exc) from exc
    if not first.strip():
        raise NGSIMFormatError(path, "Vehicle_ID", "empty file: no NGSIM rows")
    if "," in first:
        header = [c.strip() for c in first.strip().split(",")]
        lower = {c.lower() for c in header}
        for col in (*RAW_COLUMNS, "Location"):
            if col.lower() not in lower:
                shown = [clip_text(c) for c in header[:6]]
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
                    f"'{clip_text(value)}' "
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
            converted = convert_chunk(chunk)
            check_speeds(path, converted, chunk.index.to_numpy() + line_offset)
            parts.append(converted)
    except NGSIMFormatError:
        raise
    except READ_ERRORS as exc:
        raise unreadable(path, exc) from exc
    except (ValueError, OverflowError) as exc:
        try:
            _diagnose(path, kind, columns, exc)
        except READ_ERRORS as exc2:
            raise unreadable(path, exc2) from exc
    if not parts or sum(len(p) for p in parts) == 0:
        if kind == "csv" and n_raw == 0:
            raise NGSIMFormatError(
                path, "Location", "no I-80 rows (Location == 'i-80')"
            )
        raise NGSIMFormatError(path, "Vehicle_ID", "empty file: no NGSIM rows")
    df = pd.concat(parts, ignore_index=True)
    del parts
    check_units(path, df)
    n_rows = len(df)
    df = df.drop_duplicates(ignore_index=True)
    n_dup = n_rows - len(df)

    if kind == "txt" and (m := PERIOD_IN_NAME.search(path.name)):
        period = np.full(len(df), f"{m.group(1)}-{m.group(2)}", dtype=object)
    else:
        period = periods_from_time(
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
    integer("chunksize", chunksize, low=1)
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
        raise InvalidArgumentError("paths", "at least one raw NGSIM file is needed")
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
