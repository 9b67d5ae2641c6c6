"""The prediction: everything of one state's look-ahead that does not depend
on the candidate action.

Every other vehicle keeps its reported acceleration for at most
:data:`ACCEL_HOLD` seconds (never reversing), then its velocity; a vehicle
that ``state.others_yield`` says is reactive and that drives ahead of the ego
is not counted on to speed up (only its braking and lateral acceleration are
kept: it reacts to traffic the ego does not see). The noise margin of each
vehicle grows with the time since now (the sampled check's margin), and the
backups' goal speeds are fixed here.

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
vehicle passing beside a stopped ego is as close as before
(:func:`_spread_shift`).

Step to step
------------
The noise margin of a point ``t`` seconds ahead is ``z sqrt(lambda dt t)``.
One control step later the same point is ``t - dt`` ahead and the step's own
noise, at most ``z sqrt(lambda) dt`` at the same confidence, has been drawn:
as ``sqrt(dt) + sqrt(t - dt) >= sqrt(t)``, the plan's margin can be lower by
up to ``z sqrt(lambda) dt`` than it was (:func:`_step_change`). An action kept
at a margin below that may leave no recoverable action one step later, so the
threshold every margin is measured from includes it: ``r_safe + margin +
z sqrt(lambda_max) dt``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, cast

import numpy as np

from .._jit import cabs, cdiv_real, cmul, kernel
from ..state import SafetyState
from ..validation import FloatArray
from .ego import _STOP_SPEED, _V_CAP, _Ego
from .geometry import _memo

LATERAL_TAU = 1.0
"""Time constant [s] with which the ego's offset from ``state.path`` decays in
the prediction (its own path follower or lane keeping closes it)."""

ACCEL_HOLD = 1.0
"""How long [s] another vehicle is predicted to keep its reported acceleration."""

TAIL = 4.0
"""How long [s] after the horizon both vehicles are extrapolated at constant
velocity. Long enough to see a host that will pass a stopped ego; finite,
because with constant velocities any two vehicles on one lane at different
speeds collide *eventually*, which says nothing about the next seconds."""


def backup_names(n_others: int) -> tuple[str, ...]:
    """Names of the backups of a state with ``n_others`` other vehicles, in the
    column order of :func:`~pcbf_filter.lookahead.lookahead_margins`."""
    return ("brake", "hold", "throttle", *(f"match_{j}" for j in range(n_others)))


class _Prediction:
    """Everything of one state's look-ahead that does not depend on the action.

    Parameters
    ----------
    state : SafetyState
    r_safe, z, horizon, step, margin
        As in :func:`~pcbf_filter.lookahead.lookahead_margins`.
    accel_spread : float or None, default None, [m/s^2]
        Overrides ``state.accel_spread``.
    """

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
        self.t, self.t_abs, self.decay = _grid(horizon, step, ego.dt)
        self.t_ext, self.bump = _grid_ext(horizon, step, ego.dt)
        yields = state.others_yield
        self.yields = (
            np.zeros(k, dtype=bool) if yields is None else np.array(yields, bool)
        )
        self.any_yield = bool(self.yields.any())
        self._set_motion(state)
        if k == 0:
            return
        self.noise_key = (
            cast(FloatArray, state.cov_others),
            state.cov_ego,
            float(z),
            horizon,
            step,
        )
        self.noise = self.noise_for(TAIL)
        cov_o = cast(FloatArray, state.cov_others)
        # Cached with the noise margins (an env hands out the same noise).
        self.threshold += _memo(
            "step_change",
            (cov_o, state.cov_ego),
            (float(z), ego.dt),
            lambda: _step_change(cov_o, state.cov_ego, z, ego.dt),
        )
        spread = state.accel_spread if accel_spread is None else accel_spread
        self.ahead: Any = None
        if spread > 0.0:
            self.ahead, self.heading_conj = _spread_shift(
                self.t_abs, horizon, spread, state.others_speed_max, self.wo
            )

    def _set_motion(self, state: SafetyState) -> None:
        """The others' motion (:func:`_motion`): positions ``zpo``, velocities
        and accelerations (complex ``x + iy``: every vector operation is one
        operation instead of two), how long each keeps its acceleration
        ``t_acc``, its velocity after that ``wo``, its largest deviation from
        the line ``zpo + wo t`` and, for yielding ones, its heading then."""
        zpo, zvo = _complex(state.p_others), _complex(state.v_others)
        ao = state.accel_others
        zao = np.zeros_like(zvo) if ao is None else _complex(ao)
        self.zpo, self.zvo = zpo, zvo
        self.zao, self.t_acc, self.wo, self.deviation, ho_conj = _motion(
            zpo, zvo, zao, self.yields, complex(*state.p_ego.tolist())
        )
        if self.any_yield:
            # Heading of each other vehicle at the horizon (for yielding ones).
            self.ho_conj = ho_conj

    # The samples every candidate shares, computed on first use: where
    # brake_bound certifies the action, no candidate is sampled.
    # Lazy: ~13 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
    @functools.cached_property
    def zo(self) -> Any:
        """The others' positions (k, J) after the first control step, complex."""
        t_abs, zao = self.t_abs, self.zao
        ta = np.minimum(t_abs, self.t_acc[:, None])
        zo = self.zpo[:, None] + self.zvo[:, None] * t_abs
        zo += zao[:, None] * (ta * (t_abs - 0.5 * ta))
        return zo

    # Lazy: ~7 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
    @functools.cached_property
    def goals(self) -> FloatArray:
        """Goal speeds (B,) [m/s]: stop, (hold: NaN = the speed after the
        first step), cap, the others' predicted speeds."""
        v_max = self.ego.v_max
        speeds = np.minimum(np.abs(self.wo), v_max)
        return np.concatenate([[0.0, np.nan, v_max], speeds])

    # Lazy: ~5 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
    @functools.cached_property
    def off(self) -> Any:
        """The ego's lateral offset from the path (J,), complex: decaying (the
        env's own follower), or ``None`` for an ego that steers itself (per
        candidate: :func:`~pcbf_filter.lookahead.sampled.lateral_offsets`)."""
        ego = self.ego
        return None if ego.steers else self.decay * complex(*ego.offset.tolist())

    def noise_for(self, tail: Any) -> FloatArray:
        """The (cached) noise margins with tails of ``tail`` (scalar or (k,))
        seconds, (1, 1, k, J) [m] (:func:`_noise_margins`)."""
        cov_o, cov_e, z, horizon, step = self.noise_key
        dt, t_abs = self.ego.dt, self.t_abs
        # Cached: ~17 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
        return cast(
            FloatArray,
            _memo(
                "noise",
                (cov_o, cov_e),
                (z, dt, horizon, step, tuple(np.atleast_1d(tail).tolist())),
                lambda: _noise_margins(cov_o, cov_e, z, dt, t_abs, tail),
            ),
        )

    def backup_actions(self) -> FloatArray:
        """First-step actions of the backups (B, n_a): one control step
        towards each goal speed."""
        ego = self.ego
        goals = np.where(np.isnan(self.goals), ego.v_t, self.goals)
        return np.stack([ego.realise(ego.step_ut(float(g))) for g in goals])


