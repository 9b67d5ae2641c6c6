"""The ego in the look-ahead: its path, heading and acceleration limits.

The ego moves along ``state.path`` (the polyline its own controller follows)
or, without a path, along the straight line of its heading. An action's
*tangential* acceleration ``ut`` [m/s^2] is its acceleration along that path;
the backups drive the ego at the hardest ``ut`` the action box allows over the
path ahead (``fut_lo, fut_hi``), and the replacement scan sweeps ``ut`` over
its range now (``ut_lo, ut_hi``).

An ego whose action box steers it (2-D action, fixed axes) is brought back to
its path by the backups' path follower, drifting on with its lateral velocity
first and returning no faster than the box's lateral range allows
(:func:`_lateral_rate`); braking and steering share the box, and on a path
with bends its speed is limited where the box cannot turn it
(:meth:`_Ego._set_curve_limits`).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from .._jit import cabs, cmul, kernel
from ..state import SafetyState
from ..validation import FloatArray
from .geometry import _box_geometry, _path_geometry

_STOP_SPEED = 0.1  # [m/s] below this a velocity gives no heading
_V_CAP = 1e3  # [m/s] stands for "no speed cap"
_AHEAD = 120.0  # [m] of path whose directions bound a 2-D action's range
_PATH_KP = 4.0  # [1/s^2] lateral gain of the 2-D backups' PD path follower
_LAT_OMEGA = math.sqrt(_PATH_KP)  # [1/s] its closing rate (critically damped)
_LAT_CAP_MIN = 0.1  # [m/s^2] lateral acceleration counted on at the least
# [m/s] the bends' speed limits are kept this far below sqrt(u_n / kappa):
# entering a bend the ego's heading still lags the path, and the lateral
# demand exceeds kappa v^2.
_BEND_SPEED_MARGIN = 0.5


class _Ego:
    """The ego's path, heading and limits at one state."""

    def __init__(self, state: SafetyState, pd_follower: bool = False) -> None:
        s = state
        # Writeable copies: the kernels are compiled for one array type, and
        # an env's read-only arrays would be another.
        self.pe, self.ve = np.array(s.p_ego), np.array(s.v_ego)
        self.M, self.u0 = s.action_matrix, s.action_offset
        self.lo, self.hi = np.array(s.action_low), np.array(s.action_high)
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
        self.drive = self.t0 if s.path is None else _drive(self.M, self.t0, self.ve)
        dx, dy = self.drive.tolist()
        # (Two-vector dot products in plain floats: the reference actions'
        # arithmetic; numpy's ``@`` saves no time here.)
        vx, vy = self.ve.tolist()
        ux, uy = self.u0.tolist()
        # Signed: an env whose action box lets the ego reverse (its action_low
        # does not stop it at zero) may already be rolling backwards.
        self.v_t = float(vx * dx + vy * dy)
        # A finite cap (no inf arithmetic downstream): 1 km/s is no cap here.
        self.v_max = min(max(float(s.speed_max), abs(self.v_t)), _V_CAP)
        # Tangential acceleration of an action: a @ gain_t + u0_t [m/s^2].
        self.gain_t = self.M.T @ self.drive
        self.u0_t = float(ux * dx + uy * dy)
        self._set_range(pd_follower)

    def _set_range(self, pd_follower: bool) -> None:
        """Tangential acceleration range of the action box, now
        (``ut_lo, ut_hi``) and over the path ahead (``fut_lo, fut_hi``).

        A 1-D action accelerates along its map, whose direction the env turns
        with the path, so the range stays; the backups brake at the weaker of
        ``ut_lo`` and what the hardest braking realises over a step now
        (:meth:`_realised_rate`: on a bend, less). A 2-D action has fixed axes and
        must also supply the lateral acceleration that keeps the ego on its
        path (``u_lat``, :meth:`_set_lateral`): its range is that of ``ut`` on
        the line ``M a + u0 = t ut + n u_lat`` inside the box, which changes
        with the path's direction ``t``; the backups use the smallest range
        over the directions ahead, so a path that turns away from the strong
        axis is not counted on."""
        self.u_lat = 0.0
        if self.M.shape[1] == 1:
            g = float(self.gain_t[0])
            lo_t = float(self.lo[0]) * g + self.u0_t
            hi_t = float(self.hi[0]) * g + self.u0_t
            self.ut_lo, self.ut_hi = min(lo_t, hi_t), max(lo_t, hi_t)
            self.fut_lo, self.fut_hi = self.ut_lo, self.ut_hi
            hardest = float(self.lo[0]) if g >= 0.0 else float(self.hi[0])
            self.fut_lo = max(self.fut_lo, min(self._realised_rate(hardest), 0.0))
            self._set_divisors()
            return
        ahead: tuple[float, float] | None = None
        if len(self.ahead):
            lo, hi = self._range_along(self.ahead, 0.0)
            ahead = float(lo.max()), float(hi.min())
        if self.steers:
            self._set_lateral(ahead, pd_follower)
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

    def _realised_rate(self, a: float) -> float:
        """The rate [m/s^2] at which the 1-D action ``a`` changes the ego's speed over
        one control step: ``(|v + u dt| - |v|) / dt`` with ``u = M a + u0``
        held over the step, the state's contract (``-inf`` for an ego too slow
        to have a heading).

        On a bend, ``u`` also turns the ego (the path follower's lateral part
        of ``u0``), and a world-frame acceleration held over a step turns it
        less than the path does: braking along the path there slows the ego
        by about ``dt u_n^2 / (2 v)`` less than ``u_t`` (plus the part of
        ``u_n`` along a heading that lags the path). Counted as ``u_t``, full
        braking on RampMergeMulti-v0's last bend at full throttle looked
        strong enough a step after the point of no return. The loss
        shrinks as the ego slows (``~ kappa^2 v^3``), so the rate now bounds
        it for the rest of the bend; a bend the ego has not reached yet is
        not counted."""
        vx, vy = self.ve.tolist()
        speed = math.hypot(vx, vy)
        if speed <= _STOP_SPEED:
            return -math.inf
        (mx,), (my,) = self.M.tolist()
        ux, uy = self.u0.tolist()
        # (Plain floats: a numpy product costs more than the rest here.)
        ux, uy = ux + mx * a, uy + my * a
        return (math.hypot(vx + ux * self.dt, vy + uy * self.dt) - speed) / self.dt

    def _set_lateral(
        self, ahead: tuple[float, float] | None, pd_follower: bool
    ) -> None:
        """The lateral error's state, the box's lateral capacity towards each
        side of the path and the path follower's demand ``u_lat`` [m/s^2] of
        an ego that steers itself.

        That demand is the one of the path follower the prediction drives
        (:func:`_lateral_rate`'s critically damped return, whose first demand
        the box meets while braking at half its capacity, ``ahead`` the range
        over the path ahead), so its backups' actions brake and return as
        predicted; with ``pd_follower`` (the scripted drivers) the fixed PD
        gains."""
        e = float(self.offset @ self.n0)
        v_n = float(self.ve @ self.n0)
        # The lateral error's own state (see sampled.lateral_offsets).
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

    def _set_divisors(self) -> None:
        # The backups divide a speed change by these: +-inf where the range
        # cannot make it (the time to the goal speed is then 0).
        self.fut_hi_div = self.fut_hi if self.fut_hi > 0.0 else math.inf
        self.fut_lo_div = self.fut_lo if self.fut_lo < 0.0 else -math.inf

    @functools.cached_property
    def kernel_scalars(self) -> FloatArray:
        """The scalars the sampled check's kernel reads, (9,): ``u0_t, v_t,
        dt, v_max, s0, fut_hi, fut_lo, fut_hi_div, fut_lo_div``."""
        return np.array(
            [
                self.u0_t,
                self.v_t,
                self.dt,
                self.v_max,
                self.s0,
                self.fut_hi,
                self.fut_lo,
                self.fut_hi_div,
                self.fut_lo_div,
            ]
        )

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
        """The ego's arc length ``s0``, direction ``t0``, offset and the
        curvature where it is on ``path`` (its nearest point)."""
        geo = _path_geometry(path)
        length, cum = geo.length, geo.cum
        i, tau_i, g = _project(
            complex(*self.pe.tolist()), geo.zstart, geo.zseg, geo.zseg_conj, geo.length2
        )
        self.s0 = float(cum[i] + tau_i * length[i])
        self.t0 = geo.unit[i]
        if self.M.shape[1] > 1:
            # Directions of the path ahead (for a 2-D action's range).
            near = np.flatnonzero((cum[1:] > self.s0) & (cum[:-1] < self.s0 + _AHEAD))
            self.ahead: FloatArray = geo.unit[near]
        self.offset = np.array([g.real, g.imag])
        self.px, self.py, self.ps, self.pz = geo.px, geo.py, geo.ps, geo.pz
        self.kappa = geo.kappa[i]
        self.curve_s: FloatArray | None = None
        self.curve_v: FloatArray | None = None
        if self.M.shape[1] > 1 and len(length) > 1:
            # Cached per box: ~30 % of a PCBFWrapper step on RampMerge2D-v0.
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
        """The action in the box whose acceleration best matches ``ut`` along
        :attr:`drive` (a 1-D action) or ``t0 ut`` plus the path follower's
        lateral term (actions that steer)."""
        if self.M.shape[1] == 1:
            gain = float(self.M[:, 0] @ self.drive)
            a1 = (ut - float(self.u0 @ self.drive)) / gain if gain != 0.0 else 0.0
            return np.asarray(np.clip(np.array([a1]), self.lo, self.hi))
        target = self.t0 * ut + self.n0 * self.u_lat - self.u0
        a, *_ = np.linalg.lstsq(self.M, target, rcond=None)
        return np.asarray(np.clip(a, self.lo, self.hi))

    def tangential_line(self, a: FloatArray) -> Any:
        """``ut -> actions``: ``a`` with only its tangential acceleration
        changed to ``ut`` (its lateral part kept), clipped to the box."""
        # d action / d ut (the box's cached pseudo-inverse: an SVD per call
        # cost more than the rest of a replacement scan's set-up).
        direction = _box_geometry(self.M, self.lo, self.hi)[0] @ self.drive
        ut_a = float((self.M @ a + self.u0) @ self.drive)

        def line(ut: FloatArray) -> FloatArray:
            moved = a + (ut[:, None] - ut_a) * direction
            return np.asarray(np.clip(moved, self.lo, self.hi))

        return line

    def step_ut(self, goal: float) -> float:
        """Tangential acceleration of one control step towards speed ``goal``."""
        return min(max((goal - self.v_t) / self.dt, self.ut_lo), self.ut_hi)


