"""The state an environment hands the filter at one step: :class:`SafetyState`.

An environment that wants to be filtered exposes ``env.unwrapped.safety_state()``
returning one; the filter, the gym wrapper, the VecEnv filter and SAPORM read
only this, so they work with any env that implements it. Import it from
:mod:`pcbf_filter` or :mod:`pcbf_filter.state`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from .errors import InvalidArgumentError, InvalidShapeError, InvalidTypeError
from .validation import (
    FloatArray,
    as_finite_array,
    check_covariance,
    check_shape,
    instance,
    positive_scalar,
    real,
)

__all__ = ["SafetyState"]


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
        The environment's control step: the look-ahead holds each candidate
        action for it, its noise margin grows with it, and the online noise
        estimator steps with it (the order-1 rows' "time unit" is
        :attr:`FilterConfig.dt`, another thing).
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
        :mod:`pcbf_filter.lookahead.prediction`, "Unpredicted acceleration"); ``0``: as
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
        """Validate, copy and freeze the fields (raises naming the first bad one).

        Lean on purpose: envs build one state per step.

        1. The array fields as float64 copies (the state is a snapshot), the
           others' omitted noise terms and accelerations as zeros:
           :func:`_converted`.
        2. Their shapes: :func:`_check_shapes`.
        3. Their values, one finiteness check over everything and one PSD
           check over all covariances (the slow path only runs to name the
           offending field): :func:`_check_values`.
        4. The scalar and per-vehicle fields: :func:`_set_extras`.
        5. Every array made read-only.
        """
        arrs = _converted(self)
        k = arrs["p_others"].shape[0] if arrs["p_others"].ndim == 2 else 0
        _check_shapes(arrs, k)
        _check_values(arrs)
        _set_extras(self, k)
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
        which validates and copies; envs test that their states pass it
        (:meth:`checked`).
        """
        k = p_others.shape[0]
        if others_yield is None:
            others_yield = np.zeros(k, dtype=bool)
        if others_speed_max is None:
            others_speed_max = _no_speed_caps(k)
        out = object.__new__(cls)
        out.__dict__.update(
            p_ego=p_ego, v_ego=v_ego, p_others=p_others, v_others=v_others,
            action_matrix=action_matrix, action_offset=action_offset,
            action_low=action_low, action_high=action_high, dt=dt,
            mean_ego=mean_ego, cov_ego=cov_ego, mean_others=mean_others,
            cov_others=cov_others, accel_others=accel_others, path=path,
            speed_max=speed_max, others_yield=others_yield, footprint=footprint,
            accel_spread=accel_spread, others_speed_max=others_speed_max,
        )  # fmt: skip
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


#: Array fields a state must have (the others are optional: ``None`` omits them).
_REQUIRED = frozenset(
    ("p_ego", "v_ego", "p_others", "v_others", "action_matrix", "action_offset",
     "action_low", "action_high")
)  # fmt: skip


#: Array fields with a row per other vehicle (of ``p_others``).
_PER_VEHICLE = frozenset(("v_others", "mean_others", "cov_others", "accel_others"))


def _converted(state: SafetyState) -> dict[str, FloatArray]:
    """The array fields of ``state`` given (``None`` left out) as float64
    copies; empty others as (0, 2); the ego's omitted noise terms as zeros,
    the others' noise terms and accelerations, where omitted, as zeros of
    ``k`` vehicles. A required field that is ``None``, or any field that is
    not real numbers (strings, complex, objects), raises naming it."""
    arrs: dict[str, FloatArray] = {}
    for name in _ARRAY_FIELDS:
        value = getattr(state, name)
        if value is None:
            if name in _REQUIRED:
                raise InvalidTypeError(name, "required, got None")
            continue
        arrs[name] = np.array(as_finite_array(name, value), dtype=np.float64)
    for name in ("p_others", "v_others"):
        if arrs[name].size == 0:
            arrs[name] = arrs[name].reshape(0, 2)
    po = arrs["p_others"]
    k = po.shape[0] if po.ndim == 2 else 0
    arrs.setdefault("mean_ego", np.zeros(2))
    arrs.setdefault("cov_ego", np.zeros((2, 2)))
    arrs.setdefault("mean_others", np.zeros((k, 2)))
    arrs.setdefault("cov_others", np.zeros((k, 2, 2)))
    arrs.setdefault("accel_others", np.zeros((k, 2)))
    return arrs


