"""Argument checks of ``pcbf_filter``, ``envs`` and ``sb3_ext``: the one helper.

Every public function, config dataclass and algorithm of the project checks
its arguments through these, so a bad argument always ends in one error
family, :class:`~pcbf_filter.errors.InvalidArgumentError` (a ``ValueError``)
naming the argument: :class:`~pcbf_filter.errors.InvalidTypeError` (also a
``TypeError``) for a wrong type, :class:`~pcbf_filter.errors.NonFiniteError`
for NaN or infinity, :class:`~pcbf_filter.errors.InvalidShapeError` for an
array of the wrong shape, :class:`~pcbf_filter.errors.UnknownKeyError` for a
misspelt config key.

Scalars: :func:`real` (with optional bounds), :func:`integer`, :func:`flag`,
:func:`choice`, :func:`real_pair`, :func:`instance`; arrays:
:func:`as_finite_array`, :func:`check_shape`, :func:`check_covariance`;
config keys: :func:`check_config_keys`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import (
    InvalidArgumentError,
    InvalidShapeError,
    InvalidTypeError,
    NonFiniteError,
    UnknownKeyError,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "FloatArray",
    "as_finite_array",
    "check_config_keys",
    "check_covariance",
    "check_eta",
    "check_shape",
    "choice",
    "flag",
    "instance",
    "int_at_least",
    "integer",
    "positive_scalar",
    "real",
    "real_pair",
]


def _type_name(value: Any) -> str:
    return "None" if value is None else type(value).__name__


def _bound_text(
    low: float | None, high: float | None, lo_open: bool, hi_open: bool
) -> str:
    if low is not None and high is not None:
        return f"lie in {'(' if lo_open else '['}{low}, {high}{')' if hi_open else ']'}"
    if low is not None:
        return f"be {'>' if lo_open else '>='} {low}"
    return f"be {'<' if hi_open else '<='} {high}"


def real(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    allow_inf: bool = False,
) -> float:
    """``value`` as a float, checked.

    1. Its type is a real number (Python or numpy; a 0-d numeric array too),
       not ``bool``, ``str``, ``complex`` or ``None``: else
       :class:`InvalidTypeError`.
    2. It is finite (``+-inf`` allowed with ``allow_inf``; NaN never): else
       :class:`NonFiniteError`.
    3. It lies within ``[low, high]`` (either end open with ``low_open`` /
       ``high_open``; ``None``: unbounded): else :class:`InvalidArgumentError`.
    """
    if type(value) is float:  # the common case, without the ABC check below
        x = value
    else:
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value.item()
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise InvalidTypeError(
                name, f"expected a real number, got {_type_name(value)}"
            )
        x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise NonFiniteError(name, f"must be finite, got {x}")
    if (low is not None and (x < low or (low_open and x == low))) or (
        high is not None and (x > high or (high_open and x == high))
    ):
        raise InvalidArgumentError(
            name, f"must {_bound_text(low, high, low_open, high_open)}, got {value!r}"
        )
    return x


def integer(
    name: str, value: Any, *, low: int | None = None, high: int | None = None
) -> int:
    """``value`` as an int: an integral type (Python or numpy, not ``bool``;
    else :class:`InvalidTypeError`) within ``[low, high]`` (else
    :class:`InvalidArgumentError`)."""
    if type(value) is int:  # the common case, without the ABC check below
        out = value
    else:
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value.item()
        if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, numbers.Integral
        ):
            raise InvalidTypeError(name, f"expected an int, got {_type_name(value)}")
        out = int(value)
    if (low is not None and out < low) or (high is not None and out > high):
        raise InvalidArgumentError(
            name, f"must {_bound_text(low, high, False, False)}, got {out}"
        )
    return out


def flag(name: str, value: Any) -> bool:
    """``value`` as a bool: ``bool`` or ``numpy.bool_`` only (``0``, ``"no"``
    and the like raise :class:`InvalidTypeError`)."""
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidTypeError(name, f"expected a bool, got {_type_name(value)}")
    return bool(value)


def choice(name: str, value: Any, choices: Sequence[Any]) -> Any:
    """``value`` if it is one of ``choices`` (compared with ``==``, a string
    never matching a number), else :class:`InvalidArgumentError` listing them."""
    for option in choices:
        if type(value) is type(option) and value == option:
            return value
    listed = ", ".join(repr(c) for c in choices)
    raise InvalidArgumentError(name, f"must be one of {listed}, got {value!r}")


def instance(name: str, value: Any, cls: type | tuple[type, ...], what: str) -> Any:
    """``value`` if it is an instance of ``cls``, else :class:`InvalidTypeError`
    saying it expected ``what`` (e.g. ``"a FilterConfig or None"``)."""
    if not isinstance(value, cls):
        raise InvalidTypeError(name, f"expected {what}, got {_type_name(value)}")
    return value


def real_pair(
    name: str, value: Any, *, low: float | None = None
) -> tuple[float, float]:
    """A finite ordered pair ``(a, b)``, ``a <= b`` and (unless ``low`` is None)
    ``a >= low``: a non-pair raises :class:`InvalidTypeError`, bad values
    :class:`InvalidArgumentError`."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise InvalidTypeError(name, f"expected a pair (low, high), got {value!r}")
    if len(value) != 2:
        raise InvalidTypeError(name, f"expected a pair (low, high), got {value!r}")
    a, b = (real(f"{name}[{i}]", v) for i, v in enumerate(value))
    if a > b or (low is not None and a < low):
        floor = "" if low is None else f" and low >= {low}"
        raise InvalidArgumentError(
            name, f"must be a pair low <= high{floor}, got {value!r}"
        )
    return (a, b)


