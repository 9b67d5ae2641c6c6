"""Validation helpers shared by the envs' frozen config dataclasses."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import check_config_keys

from .noise_presets import resolve_noise

__all__ = [
    "ConfigMixin",
    "check_keys",
    "finite",
    "make_config",
    "pair",
    "positive",
    "vehicle_noises",
]

C = TypeVar("C")

#: Default host velocity noise [m/s] when ``host_noise=None``.
DEFAULT_HOST_SIGMA = 0.25
#: Default ego velocity noise [m/s] when ``ego_noise=None``.
DEFAULT_EGO_SIGMA = 0.05


def finite(name: str, value: Any) -> float:
    """``value`` as a finite float; a non-number raises ``TypeError``."""
    if isinstance(value, bool):
        raise TypeError(f"{name}: expected a number, got bool")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(
            f"{name}: expected a number, got {type(value).__name__}"
        ) from None
    if not math.isfinite(v):
        raise InvalidArgumentError(name, f"must be finite, got {value!r}")
    return v


def positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """``value`` as a finite float ``> 0`` (``>= 0`` with ``allow_zero``)."""
    v = finite(name, value)
    if v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidArgumentError(name, f"must be finite and {bound}, got {value!r}")
    return v


def pair(name: str, value: Any, low: float | None = 0.0) -> tuple[float, float]:
    """A finite pair ``(a, b)`` with ``a <= b`` and, unless ``low`` is None,
    ``a >= low``."""
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a pair (low, high), got {value!r}") from None
    if (
        not (math.isfinite(a) and math.isfinite(b))
        or a > b
        or (low is not None and a < low)
    ):
        raise InvalidArgumentError(
            name, f"must be a finite pair low <= high with low >= {low}, got {value!r}"
        )
    return (a, b)


def check_keys(config_cls: type, changes: dict[str, Any]) -> None:
    """Raise :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``) naming the
    first key that is not a ``config_cls`` field."""
    check_config_keys(config_cls, changes)


class ConfigMixin:
    """A validated ``replace`` and ``_put`` (for normalising fields in
    ``__post_init__``) for the envs' frozen configs."""

    def _put(self, name: str, value: Any) -> None:
        """Set a field of the frozen instance (only from ``__post_init__``)."""
        object.__setattr__(self, name, value)

    def replace(self: C, **changes: Any) -> C:
        """A validated copy with ``changes``; an unknown key raises ``TypeError``."""
        check_keys(type(self), changes)
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def make_config(config_cls: type[C], config: Any, overrides: dict[str, Any]) -> C:
    """An env's config from ``config=`` and/or keyword overrides.

    Keywords override the given config's fields; a misspelt keyword raises
    ``TypeError`` naming it; a ``config`` of the wrong type raises ``TypeError``.
    """
    check_keys(config_cls, overrides)
    if config is None:
        return config_cls(**overrides)
    if not isinstance(config, config_cls):
        raise TypeError(
            f"config: expected a {config_cls.__name__}, got {type(config).__name__}"
        )
    return dataclasses.replace(config, **overrides) if overrides else config


def vehicle_noises(host_noise: Any, ego_noise: Any) -> tuple[NoiseModel, NoiseModel]:
    """Resolve the ``host_noise`` / ``ego_noise`` config fields (see
    :func:`envs.noise_presets.resolve_noise`); presets describe human drivers, so
    the ego takes only a model, a sigma or ``None``."""
    host = resolve_noise(host_noise, NoiseModel.isotropic(DEFAULT_HOST_SIGMA))
    if isinstance(ego_noise, str):
        raise TypeError("ego_noise: expected a NoiseModel, a sigma or None, got a str")
    ego = resolve_noise(ego_noise, NoiseModel.isotropic(DEFAULT_EGO_SIGMA))
    return host, ego
