"""The envs' config mechanism: frozen dataclasses built from ``config=`` and keywords.

``gym.make(id, key=...)`` and ``Env(config=..., key=...)`` go through
:func:`make_config`; a misspelt key raises :class:`pcbf_filter.UnknownKeyError`.
Field values are checked in each config's ``__post_init__`` with the helpers of
:mod:`pcbf_filter.validation` (:meth:`ConfigMixin._each` applies one to many
fields).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from pcbf_filter.errors import InvalidArgumentError, InvalidTypeError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import check_config_keys, instance, real

from .noise_presets import resolve_noise

__all__ = ["ConfigMixin", "make_config", "real_sequence", "vehicle_noises"]

C = TypeVar("C")

#: Default host velocity noise [m/s] when ``host_noise=None``.
DEFAULT_HOST_SIGMA = 0.25
#: Default ego velocity noise [m/s] when ``ego_noise=None``.
DEFAULT_EGO_SIGMA = 0.05


class ConfigMixin:
    """A validated ``replace``, and ``_put`` / ``_each`` for normalising fields
    in ``__post_init__``, for the envs' frozen configs."""

    def _put(self, name: str, value: Any) -> None:
        """Set a field of the frozen instance (only from ``__post_init__``)."""
        object.__setattr__(self, name, value)

    def _each(
        self, check: Callable[..., Any], names: Iterable[str], **options: Any
    ) -> None:
        """Replace each field in ``names`` by ``check(name, value, **options)``
        (a :mod:`pcbf_filter.validation` helper: it raises naming the field)."""
        for name in names:
            self._put(name, check(name, getattr(self, name), **options))

    def replace(self: C, **changes: Any) -> C:
        """A validated copy with ``changes``; an unknown key raises
        :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``)."""
        check_config_keys(type(self), changes)
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def make_config(config_cls: type[C], config: Any, overrides: dict[str, Any]) -> C:
    """An env's config from ``config=`` and/or keyword overrides.

    Keywords override the given config's fields; a misspelt keyword raises
    :class:`pcbf_filter.UnknownKeyError` naming it; a ``config`` of the wrong
    type raises :class:`pcbf_filter.errors.InvalidTypeError`.
    """
    check_config_keys(config_cls, overrides)
    if config is None:
        return config_cls(**overrides)
    instance("config", config, config_cls, f"a {config_cls.__name__}")
    return dataclasses.replace(config, **overrides) if overrides else config


def real_sequence(
    name: str, value: Any, length: int, **bounds: Any
) -> tuple[float, ...]:
    """``value`` as a tuple of ``length`` floats, each checked by
    :func:`pcbf_filter.validation.real` with ``bounds`` (``low=``, ``high=``)
    and named ``name[i]``; a non-sequence raises ``InvalidTypeError``, a wrong
    length ``InvalidArgumentError``."""
    if isinstance(value, (str, bytes)):
        raise InvalidTypeError(name, f"expected {length} numbers, got {value!r}")
    items = tuple(instance(name, value, Iterable, f"{length} numbers"))
    if len(items) != length:
        raise InvalidArgumentError(name, f"expected {length} numbers, got {value!r}")
    return tuple(real(f"{name}[{i}]", v, **bounds) for i, v in enumerate(items))


def vehicle_noises(host_noise: Any, ego_noise: Any) -> tuple[NoiseModel, NoiseModel]:
    """Resolve the ``host_noise`` / ``ego_noise`` config fields (see
    :func:`envs.noise_presets.resolve_noise`); presets describe human drivers, so
    the ego takes only a model, a sigma or ``None``."""
    host = resolve_noise(host_noise, NoiseModel.isotropic(DEFAULT_HOST_SIGMA))
    if isinstance(ego_noise, str):
        raise InvalidTypeError(
            "ego_noise", "expected a NoiseModel, a sigma or None, got a str"
        )
    ego = resolve_noise(ego_noise, NoiseModel.isotropic(DEFAULT_EGO_SIGMA))
    return host, ego
