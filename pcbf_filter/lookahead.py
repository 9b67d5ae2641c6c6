"""Look-ahead backup check: does an action leave the ego a way to stay clear?

A CBF row only looks at the present instant. On a ramp the ego can get into a
state from which no admissible acceleration keeps ``R_safe``: beside a host,
with the path curving into its lane, or stopped where the next host passes
within ``R_safe``. This module predicts, for a candidate action held over one
control step ``state.dt``, what each *backup manoeuvre* does afterwards. A
backup drives the ego along its path at the hardest acceleration or braking the
action box allows until it reaches a *goal speed*, then holds that speed:

``"brake"``
    goal speed 0: brake to a stop and stand (brakes never reverse the ego);
``"hold"``
    goal the current speed (constant speed);
``"throttle"``
    goal ``state.speed_max``: full throttle;
``"match_j"``
    goal the predicted speed of other vehicle ``j``: slot in behind (or stay
    ahead of) it.

The ego moves along ``state.path`` (the polyline its own controller follows;
its lateral offset from the path decays with time constant
:data:`LATERAL_TAU`; an ego whose action box steers it is brought back by the
backups' path follower, drifting on with its lateral velocity first and
returning no faster than the box's lateral range allows), or, without a path,
along the straight line of its heading. Every other vehicle keeps its
reported acceleration for at most :data:`ACCEL_HOLD` seconds (never
reversing), then its velocity; a vehicle
that ``state.others_yield`` says is reactive and that drives ahead of the ego
is not counted on to speed up (only its braking and lateral acceleration are
kept: it reacts to traffic the ego does not see).

Margin
------
The predicted relative positions are sampled every ``step`` seconds from the
end of the first control step to ``horizon``; between samples the relative
motion is taken as linear and its closest approach is exact, and after
``horizon`` both vehicles keep their velocities for another :data:`TAIL`
seconds (a closed-form tail: a stopped ego is safe only if no host will pass
it within ``R_safe`` in that time; a vehicle that ``state.others_yield`` says
reacts to an ego ahead of it is not extrapolated while it is behind the ego).
The margin of candidate ``c`` and backup
``b`` is::

    m(c, b) = min over vehicles and times of
              d_min - r_safe - Phi^-1(eta) sqrt(lambda_max(dSigma) dt t) - margin

[m]: the velocity noise of Eq. 1 is redrawn every control step ``dt``, so after
``t`` seconds the relative position has covariance ``dSigma dt t``. An action is
*recoverable* when ``max_b m(c, b) >= 0``; the backup attaining the max names it.
The current instant is not part of the margin (no action changes it), so a
state already inside ``R_safe`` still ranks actions by what follows.

Unpredicted acceleration
------------------------
Drivers that react to traffic the ego does not see change their acceleration
without notice: an IDM follower speeds up when its leader leaves. With
``state.accel_spread = a > 0`` [m/s^2] each other vehicle may, by time ``t``,
be up to ``0.5 a t^2`` (``t`` capped at ``horizon``; once it would exceed
``state.others_speed_max``, its desired speed, it gains no more speed) *further
along its heading* than predicted, never less far (its braking is what it
reports, and the prediction keeps it): of the relative position in that
vehicle's frame, the part by which the ego is ahead of it shrinks by that
much, the part across its heading does not. So a plan that gets ahead of a
vehicle coming from behind needs the room that vehicle could take, while a
vehicle passing beside a stopped ego is as close as before. On
HighwayRampMerge-v0 (IDM hosts) the guard, keeping plans that got ahead of a
host in the next lane, was caught when that host sped up (1 m/s^2 against
the 0.1 it reported; seed 5001).

Broad phase
-----------
Most states are far from any conflict: the ego can stop well clear of every
path another vehicle can take in the window. :func:`choose_action` first
bounds the brake backup's margin from bounding volumes (a disc around the
ego that holds its braking path, a capsule around each other vehicle's
predicted track; :meth:`_Prediction.brake_bound`, a handful of float
operations per vehicle) and keeps the action when that lower bound is
``>= 0``, without sampling any prediction. The action is the one the
samples would have kept (some backup recoverable); the reported margin is
then the bound, a lower bound of ``max_b m(c, b)``. Where the bound is
negative the samples decide, as before.

Footprints
----------
When no candidate is recoverable, the largest ``m`` is often set by something
no action changes (a host passing in the next lane, 4 m away on a highway
whose lanes are closer than ``R_safe``), and it cannot tell that pass from one
that ends in a collision. A state with a ``footprint`` therefore ranks such
candidates by the clearance of the vehicles' rectangles first (separating-axis
gap along the predicted headings, less the noise margin): every candidate whose
best backup keeps the rectangles ``margin`` metres apart ranks above every one
that does not, and among those the largest ``m`` wins. Yielding vehicles
that can stop behind every backup (:meth:`_Prediction.far_followers`) do not
take part in that ranking, and its tail lasts :data:`RANK_TAIL` seconds: a
plan whose margin is set by the end of the 4 s tail (a host still closing on
an ego that brakes to a stop) looks better than it is, and loses that host's
speed times ``dt`` every step the window slides, so the ego chose "brake a
little now, to a stop later" step after step and never braked.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from .state import SafetyState
from .validation import FloatArray, positive_scalar

__all__ = [
    "ACCEL_HOLD",
    "LATERAL_TAU",
    "RANK_TAIL",
    "TAIL",
    "YIELD_DECEL",
    "LookaheadChoice",
    "backup_actions",
    "backup_names",
    "choose_action",
    "lookahead_margins",
    "tangential_action",
    "tangential_range",
]

LATERAL_TAU = 1.0
"""Time constant [s] with which the ego's offset from ``state.path`` decays in
the prediction (its own path follower or lane keeping closes it)."""

ACCEL_HOLD = 1.0
"""How long [s] another vehicle is predicted to keep its reported acceleration."""

YIELD_DECEL = 3.0
"""Deceleration [m/s^2] a yielding vehicle is counted on to stop with for an
ego ahead of it (highway-env's IDM drivers brake up to 6, SUMO's to 4.5)."""

TAIL = 4.0
"""How long [s] after the horizon both vehicles are extrapolated at constant
velocity. Long enough to see a host that will pass a stopped ego; finite,
because with constant velocities any two vehicles on one lane at different
speeds collide *eventually*, which says nothing about the next seconds."""

RANK_TAIL = 8.0
"""How long [s] the tail of a vehicle that does not yield lasts when no
action keeps ``R_safe`` and the ways out are ranked (see :func:`choose_action`);
a power of two, as :data:`TAIL`. Yielding vehicles keep :data:`TAIL`: on
HighwayRampMerge-v0, whose IDM drivers react, the longer tail made coasting and
speed-holding egos collide (seeds 5036, 5094)."""

_HOLD = 1  # column of the "hold" backup
_STOP_SPEED = 0.1  # [m/s] below this the ego's velocity gives no heading
_GRID = 21  # candidates of the scan along the tangential acceleration
_REFINE = 8  # extra candidates between the nearest safe grid point and ``first``
_FAR = 1e5  # [m] the path is extended this far beyond its ends
_V_CAP = 1e3  # [m/s] stands for "no speed cap"
_AHEAD = 120.0  # [m] of path whose directions bound a 2-D action's range
_PATH_KP = 4.0  # [1/s^2] lateral gain of the 2-D backups' path follower
_PATH_KD = 4.0  # [1/s]
_APART = 1e6  # [m] ranks every action that keeps the footprints apart first
_LAT_OMEGA = math.sqrt(_PATH_KP)  # [1/s] the path follower's closing rate
_LAT_CAP_MIN = 0.1  # [m/s^2] lateral acceleration counted on at the least
# [m] when no candidate is recoverable, those this close to the best margin
# count as equal (the one nearest ``first`` wins), if they stay this close when
# held for _TIE_HOLD [s]. The choice recurs every step, so a candidate that is
# worse by the band defers the manoeuvre and the losses add up: with the band
# alone, 5 cm, an ego braking for a host 60 m behind on RampMerge2D-v0 (60 km/h,
# full throttle, seed 5000) took 4.8 of its 6 m/s^2 step after step, crept on
# to 7.6 m from the main lane and was inside R_safe with the QP infeasible when
# the host passed. Too narrow a band fails the other way: on SumoRampMerge-v0
# (throttle 0.6, seed 5028) every candidate's margin is set by hosts passing
# beside the ramp's end, a few cm apart; with 1 cm braking's slightly larger
# one won step after step and the ego crawled there while more hosts passed.
_TIE = 0.05
_TIE_HOLD = 1.0
# [m/s] the bends' speed limits are kept this far below sqrt(u_n / kappa):
# entering a bend the ego's heading still lags the path, and the lateral demand
# exceeds kappa v^2 (by 30 % on RampMerge2D-v0, seed 5009, full throttle, where
# the ego entered a 10.1 m/s bend at 11.1 m/s, lost its braking and collided).
_BEND_SPEED_MARGIN = 0.5


@functools.lru_cache(maxsize=64)
def backup_names(n_others: int) -> tuple[str, ...]:
    """Names of the backups of a state with ``n_others`` other vehicles, in the
    column order of :func:`lookahead_margins`."""
    return ("brake", "hold", "throttle", *(f"match_{j}" for j in range(n_others)))


@dataclass(frozen=True)
class LookaheadChoice:
    """Outcome of :func:`choose_action`.

    Attributes
    ----------
    action : ndarray, shape (n,)
        The action to apply.
    backup : str
        The backup whose prediction certifies ``action`` (or, when none does,
        keeps the largest margin).
    margin : float, [m]
        ``max_b m(action, b)``; ``>= 0`` means recoverable. Where the broad
        phase kept the action, its lower bound of the brake backup's margin
        (``backup`` is then ``"brake"``).
    replaced : bool
        Whether ``action`` differs from the candidate that was checked first.
    """

    action: FloatArray
    backup: str
    margin: float
    replaced: bool


class _Ego:
    """The ego's path, heading and limits at one state."""

    def __init__(self, state: SafetyState, pd_follower: bool = False) -> None:
        s = state
        self.pe, self.ve = s.p_ego, s.v_ego
        self.M, self.u0 = s.action_matrix, s.action_offset
        self.lo, self.hi = s.action_low, s.action_high
        self.dt = float(s.dt)
        self.steers = s.path is not None and self.M.shape[1] > 1
        if s.path is not None:
            self._set_path(s.path)
        else:
            speed = math.hypot(*self.ve.tolist())
            if speed > _STOP_SPEED:
                t0 = self.ve / speed
            else:
                col = self.M[:, 0]
                norm = math.hypot(*col.tolist())
                t0 = col / norm if norm > 0.0 else np.array([1.0, 0.0])
            self._set_path(np.array([self.pe - t0, self.pe + t0]))
        tx, ty = self.t0.tolist()
        self.n0 = np.array([-ty, tx])
        # (Two-vectors' dot products in plain floats: cheaper than numpy's.)
        vx, vy = self.ve.tolist()
        ux, uy = self.u0.tolist()
        # Signed: an env whose action box lets the ego reverse (its action_low
        # does not stop it at zero) may already be rolling backwards.
        self.v_t = float(vx * tx + vy * ty)
        # A finite cap (no inf arithmetic downstream): 1 km/s is no cap here.
        self.v_max = min(max(float(s.speed_max), abs(self.v_t)), _V_CAP)
        # Tangential acceleration of an action: a @ gain_t + u0_t [m/s^2].
        self.gain_t = self.M.T @ self.t0
        self.u0_t = float(ux * tx + uy * ty)
        self._set_range(pd_follower)

    def _set_range(self, pd_follower: bool) -> None:
        """Tangential acceleration range of the action box, now
        (``ut_lo, ut_hi``) and over the path ahead (``fut_lo, fut_hi``).

        A 1-D action accelerates along its map, whose direction the env turns
        with the path, so the range stays. A 2-D action has fixed axes and
        must also supply the lateral acceleration that keeps the ego on its
        path (``u_lat``): its range is that of ``ut`` on the line
        ``M a + u0 = t ut + n u_lat`` inside the box, which changes with the
        path's direction ``t``; the backups use the smallest range over the
        directions ahead, so a path that turns away from the strong axis is not
        counted on. An ego that steers itself demands ``u_lat`` of the path
        follower the prediction drives (:func:`_lateral_rate`'s critically
        damped return, whose first demand the box meets while braking at half
        its capacity), so its backups' actions brake and return as predicted;
        with ``pd_follower`` (the scripted drivers) the fixed PD gains."""
        self.u_lat = 0.0
        if self.M.shape[1] == 1:
            g = float(self.gain_t[0])
            lo_t = float(self.lo[0]) * g + self.u0_t
            hi_t = float(self.hi[0]) * g + self.u0_t
            self.ut_lo, self.ut_hi = min(lo_t, hi_t), max(lo_t, hi_t)
            self.fut_lo, self.fut_hi = self.ut_lo, self.ut_hi
            self._set_divisors()
            return
        ahead: tuple[float, float] | None = None
        if len(self.ahead):
            lo, hi = self._range_along(self.ahead, 0.0)
            ahead = float(lo.max()), float(hi.min())
        if self.steers:
            e = float(self.offset @ self.n0)
            v_n = float(self.ve @ self.n0)
            # The lateral error's own state (see _Prediction.lateral_offsets).
            self.e_n, self.v_n = e, v_n
            self.gain_n = self.M.T @ self.n0
            self.u0_n = float(self.u0 @ self.n0)
            self.bend_n = self.kappa * self.v_t**2
            self.zn0 = complex(*self.n0.tolist())
            # Braking over the path ahead first (the bend's own lateral
            # demand only): the lateral capacity below is what the box leaves
            # while it brakes at half of it.
            lo, _ = self._range_along(self.t0[None], self.bend_n)
            brake = float(lo[0]) if ahead is None else max(float(lo[0]), ahead[0])
            # What the box gives to close the lateral error towards each side
            # of the path while it also brakes at half its capacity (as the
            # bends' limits): with fixed axes, braking and steering share it.
            # The normal's own normal is -t0: a demand of +b on it is braking.
            lo_n, hi_n = self._range_along(self.n0[None], 0.5 * abs(min(brake, 0.0)))
            # (The error's acceleration is u_n less the bend's bend_n.)
            self.lat_cap_neg = max(self.bend_n - float(lo_n[0]), _LAT_CAP_MIN)
            self.lat_cap_pos = max(float(hi_n[0]) - self.bend_n, _LAT_CAP_MIN)
            if pd_follower:
                gain = _LAT_OMEGA
            else:
                # The path follower the prediction drives: critically damped
                # at the rate whose first demand fits that capacity (a stiff
                # PD demand far off the path saturates the box, and its
                # clipped action neither brakes nor returns as predicted).
                cap = self.lat_cap_neg if e > 0.0 else self.lat_cap_pos
                gain = float(_lateral_rate(e, v_n, cap))
            self.u_lat = self.bend_n - gain * gain * e - 2.0 * gain * v_n
        lo, hi = self._range_along(self.t0[None], self.u_lat)
        self.ut_lo, self.ut_hi = float(lo[0]), float(hi[0])
        self.fut_lo, self.fut_hi = self.ut_lo, self.ut_hi
        if ahead is not None:
            self.fut_lo = max(self.fut_lo, ahead[0])
            self.fut_hi = min(self.fut_hi, ahead[1])
        if self.fut_lo > min(self.fut_hi, 0.0):  # keep a usable range
            self.fut_lo = min(self.fut_lo, 0.0)
            self.fut_hi = max(self.fut_hi, self.fut_lo)
        self._set_divisors()

    def _set_divisors(self) -> None:
        # The backups divide a speed change by these: +-inf where the range
        # cannot make it (the time to the goal speed is then 0).
        self.fut_hi_div = self.fut_hi if self.fut_hi > 0.0 else math.inf
        self.fut_lo_div = self.fut_lo if self.fut_lo < 0.0 else -math.inf

    def _range_along(
        self, t_dirs: FloatArray, u_lat: Any
    ) -> tuple[FloatArray, FloatArray]:
        """Range of ``ut`` for path directions ``t_dirs`` (D, 2), each with the
        lateral demand ``u_lat`` (scalar or (D,)); the box's corners bound a
        direction whose lateral demand cannot be met."""
        M, lo, hi = self.M, self.lo[:, None], self.hi[:, None]
        P, corners = _box_geometry(M, self.lo, self.hi)
        n_dirs = np.stack([-t_dirs[:, 1], t_dirs[:, 0]], axis=1)
        base = P @ (n_dirs * np.reshape(u_lat, (-1, 1)) - self.u0).T  # (n, D)
        slope = P @ t_dirs.T
        moves = np.abs(slope) > 1e-12
        safe = np.where(moves, slope, 1.0)
        a, b = (lo - base) / safe, (hi - base) / safe
        inside = np.all(moves | ((lo <= base) & (base <= hi)), axis=0)
        ut_lo = np.max(np.where(moves, np.minimum(a, b), -np.inf), axis=0)
        ut_hi = np.min(np.where(moves, np.maximum(a, b), np.inf), axis=0)
        ut = (corners @ M.T + self.u0) @ t_dirs.T  # (corners, D)
        ok = inside & (ut_lo <= ut_hi)
        return np.where(ok, ut_lo, ut.min(axis=0)), np.where(ok, ut_hi, ut.max(axis=0))

    def _set_path(self, path: FloatArray) -> None:
        geo = _path_geometry(path)
        length, cum = geo.length, geo.cum
        rel = complex(*self.pe.tolist()) - geo.zstart
        # (np.minimum / np.maximum: np.clip's dispatch costs more here.)
        tau = np.minimum(np.maximum((rel * geo.zseg_conj).real / geo.length2, 0.0), 1.0)
        gap = rel - tau * geo.zseg
        i = int(np.abs(gap).argmin())
        self.s0 = float(cum[i] + tau[i] * length[i])
        self.t0 = geo.unit[i]
        if self.M.shape[1] > 1:
            # Directions of the path ahead (for a 2-D action's range).
            near = np.flatnonzero((cum[1:] > self.s0) & (cum[:-1] < self.s0 + _AHEAD))
            self.ahead: FloatArray = geo.unit[near]
        g = complex(gap[i])
        self.offset = np.array([g.real, g.imag])
        self.px, self.py, self.ps, self.pz = geo.px, geo.py, geo.ps, geo.pz
        self.kappa = geo.kappa[i]
        self.curve_s: FloatArray | None = None
        self.curve_v: FloatArray | None = None
        if self.M.shape[1] > 1 and len(length) > 1:
            key = (self.M.tobytes(), self.lo.tobytes(), self.hi.tobytes())
            limits = geo.curve_limits.get(key)
            if limits is None:
                self._set_curve_limits(geo.unit, length, cum)
                geo.curve_limits[key] = (self.curve_s, self.curve_v)
            else:
                self.curve_s, self.curve_v = limits

    def _set_curve_limits(
        self, unit: FloatArray, length: FloatArray, cum: FloatArray
    ) -> None:
        """Speeds above which an ego with fixed action axes cannot follow the
        path's bends and still brake: ``sqrt(u_n / |kappa|)`` at each inner
        knot, less :data:`_BEND_SPEED_MARGIN`, with ``u_n`` the normal
        acceleration the box allows there while it also brakes at half its
        capacity along the path (a 1-D action's lateral part is the env's own
        path follower, with no such limit)."""
        cross = unit[:-1, 0] * unit[1:, 1] - unit[:-1, 1] * unit[1:, 0]
        dot = np.einsum("ij,ij->i", unit[:-1], unit[1:])
        kappa = np.abs(np.arctan2(cross, dot)) / (0.5 * (length[:-1] + length[1:]))
        bends = kappa > 1e-4
        if not bends.any():
            return
        tangents = unit[1:][bends]
        normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
        # The normal's own normal is -tangent: a lateral demand of +b on it is
        # braking at b along the path.
        brake, _ = self._range_along(tangents, 0.0)
        lo, hi = self._range_along(normals, 0.5 * np.abs(brake))
        u_n = np.minimum(np.abs(lo), np.abs(hi))
        self.curve_s = cum[1:-1][bends]
        # The limit of the next bend ahead; none after the last one.
        self.curve_v = np.append(
            np.maximum(np.sqrt(u_n / kappa[bends]) - _BEND_SPEED_MARGIN, 0.0), np.inf
        )

    def realise(self, ut: float) -> FloatArray:
        """The action in the box whose acceleration best matches ``t0 ut`` (plus
        the path follower's lateral term for actions that steer)."""
        if self.M.shape[1] == 1:
            gain = float(self.M[:, 0] @ self.t0)
            a1 = (ut - float(self.u0 @ self.t0)) / gain if gain != 0.0 else 0.0
            return np.asarray(np.clip(np.array([a1]), self.lo, self.hi))
        target = self.t0 * ut + self.n0 * self.u_lat - self.u0
        a, *_ = np.linalg.lstsq(self.M, target, rcond=None)
        return np.asarray(np.clip(a, self.lo, self.hi))

    def tangential_line(self, a: FloatArray) -> Any:
        """``ut -> actions``: ``a`` with only its tangential acceleration
        changed to ``ut`` (its lateral part kept), clipped to the box."""
        # d action / d ut (the box's cached pseudo-inverse: an SVD per call
        # cost more than the rest of a replacement scan's set-up).
        direction = _box_geometry(self.M, self.lo, self.hi)[0] @ self.t0
        ut_a = float((self.M @ a + self.u0) @ self.t0)

        def line(ut: FloatArray) -> FloatArray:
            moved = a + (ut[:, None] - ut_a) * direction
            return np.asarray(np.clip(moved, self.lo, self.hi))

        return line

    def step_ut(self, goal: float) -> float:
        """Tangential acceleration of one control step towards speed ``goal``."""
        return min(max((goal - self.v_t) / self.dt, self.ut_lo), self.ut_hi)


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
        # Signed curvature at the end knot of each segment (0 after the last).
        rows = unit.tolist()
        self.kappa = [0.0] * len(seg)
        for i in range(len(seg) - 1):
            (ax, ay), (bx, by) = rows[i], rows[i + 1]
            turn = math.atan2(ax * by - ay * bx, ax * bx + ay * by)
            self.kappa[i] = turn / (0.5 * float(length[i] + length[i + 1]))
        for arr in (self.start, seg, length, self.length2, cum, unit):
            arr.flags.writeable = False
        for arr in (self.px, self.py, self.ps, self.pz, self.zstart, self.zseg):
            arr.flags.writeable = False
        self.zseg_conj.flags.writeable = False
        self.curve_limits: dict[
            tuple[bytes, bytes, bytes], tuple[FloatArray | None, FloatArray | None]
        ] = {}


