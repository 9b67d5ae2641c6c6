"""The NGSIM I-80 tidy car-following sample as 2-D trajectory pieces.

Input is the tidy car-following CSV of the NGSIM I-80 sample (columns in
``/work/shared/data/ngsim/README.md``, located by :func:`.loader.find_sample`);
any file with the same columns works. :func:`load_car_following` splits it in
time at one frame into a fit part and a test part (``pcbf noise fit`` /
``pcbf noise coverage`` fit the human-driver noise model on them).

2-D trajectories
----------------
Followers have both coordinates: ``p = (local_x, local_y)`` [m] (lateral,
longitudinal). Their velocity vector is

``velocity="speed"`` (default)
    the reported speed ``v_vel`` along the path direction, the unit vector of the
    centred position difference ``p[t+w] - p[t-w]`` (``w = smooth_window``
    frames, one-sided at a segment's ends; straight ahead ``(0, 1)`` when the
    vehicle stands still);
``velocity="smoothed"``
    the centred difference itself, ``(p[t+w] - p[t-w]) / (2 w dt)``.

Leaders have only ``preceding_local_y`` and ``preceding_vel``; they are used in
the coverage check along the longitudinal axis only (see ``_leader_segments``).
"""

from __future__ import annotations

import hashlib
import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pcbf_filter.validation import choice, integer, real

from .raw import FRAME_DT, NGSIMFormatError
from .sample import find_sample, sample_path  # noqa: F401  (find_sample: the one lookup, re-exported)

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["REQUIRED_COLUMNS", "CarFollowingData", "load_car_following"]

#: Columns :func:`load_car_following` reads.
REQUIRED_COLUMNS = (
    "pair_id",
    "vehicle_id",
    "frame_id",
    "local_x",
    "local_y",
    "v_vel",
    "preceding_local_y",
    "preceding_vel",
)


@dataclass(frozen=True)
class CarFollowingData:
    """Trajectory pieces of one time part of the sample.

    Attributes
    ----------
    positions, velocities : list of ndarray, shape (T_i, 2), [m], [m/s]
        Follower segments (lateral, longitudinal).
    directions : list of ndarray, shape (T_i, 2)
        Follower-to-leader direction ``(0, 1)`` per sample.
    leader_positions, leader_velocities, leader_directions : list of ndarray
        Leader segments, longitudinal only (lateral column 0; direction
        ``(0, -1)``, so the lateral column never enters the check).
    frames : tuple of int
        First and last frame of this part.
    n_rows : int
        Rows of the CSV in this part.
    """

    positions: list[np.ndarray]
    velocities: list[np.ndarray]
    directions: list[np.ndarray]
    leader_positions: list[np.ndarray]
    leader_velocities: list[np.ndarray]
    leader_directions: list[np.ndarray]
    frames: tuple[int, int]
    n_rows: int


