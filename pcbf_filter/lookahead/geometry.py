"""Path and action-box geometry that does not depend on the ego's state.

An env hands out the same path polyline and action box every step; their
geometry (segments, arc lengths, the far-extended polyline that
``np.interp`` reads, curvatures, the box's pseudo-inverse and corners) is
built once per value and shared (:func:`_memo`). Points and vectors are also
kept as complex numbers ``x + iy``: one array operation instead of two.
"""

from __future__ import annotations

import math
from typing import Any, cast

import numpy as np

from ..validation import FloatArray

_FAR = 1e5  # [m] the path is extended this far beyond its ends
_MEMO_SIZE = 128  # entries of _memo (a few envs' paths, boxes and noise)


class _PathGeometry:
    """What the look-ahead uses of a path that does not depend on the ego:
    segments, arc lengths, the far-extended polyline for ``np.interp``, the
    curvature at each segment's end knot and (per action box) the bends'
    speed limits."""

    def __init__(self, path: FloatArray) -> None:
        seg = np.diff(path, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        if not np.all(length > 1e-9):  # repeated points carry no direction
            keep = length > 1e-9
            path = np.concatenate([path[:-1][keep], path[-1:]])
            seg, length = seg[keep], length[keep]
        self.start = path[:-1]
        self.seg, self.length = seg, length
        self.length2 = length**2
        self.cum = cum = np.concatenate([[0.0], np.cumsum(length)])
        self.unit = unit = seg / length[:, None]
        # Extend both end segments far enough that np.interp never clamps.
        back = path[0] - _FAR * seg[0] / length[0]
        far = path[-1] + _FAR * seg[-1] / length[-1]
        self.px = np.concatenate([[back[0]], path[:, 0], [far[0]]])
        self.py = np.concatenate([[back[1]], path[:, 1], [far[1]]])
        self.ps = np.concatenate([[-_FAR], cum, [cum[-1] + _FAR]])
        # The same in complex form (x + iy): half the array operations.
        self.pz = self.px + 1j * self.py
        self.zstart = self.start[:, 0] + 1j * self.start[:, 1]
        self.zseg = seg[:, 0] + 1j * seg[:, 1]
        self.zseg_conj = self.zseg.conj()
        self.kappa = _knot_curvatures(unit, length)
        for arr in (self.start, seg, length, self.length2, cum, unit):
            arr.flags.writeable = False
        for arr in (self.px, self.py, self.ps, self.pz, self.zstart, self.zseg):
            arr.flags.writeable = False
        self.zseg_conj.flags.writeable = False
        self.curve_limits: dict[
            tuple[bytes, bytes, bytes], tuple[FloatArray | None, FloatArray | None]
        ] = {}


def _knot_curvatures(unit: FloatArray, length: FloatArray) -> list[float]:
    """Signed curvature [1/m] at the end knot of each segment (0 after the
    last): the turn between neighbouring unit directions ``unit`` (S, 2) over
    the mean of their lengths ``length`` (S,)."""
    rows = unit.tolist()
    kappa = [0.0] * len(rows)
    for i in range(len(rows) - 1):
        (ax, ay), (bx, by) = rows[i], rows[i + 1]
        turn = math.atan2(ax * by - ay * bx, ax * bx + ay * by)
        kappa[i] = turn / (0.5 * float(length[i] + length[i + 1]))
    return kappa


_MEMO: dict[tuple[Any, ...], Any] = {}


def _memo(
    kind: str, arrays: tuple[FloatArray, ...], extra: tuple[Any, ...], build: Any
) -> Any:
    """``build()``, shared between calls with equal ``arrays`` (by value:
    shape and bytes) and ``extra``. An env hands out the same polyline and
    noise every step; keying on the values of these few dozen floats costs
    far less than recomputing, and cannot go stale when memory is reused or
    written."""
    key = (kind, *((a.shape, a.tobytes()) for a in arrays), *extra)
    hit = _MEMO.get(key)
    if hit is not None:
        return hit
    value = build()
    if len(_MEMO) >= _MEMO_SIZE:
        del _MEMO[next(iter(_MEMO))]
    _MEMO[key] = value
    return value


def _box_geometry(
    M: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The (cached) pseudo-inverse of the action map ``M`` (n, n_a) and the
    corners of the box ``[lo, hi]`` (2^n_a, n_a): an env's box changes rarely,
    and each costs more than the rest of a range computation."""

    def build() -> tuple[FloatArray, FloatArray]:
        n = lo.shape[0]
        pick = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1)
        out = (
            np.asarray(np.linalg.pinv(M), dtype=np.float64),
            np.asarray(np.where(pick.T == 0, lo, hi), dtype=np.float64),
        )
        for arr in out:
            arr.flags.writeable = False
        return out

    # Cached: ~64 % of a PCBFWrapper step on RampMerge2D-v0, ~12 % on RampMerge-v0.
    return cast(tuple[FloatArray, FloatArray], _memo("box", (M, lo, hi), (), build))


def _path_geometry(path: FloatArray) -> _PathGeometry:
    """The (cached) geometry of ``path``."""
    # Cached: ~57 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
    return cast(_PathGeometry, _memo("path", (path,), (), lambda: _PathGeometry(path)))
