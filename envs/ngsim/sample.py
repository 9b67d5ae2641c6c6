"""The tidy real NGSIM I-80 car-following sample: where it is and how to read it.

A metric CSV (one row per follower frame with its leader's columns), described
in its README next to the file; located by :func:`find_sample`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from .raw import NGSIMFormatError

__all__ = ["SAMPLE_COLUMNS", "SAMPLE_NAME", "find_sample", "load_sample", "sample_path"]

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
