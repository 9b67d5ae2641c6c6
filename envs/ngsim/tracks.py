"""A recorded vehicle on the common 0.1 s frame grid: positions interpolated
over gaps, smoothed, and velocity and heading derived from the smoothed path
(so ``p' = v`` holds on the grid)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .loader import FRAME_DT

__all__ = ["kinematics", "smooth", "track"]


def smooth(a: np.ndarray, w: int) -> np.ndarray:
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


def kinematics(p: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (T,2) [m/s] and heading (T,) [rad] from positions (T,2)."""
    s = smooth(p, w)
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


def track(rows: pd.DataFrame, grid: np.ndarray, w: int) -> dict[str, np.ndarray]:
    """One vehicle's position (T, 2) [m], velocity (T, 2) [m/s], heading (T,)
    [rad] and lane (T,) on the frames ``grid`` (T,): its recorded ``rows``
    interpolated, smoothed over ``w`` frames and differentiated."""
    f = rows["frame_id"].to_numpy()
    # derive kinematics on a grid extended by the smoothing half-width (where the
    # vehicle is recorded), so the window's end points are interior points
    margin = w // 2 + 1
    lo = max(int(grid[0]) - margin, int(f[0]))
    hi = min(int(grid[-1]) + margin, int(f[-1]))
    ext = np.arange(lo, hi + 1)
    x = np.interp(ext, f, rows["local_y"].to_numpy())
    y = np.interp(ext, f, rows["local_x"].to_numpy())
    v, psi = kinematics(np.column_stack([x, y]), w)
    sel = slice(int(grid[0]) - lo, int(grid[0]) - lo + len(grid))
    lanes = rows["lane_id"].to_numpy()
    lane = lanes[np.clip(np.searchsorted(f, grid, side="right") - 1, 0, len(f) - 1)]
    return {
        "p": np.column_stack([x, y])[sel],
        "v": v[sel],
        "psi": psi[sel],
        "lane": lane,
    }