def _complex(a: FloatArray) -> Any:
    """(k, 2) points or vectors as (k,) complex numbers ``x + iy`` (a
    writeable copy, whatever the state's arrays: one compiled kernel)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.complex128)[:, 0].copy()


@kernel
def _motion(
    zpo: Any, zvo: Any, zao_in: Any, yields: Any, p_ego: complex
) -> tuple[Any, FloatArray, Any, FloatArray, Any]:
    """The others' motion (k,) from positions ``zpo``, velocities ``zvo`` and
    accelerations ``zao_in`` (complex):

    1. a yielding vehicle ahead of the ego ``p_ego`` is not counted on to
       speed up (it reacts to traffic the ego does not see and may brake
       instead: its braking is kept);
    2. each keeps its acceleration for :data:`ACCEL_HOLD` seconds or until it
       stops (``t_acc``), then its velocity ``wo``;
    3. each predicted position lies within ``|a| t_acc^2 / 2`` of the line
       ``zpo + wo t`` (``deviation``, the broad phase's capsules);
    4. each one's heading after the acceleration (conjugate; for the yielding
       ones' tails).

    Returns ``(zao, t_acc, wo, deviation, ho_conj)``."""
    k = zpo.shape[0]
    zao = zao_in.copy()
    t_acc, deviation = np.empty(k), np.empty(k)
    wo = np.empty(k, dtype=np.complex128)
    ho_conj = np.empty(k, dtype=np.complex128)
    for i in range(k):
        speed = cabs(zvo[i])
        along = cmul(zao[i], zvo[i].conjugate()).real / max(speed, 1e-12)
        if yields[i] and along > 0.0:
            ahead = cmul(p_ego - zpo[i], zvo[i].conjugate())
            if ahead.real < 0.0:
                zao[i] = zao[i] - cdiv_real(_times(zvo[i], along), max(speed, 1e-12))
                along = 0.0
        t_acc[i] = (
            min(ACCEL_HOLD, speed / max(-along, 1e-12)) if along < 0.0 else ACCEL_HOLD
        )
        wo[i] = zvo[i] + _times(zao[i], t_acc[i])
        deviation[i] = 0.5 * cabs(zao[i]) * t_acc[i] * t_acc[i]
        ho_conj[i] = cdiv_real(wo[i], max(cabs(wo[i]), 1e-12)).conjugate()
    return zao, t_acc, wo, deviation, ho_conj


@kernel
def _times(z: complex, x: float) -> complex:
    """``z * x`` as numpy multiplies a complex by a real (``x + 0j``)."""
    return complex(z.real * x - z.imag * 0.0, z.real * 0.0 + z.imag * x)


@kernel
def _spread_shift(
    t_abs: FloatArray, horizon: float, spread: float, speed_max: FloatArray, wo: Any
) -> tuple[FloatArray, Any]:
    """How much further along its heading each vehicle may be (module
    docstring, "Unpredicted acceleration"), (k, J) [m] at each segment's later
    end and, last, the tail's (the horizon's), and the conjugate of its
    heading (k, 1) (1 for a stopped vehicle, which gets no shift).

    1. Each vehicle gains speed at ``spread`` [m/s^2] from its speed after
       the acceleration ``|wo|`` until its headroom to ``speed_max`` is used.
    2. The shift is ``0.5 spread t^2`` while it gains speed, then the headroom
       times the time after that (``t`` capped at the horizon)."""
    k, J = wo.shape[0], t_abs.shape[0]
    shift = np.zeros((k, J))
    heading_conj = np.ones((k, 1), dtype=np.complex128)
    for i in range(k):
        end_speed = cabs(wo[i])
        if not end_speed > _STOP_SPEED:
            continue
        heading_conj[i, 0] = cdiv_real(wo[i], max(end_speed, 1e-12)).conjugate()
        gain = max(min(speed_max[i], _V_CAP) - end_speed, 0.0)
        for j in range(J):
            t_end = min(t_abs[j + 1] if j < J - 1 else t_abs[J - 1], horizon)
            t_up = min(t_end, gain / spread)
            x = 0.5 * spread * t_up * t_up
            x += gain * (t_end - t_up) if t_end > t_up else 0.0
            shift[i, j] = x
    return shift, heading_conj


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
    tail, (1, 1, k, J) [m]: ``z sqrt(lambda_max(dSigma) dt t)``, the velocity
    noise of Eq. 1 being redrawn every control step ``dt``."""
    lam = _lambda_max(cov_others + cov_ego)
    noise = z * np.sqrt(lam[:, None] * dt * t_abs[None, 1:])
    noise_tail = z * np.sqrt(lam * dt * (t_abs[-1] + tail))
    # The segments' later ends, then the tail's; broadcast over (C, B).
    out = np.concatenate([noise, noise_tail[:, None]], axis=1)[None, None]
    out.flags.writeable = False
    return out


def _lambda_max(cov: FloatArray) -> FloatArray:
    """The largest eigenvalue of each symmetric 2 x 2 covariance (k, 2, 2)."""
    a, d = cov[:, 0, 0], cov[:, 1, 1]
    b = 0.5 * (cov[:, 0, 1] + cov[:, 1, 0])
    return np.asarray(
        np.maximum(0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0)
    )


def _step_change(
    cov_others: FloatArray, cov_ego: FloatArray, z: float, dt: float
) -> float:
    """How far [m] one control step's noise can lower a plan's margin:
    ``z sqrt(lambda_max) dt``, the largest over the other vehicles (module
    docstring, "Step to step")."""
    lam = _lambda_max(cov_others + cov_ego)
    return float(z * math.sqrt(float(lam.max())) * dt) if lam.size else 0.0


# Cached: ~17 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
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


# Cached: ~11 % of a PCBFWrapper step on RampMerge-v0 (uniform_random).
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
