"""Argument checks shared by the public functions (internal)."""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import (
    InvalidArgumentError,
    InvalidShapeError,
    NonFiniteError,
    UnknownKeyError,
)

FloatArray = NDArray[np.float64]


def as_finite_array(name: str, value: Any) -> FloatArray:
    """Convert ``value`` to a float64 array, rejecting NaN/inf and non-numbers."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(name, f"not a numeric array ({exc})") from None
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
    """Return ``value`` as a float, requiring it finite and > 0 (or >= 0)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InvalidArgumentError(name, f"expected a number, got {value!r}") from None
    if not np.isfinite(x):
        raise NonFiniteError(name, f"must be finite, got {x}")
    if x < 0 or (x == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidArgumentError(name, f"must be {bound}, got {x}")
    return x


def int_at_least(name: str, value: Any, minimum: int) -> int:
    """Return ``value`` as an int, requiring an integral number ``>= minimum``."""
    ok = not isinstance(value, bool)
    try:
        out = int(value)
        ok = ok and out == value
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or out < minimum:
        raise InvalidArgumentError(name, f"must be an int >= {minimum}, got {value!r}")
    return out


def check_eta(value: Any) -> float:
    """Return the confidence level ``eta``, required in the open interval (0.5, 1)."""
    try:
        eta = float(value)
    except (TypeError, ValueError):
        raise InvalidArgumentError("eta", f"expected a number, got {value!r}") from None
    if not (0.5 < eta < 1.0):
        raise InvalidArgumentError("eta", f"must lie in (0.5, 1), got {eta}")
    return eta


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