_MEMO: dict[tuple[Any, ...], Any] = {}
_MEMO_SIZE = 128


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

    return cast(tuple[FloatArray, FloatArray], _memo("box", (M, lo, hi), (), build))


def _path_geometry(path: FloatArray) -> _PathGeometry:
    """The (cached) geometry of ``path``."""
    return cast(_PathGeometry, _memo("path", (path,), (), lambda: _PathGeometry(path)))


def _lateral_rate(e: Any, w: Any, cap: Any) -> Any:
    """The path follower's closing rate ``omega`` [1/s] (floats or arrays): the
    largest, at most ``sqrt(_PATH_KP)``, whose first demand ``omega^2 |e| + 2
    omega |w|`` on a lateral error ``e`` [m] moving at ``w`` [m/s] is the
    capacity ``cap`` [m/s^2]."""
    speed, dist = abs(w), abs(e)
    omega = cap / np.maximum(speed + (speed * speed + cap * dist) ** 0.5, 1e-12)
    return np.minimum(omega, _LAT_OMEGA)


def _noise_margins(
    cov_others: FloatArray,
    cov_ego: FloatArray,
    z: float,
    dt: float,
    t_abs: FloatArray,
    tail: Any = TAIL,
) -> FloatArray:
    """The noise margin of each other vehicle at each segment's later end
    and, last, at the end of its ``tail`` (scalar or (k,)) seconds long
    tail, (1, 1, k, J) [m]."""
    cov = cov_others + cov_ego
    a, d = cov[:, 0, 0], cov[:, 1, 1]
    b = 0.5 * (cov[:, 0, 1] + cov[:, 1, 0])
    lam = np.maximum(0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0)
    noise = z * np.sqrt(lam[:, None] * dt * t_abs[None, 1:])
    noise_tail = z * np.sqrt(lam * dt * (t_abs[-1] + tail))
    # The segments' later ends, then the tail's; broadcast over (C, B).
    out = np.concatenate([noise, noise_tail[:, None]], axis=1)[None, None]
    out.flags.writeable = False
    return out


