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

import math
from typing import Any

import numpy as np

from .._jit import cabs, cdiv_real, cmul, kernel
from ..validation import FloatArray
from .ego import _STOP_SPEED, _lateral_rate
from .footprint import pair_reach, sat_gap
from .prediction import TAIL, _Prediction

_HOLD = 1  # column of the "hold" backup (its goal: the speed after the step)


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

    The arrays of the prediction go to one compiled kernel,
    :func:`_sampled_kernel`, which follows the numbered steps of its
    docstring for every candidate and backup.
    """
    ego = pred.ego
    C = actions.shape[0]
    if pred.k == 0:
        m = np.full((C, pred.goals.shape[0]), np.inf)
        return m, (None if footprint is None else m)
    acts = np.clip(actions, ego.lo, ego.hi)
    off = lateral_offsets(pred, acts) if pred.off is None else pred.off[None]
    tails = _tails(pred, tail)
    noise = pred.noise if tail == TAIL else pred.noise_for(tails)
    k = pred.k
    foot = np.empty(0)
    if footprint is not None:
        hl, hw = 0.5 * footprint[0], 0.5 * footprint[1]
        diag = math.hypot(hl, hw)
        # The largest reach of the pair (hl + diag), with slack: the
        # clearance's part of the segment bound (the kernel's step 5).
        foot = np.array([hl, hw, diag, (max(hl, hw) + diag) * (1.0 + 1e-12) + 1e-9])
    out = np.empty((2, C, pred.goals.shape[0]))
    _sampled_kernel(
        acts,
        ego.kernel_scalars,
        ego.gain_t,
        ego.ps,
        ego.pz,
        _EMPTY if ego.curve_s is None else ego.curve_s,
        _EMPTY if ego.curve_v is None else ego.curve_v,
        pred.goals,
        pred.t_ext,
        pred.bump,
        off,
        pred.zo,
        pred.wo,
        np.full(k, tails) if np.ndim(tails) == 0 else np.array(tails, np.float64),
        pred.yields,
        pred.ho_conj if pred.any_yield else _no_heading(k),
        noise[0, 0],
        _EMPTY_2D if pred.ahead is None else pred.ahead,
        pred.heading_conj[:, 0] if pred.ahead is not None else _no_heading(k),
        np.zeros(k, dtype=bool) if ignore is None else np.asarray(ignore, bool),
        pred.threshold,
        float(held_for),
        foot,
        out,
    )
    return out[0], (None if footprint is None else out[1])


# Writeable like the arrays they stand in for (one compiled kernel for both).
_EMPTY = np.empty(0)
_EMPTY_2D = np.empty((0, 0))


def _no_heading(k: int) -> Any:
    """A stand-in heading array (k,) where the kernel reads none."""
    return np.ones(k, dtype=np.complex128)


def _tails(pred: _Prediction, tail: float) -> Any:
    """The tail's length [s], scalar or per vehicle (k,): ``tail``, but
    :data:`TAIL` for yielding vehicles."""
    if tail != TAIL and pred.any_yield:
        return np.where(pred.yields, TAIL, tail)
    return tail


@kernel
def _interp(x: float, xp: FloatArray, fp: Any) -> complex:
    """``np.interp(x, xp, fp)`` for one ``x`` and complex ``fp``, operation
    for operation (its binary search, its special cases, its slopes as the
    difference times ``1 / dx``)."""
    n = xp.shape[0]
    if x < xp[0]:
        return complex(fp[0])
    if x > xp[n - 1]:
        return complex(fp[n - 1])
    j = int(np.searchsorted(xp, x, side="right")) - 1
    if j == n - 1 or xp[j] == x:
        return complex(fp[j])
    inv_dx = 1.0 / (xp[j + 1] - xp[j])
    slope_re = (fp[j + 1].real - fp[j].real) * inv_dx
    slope_im = (fp[j + 1].imag - fp[j].imag) * inv_dx
    re = slope_re * (x - xp[j]) + fp[j].real
    if math.isnan(re):
        re = slope_re * (x - xp[j + 1]) + fp[j + 1].real
        if math.isnan(re) and fp[j].real == fp[j + 1].real:
            re = fp[j].real
    im = slope_im * (x - xp[j]) + fp[j].imag
    if math.isnan(im):
        im = slope_im * (x - xp[j + 1]) + fp[j + 1].imag
        if math.isnan(im) and fp[j].imag == fp[j + 1].imag:
            im = fp[j].imag
    return complex(re, im)


@kernel
def _scale(z: complex, x: float) -> complex:
    """``z * x`` as numpy multiplies a complex by a real (``x + 0j``)."""
    return complex(z.real * x - z.imag * 0.0, z.real * 0.0 + z.imag * x)


@kernel
def _start(
    acts: FloatArray,
    c: int,
    es: FloatArray,
    gain_t: FloatArray,
    T_ext: FloatArray,
    held_for: float,
    s_start: FloatArray,
    T: FloatArray,
    v_held: FloatArray,
) -> float:
    """Where candidate ``c``'s backups start: its speed (returned) [m/s], the
    arc length at each sample ``s_start`` [m], the sample times from then
    ``T`` [s] and, held, the speed at the samples inside the hold
    ``v_held``. The first control step is plain kinematics (the state's action
    bounds, to which the candidate is clipped, carry the env's no-reverse
    limit); with ``held_for`` the candidate's acceleration goes on for that
    long (until the ego stops or reaches its cap)."""
    u0_t, v_t, dt, v_max, s0 = es[0], es[1], es[2], es[3], es[4]
    dot = 0.0
    for d in range(acts.shape[1]):
        dot += acts[c, d] * gain_t[d]
    u_t = dot + u0_t
    v1 = min(v_t + u_t * dt, v_max)
    s1 = 0.5 * (v_t + v1) * dt
    n = T_ext.shape[0]
    if held_for <= 0.0:
        for j in range(n):
            s_start[j] = s0 + s1
            T[j] = T_ext[j]
        return float(v1)
    cap = v_max if u_t > 0.0 else 0.0
    moving = (u_t > 0.0 and v1 < cap) or (u_t < 0.0 and v1 > cap)
    t_cap = (cap - v1) / u_t if moving else 0.0
    for j in range(n):
        t_in = min(T_ext[j], held_for)
        ta = min(t_in, t_cap)
        v_held[j] = v1 + u_t * ta
        s_held = v1 * ta + 0.5 * u_t * ta * ta
        s_held += v_held[j] * (t_in - ta)
        s_start[j] = (s0 + s1) + s_held
        T[j] = T_ext[j] - t_in
    return float(v1 + u_t * min(min(held_for, T_ext[n - 1]), t_cap))


@kernel
def _backup_path(
    v1: float,
    goal: float,
    es: FloatArray,
    s_start: FloatArray,
    T: FloatArray,
    bump: FloatArray,
    ps: FloatArray,
    pz: Any,
    tt: FloatArray,
    s: FloatArray,
    z: Any,
) -> tuple[float, float]:
    """One backup from speed ``v1``: full acceleration or braking to ``goal``
    [m/s], then that speed. Fills the times accelerating ``tt``, the arc
    lengths ``s`` and the path's points ``z`` at the samples and, last, half a
    metre past the horizon's end (for the path's direction there); returns
    the acceleration [m/s^2] and the time to the goal [s] (``0`` where the
    range cannot get there: its divisor is ``+-inf``)."""
    fut_hi, fut_lo, hi_div, lo_div = es[5], es[6], es[7], es[8]
    dv = goal - v1
    up = dv > 0.0
    ut = fut_hi if up else fut_lo
    t_end = dv / (hi_div if up else lo_div)
    for j in range(T.shape[0]):
        tt[j] = min(T[j], t_end)
        x = s_start[j] + v1 * tt[j] + 0.5 * ut * tt[j] * tt[j]
        x += (v1 + ut * tt[j]) * (T[j] - tt[j])
        x += bump[j]
        s[j] = x
        z[j] = _interp(x, ps, pz)
    return ut, t_end


@kernel
def _bend_excess(
    v1: float,
    ut: float,
    tt: FloatArray,
    T: FloatArray,
    s: FloatArray,
    v_held: FloatArray,
    held: bool,
    curve_s: FloatArray,
    curve_v: FloatArray,
) -> float:
    """By how much [m/s] a backup exceeds the speed limit of a bend it
    reaches (it leaves its path there: not a way out), over the samples."""
    over = 0.0
    for j in range(T.shape[0] - 1):
        v = v1 + ut * tt[j]
        if held and not T[j] > 0.0:  # inside the hold: the held speed
            v = v_held[j]
        limit = curve_v[np.searchsorted(curve_s, s[j])]
        over = max(over, max(v - limit, 0.0))
    return over


@kernel
def _sampled_kernel(
    acts: FloatArray,
    es: FloatArray,
    gain_t: FloatArray,
    ps: FloatArray,
    pz: Any,
    curve_s: FloatArray,
    curve_v: FloatArray,
    goals: FloatArray,
    T_ext: FloatArray,
    bump: FloatArray,
    off: Any,
    zo: Any,
    wo: Any,
    tails: FloatArray,
    yields: Any,
    ho_conj: Any,
    noise: FloatArray,
    ahead: FloatArray,
    hd_conj: Any,
    left_out: Any,
    threshold: float,
    held_for: float,
    foot: FloatArray,
    out: FloatArray,
) -> None:
    """The margins ``out[0]`` (C, B) [m] and clearances ``out[1]`` of the
    candidates ``acts`` (C, n_a), for every candidate ``c`` and backup ``b``:

    1. the first control step, and the hold (:func:`_start`);
    2. the backup's arc lengths and path points at the samples
       (:func:`_backup_path`), where it is faster than a bend allows
       (:func:`_bend_excess`), its velocity at the horizon ``w_end``;
    3. per other vehicle ``i``, the relative positions at the samples (with
       the ego's lateral offset ``off``) and the segments between them, the
       tail one more segment (none for a yielding vehicle then behind the
       ego: it brakes);
    4. the closest approach on each segment less the noise margin (and the
       unpredicted acceleration's shift, ``ahead``); the smallest over the
       vehicles not ``left_out`` and the segments, less ``threshold``, is
       ``m``, at most ``-excess`` where the backup exceeds a bend's limit;
    5. with a footprint (``foot = (hl, hw, diag, reach bound)``), the
       rectangles' clearance at the same points (the ego's heading at each
       sample its path's direction there; each segment at the headings of
       both its ends, the tail at the horizon's), less the noise margin.

    A segment whose lower bound (:func:`_segment_bound`; for the clearance,
    over ``sqrt 2`` less the pair's largest reach) cannot lower the minimum
    so far is skipped: both minima are exactly what computing it would give.
    """
    C, B, k = acts.shape[0], goals.shape[0], zo.shape[0]
    J = zo.shape[1]
    n = T_ext.shape[0]
    bends, held = curve_s.shape[0] > 0, held_for > 0.0
    spread, with_foot = ahead.shape[0] > 0, foot.shape[0] > 0
    s_start, T, v_held = np.empty(n), np.empty(n), np.empty(n)
    tt, s = np.empty(n), np.empty(n)
    z = np.empty(n, dtype=np.complex128)
    r = np.empty(J, dtype=np.complex128)
    ux, uy = np.empty(J), np.empty(J)
    for c in range(C):
        v1 = _start(acts, c, es, gain_t, T_ext, held_for, s_start, T, v_held)
        oc = c if off.shape[0] > 1 else 0
        for b in range(B):
            goal = v1 if b == _HOLD else goals[b]
            ut, t_end = _backup_path(v1, goal, es, s_start, T, bump, ps, pz, tt, s, z)
            over = (
                _bend_excess(v1, ut, tt, T, s, v_held, held, curve_s, curve_v)
                if bends
                else 0.0
            )
            h = z[n - 1] - z[n - 2]
            v_end = goal if t_end < T[n - 1] else v1 + ut * T[n - 1]
            w_end = _scale(h, v_end / max(cabs(h), 1e-12))
            if with_foot:
                _headings(s, z, ps, pz, ux, uy)
            m_min = math.inf
            c_min = math.inf
            for i in range(k):
                if left_out[i]:
                    continue
                for j in range(J):
                    r[j] = (z[j] + off[oc, j]) - zo[i, j]
                span = tails[i]
                if yields[i] and cmul(r[J - 1], ho_conj[i]).real > 0.0:
                    span = 0.0
                tail_dr = _scale(w_end - wo[i], span)
                ox, oy, known = _heading_of(wo[i])
                for j in range(J):
                    dr = r[j + 1] - r[j] if j < J - 1 else tail_dr
                    # A lower bound of the segment's distance (max-norms, no
                    # division): segments that cannot lower either minimum
                    # are skipped, which leaves both minima as they are.
                    lb = _segment_bound(r[j], dr)
                    shift = ahead[i, j] if spread else 0.0
                    need_m = lb - shift - noise[i, j] < m_min
                    need_c = (
                        with_foot and lb * _INV_SQRT2 - foot[3] - noise[i, j] < c_min
                    )
                    if not (need_m or need_c):
                        continue
                    cp = _closest(r[j], dr)
                    if need_m:
                        d = _distance(cp, hd_conj[i], ahead, i, j, spread)
                        m_min = min(m_min, d - noise[i, j])
                    if need_c:
                        cl = _clear(cp, r[j], ux, uy, j, ox, oy, known, foot)
                        c_min = min(c_min, cl - noise[i, j])
            margin = m_min - threshold
            if bends and over > 0.0:
                margin = min(margin, -over)
            out[0, c, b] = margin
            out[1, c, b] = c_min


_INV_SQRT2 = 0.7071067811865475  # 1 / sqrt(2), rounded down
_LB_REL, _LB_ABS = 1.0 - 1e-12, 1e-9  # slack for the bound's own rounding


@kernel
def _segment_bound(r: complex, dr: complex) -> float:
    """A lower bound [m] of the distance from the origin of every point
    ``r + tau dr``, ``tau`` in [0, 1]: ``|p| >= |p|_inf >= |r|_inf -
    |dr|_inf``, less a slack for rounding."""
    lb = max(abs(r.real), abs(r.imag)) - max(abs(dr.real), abs(dr.imag))
    return max(lb, 0.0) * _LB_REL - _LB_ABS


@kernel
def _heading_of(w: complex) -> tuple[float, float, bool]:
    """The unit heading of a vehicle moving at ``w`` and whether it has one
    (``|w|`` above the stop speed; else ``(1, 0)`` and ``False``)."""
    speed = cabs(w)
    if speed > _STOP_SPEED:
        return w.real / speed, w.imag / speed, True
    return 1.0, 0.0, False


@kernel
def _closest(r: complex, dr: complex) -> complex:
    """The point of the segment ``r + tau dr``, ``tau`` in [0, 1], closest to
    the origin [m] (the products as numpy's ``r * conj(dr)``)."""
    drc = dr.conjugate()
    num = cmul(r, drc).real
    den = cmul(dr, drc).real
    tau = min(max(-num / max(den, 1e-18), 0.0), 1.0)
    return r + _scale(dr, tau)


@kernel
def _distance(
    cp: complex, hd: complex, ahead: Any, i: int, j: int, spread: bool
) -> float:
    """The distance [m] of the closest point ``cp``; with an
    unpredicted-acceleration bound (``spread``), the part by which the ego is
    ahead of vehicle ``i`` along its heading (conjugate ``hd``) shrinks by
    that vehicle's shift ``ahead[i, j]``, never below 0."""
    if not spread:
        return cabs(cp)
    cl = cmul(cp, hd)  # in the vehicle's frame; > 0: the ego is ahead
    along = cl.real if cl.real < 0.0 else max(cl.real - ahead[i, j], 0.0)
    return math.hypot(along, cl.imag)


@kernel
def _headings(
    s: FloatArray, z: Any, ps: FloatArray, pz: Any, ux: FloatArray, uy: FloatArray
) -> None:
    """The ego's heading ``(ux, uy)`` at each sample: its path's direction
    there (half a metre on)."""
    for j in range(ux.shape[0]):
        u = _interp(s[j] + 0.5, ps, pz) - z[j]
        u = cdiv_real(u, max(cabs(u), 1e-12))
        ux[j], uy[j] = u.real, u.imag


@kernel
def _clear(
    cp: complex,
    rj: complex,
    ux: FloatArray,
    uy: FloatArray,
    j: int,
    ox: float,
    oy: float,
    known: bool,
    foot: FloatArray,
) -> float:
    """The rectangles' clearance [m] on segment ``j``: at its closest point
    ``cp`` at the headings of both its ends (the tail: the horizon's), and at
    its start ``rj``; the other vehicle's heading ``(ox, oy)`` (``known``
    false: stopped, :func:`_heading_of`)."""
    j1 = j + 1 if j < ux.shape[0] - 1 else j
    rl, rw = pair_reach(ux[j], uy[j], ox, oy, foot[0], foot[1])
    rl1, rw1 = pair_reach(ux[j1], uy[j1], ox, oy, foot[0], foot[1])
    c1 = _gap_at(cp, ux[j], uy[j], ox, oy, rl, rw, known, foot)
    c2 = _gap_at(cp, ux[j1], uy[j1], ox, oy, rl1, rw1, known, foot)
    c3 = _gap_at(rj, ux[j], uy[j], ox, oy, rl, rw, known, foot)
    return min(min(c1, c2), c3)


@kernel
def _gap_at(
    r: complex,
    ex: float,
    ey: float,
    ox: float,
    oy: float,
    rl: float,
    rw: float,
    known: bool,
    foot: FloatArray,
) -> float:
    """:func:`~pcbf_filter.lookahead.footprint.sat_gap` at relative position
    ``r``, the ego heading ``(ex, ey)``, the other's ``(ox, oy)`` and the
    pair's reach ``(rl, rw)``."""
    x, y = r.real, r.imag
    return sat_gap(
        abs(x * ox + y * oy),
        abs(y * ox - x * oy),
        abs(x * ex + y * ey),
        abs(y * ex - x * ey),
        rl,
        rw,
        known,
        foot[0],
        foot[1],
        foot[2],
    )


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
