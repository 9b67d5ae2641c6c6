"""The broad phase: a lower bound of the brake backup's margin from bounding
volumes, without sampling any prediction.

Broad phase
-----------
Most states are far from any conflict: the ego can stop well clear of every
path another vehicle can take in the window. :func:`brake_bound` bounds the
brake backup's margin from bounding volumes (a disc around the ego that holds
its braking path, a capsule around each other vehicle's predicted track; a
handful of float operations per vehicle), and
:func:`~pcbf_filter.lookahead.choose_action` keeps the action when that lower
bound is ``>= 0``, without sampling any prediction. The action is the one the
samples would have kept (some backup recoverable); the reported margin is
then the bound, a lower bound of ``max_b m(c, b)``. Where the bound is
negative the samples decide.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._jit import kernel
from ..validation import FloatArray
from .prediction import TAIL, _Prediction


def brake_bound(pred: _Prediction, action: FloatArray) -> float:
    """A lower bound [m] of ``m(action, "brake")`` from bounding volumes,
    without the samples.

    1. Braking along the path after the first control step, the ego stays
       within ``R_e`` of ``p_ego``: the arc length it drives (the path is no
       longer than its arc) plus its offset from the path (which decays)
       (:func:`_ego_reach`).
    2. Every predicted position of other vehicle ``j``, the tail's included,
       lies within ``deviation_j = |a_j| t_acc^2 / 2`` of the segment from
       ``p_j`` to ``p_j + w_j (t_end + TAIL)`` (``w_j`` its velocity after the
       acceleration).
    3. The closest approaches the sampled check takes between samples are
       between points of those two convex sets, so every one is at least the
       distance of ``p_ego`` from the segment less ``R_e`` and
       ``deviation_j``; the noise margin is at most its value at the tail's
       end and an unpredicted acceleration takes at most its largest shift.

    ``-inf`` where the bound does not apply (an ego that steers itself or
    has speed limits in bends: its brake margin depends on more), ``+inf``
    with no other vehicles.

    Parameters
    ----------
    pred : _Prediction
    action : ndarray, shape (n_a,)

    Returns
    -------
    float, [m]
    """
    ego = pred.ego
    if pred.k == 0:
        return math.inf
    if ego.steers or ego.curve_s is not None:
        return -math.inf
    ahead = np.zeros(pred.k) if pred.ahead is None else pred.ahead.max(axis=1)
    return float(
        _bound(
            np.array(action, dtype=np.float64),
            ego.lo,
            ego.hi,
            ego.gain_t,
            ego.kernel_scalars,
            ego.offset,
            ego.pe,
            float(pred.t_ext[-1]),
            float(pred.t_abs[-1]) + TAIL,
            pred.zpo,
            pred.wo,
            pred.deviation,
            pred.noise[0, 0, :, -1].copy(),  # one array type: one compiled kernel
            ahead,
        )
        - pred.threshold
    )


@kernel
def _bound(
    action: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    gain_t: FloatArray,
    es: FloatArray,
    offset: FloatArray,
    pe: FloatArray,
    t_max: float,
    span: float,
    zpo: Any,
    wo: Any,
    deviation: FloatArray,
    noise: FloatArray,
    ahead: FloatArray,
) -> float:
    """Steps 1-3 of :func:`brake_bound` (less the threshold) on the
    prediction's arrays: the distance of ``p_ego`` from each other vehicle's
    capsule, less its deviation, noise margin and shift, less the ego's
    reach."""
    r_e = _ego_reach(action, lo, hi, gain_t, es, offset, t_max)
    px, py = pe[0], pe[1]
    gap = math.inf
    for i in range(zpo.shape[0]):
        rx, ry = px - zpo[i].real, py - zpo[i].imag
        sx, sy = wo[i].real * span, wo[i].imag * span
        n2 = sx * sx + sy * sy
        tau = min(max((rx * sx + ry * sy) / n2, 0.0), 1.0) if n2 > 0.0 else 0.0
        d = math.hypot(rx - tau * sx, ry - tau * sy) - deviation[i] - noise[i]
        gap = min(gap, d - ahead[i])
    return gap - r_e


@kernel
def _ego_reach(
    action: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    gain_t: FloatArray,
    es: FloatArray,
    offset: FloatArray,
    t_max: float,
) -> float:
    """How far [m] from ``p_ego`` the ego gets braking after ``action`` (n_a,)
    over the first control step, ``t_max`` seconds after it and the tail: the
    arc length (as the sampled check drives it) plus its offset from the
    path (``es``: the ego's kernel scalars)."""
    u0_t, v_t, dt, v_max, fut_hi, fut_lo = es[0], es[1], es[2], es[3], es[5], es[6]
    u_t = u0_t
    for d in range(action.shape[0]):
        u_t += min(max(action[d], lo[d]), hi[d]) * gain_t[d]
    v1 = min(v_t + u_t * dt, v_max)
    # Arc length from the end of the first step to the goal speed 0, as in
    # the sampled check: at fut_lo (fut_hi for an ego rolling backwards), or
    # on at |v1| where the range cannot get there (its time to the goal is 0).
    speed = abs(v1)
    rate = -fut_lo if v1 > 0.0 else fut_hi
    stretch, v_end = speed * t_max, 0.0
    if rate > 0.0:
        t_in = min(speed / rate, t_max)
        stretch = speed * t_in - 0.5 * rate * t_in * t_in
        v_end = speed - rate * t_in
    r_e = abs(0.5 * (v_t + v1) * dt) + stretch + v_end * TAIL
    r_e += math.hypot(offset[0], offset[1])
    return float(r_e)