def tangential_range(state: SafetyState) -> tuple[float, float]:
    """Smallest and largest acceleration [m/s^2] along the ego's path (or
    heading) that the state's action box allows."""
    ego = _Ego(state, pd_follower=True)
    return ego.ut_lo, ego.ut_hi


def tangential_action(state: SafetyState, ut: float) -> FloatArray:
    """The action, shape (n_a,), whose acceleration along the ego's path is
    ``ut`` [m/s^2] (clipped to the box; with a 2-D action it also follows the
    path, with the look-ahead's lateral PD gains uncapped: far off the path
    their demand saturates the box, and the clipped action then does not
    realise ``ut``)."""
    return _Ego(state, pd_follower=True).realise(float(ut))


@functools.lru_cache(maxsize=32)
def _grid(
    horizon: float, step: float, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sample times after the first control step ``t``, the same from now
    ``t_abs`` (J,) [s], and the lateral offset's decay at ``t_abs``."""
    n = max(math.ceil(horizon / step - 1e-9), 1)
    t = np.linspace(0.0, n * step, n + 1)
    t_abs = t + dt
    decay = np.exp(-t_abs / LATERAL_TAU)
    for arr in (t, t_abs, decay):
        arr.flags.writeable = False
    return t, t_abs, decay


@functools.lru_cache(maxsize=32)
def _grid_ext(horizon: float, step: float, dt: float) -> tuple[FloatArray, FloatArray]:
    """The sample times ``t`` with the last repeated, (J + 1,), and the arc
    length added to each (half a metre to the last: a point past the
    horizon's end gives the path's direction there)."""
    t = _grid(horizon, step, dt)[0]
    t_ext = np.append(t, t[-1])
    bump = np.zeros_like(t_ext)
    bump[-1] = 0.5
    for arr in (t_ext, bump):
        arr.flags.writeable = False
    return t_ext, bump


@functools.lru_cache(maxsize=64)
def _hold_column(n_backups: int) -> Any:
    """(B,) bool: the column of the "hold" backup."""
    mask = np.zeros(n_backups, dtype=bool)
    mask[_HOLD] = True
    mask.flags.writeable = False
    return mask


def _complex(a: FloatArray) -> Any:
    """(k, 2) points or vectors as (k,) complex numbers ``x + iy`` (a view
    when ``a`` is contiguous)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.complex128)[:, 0]


class _Prediction:
    """Everything of one state's look-ahead that does not depend on the action."""

    def __init__(
        self,
        state: SafetyState,
        r_safe: float,
        z: float,
        horizon: float,
        step: float,
        margin: float,
        accel_spread: float | None = None,
    ) -> None:
        self.ego = ego = _Ego(state)
        self.k = k = state.n_others
        self.names = backup_names(k)
        self.threshold = r_safe + margin
        self.t, self.t_abs, decay = _grid(horizon, step, ego.dt)
        self.t_ext, self.bump = _grid_ext(horizon, step, ego.dt)
        t_abs = self.t_abs
        # Positions and velocities as complex numbers x + iy: every vector
        # operation below is then one array operation instead of two.
        zpo, zvo = _complex(state.p_others), _complex(state.v_others)
        ao = state.accel_others
        zao = np.zeros_like(zvo) if ao is None else _complex(ao)
        speeds = np.abs(zvo)
        along = (zao * zvo.conj()).real / np.maximum(speeds, 1e-12)
        yields = state.others_yield
        self.yields = (
            np.zeros(k, dtype=bool) if yields is None else np.asarray(yields, bool)
        )
        # (a list's ``in``: ndarray.any's dispatch costs more on k entries.)
        self.any_yield = True in self.yields.tolist()
        if self.any_yield:
            # A reactive driver ahead of the ego is not counted on to speed
            # up: it reacts to traffic the ego does not see and may brake
            # instead (its braking is kept).
            ahead = (complex(*state.p_ego.tolist()) - zpo) * zvo.conj()
            up = self.yields & (ahead.real < 0.0) & (along > 0.0)
            if True in up.tolist():
                zao = np.where(up, zao - along * zvo / np.maximum(speeds, 1e-12), zao)
                along = np.where(up, 0.0, along)
        # Others: acceleration for ACCEL_HOLD (or until they stop), then
        # constant velocity.
        t_acc = np.where(
            along < 0.0, np.minimum(ACCEL_HOLD, speeds / np.maximum(-along, 1e-12)),
            ACCEL_HOLD,
        )  # fmt: skip
        self.wo = wo = zvo + zao * t_acc  # velocities after the acceleration
        self.zpo, self._zvo, self._zao, self._t_acc = zpo, zvo, zao, t_acc
        # Each predicted position (the tail's included) is within
        # |zao| t_acc^2 / 2 of the line zpo + wo t (brake_bound's capsules).
        self.deviation = 0.5 * np.abs(zao) * t_acc * t_acc
        self._decay = decay
        self.hold = _hold_column(3 + k)
        end_speeds = np.abs(wo)
        if self.any_yield:
            # Heading of each other vehicle at the horizon (for yielding ones).
            self.ho_conj = (wo / np.maximum(end_speeds, 1e-12)).conj()
        if k == 0:
            return
        self._noise_key = (
            cast(FloatArray, state.cov_others),
            state.cov_ego,
            float(z),
            horizon,
            step,
        )
        self.noise = self._noise(TAIL)
        spread = state.accel_spread if accel_spread is None else accel_spread
        self.ahead: Any = None
        if spread > 0.0:
            # How much further along its heading each vehicle may be (module
            # docstring): 0.5 a t^2 while it gains speed, then its headroom to
            # state.others_speed_max times the time (t capped at the horizon).
            t_end = np.minimum(np.append(t_abs[1:], t_abs[-1]), horizon)
            cap = np.minimum(state.others_speed_max, _V_CAP)
            gain = np.maximum(cap - end_speeds, 0.0)[:, None]
            t_up = np.minimum(t_end, gain / spread)
            shift = 0.5 * spread * t_up * t_up
            shift += np.where(t_end > t_up, gain * (t_end - t_up), 0.0)
            moving = end_speeds > _STOP_SPEED
            self.ahead = np.where(moving[:, None], shift, 0.0)
            self.heading_conj = np.where(
                moving, (wo / np.maximum(end_speeds, 1e-12)).conj(), 1.0
            )[:, None]

    # The samples every candidate shares, computed on first use: where
    # brake_bound certifies the action, no candidate is sampled.
    @functools.cached_property
    def zo(self) -> Any:
        """The others' positions (k, J) after the first control step, complex."""
        t_abs, zao = self.t_abs, self._zao
        ta = np.minimum(t_abs, self._t_acc[:, None])
        zo = self.zpo[:, None] + self._zvo[:, None] * t_abs
        zo += zao[:, None] * (ta * (t_abs - 0.5 * ta))
        return zo

    @functools.cached_property
    def goals(self) -> FloatArray:
        """Goal speeds (B,) [m/s]: stop, (hold: NaN = the speed after the
        first step), cap, the others' predicted speeds."""
        v_max = self.ego.v_max
        speeds = np.minimum(np.abs(self.wo), v_max)
        return np.concatenate([[0.0, np.nan, v_max], speeds])

    @functools.cached_property
    def off(self) -> Any:
        """The ego's lateral offset from the path (J,), complex: decaying (the
        env's own follower), or ``None`` for an ego that steers itself (per
        candidate: :meth:`lateral_offsets`)."""
        ego = self.ego
        return None if ego.steers else self._decay * complex(*ego.offset.tolist())

    def _noise(self, tail: Any) -> FloatArray:
        """The (cached) noise margins with tails of ``tail`` (scalar or (k,))
        seconds."""
        cov_o, cov_e, z, horizon, step = self._noise_key
        dt, t_abs = self.ego.dt, self.t_abs
        return cast(
            FloatArray,
            _memo(
                "noise",
                (cov_o, cov_e),
                (z, dt, horizon, step, tuple(np.atleast_1d(tail).tolist())),
                lambda: _noise_margins(cov_o, cov_e, z, dt, t_abs, tail),
            ),
        )

    def far_followers(self, state: SafetyState) -> Any:
        """Yielding vehicles (k,) behind the ego that can stop for it: braking
        at :data:`YIELD_DECEL` from now, each stays a footprint length behind
        the ego (along its own heading) while the ego brakes as hard as its
        action box allows, the shortest way any backup drives, so behind every
        backup. Whatever the ego does they can stop short of it (and they are
        the ones that brake for it), so they do not rank the ways out of a
        state that cannot keep ``R_safe``. ``None`` if there are none."""
        if not self.any_yield or state.footprint is None:
            return None
        rel = state.p_ego - state.p_others
        v_f = np.hypot(state.v_others[:, 0], state.v_others[:, 1])
        heading = state.v_others / np.maximum(v_f, 1e-12)[:, None]
        gap = np.einsum("ij,ij->i", rel, heading)  # > 0: the ego is ahead
        v_e = np.maximum(heading @ state.v_ego, 0.0)  # along each heading
        b_e = max(-self.ego.fut_lo, 0.0)  # the ego's hardest braking [m/s^2]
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
        far = self.yields & (v_f > _STOP_SPEED) & (gap > 0.0)
        far &= g.min(axis=0) > state.footprint[0]
        return far if far.any() else None

    def brake_bound(self, action: FloatArray) -> float:
        """A lower bound [m] of ``m(action, "brake")`` from bounding volumes,
        without the samples: the broad phase of :func:`choose_action`.

        Braking along the path after the first control step, the ego stays
        within ``R_e`` of ``p_ego``: the arc length it drives (the path is no
        longer than its arc) plus its offset from the path (which decays).
        Every predicted position of other vehicle ``j``, the tail's included,
        lies within ``deviation_j = |a_j| t_acc^2 / 2`` of the segment from
        ``p_j`` to ``p_j + w_j (t_end + TAIL)`` (``w_j`` its velocity after the
        acceleration). The closest approaches :meth:`evaluate` takes between
        samples are between points of those two convex sets, so every one is
        at least the distance of ``p_ego`` from the segment less ``R_e`` and
        ``deviation_j``; the noise margin is at most its value at the tail's
        end and an unpredicted acceleration takes at most its largest shift.
        ``-inf`` where the bound does not apply (an ego that steers itself or
        has speed limits in bends: its brake margin depends on more), ``+inf``
        with no other vehicles.

        Parameters
        ----------
        action : ndarray, shape (n_a,)

        Returns
        -------
        float, [m]
        """
        ego = self.ego
        if self.k == 0:
            return math.inf
        if ego.steers or ego.curve_s is not None:
            return -math.inf
        # (Plain floats: a handful of numbers, cheaper than numpy's dispatch.)
        u_t = ego.u0_t
        for x, lo, hi, g in zip(
            action.tolist(),
            ego.lo.tolist(),
            ego.hi.tolist(),
            ego.gain_t.tolist(),
            strict=True,
        ):
            u_t += min(max(x, lo), hi) * g
        v1 = min(ego.v_t + u_t * ego.dt, ego.v_max)
        t_max = float(self.t_ext[-1])
        # Arc length from the end of the first step to the goal speed 0, as in
        # evaluate: at fut_lo (fut_hi for an ego rolling backwards), or on at
        # |v1| where the range cannot get there (its time to the goal is 0).
        speed = abs(v1)
        rate = -ego.fut_lo if v1 > 0.0 else ego.fut_hi
        stretch, v_end = speed * t_max, 0.0
        if rate > 0.0:
            t_in = min(speed / rate, t_max)
            stretch = speed * t_in - 0.5 * rate * t_in * t_in
            v_end = speed - rate * t_in
        ox, oy = ego.offset.tolist()
        r_e = abs(0.5 * (ego.v_t + v1) * ego.dt) + stretch + v_end * TAIL
        r_e += math.hypot(ox, oy)
        span = float(self.t_abs[-1]) + TAIL
        px, py = ego.pe.tolist()
        ahead = (
            [0.0] * self.k if self.ahead is None else self.ahead.max(axis=1).tolist()
        )
        gap = math.inf
        for zp, w, dev, noise, shift in zip(
            self.zpo.tolist(),
            self.wo.tolist(),
            self.deviation.tolist(),
            self.noise[0, 0, :, -1].tolist(),
            ahead,
            strict=True,
        ):
            rx, ry = px - zp.real, py - zp.imag
            sx, sy = w.real * span, w.imag * span
            n2 = sx * sx + sy * sy
            tau = min(max((rx * sx + ry * sy) / n2, 0.0), 1.0) if n2 > 0.0 else 0.0
            d = math.hypot(rx - tau * sx, ry - tau * sy) - dev - noise - shift
            gap = min(gap, d)
        return gap - r_e - self.threshold

    def backup_actions(self) -> FloatArray:
        ego = self.ego
        goals = np.where(np.isnan(self.goals), ego.v_t, self.goals)
        return np.stack([ego.realise(ego.step_ut(float(g))) for g in goals])

    def margins(self, actions: FloatArray) -> FloatArray:
        """``m(c, b)`` [m] of candidate actions (C, n_a) -> (C, B)."""
        return self.evaluate(actions)[0]

    def evaluate(
        self,
        actions: FloatArray,
        footprint: tuple[float, float] | None = None,
        ignore: Any = None,
        tail: float = TAIL,
        held_for: float = 0.0,
    ) -> tuple[FloatArray, FloatArray | None]:
        """``(m(c, b), clearance(c, b))`` [m] of candidate actions (C, n_a),
        each (C, B): the clearance of the rectangles ``footprint`` (see
        :func:`_clearance`; ``None`` without a footprint). Other vehicles
        flagged in ``ignore`` (k,) are left out of both; the constant-velocity
        tail lasts ``tail`` seconds (a power of two keeps its scaling exact)
        for vehicles that do not yield, :data:`TAIL` for those that do (they
        react: their constant velocity is not to be extrapolated long). With
        ``held_for > 0`` [s] each candidate's acceleration along the path is kept
        that much longer after the first control step (never reversing the
        ego, never beyond its speed cap) before the backups start."""
        ego = self.ego
        C = actions.shape[0]
        if self.k == 0:
            m = np.full((C, self.goals.shape[0]), np.inf)
            return m, (None if footprint is None else m)
        # np.minimum / np.maximum / ufunc.reduce rather than np.clip and the
        # array methods: their dispatch costs more than the arithmetic on
        # these small arrays (same values).
        acts = np.minimum(np.maximum(actions, ego.lo), ego.hi)
        # First control step: plain kinematics (the state's action bounds, to
        # which the candidate is clipped, carry the env's no-reverse limit).
        u_t = acts @ ego.gain_t + ego.u0_t  # (C,)
        v1 = np.minimum(ego.v_t + u_t * ego.dt, ego.v_max)
        s1 = 0.5 * (ego.v_t + v1) * ego.dt
        T = self.t_ext  # from the end of the first step; (J + 1,)
        if held_for > 0.0:
            v1, s_held, v_held, T = self._held(u_t, v1, held_for)
            s_start: Any = (ego.s0 + s1)[:, None, None] + s_held[:, None, :]
        else:
            s_start = (ego.s0 + s1)[:, None, None]
        # Then each backup: full acceleration or braking to its goal speed.
        v1c = v1[:, None]
        goal = np.where(self.hold, v1c, self.goals)  # (C, B)
        dv = goal - v1c
        up = dv > 0.0
        ut = np.where(up, ego.fut_hi, ego.fut_lo)
        # Time to reach the goal speed: dv / ut, or 0 where ut cannot get
        # there (it is the divisor ``+-inf`` then).
        t_end = dv / np.where(up, ego.fut_hi_div, ego.fut_lo_div)
        # Arc length at the samples and, last, half a metre past the
        # horizon's end (for the path's direction there), (C, B, J + 1).
        tt = np.minimum(T, t_end[..., None])
        ut3 = ut[..., None]
        v13 = v1[:, None, None]
        s_ext = s_start + v13 * tt + 0.5 * ut3 * tt * tt
        s_ext += (v13 + ut3 * tt) * (T - tt)
        s_ext += self.bump
        z_ext = np.interp(s_ext, ego.ps, ego.pz)  # one interpolation, x + iy
        z, s = z_ext[..., :-1], s_ext[..., :-1]
        over = 0.0
        if ego.curve_s is not None and ego.curve_v is not None:
            # A backup that reaches a bend faster than the ego can turn there
            # leaves its path: not a way out (by how much, in m/s).
            v = v13 + ut3 * tt[..., :-1]
            if held_for > 0.0:  # the samples inside the hold: the held speed
                v = np.where(T[:-1] > 0.0, v, v_held[:, None, :-1])
            limit = ego.curve_v[np.searchsorted(ego.curve_s, s)]
            over = np.maximum.reduce(np.maximum(v - limit, 0.0), axis=-1)  # (C, B)
        # End-of-horizon velocity along the path's direction there.
        h = z_ext[..., -1] - z_ext[..., -2]
        v_end = np.where(t_end < T[-1], goal, v1c + ut * T[-1])
        w_end = h * (v_end / np.maximum(np.abs(h), 1e-12))
        # Relative positions at the samples (with the lateral offset),
        # (C, B, k, J).
        off = self.lateral_offsets(acts)[:, None] if self.off is None else self.off
        r = (z + off)[:, :, None, :] - self.zo
        # Tail: constant velocities for TAIL seconds after the horizon, except
        # for a yielding vehicle that is then behind the ego (it brakes). It
        # is one more segment, from the last sample by ``span`` times the
        # relative velocity (TAIL is a power of two: the scaling is exact, so
        # this is the closest approach over ``[0, TAIL]`` seconds).
        tails: Any = tail
        if tail != TAIL and self.any_yield:
            tails = np.where(self.yields, TAIL, tail)
        span: Any = tails
        if self.any_yield:
            behind = self.yields & ((r[..., -1] * self.ho_conj).real > 0.0)
            span = np.where(behind, 0.0, tails)
        dr = np.empty_like(r)
        np.subtract(r[..., 1:], r[..., :-1], out=dr[..., :-1])
        np.multiply(w_end[..., None] - self.wo, span, out=dr[..., -1])
        # Closest approach on each segment, (C, B, k, J): J - 1 between the
        # samples, then the tail.
        drc = dr.conj()
        tau = np.minimum(
            np.maximum(-(r * drc).real / np.maximum((dr * drc).real, 1e-18), 0.0),
            1.0,
        )
        c = r + tau * dr
        noise = self.noise if tail == TAIL else self._noise(tails)
        if self.ahead is None:
            d = np.abs(c) - noise
        else:  # the others' unpredicted acceleration (state.accel_spread)
            cl = c * self.heading_conj  # in each vehicle's frame; > 0: ego ahead
            ahead = np.maximum(cl.real - self.ahead, 0.0)
            along = np.where(cl.real < 0.0, cl.real, ahead)
            d = np.hypot(along, cl.imag) - noise
        if ignore is not None:
            left_out = np.asarray(ignore)[:, None]
            d = np.where(left_out, np.inf, d)
        margin = np.minimum.reduce(d, axis=(-2, -1)) - self.threshold
        if not isinstance(over, float):  # bends checked
            margin = np.where(over > 0.0, np.minimum(margin, -over), margin)
        if footprint is None:
            return np.asarray(margin), None
        # The ego's heading at each sample: its path's direction there.
        u = np.interp(s + 0.5, ego.ps, ego.pz) - z
        u = (u / np.maximum(np.abs(u), 1e-12))[:, :, None]  # (C, B, 1, J)
        ux, uy = u.real, u.imag
        # Segments j (between samples j and j + 1) at the headings of both
        # ends; the tail at the horizon's.
        ux1 = np.concatenate([ux[..., 1:], ux[..., -1:]], -1)
        uy1 = np.concatenate([uy[..., 1:], uy[..., -1:]], -1)
        end_speed = np.abs(self.wo)
        known = end_speed > _STOP_SPEED
        ox = np.where(known, self.wo.real, 1.0) / np.where(known, end_speed, 1.0)
        oy = np.where(known, self.wo.imag, 0.0) / np.where(known, end_speed, 1.0)
        o = (ox[:, None], oy[:, None], known[:, None])  # (k, 1)
        cx, cy, rx, ry = c.real, c.imag, r.real, r.imag
        # Shared by the three calls: the pair's reach at the headings (at the
        # later ends': the same, shifted by one sample) and the closest
        # points' projections on the others' axes.
        reach = _pair_reach(ux, uy, o[0], o[1], footprint)
        reach1 = (
            np.concatenate([reach[0][..., 1:], reach[0][..., -1:]], -1),
            np.concatenate([reach[1][..., 1:], reach[1][..., -1:]], -1),
        )
        other = (np.abs(cx * o[0] + cy * o[1]), np.abs(cy * o[0] - cx * o[1]))
        clear = np.minimum(
            np.minimum(
                _clearance(cx, cy, ux, uy, *o, footprint, reach, other),
                _clearance(cx, cy, ux1, uy1, *o, footprint, reach1, other),
            ),
            _clearance(rx, ry, ux, uy, *o, footprint, reach),
        )
        if ignore is not None:
            clear = np.where(left_out, np.inf, clear)
        clear = np.minimum.reduce(clear - noise, axis=(-2, -1))
        return np.asarray(margin), np.asarray(clear)

    def lateral_offsets(self, acts: FloatArray) -> Any:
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
        ego, dt, t = self.ego, self.ego.dt, self.t
        u_n = acts @ ego.gain_n + (ego.u0_n - ego.bend_n)  # (C,) [m/s^2]
        e1 = ego.e_n + ego.v_n * dt + 0.5 * dt * dt * u_n
        w1 = ego.v_n + dt * u_n
        # Returning from the + side of n0 takes a negative normal acceleration.
        cap = np.where(e1 > 0.0, ego.lat_cap_neg, ego.lat_cap_pos)
        omega = _lateral_rate(e1, w1, cap)[:, None]
        e = (e1[:, None] + (w1[:, None] + omega * e1[:, None]) * t) * np.exp(-omega * t)
        return e * ego.zn0

    def _held(
        self, u_t: FloatArray, v1: FloatArray, hold: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The candidates' accelerations ``u_t`` (C,) kept for ``hold`` [s]
        from speeds ``v1`` (C,) (until the ego stops or reaches its cap).
        Returns the speeds when the hold ends (C,), the arc length driven by
        each sample time of :attr:`t_ext` within the hold (C, J + 1) and the
        speed then (C, J + 1), and the sample times from the hold's end
        (J + 1,) (0 inside it)."""
        ego = self.ego
        T = self.t_ext
        cap = np.where(u_t > 0.0, ego.v_max, 0.0)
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


def _pair_reach(
    ux: FloatArray,
    uy: FloatArray,
    ox: FloatArray,
    oy: FloatArray,
    footprint: tuple[float, float],
) -> tuple[FloatArray, FloatArray]:
    """Half-extents [m] of two ``footprint`` rectangles with headings ``u`` and
    ``o`` together, along either heading and across it (of
    :func:`_clearance`)."""
    hl, hw = 0.5 * footprint[0], 0.5 * footprint[1]
    cos = np.abs(ux * ox + uy * oy)
    sin = np.abs(ux * oy - uy * ox)
    return hl + hl * cos + hw * sin, hw + hl * sin + hw * cos


def _clearance(
    px: FloatArray,
    py: FloatArray,
    ux: FloatArray,
    uy: FloatArray,
    ox: FloatArray,
    oy: FloatArray,
    o_known: Any,
    footprint: tuple[float, float],
    reach: tuple[FloatArray, FloatArray] | None = None,
    other: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Clearance [m] of two ``footprint = (length, width)`` rectangles, the
    ego's (heading ``u``) at ``p`` from the other's (heading ``o``), by the
    separating-axis test on the four axes: the largest gap between their
    projections. ``> 0``: the rectangles do not overlap; ``<= 0`` they may.
    An other vehicle without a heading (``o_known`` false, stopped) is taken
    in every orientation (its half-diagonal). ``reach``
    (:func:`_pair_reach` of ``u`` and ``o``) and ``other`` (``|p . o|,
    |p x o|``) may be passed where several calls share them."""
    hl, hw = 0.5 * footprint[0], 0.5 * footprint[1]
    reach_l, reach_w = (
        _pair_reach(ux, uy, ox, oy, footprint) if reach is None else reach
    )
    along_o, across_o = (
        (np.abs(px * ox + py * oy), np.abs(py * ox - px * oy))
        if other is None
        else other
    )
    along_e = np.abs(px * ux + py * uy)
    across_e = np.abs(py * ux - px * uy)
    gap = np.maximum(
        np.maximum(along_o - reach_l, across_o - reach_w),
        np.maximum(along_e - reach_l, across_e - reach_w),
    )
    if np.all(o_known):  # (every other vehicle has a heading)
        return np.asarray(gap)
    diag = math.hypot(hl, hw)
    unknown = np.maximum(along_e - (hl + diag), across_e - (hw + diag))
    return np.asarray(np.where(o_known, gap, unknown))


def backup_actions(state: SafetyState) -> FloatArray:
    """First-step actions of the backups at ``state``, shape (3 + k, n_a), in
    :func:`backup_names` order."""
    return _Prediction(state, 0.0, 0.0, 1.0, 1.0, 0.0).backup_actions()


def lookahead_margins(
    state: SafetyState,
    actions: Any,
    *,
    r_safe: float,
    z: float,
    horizon: float,
    step: float,
    margin: float,
    held_for: float = 0.0,
    accel_spread: float | None = None,
) -> FloatArray:
    """Margins ``m(c, b)`` [m] of candidate actions, see the module docstring.

    Parameters
    ----------
    state : SafetyState
        The current state (its ``path``, ``accel_others`` and ``speed_max`` are
        used).
    actions : array_like, shape (C, n_a)
        Candidate actions (clipped to the state's action bounds).
    r_safe : float, [m]
    z : float
        ``Phi^-1(eta)``: the one-sided quantile of the noise margin.
    horizon, step : float, [s]
        Prediction horizon and sampling step after the first control step.
    margin : float, [m]
        Extra distance required beyond ``r_safe`` and the noise margin.
    held_for : float, default 0.0, [s]
        How much longer than the first control step each candidate's
        acceleration along the path is kept before the backups start (the
        ego never reverses and never exceeds ``state.speed_max`` meanwhile).
    accel_spread : float or None, default None, [m/s^2]
        Overrides ``state.accel_spread`` (module docstring, "Unpredicted
        acceleration").

    Returns
    -------
    ndarray, shape (C, 3 + k)
        Columns in :func:`backup_names` order; ``+inf`` when there are no
        others.
    """
    held = positive_scalar("held_for", held_for, allow_zero=True)
    if accel_spread is not None:
        accel_spread = positive_scalar("accel_spread", accel_spread, allow_zero=True)
    pred = _Prediction(state, r_safe, z, horizon, step, margin, accel_spread)
    acts = np.atleast_2d(np.asarray(actions, dtype=np.float64))
    return pred.evaluate(acts, held_for=held)[0]


def choose_action(
    state: SafetyState,
    first: Any,
    *,
    r_safe: float,
    z: float,
    horizon: float,
    step: float,
    margin: float,
    safest: bool = False,
    accel_spread: float | None = None,
) -> LookaheadChoice:
    """Keep ``first`` if it is recoverable (first by the broad phase's bound,
    see the module docstring, then by the samples), else the recoverable
    action nearest to it; with ``safest`` (or when nothing is recoverable) the
    action whose best backup keeps the largest margin; with a ``state.footprint``, among
    those first the actions whose best backup keeps the vehicles' rectangles
    ``margin`` apart (ignoring :meth:`_Prediction.far_followers`; module
    docstring, "Footprints").

    The candidates are ``first`` with its tangential acceleration set to each of
    a grid over the box's range (its lateral part, if any, kept; refined between
    the nearest recoverable one and ``first``), for an ego that steers itself
    the same grid with the backups' path-following lateral part and the box's
    corners, and the backups' own first actions.

    Parameters
    ----------
    state : SafetyState
    first : array_like, shape (n_a,)
        The action to check first (the CBF-QP's).
    r_safe, z, horizon, step, margin
        As in :func:`lookahead_margins`.
    safest : bool
        Choose the largest margin outright (what an infeasible QP asks for: its
        least-violating action says nothing about the next seconds).
    accel_spread : float or None, default None, [m/s^2]
        Overrides ``state.accel_spread``.

    Returns
    -------
    LookaheadChoice
    """
    pred = _Prediction(state, r_safe, z, horizon, step, margin, accel_spread)
    first = np.asarray(first, dtype=np.float64).reshape(-1)
    if not safest:
        # Broad phase first: most states are far from any conflict, and
        # there the bound certifies ``first`` without the samples.
        bound = pred.brake_bound(first)
        if bound >= 0.0:
            return LookaheadChoice(first, "brake", bound, False)
        m0 = pred.margins(first[None])[0]
        best0 = int(m0.argmax())
        if m0[best0] >= 0.0:
            return LookaheadChoice(first, pred.names[best0], float(m0[best0]), False)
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
    cands = np.concatenate([first[None], *lines, pred.backup_actions()])
    m = pred.margins(cands)
    score = m.max(axis=1)
    dist = np.linalg.norm(cands - first, axis=1)
    ok = score >= 0.0
    if ok.any() and not safest:
        i = int(np.argmin(np.where(ok, dist, np.inf)))
        a_best, m_best = cands[i], m[i]
        # The boundary lies between the nearest recoverable candidate and
        # ``first``: walk towards ``first`` while the candidates stay so.
        frac = np.linspace(0.0, 1.0, _REFINE + 2)[1:-1, None]
        fine = a_best + frac * (first - a_best)
        mf = pred.margins(fine)
        bad = np.flatnonzero(mf.max(axis=1) < 0.0)
        last = (bad[0] if bad.size else len(fine)) - 1
        if last >= 0:
            a_best, m_best = fine[last], mf[last]
        b = int(np.argmax(m_best))
        return LookaheadChoice(np.array(a_best), pred.names[b], float(m_best[b]), True)
    # Nothing keeps R_safe (or ``safest``): the largest margin, but first
    # whatever keeps the footprints apart. The R_safe margin alone is ruled
    # by what no action changes (a host passing in the next lane, 4 m away)
    # and cannot tell that pass from one that ends in a collision.
    # Ranked with a longer tail: a plan whose margin is set by the end of
    # the tail (a host still closing on a stopped ego) looks better than it
    # is and loses that host's speed times dt every step the window slides.
    ignore = pred.far_followers(state)

    def rank(actions: FloatArray, held_for: float = 0.0) -> FloatArray:
        """(C, B) ranking keys: the R_safe margin where the footprints stay
        ``margin`` apart, else the clearance's shortfall less _APART."""
        key, clear = pred.evaluate(
            actions, state.footprint, ignore, tail=RANK_TAIL, held_for=held_for
        )
        if clear is None:
            return key
        gap = clear - margin
        return np.asarray(np.where(gap >= 0.0, key, gap - _APART))

    key = rank(cands)
    score = key.max(axis=1)
    # Within _TIE of the best, the candidate nearest ``first``; but only if
    # it stays there when held for _TIE_HOLD seconds. The choice recurs every
    # step, and one held a step at a time is what the ego then drives.
    near_best = score >= score.max() - _TIE
    tied = np.flatnonzero(near_best)
    if tied.size > 1:
        held_score = rank(cands[tied], _TIE_HOLD).max(axis=1)
        near_best[tied] = held_score >= held_score.max() - _TIE
    i = int(np.argmin(np.where(near_best, dist, np.inf)))
    b = int(np.argmax(key[i]))
    replaced = bool(np.any(cands[i] != first))
    return LookaheadChoice(np.array(cands[i]), pred.names[b], float(m[i, b]), replaced)