def _check_shapes(arrs: dict[str, FloatArray], k: int) -> None:
    """Raise naming the first array field whose shape is wrong for ``k``
    others and the action matrix's ``n_a >= 1`` columns."""
    M = arrs["action_matrix"]
    n_a = M.shape[1] if M.ndim == 2 else 0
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
        have = arrs[name].shape
        if have == want:
            continue
        if name in _PER_VEHICLE and have[:1] != (k,):
            raise InvalidShapeError(
                name, f"expected shape {want} (a row per vehicle of p_others, "
                f"which has {k}), got {have}",
            )  # fmt: skip
        check_shape(name, arrs[name], (None, 2) if name == "p_others" else want)
    if n_a < 1:
        raise InvalidArgumentError("action_matrix", "needs at least one column")


def _check_values(arrs: dict[str, FloatArray]) -> None:
    """Raise unless every array is finite, ``action_low <= action_high`` and
    both covariances are PSD (one check over all, per field to name one)."""
    if not np.isfinite(np.concatenate([a.ravel() for a in arrs.values()])).all():
        for name, arr in arrs.items():
            as_finite_array(name, arr)
    path = arrs.get("path")
    if path is not None and not (np.abs(np.diff(path, axis=0)) > 1e-9).any():
        raise InvalidArgumentError("path", "has no length: all its points coincide")
    if not (arrs["action_matrix"] != 0.0).any():
        raise InvalidArgumentError(
            "action_matrix", "is all zero: no action changes the ego's acceleration"
        )
    if (arrs["action_low"] > arrs["action_high"]).any():
        raise InvalidArgumentError("action_low", "must be <= action_high elementwise")
    try:
        check_covariance(
            "cov", np.concatenate([arrs["cov_ego"][None], arrs["cov_others"]])
        )
    except InvalidArgumentError:
        check_covariance("cov_ego", arrs["cov_ego"])
        check_covariance("cov_others", arrs["cov_others"])


def _set_extras(state: SafetyState, k: int) -> None:
    """Check and set the non-array fields of ``state``, in field order:
    ``dt > 0``, ``speed_max > 0`` (``inf``: no cap), ``others_yield`` (k,)
    booleans, the footprint, ``accel_spread >= 0``, ``others_speed_max``."""
    setattr_ = object.__setattr__
    setattr_(state, "dt", positive_scalar("dt", state.dt))
    speed_max = real(
        "speed_max", state.speed_max, low=0.0, low_open=True, allow_inf=True
    )
    setattr_(state, "speed_max", speed_max)
    setattr_(state, "others_yield", _check_yields(state.others_yield, k))
    if state.footprint is not None:
        setattr_(state, "footprint", _check_footprint(state.footprint))
    spread = positive_scalar("accel_spread", state.accel_spread, allow_zero=True)
    setattr_(state, "accel_spread", spread)
    caps = _check_speed_caps(state.others_speed_max, k)
    setattr_(state, "others_speed_max", caps)


def _check_yields(value: Any, k: int) -> Any:
    """``others_yield`` as a read-only (k,) bool array (``False`` where
    omitted): booleans, or numbers that are 0 or 1; anything else (NaN, 0.5,
    strings) raises naming it."""
    if value is None:
        yields = np.zeros(k, dtype=bool)
    else:
        try:
            raw = np.asarray(value)
        except (TypeError, ValueError):
            raise InvalidArgumentError("others_yield", "expected booleans") from None
        if raw.dtype.kind not in "biuf" or not np.isin(raw, (0, 1)).all():
            raise InvalidArgumentError(
                "others_yield", f"expected booleans (or 0 / 1), got {value!r}"
            )
        yields = raw.astype(bool)
    if yields.shape != (k,):
        check_shape("others_yield", yields.astype(float), (k,))
    yields.setflags(write=False)
    return yields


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
    except (TypeError, ValueError):
        # The same conversion raises there, naming the argument.
        caps = as_finite_array("others_speed_max", value)
    check_shape("others_speed_max", caps, (k,))
    if np.isnan(caps).any() or (caps < 0.0).any():
        raise InvalidArgumentError(
            "others_speed_max", f"must be >= 0 (inf: no cap), got {caps}"
        )
    caps.setflags(write=False)
    return caps


def _check_footprint(value: Any) -> tuple[float, float]:
    """``(length, width)`` [m] as two finite positive floats, or raise naming
    ``footprint``."""
    instance("footprint", value, (tuple, list, np.ndarray), "(length, width)")
    items = np.ravel(value).tolist() if isinstance(value, np.ndarray) else value
    if len(items) != 2:
        raise InvalidArgumentError(
            "footprint", f"expected (length, width), got {value!r}"
        )
    length, width = (real("footprint", x, low=0.0, low_open=True) for x in items)
    return length, width
