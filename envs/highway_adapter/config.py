"""The adapter's parameters (:class:`HighwayAdapterConfig`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import positive_scalar

from .._config import ConfigMixin
from ..noise_presets import resolve_noise

__all__ = ["HighwayAdapterConfig"]


@dataclass(frozen=True)
class HighwayAdapterConfig(ConfigMixin):
    """Parameters of :class:`envs.highway_adapter.HighwayEnvAdapter` (validated;
    frozen; a misspelt keyword raises :class:`pcbf_filter.UnknownKeyError`).

    Parameters
    ----------
    sensor_range : float, default 80.0
        Other vehicles whose centre is within this distance of the ego's [m]
        are in the safety state (highway-env's ``road.close_vehicles_to``);
        their number varies from step to step.
    cost_clearance : float, default 1.5
        ``info["cost"]`` is 1 while another vehicle's rectangle is closer than
        this to the ego's [m] (the footprint clearance, 0 when they touch).
        Below the 2 m between two vehicles driving side by side in adjacent
        4 m lanes, so traffic that keeps its lane beside the ego costs
        nothing; a 1.5 m bumper gap in the ego's lane does.
    accel_spread : float, default 1.5
        ``safety_state().accel_spread`` [m/s^2]: how much harder than they
        report the IDM drivers may accelerate in the next seconds.
    host_noise : NoiseModel, str, float or None, default None
        The velocity noise ``safety_state()`` reports for every other vehicle
        (:func:`envs.noise_presets.resolve_noise`); ``None``: none
        (highway-env's vehicles move exactly as their model says).
    path_time : float, default 11.0
        The ego's path covers what it can drive in this long [s] at up to its
        speed cap (the look-ahead's 6 s horizon, its 4 s tail and a step).
    """

    sensor_range: float = 80.0
    cost_clearance: float = 1.5
    accel_spread: float = 1.5
    host_noise: Any = None
    path_time: float = 11.0

    def __post_init__(self) -> None:
        self._each(positive_scalar, ("sensor_range", "path_time"))
        self._each(positive_scalar, ("cost_clearance", "accel_spread"), allow_zero=True)
        noise = resolve_noise(self.host_noise, NoiseModel.isotropic(0.0))
        self._put("host_noise", noise)