def _segments(frames: np.ndarray) -> list[slice]:
    """Runs of consecutive frames (NGSIM pairs can have gaps)."""
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = [0, *breaks.tolist(), len(frames)]
    return [slice(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _centred_difference(p: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """``p[t+w] - p[t-w]`` with indices clipped to the segment, and the frame span."""
    t = np.arange(p.shape[0])
    hi = np.minimum(t + w, p.shape[0] - 1)
    lo = np.maximum(t - w, 0)
    return p[hi] - p[lo], (hi - lo).astype(float)


def _follower_velocity(
    p: np.ndarray, speed: np.ndarray, mode: str, w: int, dt: float
) -> np.ndarray:
    diff, span = _centred_difference(p, w)
    if mode == "smoothed":
        out = np.zeros_like(p)
        ok = span > 0
        out[ok] = diff[ok] / (span[ok, None] * dt)
        return out
    norm = np.linalg.norm(diff, axis=1)
    heading = np.tile([0.0, 1.0], (p.shape[0], 1))  # standing still: straight ahead
    moving = norm > 1e-6
    heading[moving] = diff[moving] / norm[moving, None]
    return heading * speed[:, None]


def _leader_segments(
    y: np.ndarray, speed: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longitudinal-only 2-D arrays for a leader piece.

    The tidy sample has no lateral position of the leader. Its lateral column is
    set to 0 in position and velocity and its check direction is ``(0, -1)``, so
    ``c^T eps`` and ``c^T Sigma c`` involve only the longitudinal component: the
    check is exact although the lateral motion is unobserved. Its heading is
    taken as the lane direction (+y); on this straight section the lateral
    heading component is below 1 %, a < 0.01 % speed error.
    """
    n = y.shape[0]
    pos = np.column_stack([np.zeros(n), y])
    vel = np.column_stack([np.zeros(n), speed])
    dirs = np.tile([0.0, -1.0], (n, 1))
    return pos, vel, dirs


def load_car_following(
    path: str | os.PathLike[str] | None = None,
    *,
    fit_fraction: float = 0.7,
    velocity: str = "speed",
    smooth_window: int = 5,
    dt: float = FRAME_DT,
) -> tuple[CarFollowingData, CarFollowingData, dict[str, Any]]:
    """Read the tidy CSV and split it in time into a fit part and a test part.

    Parameters
    ----------
    path : path-like, optional
        Tidy car-following CSV (``.csv`` or ``.csv.gz``); defaults to the real
        sample, located by :func:`envs.ngsim.loader.find_sample`.
    fit_fraction : float
        Share of the rows, ordered by frame, in the fit part (0 < f < 1). The cut
        is one frame for all vehicles, so the test part lies later in time.
    velocity : {"speed", "smoothed"}
        How the 2-D follower velocity is built (module docstring).
    smooth_window : int
        Half-width ``w`` [frames] of the centred difference.
    dt : float
        Frame interval [s].

    Returns
    -------
    fit, test : CarFollowingData
    info : dict
        Provenance: file name, sha256, rows, vehicles, cut frame.

    Raises
    ------
    FileNotFoundError
        If the file (or, without ``path``, the sample) is absent.
    pcbf_filter.errors.InvalidArgumentError
        For ``fit_fraction``, ``velocity`` or ``smooth_window`` out of range.
    NGSIMFormatError
        If the file is unreadable, lacks a column or has no complete row.
    """
    path = sample_path(path)
    real("fit_fraction", fit_fraction, low=0.0, high=1.0, low_open=True, high_open=True)
    choice("velocity", velocity, ("speed", "smoothed"))
    integer("smooth_window", smooth_window, low=1)
    df = _read_tidy(path)
    cut = int(np.quantile(df["frame_id"].to_numpy(), fit_fraction))
    parts = (df[df["frame_id"] < cut], df[df["frame_id"] >= cut])
    out = [_part(part, velocity, smooth_window, dt) for part in parts]
    info = {
        "file": path.name,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "rows": len(df),
        "pairs": int(df["pair_id"].nunique()),
        "followers": int(df["vehicle_id"].nunique()),
        "cut_frame": cut,
        "fit_frames": list(out[0].frames),
        "test_frames": list(out[1].frames),
        "fit_rows": out[0].n_rows,
        "test_rows": out[1].n_rows,
    }
    return out[0], out[1], info


def _read_tidy(path: Path) -> pd.DataFrame:
    """The complete rows of the tidy CSV, sorted by pair and frame."""
    import pandas as pd

    try:
        df = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise NGSIMFormatError(path, None, f"cannot read: {exc}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise NGSIMFormatError(path, missing[0], f"missing columns {missing}")
    df = df.dropna(subset=list(REQUIRED_COLUMNS))
    if df.empty:
        raise NGSIMFormatError(path, None, "no complete rows")
    return df.sort_values(["pair_id", "frame_id"], kind="stable")


def _part(df: pd.DataFrame, velocity: str, w: int, dt: float) -> CarFollowingData:
    fp, fv, fd, lp, lv, ld = [], [], [], [], [], []
    for _, g in df.groupby("pair_id", sort=True):
        frames = g["frame_id"].to_numpy(dtype=np.int64)
        p_all = g[["local_x", "local_y"]].to_numpy(dtype=float)
        s_all = g["v_vel"].to_numpy(dtype=float)
        ly_all = g["preceding_local_y"].to_numpy(dtype=float)
        ls_all = g["preceding_vel"].to_numpy(dtype=float)
        for sl in _segments(frames):
            p = p_all[sl]
            fp.append(p)
            fv.append(_follower_velocity(p, s_all[sl], velocity, w, dt))
            fd.append(np.tile([0.0, 1.0], (p.shape[0], 1)))
            pos, vel, dirs = _leader_segments(ly_all[sl], ls_all[sl])
            lp.append(pos)
            lv.append(vel)
            ld.append(dirs)
    frames_all = df["frame_id"].to_numpy()
    span = (int(frames_all.min()), int(frames_all.max())) if len(df) else (0, -1)
    return CarFollowingData(fp, fv, fd, lp, lv, ld, span, len(df))
