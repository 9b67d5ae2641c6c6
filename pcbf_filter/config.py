"""The filter's parameters: :class:`FilterConfig` (paper symbols).

Import it from :mod:`pcbf_filter` or :mod:`pcbf_filter.state`.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Literal

from scipy.special import ndtri

from .constraints import Mode, NoiseForm, check_order, noise_quantile, rows_per_vehicle
from .errors import InvalidArgumentError
from .validation import check_config_keys, check_eta, choice, positive_scalar

__all__ = ["FilterConfig", "Lookahead"]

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
        acceleration, the ego's path-following error).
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
        choice("lookahead", self.lookahead, _LOOKAHEADS)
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
