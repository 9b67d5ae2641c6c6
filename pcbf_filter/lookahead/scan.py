"""The replacement scan: candidate actions for an action that is not
recoverable, and the refinement towards it.

The candidates are ``first`` with its tangential acceleration set to each of
a grid over the box's range (its lateral part, if any, kept), for an ego that
steers itself the same grid with the backups' path-following lateral part and
the box's corners, and the backups' own first actions (:func:`candidates`).
The nearest recoverable one is then moved towards ``first`` while it stays
recoverable (:func:`refine`).
"""

from __future__ import annotations

import numpy as np

from ..validation import FloatArray
from . import sampled
from .geometry import _box_geometry
from .prediction import _Prediction

_GRID = 21  # candidates of the scan along the tangential acceleration
_REFINE = 8  # extra candidates between the nearest safe grid point and ``first``


def candidates(pred: _Prediction, first: FloatArray) -> FloatArray:
    """The scan's candidate actions (C, n_a): ``first`` (n_a,) itself, then
    the grids, the box's corners (an ego that steers itself) and the backups'
    first actions."""
    ego = pred.ego
    grid = np.linspace(ego.ut_lo, ego.ut_hi, _GRID)
    lines = [ego.tangential_line(first)(grid)]
    if ego.steers:
        # The same scan with the path follower's lateral part instead of
        # ``first``'s: a 2-D action may be what drives the ego off its path.
        lines.append(ego.tangential_line(ego.realise(0.0))(grid))
        # And the box's corners: its hardest braking sits in one, beyond the
        # range the path follower's own demand leaves (that range is what the
        # prediction counts on after the first step, not all the box has).
        lines.append(_box_geometry(ego.M, ego.lo, ego.hi)[1])
    return np.concatenate([first[None], *lines, pred.backup_actions()])


def refine(
    pred: _Prediction, first: FloatArray, a_best: FloatArray, m_best: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The recoverable action nearest ``first`` between it and the
    recoverable candidate ``a_best`` (n_a,) with margins ``m_best`` (B,), and
    its margins. The boundary lies between them: walk towards ``first`` in
    :data:`_REFINE` steps while the candidates stay recoverable."""
    frac = np.linspace(0.0, 1.0, _REFINE + 2)[1:-1, None]
    fine = a_best + frac * (first - a_best)
    mf = sampled.margins(pred, fine)
    bad = np.flatnonzero(mf.max(axis=1) < 0.0)
    last = (bad[0] if bad.size else len(fine)) - 1
    if last >= 0:
        return fine[last], mf[last]
    return a_best, m_best
