"""The ranking: which action to take when none is recoverable (or the
safest is asked for).

Footprints
----------
When no candidate is recoverable, the largest ``m`` is often set by something
no action changes (a host passing in the next lane, 4 m away on a highway
whose lanes are closer than ``R_safe``), and it cannot tell that pass from one
that ends in a collision. A state with a ``footprint`` therefore ranks such
candidates by the clearance of the vehicles' rectangles first (separating-axis
gap along the predicted headings, less the noise margin,
:mod:`~pcbf_filter.lookahead.footprint`): every candidate whose best backup
keeps the rectangles ``margin`` metres apart ranks above every one that does
not, and among those the largest ``m`` wins. A vehicle the ego is ahead of
in its own line (:func:`followers`) counts with the candidate's backup that
keeps it off best, whichever backup keeps the others off: the vehicle ahead
is never traded for one behind while braking keeps both apart. Yielding
vehicles that can stop behind every backup (:func:`far_followers`) do not
take part in that ranking, and its tail lasts :data:`RANK_TAIL` seconds: a
plan whose margin is set by the end of the 4 s tail (a host still closing on
an ego that brakes to a stop) looks better than it is, and loses that host's
speed times ``dt`` every step the window slides, so the ego chose "brake a
little now, to a stop later" step after step and never braked.

Ties
----
The choice recurs every step, and one held a step at a time is what the ego
then drives: candidates within :data:`_TIE` of the best key count as equal
(the one nearest ``first`` wins) if they stay that close when held for
:data:`_TIE_HOLD` seconds.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from ..state import SafetyState
from ..validation import FloatArray
from . import sampled
from .ego import _STOP_SPEED
from .prediction import _Prediction

YIELD_DECEL = 3.0
"""Deceleration [m/s^2] a yielding vehicle is counted on to stop with for an
ego ahead of it (highway-env's IDM drivers brake up to 6, SUMO's to 4.5)."""

RANK_TAIL = 8.0
"""How long [s] the tail of a vehicle that does not yield lasts when no
action keeps ``R_safe`` and the ways out are ranked; a power of two, as
:data:`~pcbf_filter.lookahead.prediction.TAIL`. Yielding vehicles keep ``TAIL``:
they react, and their constant velocity is not to be extrapolated long."""

_APART = 1e6  # [m] ranks every action that keeps the footprints apart first
# [m] candidates this close to the best key count as equal (the one nearest
# ``first`` wins): narrower, differences no action changes decide step after
# step. They tie only if they stay this close when held for _TIE_HOLD [s]:
# the band alone lets a candidate worse by it win every step, and the
# deferred manoeuvre's losses add up.
_TIE = 0.05
_TIE_HOLD = 1.0


def rank(
    pred: _Prediction,
    state: SafetyState,
    cands: FloatArray,
    dist: FloatArray,
    margin: float,
) -> tuple[int, int]:
    """The chosen candidate of ``cands`` (C, n_a) at distances ``dist`` (C,)
    from ``first``, and its backup: ``(i, b)``.

    1. Key each candidate and backup (:func:`_keys`, footprints first, the
       tail :data:`RANK_TAIL`, :func:`far_followers` left out).
    2. The candidates within :data:`_TIE` of the best key tie; if more than
       one does, only those that stay within :data:`_TIE` of the best when
       held for :data:`_TIE_HOLD` seconds.
    3. Of the tied, the one nearest ``first``; its best-keyed backup."""
    ignore = far_followers(pred, state)
    key = _keys(pred, state, cands, ignore, margin)
    score = key.max(axis=1)
    near_best = score >= score.max() - _TIE
    tied = np.flatnonzero(near_best)
    if tied.size > 1:
        held = _keys(pred, state, cands[tied], ignore, margin, _TIE_HOLD)
        held_score = held.max(axis=1)
        near_best[tied] = held_score >= held_score.max() - _TIE
    i = int(np.argmin(np.where(near_best, dist, np.inf)))
    return i, int(np.argmax(key[i]))


def _keys(
    pred: _Prediction,
    state: SafetyState,
    actions: FloatArray,
    ignore: Any,
    margin: float,
    held_for: float = 0.0,
) -> FloatArray:
    """(C, B) ranking keys: the R_safe margin where the footprints stay
    ``margin`` apart, else the clearance's shortfall less :data:`_APART`.

    Followers (:func:`followers`) are kept off by whichever backup of the
    candidate keeps them off best: braking to the leader's speed and on to
    a stop is, until the leader's speed, the same plan as braking to it and
    holding it, so the backup that keeps the leader furthest need not be the
    one that keeps the follower off. Scored by the same backup for both, the
    ranking preferred braking less (its brake backup stopping the ego a
    little further on, clear of a follower far behind at the end of the
    tail) and closed on the vehicle ahead until contact."""
    behind = followers(state, ignore)
    if behind is None:
        out = ignore
    else:
        out = behind if ignore is None else behind | ignore
    key, clear = sampled.evaluate(
        pred, actions, state.footprint, out, tail=RANK_TAIL, held_for=held_for
    )
    if clear is None:
        return key
    gap = clear - margin
    if behind is not None:
        rest = ~behind if ignore is None else ~behind | ignore
        key_f, clear_f = sampled.evaluate(
            pred, actions, state.footprint, rest, tail=RANK_TAIL, held_for=held_for
        )
        key = np.minimum(key, key_f.max(axis=1, keepdims=True))
        best_f = cast(FloatArray, clear_f).max(axis=1, keepdims=True)
        gap = np.minimum(gap, best_f - margin)
    return np.asarray(np.where(gap >= 0.0, key, gap - _APART))


def _along_headings(state: SafetyState) -> tuple[Any, Any, Any, Any]:
    """Per other vehicle (k,): the ego's position relative to it (k, 2) [m],
    its speed [m/s], its heading (k, 2) and how far the ego is ahead of it
    along that heading [m] (``> 0``: ahead)."""
    rel = state.p_ego - state.p_others
    speed = np.hypot(state.v_others[:, 0], state.v_others[:, 1])
    heading = state.v_others / np.maximum(speed, 1e-12)[:, None]
    return rel, speed, heading, np.einsum("ij,ij->i", rel, heading)


def followers(state: SafetyState, ignore: Any = None) -> Any:
    """Vehicles (k,) the ego is ahead of in their own line: by more than a
    footprint length along their heading, its centre within a footprint's
    width of their heading line; moving, and not in ``ignore``. ``None``
    without a footprint or if there are none."""
    if state.footprint is None:
        return None
    rel, speed, heading, gap = _along_headings(state)
    # The ego's centre within a footprint's width of each one's heading line.
    across = np.abs(rel[:, 1] * heading[:, 0] - rel[:, 0] * heading[:, 1])
    behind = (speed > _STOP_SPEED) & (gap > state.footprint[0])
    behind &= across < state.footprint[1]
    if ignore is not None:
        behind &= ~np.asarray(ignore, bool)
    return behind if behind.any() else None


def far_followers(pred: _Prediction, state: SafetyState) -> Any:
    """Yielding vehicles (k,) behind the ego that can stop for it: braking
    at :data:`YIELD_DECEL` from now, each stays a footprint length behind
    the ego (along its own heading) while the ego brakes as hard as its
    action box allows, the shortest way any backup drives, so behind every
    backup. Whatever the ego does they can stop short of it (and they are
    the ones that brake for it), so they do not rank the ways out of a
    state that cannot keep ``R_safe``. ``None`` if there are none."""
    if not pred.any_yield or state.footprint is None:
        return None
    _, v_f, heading, gap = _along_headings(state)
    v_e = np.maximum(heading @ state.v_ego, 0.0)  # along each heading
    b_e = max(-pred.ego.fut_lo, 0.0)  # the ego's hardest braking [m/s^2]
    a_f = YIELD_DECEL
    # The gap g(t) = gap + x_e(t) - x_f(t) of two braking vehicles is
    # smallest at t = 0, where their speeds are equal, or where one stops.
    t_e = v_e / b_e if b_e > 0.0 else np.full_like(v_e, np.inf)
    t_f = v_f / a_f
    with np.errstate(divide="ignore", invalid="ignore"):
        t_eq = np.where(b_e != a_f, (v_e - v_f) / (b_e - a_f), 0.0)
    t_eq = np.clip(np.nan_to_num(t_eq), 0.0, np.minimum(t_e, t_f))
    times = np.stack([np.zeros_like(t_f), t_eq, np.minimum(t_e, t_f), t_f])
    te, tf = np.minimum(times, t_e), np.minimum(times, t_f)
    g = gap + v_e * te - 0.5 * b_e * te * te - (v_f * tf - 0.5 * a_f * tf * tf)
    far = pred.yields & (v_f > _STOP_SPEED) & (gap > 0.0)
    far &= g.min(axis=0) > state.footprint[0]
    return far if far.any() else None
