"""The sampled check: the margin of each candidate action and backup.

A candidate action is held over one control step ``state.dt``; then each
*backup* drives the ego along its path at the hardest acceleration or braking
the action box allows until it reaches the backup's goal speed, and holds that
speed (:func:`_backups`). The ego's lateral offset from the path decays
(:data:`~pcbf_filter.lookahead.prediction.LATERAL_TAU`), or, for an ego that
steers itself, returns as its box allows (:func:`lateral_offsets`).

Margin
------
The predicted relative positions are sampled every ``step`` seconds from the
end of the first control step to ``horizon``; between samples the relative
motion is taken as linear and its closest approach is exact, and after
``horizon`` both vehicles keep their velocities for another :data:`TAIL`
seconds (a closed-form tail: a stopped ego is safe only if no host will pass
it within ``R_safe`` in that time; a vehicle that ``state.others_yield`` says
reacts to an ego ahead of it is not extrapolated while it is behind the ego).
The margin of candidate ``c`` and backup ``b`` is::

    m(c, b) = min over vehicles and times of
              d_min - r_safe - Phi^-1(eta) sqrt(lambda_max(dSigma) dt t) - margin

[m]: the velocity noise of Eq. 1 is redrawn every control step ``dt``, so after
``t`` seconds the relative position has covariance ``dSigma dt t``. An action is
*recoverable* when ``max_b m(c, b) >= 0``; the backup attaining the max names it.
The current instant is not part of the margin (no action changes it), so a
state already inside ``R_safe`` still ranks actions by what follows.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..validation import FloatArray
from .ego import _Ego, _lateral_rate
from .footprint import sampled_clearance
from .prediction import TAIL, _Prediction


def margins(pred: _Prediction, actions: FloatArray) -> FloatArray:
    """``m(c, b)`` [m] of candidate actions (C, n_a) -> (C, B)."""
    return evaluate(pred, actions)[0]


def evaluate(
    pred: _Prediction,
    actions: FloatArray,
    footprint: tuple[float, float] | None = None,
    ignore: Any = None,
    tail: float = TAIL,
    held_for: float = 0.0,
) -> tuple[FloatArray, FloatArray | None]:
    """``(m(c, b), clearance(c, b))`` [m] of candidate actions (C, n_a),
    each (C, B); the clearance of the rectangles ``footprint``
    (:mod:`~pcbf_filter.lookahead.footprint`) is ``None`` without one.
    Vehicles flagged in ``ignore`` (k,) are left out of both. The tail lasts
    ``tail`` seconds (a power of two keeps its scaling exact), :data:`TAIL`
    for yielding vehicles (they react: their constant velocity is not to be
    extrapolated long). With ``held_for > 0`` [s] each candidate's
    acceleration along the path is kept that much longer (never reversing
    the ego, never beyond its speed cap) before the backups start.

    1. The first control step (and the hold): where the backups start.
    2. Each backup's arc length at the samples and the path's points there;
       where it is faster than a bend allows; its velocity at the horizon.
    3. The relative positions to each other vehicle at the samples (with the
       ego's lateral offset), and the tail as one more segment.
    4. The closest approach on each segment less the noise margin (and the
       unpredicted acceleration's shift); the smallest over vehicles and
       segments less ``r_safe + margin`` is ``m``.
    5. With a footprint, the rectangles' clearance at the same points.
    """
    ego = pred.ego
    C = actions.shape[0]
    if pred.k == 0:
        m = np.full((C, pred.goals.shape[0]), np.inf)
        return m, (None if footprint is None else m)
    acts = np.clip(actions, ego.lo, ego.hi)
    v1, s_start, T, v_held = _start(pred, acts, held_for)
    goal, ut, t_end, tt, s_ext = _backups(pred, v1, s_start, T)
    z_ext = np.interp(s_ext, ego.ps, ego.pz)  # one interpolation, x + iy
    z, s = z_ext[..., :-1], s_ext[..., :-1]
    over = _bend_excess(ego, v1, ut, tt, T, s, v_held)
    # End-of-horizon velocity along the path's direction there.
    h = z_ext[..., -1] - z_ext[..., -2]
    v_end = np.where(t_end < T[-1], goal, v1[:, None] + ut * T[-1])
    w_end = h * (v_end / np.maximum(np.abs(h), 1e-12))
    # Relative positions at the samples (with the lateral offset),
    # (C, B, k, J).
    off = lateral_offsets(pred, acts)[:, None] if pred.off is None else pred.off
    r = (z + off)[:, :, None, :] - pred.zo
    tails = _tails(pred, tail)
    c = _closest_points(r, _segments(pred, r, w_end, tails))
    noise = pred.noise if tail == TAIL else pred.noise_for(tails)
    left_out = None if ignore is None else np.asarray(ignore)[:, None]
    margin = _margin(pred, _distances(pred, c, noise), left_out, over)
    if footprint is None:
        return margin, None
    clear = sampled_clearance(ego, pred.wo, z, s, c, r, footprint)
    if left_out is not None:
        clear = np.where(left_out, np.inf, clear)
    clear = (clear - noise).min(axis=(-2, -1))
    return margin, np.asarray(clear)


def _margin(pred: _Prediction, d: FloatArray, left_out: Any, over: Any) -> FloatArray:
    """``m`` (C, B) [m] from the distances ``d`` (C, B, k, J) less the noise
    margins: the smallest over the vehicles not ``left_out`` (k, 1) and the
    segments, less ``r_safe + margin``, and at most ``-over`` where a backup
    exceeds a bend's speed limit by ``over`` [m/s] (:func:`_bend_excess`)."""
    if left_out is not None:
        d = np.where(left_out, np.inf, d)
    margin = d.min(axis=(-2, -1)) - pred.threshold
    if not isinstance(over, float):  # bends checked
        margin = np.where(over > 0.0, np.minimum(margin, -over), margin)
    return np.asarray(margin)


def _start(
    pred: _Prediction, acts: FloatArray, held_for: float
) -> tuple[FloatArray, Any, FloatArray, FloatArray | None]:
    """Where the backups start, for candidates ``acts`` (C, n_a) clipped to
    the box: their speeds (C,) [m/s], arc lengths (C, 1, 1) or, held, at each
    sample (C, 1, J + 1) [m], the sample times from then (J + 1,) [s] and,
    held, the speeds at the samples inside the hold (C, J + 1) (else
    ``None``). The first control step is plain kinematics (the state's action
    bounds, to which the candidate is clipped, carry the env's no-reverse
    limit)."""
    ego = pred.ego
    u_t = acts @ ego.gain_t + ego.u0_t  # (C,)
    v1 = np.minimum(ego.v_t + u_t * ego.dt, ego.v_max)
    s1 = 0.5 * (ego.v_t + v1) * ego.dt
    if held_for > 0.0:
        v1, s_held, v_held, T = _held(u_t, v1, held_for, pred.t_ext, ego.v_max)
        return v1, (ego.s0 + s1)[:, None, None] + s_held[:, None, :], T, v_held
    # From the end of the first step; (J + 1,).
    return v1, (ego.s0 + s1)[:, None, None], pred.t_ext, None


def _held(
    u_t: FloatArray, v1: FloatArray, hold: float, T: FloatArray, v_max: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The candidates' accelerations ``u_t`` (C,) kept for ``hold`` [s]
    from speeds ``v1`` (C,) (until the ego stops or reaches its cap
    ``v_max``), at sample times ``T`` (J + 1,). Returns the speeds when the
    hold ends (C,), the arc length driven by each sample time within the hold
    (C, J + 1) and the speed then (C, J + 1), and the sample times from the
    hold's end (J + 1,) (0 inside it)."""
    cap = np.where(u_t > 0.0, v_max, 0.0)
    moving = ((u_t > 0.0) & (v1 < cap)) | ((u_t < 0.0) & (v1 > cap))
    t_cap = np.where(moving, (cap - v1) / np.where(moving, u_t, 1.0), 0.0)
    t_in = np.minimum(T, hold)  # time into the hold at each sample
    ta = np.minimum(t_in, t_cap[:, None])  # ... while accelerating
    v_held = v1[:, None] + u_t[:, None] * ta
    s_held = v1[:, None] * ta + 0.5 * u_t[:, None] * ta * ta
    s_held += v_held * (t_in - ta)
    t_c = min(hold, float(T[-1]))
    v_end = v1 + u_t * np.minimum(t_c, t_cap)
    return v_end, s_held, v_held, np.asarray(T - t_in)


def _backups(
    pred: _Prediction, v1: FloatArray, s_start: Any, T: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Each backup from speeds ``v1`` (C,) and arc lengths ``s_start``: full
    acceleration or braking to its goal speed, then that speed. Returns the
    goal speeds (C, B) [m/s], the accelerations (C, B) [m/s^2], the times to
    the goal (C, B) [s], the times accelerating at each sample (C, B, J + 1)
    and the arc lengths at the samples and, last, half a metre past the
    horizon's end (for the path's direction there), (C, B, J + 1) [m]."""
    ego = pred.ego
    v1c = v1[:, None]
    goal = np.where(pred.hold, v1c, pred.goals)  # (C, B)
    dv = goal - v1c
    up = dv > 0.0
    ut = np.where(up, ego.fut_hi, ego.fut_lo)
    # Time to reach the goal speed: dv / ut, or 0 where ut cannot get
    # there (it is the divisor ``+-inf`` then).
    t_end = dv / np.where(up, ego.fut_hi_div, ego.fut_lo_div)
    tt = np.minimum(T, t_end[..., None])
    ut3 = ut[..., None]
    v13 = v1[:, None, None]
    s_ext = s_start + v13 * tt + 0.5 * ut3 * tt * tt
    s_ext += (v13 + ut3 * tt) * (T - tt)
    s_ext += pred.bump
    return goal, ut, t_end, tt, s_ext


def _bend_excess(
    ego: _Ego,
    v1: FloatArray,
    ut: FloatArray,
    tt: FloatArray,
    T: FloatArray,
    s: FloatArray,
    v_held: FloatArray | None,
) -> Any:
    """By how much [m/s] each backup (C, B) exceeds the speed limit of a bend
    it reaches (it leaves its path there: not a way out), or ``0.0`` where the
    path has no bend limits (:meth:`~pcbf_filter.lookahead.ego._Ego._set_curve_limits`).
    ``s`` (C, B, J) are the arc lengths at the samples."""
    if ego.curve_s is None or ego.curve_v is None:
        return 0.0
    v = v1[:, None, None] + ut[..., None] * tt[..., :-1]
    if v_held is not None:  # the samples inside the hold: the held speed
        v = np.where(T[:-1] > 0.0, v, v_held[:, None, :-1])
    limit = ego.curve_v[np.searchsorted(ego.curve_s, s)]
    return np.maximum(v - limit, 0.0).max(axis=-1)  # (C, B)


def _tails(pred: _Prediction, tail: float) -> Any:
    """The tail's length [s], scalar or per vehicle (k,): ``tail``, but
    :data:`TAIL` for yielding vehicles."""
    if tail != TAIL and pred.any_yield:
        return np.where(pred.yields, TAIL, tail)
    return tail


def _segments(pred: _Prediction, r: Any, w_end: Any, tails: Any) -> Any:
    """The relative motion on each segment (C, B, k, J), complex [m]: J - 1
    between the samples ``r`` (C, B, k, J), then the tail, from the last
    sample by ``tails`` times the relative velocity (``w_end`` (C, B) the
    ego's), except for a yielding vehicle that is then behind the ego (it
    brakes). The tail's length is a power of two: the scaling is exact, so
    its closest approach is the one over ``[0, tail]`` seconds."""
    span: Any = tails
    if pred.any_yield:
        behind = pred.yields & ((r[..., -1] * pred.ho_conj).real > 0.0)
        span = np.where(behind, 0.0, tails)
    dr = np.empty_like(r)
    np.subtract(r[..., 1:], r[..., :-1], out=dr[..., :-1])
    np.multiply(w_end[..., None] - pred.wo, span, out=dr[..., -1])
    return dr


def _closest_points(r: Any, dr: Any) -> Any:
    """The point of each segment ``r + tau dr``, ``tau`` in [0, 1], closest to
    the origin (C, B, k, J), complex [m]."""
    drc = dr.conj()
    tau = np.clip(-(r * drc).real / np.maximum((dr * drc).real, 1e-18), 0.0, 1.0)
    return r + tau * dr


def _distances(pred: _Prediction, c: Any, noise: FloatArray) -> FloatArray:
    """The distances [m] of the closest points ``c`` (C, B, k, J) less the
    noise margins ``noise``; with an unpredicted-acceleration bound
    (``pred.ahead``), the part by which the ego is ahead of each vehicle
    along its heading shrinks by that vehicle's shift, never below 0."""
    if pred.ahead is None:
        return np.asarray(np.abs(c) - noise)
    cl = c * pred.heading_conj  # in each vehicle's frame; > 0: ego ahead
    ahead = np.maximum(cl.real - pred.ahead, 0.0)
    along = np.where(cl.real < 0.0, cl.real, ahead)
    return np.asarray(np.hypot(along, cl.imag) - noise)


def lateral_offsets(pred: _Prediction, acts: FloatArray) -> Any:
    """Offsets from the path (C, J), complex, of an ego that steers itself
    (2-D action box) after candidate actions ``acts`` (C, n_a) [m].

    The first control step applies the candidate's normal acceleration
    (less what the bend takes); then the backups' path follower closes the
    error ``e`` critically damped, ``e(t) = (e1 + (w1 + omega e1) t)
    exp(-omega t)``, at the rate ``omega`` (at most ``sqrt(_PATH_KP)``)
    whose initial demand ``omega^2 |e1| + 2 omega |w1|`` the box's lateral
    acceleration towards the path can meet while it brakes at half its
    capacity. So an ego drifting off its path is predicted to drift on for
    a while, and to come back no faster than the box allows: 8 m off at
    2 m/s^2 takes seconds, not the decay's one."""
    ego, dt, t = pred.ego, pred.ego.dt, pred.t
    u_n = acts @ ego.gain_n + (ego.u0_n - ego.bend_n)  # (C,) [m/s^2]
    e1 = ego.e_n + ego.v_n * dt + 0.5 * dt * dt * u_n
    w1 = ego.v_n + dt * u_n
    # Returning from the + side of n0 takes a negative normal acceleration.
    cap = np.where(e1 > 0.0, ego.lat_cap_neg, ego.lat_cap_pos)
    omega = _lateral_rate(e1, w1, cap)[:, None]
    e = (e1[:, None] + (w1[:, None] + omega * e1[:, None]) * t) * np.exp(-omega * t)
    return e * ego.zn0
