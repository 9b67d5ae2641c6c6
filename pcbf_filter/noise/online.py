"""Running per-vehicle estimates of the other drivers' velocity noise."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Hashable, Sequence
from typing import Any

import numpy as np

from ..errors import InvalidArgumentError, InvalidShapeError
from ..validation import (
    FloatArray,
    as_finite_array,
    check_shape,
    instance,
    int_at_least,
    positive_scalar,
    real,
)
from .model import NoiseModel
from .residuals import Predictor, _check_predictor, predicted_velocity

__all__ = ["OnlineNoiseEstimator"]


class _Track:
    """Running noise statistics of one observed vehicle."""

    __slots__ = ("buf", "m", "p_prev", "s", "v_prev", "v_prev2", "w", "w2")

    def __init__(self, window: int | None) -> None:
        self.p_prev: FloatArray | None = None
        self.v_prev: FloatArray | None = None
        self.v_prev2: FloatArray | None = None
        self.w = 0.0  # sum of weights
        self.w2 = 0.0  # sum of squared weights
        self.m = np.zeros(2)
        self.s = np.zeros((2, 2))
        self.buf: deque[FloatArray] | None = deque(maxlen=window) if window else None

    def add(self, eps: FloatArray, lam: float) -> None:
        if self.buf is not None:
            self.buf.append(eps)
            return
        # Weighted Welford with all old weights multiplied by lam (West 1979).
        self.w = lam * self.w + 1.0
        self.w2 = lam * lam * self.w2 + 1.0
        delta = eps - self.m
        self.m = self.m + delta / self.w
        self.s = lam * self.s + np.outer(delta, eps - self.m)

    def observe(
        self, p: FloatArray, v: FloatArray, dt: float, lam: float, predictor: str
    ) -> None:
        """Take the observation ``p``, ``v`` (2,) of this step, ``dt`` after the
        previous one: its residual against the previous observation (under
        ``predictor``; the constant-acceleration one needs two) updates the
        statistics (forgetting ``lam``), and it becomes the previous one."""
        if self.p_prev is not None and self.v_prev is not None:
            v_pred = self.v_prev
            ready = True
            if predictor == "constant_acceleration":
                ready = self.v_prev2 is not None
                if self.v_prev2 is not None:
                    v_pred = predicted_velocity(self.v_prev, self.v_prev2)
            if ready:
                self.add((p - self.p_prev) / dt - v_pred, lam)
        self.v_prev2 = self.v_prev
        self.p_prev = p.copy()
        self.v_prev = v.copy()

    def n_eff(self) -> float:
        return float(len(self.buf)) if self.buf is not None else self.w

    def stats(self) -> tuple[FloatArray, FloatArray | None]:
        if self.buf is not None:
            if not self.buf:
                return np.zeros(2), None
            x = np.asarray(self.buf)
            mean = x.mean(axis=0)
            cov = np.cov(x, rowvar=False, ddof=1) if x.shape[0] > 1 else None
            return mean, cov
        denom = self.w - self.w2 / self.w if self.w > 0 else 0.0
        if denom <= 1e-12:
            return self.m.copy(), None
        s = self.s / denom
        return self.m.copy(), 0.5 * (s + s.T)


class OnlineNoiseEstimator:
    """Per-vehicle running estimate of the other drivers' velocity noise.

    Feed it each step's observation of the other vehicles; it keeps each vehicle's
    previous position and velocity, forms the residual ``eps = (p - p_prev) / dt
    - v_pred`` (see the module docstring) and updates a running mean and
    covariance, with exponential forgetting or over a sliding window. Until a
    vehicle has ``min_samples`` (effective) residuals its estimate is blended
    linearly with the prior: weight ``w = min(1, n_eff / min_samples)`` on the
    data, ``1 - w`` on the prior, for the mean and for ``Sigma``.

    Use in a filter (what ``PCBFWrapper(noise_model="online")`` does)::

        est = OnlineNoiseEstimator(prior, n_vehicles=state.n_others)
        # after env.reset():               est.reset()
        # each step, with s = env.unwrapped.safety_state():
        est.update(s.p_others, s.v_others, s.dt)   # s.dt: time since last call
        rows = pairwise_constraints(..., mean_others=est.means(),
                                    cov_others=est.covs())

    Parameters
    ----------
    prior : NoiseModel
        Used alone before any residual and blended in below ``min_samples``.
    n_vehicles : int, optional
        Fixed number ``k`` of vehicles, identified by row index. ``None``: the
        number is taken from the first update (index identity), or vehicles are
        identified by the ``keys`` passed to :meth:`update` and may come and go.
    forgetting : float, optional
        Forgetting factor ``lam`` in (0, 1]; the effective memory is
        ``1 / (1 - lam)`` steps. Default 0.99 unless ``window`` is given.
    window : int, optional
        Use the last ``window`` residuals instead of forgetting (exclusive with
        ``forgetting``).
    min_samples : int, default 20
        Effective residuals needed before the prior is dropped; must be reachable
        (``<= window`` or ``<= 1 / (1 - lam)``).
    predictor : {"constant_velocity", "constant_acceleration"}
        Residual predictor, as in :func:`fit_noise_model`.
    """

    def __init__(
        self,
        prior: NoiseModel,
        n_vehicles: int | None = None,
        *,
        forgetting: float | None = None,
        window: int | None = None,
        min_samples: int = 20,
        predictor: Predictor = "constant_velocity",
    ) -> None:
        instance("prior", prior, NoiseModel, "a NoiseModel")
        if n_vehicles is not None:
            n_vehicles = int_at_least("n_vehicles", n_vehicles, 0)
        if forgetting is not None and window is not None:
            raise InvalidArgumentError(
                "window", "give either forgetting or window, not both"
            )
        memory: float
        if window is not None:
            window = int_at_least("window", window, 2)
            self._window: int | None = window
            self._lam = 1.0
            memory = float(window)
        else:
            lam = 0.99
            if forgetting is not None:
                lam = real("forgetting", forgetting, low=0.0, high=1.0, low_open=True)
            self._window = None
            self._lam = lam
            memory = math.inf if lam == 1.0 else 1.0 / (1.0 - lam)
        min_samples = int_at_least("min_samples", min_samples, 2)
        if min_samples > memory + 1e-9:
            raise InvalidArgumentError(
                "min_samples",
                f"{min_samples} is never reached with effective memory {memory:g}",
            )
        self.prior = prior
        self.n_vehicles = None if n_vehicles is None else int(n_vehicles)
        self.min_samples = int(min_samples)
        self.predictor = _check_predictor(predictor)
        self._tracks: dict[Hashable, _Track] = {}
        self._order: list[Hashable] = []
        self._keyed: bool | None = None
        self.reset()

    @property
    def forgetting(self) -> float | None:
        """Forgetting factor, ``None`` when a window is used."""
        return None if self._window is not None else self._lam

    @property
    def window(self) -> int | None:
        """Window length, ``None`` when forgetting is used."""
        return self._window

    @property
    def keys(self) -> tuple[Hashable, ...]:
        """Vehicle identities of the rows of :meth:`means` / :meth:`covs`."""
        return tuple(self._order)

    def reset(self) -> None:
        """Forget every vehicle (call on ``env.reset()``)."""
        self._tracks = {}
        self._keyed = None
        self._order = (
            list(range(self.n_vehicles)) if self.n_vehicles is not None else []
        )

    def update(
        self,
        p_others: Any,
        v_others: Any,
        dt: float,
        keys: Sequence[Hashable] | None = None,
    ) -> None:
        """Consume one observation of the other vehicles.

        Parameters
        ----------
        p_others : array_like, shape (k, 2), [m]
            Positions now.
        v_others : array_like, shape (k, 2), [m/s]
            Velocities now.
        dt : float
            Time since the previous :meth:`update` [s], > 0 (the env step).
        keys : sequence of hashable, length k, optional
            Vehicle identities (keyed mode). A vehicle missing from an update
            keeps its statistics but its next residual starts afresh (its
            previous observation is dropped, because it is no longer ``dt`` old).

        Raises
        ------
        InvalidShapeError
            ``k`` differs from ``n_vehicles`` (or from the first update's ``k`` in
            index mode), or ``keys`` has the wrong length.
        InvalidArgumentError
            ``dt <= 0``, duplicate keys, or keys given in index mode (and vice versa).

        1. The observation checked: ``dt``, positions and velocities (k, 2).
        2. The vehicles' identities: :meth:`_identities`.
        3. Vehicles absent from this update lose their previous observation.
        4. Each observed vehicle's track takes the observation
           (:meth:`_Track.observe`).
        """
        dt = positive_scalar("dt", dt)
        p, v = _observation(p_others, v_others)
        order = self._identities(keys, p.shape[0])
        self._keyed = keys is not None
        present = set(order)
        for key, old in self._tracks.items():
            if key not in present:
                old.p_prev = old.v_prev = old.v_prev2 = None
        for i, key in enumerate(order):
            if key not in self._tracks:
                self._tracks[key] = _Track(self._window)
            self._tracks[key].observe(p[i], v[i], dt, self._lam, self.predictor)
        self._order = order

    def _identities(self, keys: Sequence[Hashable] | None, k: int) -> list[Hashable]:
        """The identities of the ``k`` observed vehicles: ``keys`` (keyed
        mode: ``k`` distinct hashables, no fixed ``n_vehicles``) or the row
        indices (index mode: ``k`` as fixed or as first seen); the mode may
        not change between resets."""
        keyed = keys is not None
        if self._keyed is not None and keyed != self._keyed:
            raise InvalidArgumentError(
                "keys", "give keys on every update or on none since the last reset"
            )
        if keys is None:
            want = self.n_vehicles
            if want is None and self._keyed is not None:
                want = len(self._order)
            if want is not None and k != want:
                raise InvalidShapeError(
                    "p_others", f"expected {want} vehicles, got {k}"
                )
            return list(range(k))
        if self.n_vehicles is not None:
            raise InvalidArgumentError("keys", "not allowed with a fixed n_vehicles")
        try:
            order = list(keys)
            distinct = len(set(order))
        except TypeError:
            raise InvalidArgumentError(
                "keys", f"expected a sequence of hashable keys, got {keys!r}"
            ) from None
        if len(order) != k:
            raise InvalidShapeError("keys", f"{len(order)} keys for {k} vehicles")
        if distinct != k:
            raise InvalidArgumentError("keys", "duplicate vehicle keys")
        return order

    def _blend(self, key: Hashable) -> tuple[FloatArray, FloatArray, float]:
        track = self._tracks.get(key)
        if track is None:
            return np.array(self.prior.mean), np.array(self.prior.cov), 0.0
        n = track.n_eff()
        mean, cov = track.stats()
        w_mean = min(1.0, n / self.min_samples)
        # Without at least two residuals there is no sample covariance yet.
        w_cov = w_mean if cov is not None else 0.0
        m = (1.0 - w_mean) * self.prior.mean + w_mean * mean
        c = (1.0 - w_cov) * self.prior.cov + (w_cov * cov if cov is not None else 0.0)
        return m, c, n

    def means(self) -> FloatArray:
        """Blended noise means, shape (k, 2) [m/s], rows in :attr:`keys` order."""
        out = np.zeros((len(self._order), 2))
        for i, key in enumerate(self._order):
            out[i] = self._blend(key)[0]
        return out

    def covs(self) -> FloatArray:
        """Blended noise covariances, shape (k, 2, 2) [m^2/s^2], :attr:`keys` order."""
        out = np.zeros((len(self._order), 2, 2))
        for i, key in enumerate(self._order):
            out[i] = self._blend(key)[1]
        return out

    def n_samples(self) -> FloatArray:
        """Effective residual counts, shape (k,), :attr:`keys` order."""
        return np.array([self._blend(key)[2] for key in self._order], dtype=np.float64)

    def models(self) -> list[NoiseModel]:
        """The blended estimates as :class:`NoiseModel` objects, :attr:`keys` order."""
        out = []
        for key in self._order:
            m, c, n = self._blend(key)
            out.append(NoiseModel(mean=m, cov=c, n_samples=round(n)))
        return out


def _observation(p_others: Any, v_others: Any) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities of one update as finite (k, 2) arrays."""
    p = as_finite_array("p_others", p_others)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InvalidShapeError("p_others", f"expected shape (k, 2), got {p.shape}")
    v = as_finite_array("v_others", v_others)
    check_shape("v_others", v, p.shape)
    return p, v
