"""The safety interface between environments and the filter.

An environment that wants to be filtered exposes ``env.unwrapped.safety_state()``
returning a :class:`SafetyState`. The filter, the gym wrapper, the VecEnv filter and
SAPORM read only this, so they work with any env that implements it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal, cast

import numpy as np
from scipy.special import ndtri

from .constraints import (
    Mode,
    NoiseForm,
    check_order,
    noise_quantile,
    rows_per_vehicle,
    rows_unchecked,
)
from .errors import InvalidArgumentError
from .validation import (
    FloatArray,
    as_finite_array,
    check_config_keys,
    check_covariance,
    check_eta,
    check_shape,
    positive_scalar,
)

__all__ = [
    "FilterConfig",
    "SafetyState",
    "constraints_from_state",
    "constraints_from_states",
]


def _frozen(arr: FloatArray) -> FloatArray:
    out = np.array(arr, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class SafetyState:
    """What the filter needs to know about one environment at one step.

    Parameters
    ----------
    p_ego : ndarray, shape (2,), [m]
        Ego position in the world frame.
    v_ego : ndarray, shape (2,), [m/s]
        Ego velocity.
    p_others : ndarray, shape (k, 2), [m]
        Positions of the ``k`` other vehicles the filter must keep clear of.
    v_others : ndarray, shape (k, 2), [m/s]
        Their velocities.
    action_matrix : ndarray, shape (2, n_a), [m/s^2 per action unit]
        ``M`` of the affine action map ``u = M a + u0`` at this state.
    action_offset : ndarray, shape (2,), [m/s^2]
        ``u0`` of the affine action map (e.g. the path-following lateral term).
    action_low, action_high : ndarray, shape (n_a,)
        Bounds of the agent's action ``a`` (the env's action space).
    dt : float, [s]
        The environment's control step (for logging and estimators; the filter's
        own ``dt`` is :attr:`FilterConfig.dt`).
    mean_ego : ndarray, shape (2,), [m/s], optional
        Mean of the ego velocity noise; zero if omitted.
    cov_ego : ndarray, shape (2, 2), [m^2/s^2], optional
        Covariance of the ego velocity noise; zero if omitted.
    mean_others : ndarray, shape (k, 2), [m/s], optional
        Means of the others' velocity noises; zero if omitted.
    cov_others : ndarray, shape (k, 2, 2), [m^2/s^2], optional
        Covariances of the others' velocity noises; zero if omitted.
    accel_others : ndarray, shape (k, 2), [m/s^2], optional
        The others' accelerations over the next step, as well as the env knows
        them (commanded, or estimated from the motion); zero if omitted. The
        order-2 rows use it; the look-ahead holds it for a second.
    path : ndarray, shape (P, 2), [m], optional
        The polyline the ego's own controller makes it follow, from near the
        ego to at least as far as it can drive in the look-ahead horizon
        (P >= 2). ``None``: the look-ahead predicts the ego in the plane with
        its acceleration held.
    speed_max : float, [m/s], default inf
        The ego's speed cap (the look-ahead's throttle backup stops
        accelerating there).
    others_yield : ndarray of bool, shape (k,), optional
        Which other vehicles react to an ego ahead of them (brake instead of
        driving into it, as highway-env's IDM drivers do); ``False`` if
        omitted (the paper's non-reactive hosts). The look-ahead does not
        extrapolate a yielding vehicle past its horizon while it is behind the
        ego.
    footprint : (float, float), [m], optional
        ``(length, width)`` of the rectangle every vehicle occupies (what the
        env's collision test uses). Only when no action can keep ``R_safe``
        does the look-ahead read it: it then keeps the footprints apart first
        (:func:`pcbf_filter.lookahead.choose_action`). ``None``: the margin to
        ``R_safe`` alone ranks such actions.
    accel_spread : float, [m/s^2], default 0.0
        How much harder than ``accel_others`` says the other vehicles may
        accelerate along their headings in the next seconds (drivers that
        react to traffic the ego does not see: an IDM follower speeds up when
        its leader leaves). The look-ahead counts each up to ``0.5 accel_spread
        t^2`` further along its heading than predicted (module
        :mod:`pcbf_filter.lookahead`, "Unpredicted acceleration"); ``0``: as
        predicted (the paper's constant-speed hosts).
    others_speed_max : ndarray, shape (k,), [m/s], optional
        Speeds the other vehicles do not accelerate beyond (a driver's desired
        speed); ``inf`` if omitted. Bounds what ``accel_spread`` adds: a
        vehicle at its desired speed is not counted on to speed up.

    Notes
    -----
    Arrays are copied and made read-only, so a state is a snapshot.
    """

    p_ego: FloatArray
    v_ego: FloatArray
    p_others: FloatArray
    v_others: FloatArray
    action_matrix: FloatArray
    action_offset: FloatArray
    action_low: FloatArray
    action_high: FloatArray
    dt: float
    mean_ego: FloatArray = field(default_factory=lambda: np.zeros(2))
    cov_ego: FloatArray = field(default_factory=lambda: np.zeros((2, 2)))
    mean_others: FloatArray | None = None
    cov_others: FloatArray | None = None
    accel_others: FloatArray | None = None
    path: FloatArray | None = None
    speed_max: float = math.inf
    others_yield: Any = None
    footprint: Any = None
    accel_spread: float = 0.0
    others_speed_max: Any = None

    def __post_init__(self) -> None:
        # Lean on purpose: envs build one state per step. Convert (copying, so
        # the state is a snapshot), check shapes, then one finiteness check
        # over everything and one PSD check over all covariances; the slow path
        # only runs to name the offending field.
        arrs: dict[str, FloatArray] = {}
        for name in _ARRAY_FIELDS:
            value = getattr(self, name)
            if value is None:
                continue
            try:
                arrs[name] = np.array(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InvalidArgumentError(
                    name, f"not a numeric array ({exc})"
                ) from None
        po = arrs["p_others"]
        if po.size == 0:
            po = arrs["p_others"] = po.reshape(0, 2)
        if arrs["v_others"].size == 0:
            arrs["v_others"] = arrs["v_others"].reshape(0, 2)
        k = po.shape[0] if po.ndim == 2 else 0
        M = arrs["action_matrix"]
        n_a = M.shape[1] if M.ndim == 2 else 0
        arrs.setdefault("mean_others", np.zeros((k, 2)))
        arrs.setdefault("cov_others", np.zeros((k, 2, 2)))
        arrs.setdefault("accel_others", np.zeros((k, 2)))
        shapes = {
            "p_ego": (2,), "v_ego": (2,), "p_others": (k, 2), "v_others": (k, 2),
            "action_matrix": (2, n_a), "action_offset": (2,), "action_low": (n_a,),
            "action_high": (n_a,), "mean_ego": (2,), "cov_ego": (2, 2),
            "mean_others": (k, 2), "cov_others": (k, 2, 2), "accel_others": (k, 2),
        }  # fmt: skip
        path = arrs.get("path")
        if path is not None and (path.ndim != 2 or path.shape[1] != 2 or len(path) < 2):
            check_shape("path", path, (None, 2))
            raise InvalidArgumentError("path", "needs at least 2 points")
        for name, want in shapes.items():
            if arrs[name].shape != want:  # raise, naming the field and its shape
                check_shape(name, arrs[name], (None, 2) if name == "p_others" else want)
        if n_a < 1:
            raise InvalidArgumentError("action_matrix", "needs at least one column")
        if not np.isfinite(np.concatenate([a.ravel() for a in arrs.values()])).all():
            for name, arr in arrs.items():
                as_finite_array(name, arr)
        if (arrs["action_low"] > arrs["action_high"]).any():
            raise InvalidArgumentError(
                "action_low", "must be <= action_high elementwise"
            )
        try:
            check_covariance(
                "cov", np.concatenate([arrs["cov_ego"][None], arrs["cov_others"]])
            )
        except InvalidArgumentError:
            check_covariance("cov_ego", arrs["cov_ego"])
            check_covariance("cov_others", arrs["cov_others"])
        object.__setattr__(self, "dt", positive_scalar("dt", self.dt))
        try:
            speed_max = float(self.speed_max)
        except (TypeError, ValueError):
            raise InvalidArgumentError(
                "speed_max", f"expected a number, got {self.speed_max!r}"
            ) from None
        if not speed_max > 0.0:  # also rejects NaN; inf means no cap
            raise InvalidArgumentError("speed_max", f"must be > 0, got {speed_max}")
        object.__setattr__(self, "speed_max", speed_max)
        yields = (
            np.zeros(k, dtype=bool) if self.others_yield is None else self.others_yield
        )
        try:
            yields = np.array(yields, dtype=bool)
        except (TypeError, ValueError):
            raise InvalidArgumentError("others_yield", "expected booleans") from None
        if yields.shape != (k,):
            check_shape("others_yield", yields.astype(float), (k,))
        yields.setflags(write=False)
        object.__setattr__(self, "others_yield", yields)
        if self.footprint is not None:
            object.__setattr__(self, "footprint", _check_footprint(self.footprint))
        object.__setattr__(
            self,
            "accel_spread",
            positive_scalar("accel_spread", self.accel_spread, allow_zero=True),
        )
        object.__setattr__(
            self, "others_speed_max", _check_speed_caps(self.others_speed_max, k)
        )
        for name, arr in arrs.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def unchecked(
        cls,
        *,
        p_ego: FloatArray,
        v_ego: FloatArray,
        p_others: FloatArray,
        v_others: FloatArray,
        action_matrix: FloatArray,
        action_offset: FloatArray,
        action_low: FloatArray,
        action_high: FloatArray,
        dt: float,
        mean_ego: FloatArray,
        cov_ego: FloatArray,
        mean_others: FloatArray,
        cov_others: FloatArray,
        accel_others: FloatArray,
        path: FloatArray | None = None,
        speed_max: float = math.inf,
        others_yield: Any = None,
        footprint: tuple[float, float] | None = None,
        accel_spread: float = 0.0,
        others_speed_max: FloatArray | None = None,
    ) -> SafetyState:
        """A state from values that are valid by construction, without checks.

        For environments that build one state per step from their own (finite)
        simulation state: the checks and copies of the normal constructor cost
        more than the env step of a fast simulator. Every argument must already
        be a float64 array of the documented shape (noise terms included),
        finite, with PSD covariances, and must not be modified afterwards (the
        state shares it). Anything else should use the normal constructor,
        which validates and copies; envs test that their states pass it.
        """
        out = object.__new__(cls)
        out.__dict__.update(
            p_ego=p_ego,
            v_ego=v_ego,
            p_others=p_others,
            v_others=v_others,
            action_matrix=action_matrix,
            action_offset=action_offset,
            action_low=action_low,
            action_high=action_high,
            dt=dt,
            mean_ego=mean_ego,
            cov_ego=cov_ego,
            mean_others=mean_others,
            cov_others=cov_others,
            accel_others=accel_others,
            path=path,
            speed_max=speed_max,
            others_yield=(
                np.zeros(p_others.shape[0], dtype=bool)
                if others_yield is None
                else others_yield
            ),
            footprint=footprint,
            accel_spread=accel_spread,
            others_speed_max=(
                _no_speed_caps(p_others.shape[0])
                if others_speed_max is None
                else others_speed_max
            ),
        )
        return out

    def checked(self) -> SafetyState:
        """This state through the validating constructor (raises if invalid)."""
        return SafetyState(**{f.name: getattr(self, f.name) for f in fields(self)})

    @property
    def n_others(self) -> int:
        """Number of other vehicles ``k``."""
        return int(self.p_others.shape[0])

    @property
    def n_actions(self) -> int:
        """Dimension ``n_a`` of the agent's action."""
        return int(self.action_matrix.shape[1])

    def distances(self) -> FloatArray:
        """Centre distances to the other vehicles, shape (k,), [m]."""
        return np.asarray(np.linalg.norm(self.p_others - self.p_ego, axis=-1))


@functools.lru_cache(maxsize=64)
def _no_speed_caps(k: int) -> FloatArray:
    """A read-only (k,) array of ``inf`` (shared: states are snapshots)."""
    caps = np.full(k, math.inf)
    caps.setflags(write=False)
    return caps


def _check_speed_caps(value: Any, k: int) -> FloatArray:
    """``others_speed_max`` as a read-only (k,) float array (``inf`` where
    omitted), or raise naming it."""
    if value is None:
        return _no_speed_caps(k)
    try:
        caps = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(
            "others_speed_max", f"not a numeric array ({exc})"
        ) from None
    check_shape("others_speed_max", caps, (k,))
    if np.isnan(caps).any() or (caps < 0.0).any():
        raise InvalidArgumentError(
            "others_speed_max", f"must be >= 0 (inf: no cap), got {caps}"
        )
    caps.setflags(write=False)
    return caps


def _check_footprint(value: Any) -> tuple[float, float]:
    """``(length, width)`` as two finite positive floats, or raise naming
    ``footprint``."""
    # Plain floats: the checked constructor runs once per env step.
    try:
        length, width = (float(x) for x in value)
    except (TypeError, ValueError):
        raise InvalidArgumentError(
            "footprint", f"expected (length, width), got {value!r}"
        ) from None
    if not (0.0 < length < math.inf and 0.0 < width < math.inf):
        raise InvalidArgumentError(
            "footprint", f"length and width must be finite and > 0, got {value!r}"
        )
    return length, width


_ARRAY_FIELDS: tuple[str, ...] = (
    "p_ego",
    "v_ego",
    "p_others",
    "v_others",
    "action_matrix",
    "action_offset",
    "action_low",
    "action_high",
    "mean_ego",
    "cov_ego",
    "mean_others",
    "cov_others",
    "accel_others",
    "path",
)

Lookahead = Literal["off", "fallback", "guard"]
_LOOKAHEADS = ("off", "fallback", "guard")


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of the safety filter (paper symbols where the paper has them).

    Parameters
    ----------
    r_safe : float, default 8.0
        Safety radius R_safe [m] (paper sec. 4.1.2).
    alpha : float, default 0.75
        ``order=1`` only: the paper's CBF gain [1/s] (app. C).
    eta : float, default 0.99
        Confidence level of the chance constraint (paper app. C).
    dt : float, default 0.01
        ``order=1`` only: time unit of the one-step velocity approximation [s]
        (paper app. C). It sets the control authority in the rows (``A = -2 dt
        dp``): with ``dt = 0.01`` the rows act mostly by saturating the brake once
        the condition is violated.
    order : {1, 2}, default 2
        Barrier order: ``1`` is the paper's one-step condition (Eq. 3 as
        printed), ``2`` the high-order CBF in which the acceleration has full
        authority (:mod:`pcbf_filter.constraints`).
    alpha1 : float, default 6.0
        ``order=2`` only: gain [1/s] of ``psi = h_dot + alpha1 h``. A host passing
        at relative speed ``w`` with closest distance ``d`` keeps ``psi >= 0``
        only if ``alpha1 >= w / sqrt(d^2 - r_safe^2)``; 6 lets one pass at
        ``w = 20 m/s`` (72 km/h) at ``d = r_safe + 0.7 m`` without the row turning
        infeasible, so waiting beside a lane stays feasible and the
        anticipation is left to the look-ahead (see
        :mod:`pcbf_filter.constraints`).
    alpha2 : float, default 6.0
        ``order=2`` only: gain [1/s] with which ``psi`` recovers (the same time
        scale as ``alpha1``: a critically damped approach of the boundary).
    mode : {"coupled", "decoupled"}, default "coupled"
        See :func:`pcbf_filter.pairwise_constraints`.
    noise_form : {"exact", "paper"}, default "exact"
        See :func:`pcbf_filter.noise_quantile` (``"paper"``: order 1 only).
    lookahead : {"off", "fallback", "guard"}, default "guard"
        The look-ahead backup check of :mod:`pcbf_filter.lookahead`. ``"off"``:
        an infeasible QP returns the least-violating action (the first
        release's behaviour). ``"fallback"``: an infeasible QP returns the
        action whose best backup keeps the largest margin over the horizon.
        ``"guard"``: as ``"fallback"``, and every QP action is also checked;
        one that leaves no backup able to keep ``R_safe`` is replaced by the
        nearest action that does.
    horizon : float, default 6.0
        Look-ahead horizon [s] after the current control step.
    lookahead_step : float, default 0.2
        Sampling step of the look-ahead prediction [s] (closest approach between
        samples is exact for the linearised motion).
    lookahead_margin : float, default 1.0
        Distance [m] the look-ahead keeps beyond ``r_safe`` and the noise margin,
        for what its prediction leaves out (other vehicles' changes of
        acceleration, the ego's path-following error). Measured on
        HighwayRampMerge-v0 at full throttle: 0.5 m left 0.3-0.8 % of steps
        inside R_safe, 1.0 m none (``benchmarks/filter_safety.py``).
    lookahead_accel : float or None, default None
        The look-ahead's bound [m/s^2] on the other vehicles' unpredicted
        acceleration; ``None``: each state's own ``accel_spread`` (what its env
        knows about its drivers), a number overrides it.
    """

    r_safe: float = 8.0
    alpha: float = 0.75
    eta: float = 0.99
    dt: float = 0.01
    order: int = 2
    alpha1: float = 6.0
    alpha2: float = 6.0
    mode: Mode = "coupled"
    noise_form: NoiseForm = "exact"
    lookahead: Lookahead = "guard"
    horizon: float = 6.0
    lookahead_step: float = 0.2
    lookahead_margin: float = 1.0
    lookahead_accel: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "r_safe", positive_scalar("r_safe", self.r_safe, allow_zero=True)
        )
        object.__setattr__(self, "alpha", positive_scalar("alpha", self.alpha))
        object.__setattr__(self, "eta", check_eta(self.eta))
        object.__setattr__(self, "dt", positive_scalar("dt", self.dt))
        object.__setattr__(self, "order", check_order(self.order))
        object.__setattr__(self, "alpha1", positive_scalar("alpha1", self.alpha1))
        object.__setattr__(self, "alpha2", positive_scalar("alpha2", self.alpha2))
        rows_per_vehicle(self.mode)
        # Validates noise_form against the order.
        noise_quantile(self.eta, self.noise_form, self.order)
        if self.lookahead not in _LOOKAHEADS:
            raise InvalidArgumentError(
                "lookahead", f"must be one of {_LOOKAHEADS}, got {self.lookahead!r}"
            )
        object.__setattr__(self, "horizon", positive_scalar("horizon", self.horizon))
        step = positive_scalar("lookahead_step", self.lookahead_step)
        if step > self.horizon:
            raise InvalidArgumentError(
                "lookahead_step", f"must be <= horizon ({self.horizon}), got {step}"
            )
        object.__setattr__(self, "lookahead_step", step)
        object.__setattr__(
            self,
            "lookahead_margin",
            positive_scalar("lookahead_margin", self.lookahead_margin, allow_zero=True),
        )
        if self.lookahead_accel is not None:
            object.__setattr__(
                self,
                "lookahead_accel",
                positive_scalar(
                    "lookahead_accel", self.lookahead_accel, allow_zero=True
                ),
            )

    @functools.cached_property
    def quantile(self) -> float:
        """Multiplier of the rows' noise margin, :func:`pcbf_filter.noise_quantile`."""
        return noise_quantile(self.eta, self.noise_form, self.order)

    @property
    def gain(self) -> float:
        """The rows' first gain: ``alpha`` (order 1) or ``alpha1`` (order 2)."""
        return self.alpha if self.order == 1 else self.alpha1

    @functools.cached_property
    def z(self) -> float:
        """``Phi^-1(eta)``, the look-ahead's one-sided noise quantile."""
        return float(ndtri(self.eta))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> FilterConfig:
        """Build a config from a mapping, rejecting unknown (e.g. misspelt) keys."""
        _check_config_keys(values)
        return cls(**values)

    def replace(self, **changes: Any) -> FilterConfig:
        """A copy with ``changes`` applied (validated; unknown keys raise)."""
        _check_config_keys(changes)
        return dataclasses.replace(self, **changes)


def _check_config_keys(keys: Any) -> None:
    """Raise naming the first key that is not a :class:`FilterConfig` field."""
    check_config_keys(FilterConfig, keys)


def _stack(arrays: list[Any]) -> FloatArray:
    """Stack equal-shape float arrays (``np.array`` on a list is a few times
    faster than ``np.stack`` for the small arrays of a state)."""
    return np.array(arrays, dtype=np.float64)


def constraints_from_state(
    state: SafetyState, config: FilterConfig
) -> tuple[FloatArray, FloatArray]:
    """Rows ``A a <= b`` in the agent's action space for one :class:`SafetyState`.

    This is the single place the wrapper, the VecEnv filter and SAPORM build rows.

    Returns
    -------
    A : ndarray, shape (rows, n_a)
    b : ndarray, shape (rows,)
    """
    # The state and the config were validated on construction: skip re-checks.
    return rows_unchecked(
        state.p_ego,
        state.v_ego,
        state.p_others,
        state.v_others,
        state.mean_ego,
        state.cov_ego,
        cast(FloatArray, state.mean_others),  # set to arrays in __post_init__
        cast(FloatArray, state.cov_others),
        r_safe=config.r_safe,
        alpha=config.gain,
        q=config.quantile,
        dt=config.dt,
        mode=config.mode,
        M=state.action_matrix,
        u0=state.action_offset,
        order=config.order,
        alpha2=config.alpha2,
        ao=cast(FloatArray, state.accel_others),
    )


def constraints_from_states(
    states: Sequence[SafetyState], config: FilterConfig
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Batched rows for ``N`` states in one vectorized call.

    States may see different numbers of other vehicles; the batch is padded to the
    largest ``k`` with inactive rows (``0 a <= 1``) and a mask says which rows are
    real. All states must share ``n_a``.

    Returns
    -------
    A : ndarray, shape (N, rows, n_a)
    b : ndarray, shape (N, rows)
    valid : ndarray of bool, shape (N, rows)
        ``False`` on padding rows.
    """
    if len(states) == 0:
        raise InvalidArgumentError("states", "needs at least one SafetyState")
    for s in states:
        if not isinstance(s, SafetyState):
            raise InvalidArgumentError(
                "states", f"expected SafetyState entries, got {type(s).__name__}"
            )
    n_a = states[0].n_actions
    if any(s.n_actions != n_a for s in states):
        raise InvalidArgumentError(
            "states", "all states must share the action dimension"
        )
    n = len(states)
    ks = [s.n_others for s in states]
    k_max = max(ks)
    if min(ks) == k_max:  # the usual case: one stack per field, no padding
        p_o = _stack([s.p_others for s in states])
        v_o = _stack([s.v_others for s in states])
        m_o = _stack([s.mean_others for s in states])
        c_o = _stack([s.cov_others for s in states])
        a_o = _stack([s.accel_others for s in states])
        present = np.ones((n, k_max), dtype=bool)
    else:
        p_o = np.empty((n, k_max, 2))
        v_o = np.zeros((n, k_max, 2))
        m_o = np.zeros((n, k_max, 2))
        c_o = np.zeros((n, k_max, 2, 2))
        a_o = np.zeros((n, k_max, 2))
        present = np.zeros((n, k_max), dtype=bool)
        for i, s in enumerate(states):
            k = s.n_others
            # Padding vehicles sit far away; their rows are overwritten below.
            p_o[i] = s.p_ego + 1e4
            p_o[i, :k] = s.p_others
            v_o[i, :k] = s.v_others
            m_o[i, :k] = s.mean_others
            c_o[i, :k] = s.cov_others
            a_o[i, :k] = s.accel_others
            present[i, :k] = True
    A, b = rows_unchecked(
        _stack([s.p_ego for s in states]),
        _stack([s.v_ego for s in states]),
        p_o,
        v_o,
        _stack([s.mean_ego for s in states]),
        _stack([s.cov_ego for s in states]),
        m_o,
        c_o,
        r_safe=config.r_safe,
        alpha=config.gain,
        q=config.quantile,
        dt=config.dt,
        mode=config.mode,
        M=_stack([s.action_matrix for s in states]),
        u0=_stack([s.action_offset for s in states]),
        order=config.order,
        alpha2=config.alpha2,
        ao=a_o,
    )
    valid = np.tile(present, (1, rows_per_vehicle(config.mode)))
    if min(ks) < k_max:
        A[~valid] = 0.0
        b[~valid] = 1.0
    return A, b, valid