def _drive(M: FloatArray, t0: FloatArray, v: FloatArray) -> FloatArray:
    """The direction, (2,), along which the look-ahead counts the ego's speed
    and its actions' acceleration ``ut``: the path's ``t0``, or for a 1-D
    action along the ego's velocity (a vehicle that accelerates along its
    heading) the map's own direction, turned to ``t0``'s side.

    Such an ego (highway-env's and SUMO's report ``speed * heading`` and
    ``M = heading * scale``) carries its speed and its acceleration along the
    map into the path as it steers; their projections on ``t0`` shrink with the
    angle between the two for as long as the heading lags the path. Projected,
    they are cut for the whole horizon where a lane change's path turns before
    the ego does, so an ego speeding away from a host behind looks caught. An
    ego whose velocity is not along its map (a point mass and a path follower,
    the RampMerge family) moves along ``t0``; so does a 2-D action (fixed
    axes), and a map already along ``t0``."""
    if M.shape[1] != 1:
        return t0
    (mx,), (my,) = M.tolist()
    tx, ty = t0.tolist()
    vx, vy = v.tolist()
    norm, speed = math.hypot(mx, my), math.hypot(vx, vy)
    along = mx * tx + my * ty
    # t0 for a map across the path (no direction to carry), an ego too slow
    # to tell its heading, a velocity off the map, or a map already along t0
    # (within rounding: 1e-9 of the lengths).
    if (
        norm == 0.0
        or along == 0.0
        or speed <= _STOP_SPEED
        or abs(mx * vy - my * vx) > 1e-9 * norm * speed
        or abs(mx * ty - my * tx) <= 1e-9 * norm
    ):
        return t0
    sign = 1.0 if along > 0.0 else -1.0
    return np.array([sign * mx / norm, sign * my / norm])