def as_finite_array(name: str, value: Any) -> FloatArray:
    """Convert ``value`` to a float64 array, rejecting NaN/inf and non-numbers.

    Real numbers only: strings, booleans, complex, object arrays and ``None``
    raise :class:`InvalidTypeError` (a numeric string would otherwise be
    parsed, a complex number lose its imaginary part)."""
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        arr = np.asarray(value, dtype=np.float64)
    else:
        try:
            raw = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(name, f"not a numeric array ({exc})") from None
        if raw.dtype.kind not in "iuf":
            what = "None" if value is None else f"an array of {raw.dtype}"
            raise InvalidTypeError(name, f"expected real numbers, got {what}")
        arr = raw.astype(np.float64, copy=False)
    # These run on every filter call: a few entries are checked as floats, more
    # through their sum (finite only if every entry is; an overflowing sum
    # falls back to the elementwise check) -- both avoid numpy temporaries.
    if arr.size <= 16:
        finite = all(map(math.isfinite, arr.ravel().tolist()))
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            total = arr.sum()
        finite = math.isfinite(total) or bool(np.isfinite(arr).all())
    if not finite:
        raise NonFiniteError(name, "contains NaN or infinity")
    return arr


def check_shape(name: str, arr: FloatArray, shape: tuple[int | None, ...]) -> None:
    """Raise :class:`InvalidShapeError` unless ``arr`` matches ``shape``.

    ``None`` in ``shape`` matches any length on that axis.
    """
    have = arr.shape
    if len(have) == len(shape):
        for got, want in zip(have, shape, strict=True):
            if want is not None and got != want:
                break
        else:
            return
    pretty = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    raise InvalidShapeError(name, f"expected shape {pretty}, got {have}")


def positive_scalar(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """:func:`real` ``> 0`` (``>= 0`` with ``allow_zero``)."""
    return real(name, value, low=0.0, low_open=not allow_zero)


def int_at_least(name: str, value: Any, minimum: int) -> int:
    """:func:`integer` ``>= minimum``."""
    return integer(name, value, low=minimum)


def check_eta(value: Any) -> float:
    """The confidence level ``eta``: :func:`real` in the open interval (0.5, 1)."""
    return real("eta", value, low=0.5, high=1.0, low_open=True, high_open=True)


def check_covariance(name: str, cov: FloatArray, *, atol: float = 1e-9) -> None:
    """Require each trailing (2, 2) block of ``cov`` symmetric positive semidefinite.

    Closed form for 2 x 2 blocks (this runs every env step): symmetric, and
    both diagonal entries and the determinant non-negative, to a tolerance
    scaled by the block's magnitude. The determinant is taken of the block
    divided by that magnitude, so entries beyond ~1e154 (whose products
    overflow) get the same verdict as any other, on both paths.
    """
    if cov.shape[-2:] != (2, 2):
        raise InvalidArgumentError(name, f"expected (2, 2) blocks, got {cov.shape}")
    if cov.size == 0:
        return
    blocks = cov.reshape(-1, 4)
    if blocks.shape[0] <= 8:
        # A few blocks (one env step): plain floats beat a dozen numpy calls.
        for c00, c01, c10, c11 in blocks.tolist():
            scale = max(abs(c00), abs(c11), 1.0)
            if abs(c01 - c10) > atol * scale + 1e-7 * abs(c01):
                raise InvalidArgumentError(name, "covariance must be symmetric")
            d00, d11 = c00 / scale, c11 / scale
            if (
                d00 < -atol
                or d11 < -atol
                or d00 * d11 - (c01 / scale) * (c10 / scale) < -atol
            ):
                raise InvalidArgumentError(
                    name, "covariance must be positive semidefinite"
                )
        return
    a, o, t, d = blocks[:, 0], blocks[:, 1], blocks[:, 2], blocks[:, 3]
    big = np.maximum(np.maximum(np.abs(a), np.abs(d)), 1.0)
    # Entries near the float limit: a difference may overflow to inf, which
    # then fails the check as it should.
    with np.errstate(over="ignore"):
        if (np.abs(o - t) > atol * big + 1e-7 * np.abs(o)).any():
            raise InvalidArgumentError(name, "covariance must be symmetric")
        a, o, t, d = a / big, o / big, t / big, d / big
        det = a * d - o * t
    if ((a < -atol) | (d < -atol) | (det < -atol)).any():
        raise InvalidArgumentError(name, "covariance must be positive semidefinite")


def check_config_keys(
    config_cls: type,
    keys: Iterable[str],
    *,
    extra: Iterable[str] = (),
    label: str | None = None,
) -> None:
    """Raise :class:`UnknownKeyError` naming the first (sorted) unknown key.

    The project's one key check for config dataclasses: ``keys`` must be
    ``__init__`` fields of ``config_cls`` (a dataclass; any other class: the
    keywords of its constructor) or in ``extra``. ``label`` names the mapping
    in the message (default: the class's name).
    """
    if dataclasses.is_dataclass(config_cls):
        valid = [f.name for f in dataclasses.fields(config_cls) if f.init]
    else:
        valid = list(inspect.signature(config_cls).parameters)
    valid.extend(k for k in extra if k not in valid)
    unknown = sorted(set(keys) - set(valid))
    if unknown:
        name = label or config_cls.__name__
        raise UnknownKeyError(
            unknown[0], f"unknown {name} key; valid keys: {', '.join(valid)}"
        )