@kernel
def _project(
    p: complex, zstart: Any, zseg: Any, zseg_conj: Any, length2: FloatArray
) -> tuple[int, float, complex]:
    """The nearest point of a polyline (segments ``zstart + tau zseg``,
    complex) to ``p``: its segment ``i``, the fraction ``tau`` along it and
    the offset ``p - point`` (the first segment of the smallest distance)."""
    best, best_i, best_tau, best_gap = np.inf, -1, 0.0, 0j
    for i in range(zstart.shape[0]):
        rel = p - zstart[i]
        tau = min(max(cmul(rel, zseg_conj[i]).real / length2[i], 0.0), 1.0)
        gap = rel - complex(tau * zseg[i].real - 0.0 * zseg[i].imag,
                            0.0 * zseg[i].real + tau * zseg[i].imag)  # fmt: skip
        d = cabs(gap)
        if best_i < 0 or d < best:  # the first smallest, as argmin
            best, best_i, best_tau, best_gap = d, i, tau, gap
    return best_i, best_tau, best_gap


def _lateral_rate(e: Any, w: Any, cap: Any) -> Any:
    """The path follower's closing rate ``omega`` [1/s] (floats or arrays): the
    largest, at most ``sqrt(_PATH_KP)``, whose first demand ``omega^2 |e| + 2
    omega |w|`` on a lateral error ``e`` [m] moving at ``w`` [m/s] is the
    capacity ``cap`` [m/s^2]."""
    speed, dist = abs(w), abs(e)
    omega = cap / np.maximum(speed + (speed * speed + cap * dist) ** 0.5, 1e-12)
    return np.minimum(omega, _LAT_OMEGA)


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
