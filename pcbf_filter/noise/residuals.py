"""Residual velocities of recorded trajectories under a predictor (see
:mod:`pcbf_filter.noise`).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from ..errors import InvalidArgumentError, InvalidShapeError, NonFiniteError
from ..validation import (
    FloatArray,
    as_finite_array,
    choice,
    instance,
    positive_scalar,
)

__all__ = ["PREDICTORS", "Predictor", "noise_residuals", "predicted_velocity"]


Predictor = Literal["constant_velocity", "constant_acceleration"]
PREDICTORS: tuple[str, ...] = ("constant_velocity", "constant_acceleration")


def predicted_velocity(v_now: FloatArray, v_before: FloatArray) -> FloatArray:
    """The constant-acceleration predictor ``v_now + (v_now - v_before) / 2``:
    the mean velocity over the next step if the last velocity change repeats
    (elementwise; one definition for the batch residuals and the online
    estimator)."""
    return v_now + 0.5 * (v_now - v_before)


def _check_predictor(predictor: str) -> str:
    """``predictor`` if it is one of :data:`PREDICTORS`, else raise naming it."""
    return str(choice("predictor", predictor, PREDICTORS))


def _trajectories(name: str, value: Any) -> list[FloatArray]:
    """Accept one (T, 2) array, an (N, T, 2) array or a sequence of (T_i, 2) arrays."""
    instance(name, value, (np.ndarray, list, tuple), "a (T, 2) array or a list of them")
    if isinstance(value, np.ndarray):
        items: list[Any] = [value] if value.ndim != 3 else list(value)
    else:
        if len(value) == 0:
            raise InvalidArgumentError(name, "no trajectories given")
        first = np.asarray(value[0], dtype=object)
        # A list of rows [[x, y], ...] is one trajectory; a list of arrays is many.
        items = list(value) if first.ndim == 2 else [value]
    out: list[FloatArray] = []
    for i, item in enumerate(items):
        label = name if len(items) == 1 else f"{name}[{i}]"
        try:
            arr = np.asarray(item, dtype=np.float64)
        except (TypeError, ValueError):
            # The same conversion raises there, naming the argument (the rows'
            # finiteness is checked below, naming the first bad row).
            arr = as_finite_array(label, item)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InvalidShapeError(label, f"expected shape (T, 2), got {arr.shape}")
        bad = ~np.all(np.isfinite(arr), axis=1)
        if np.any(bad):
            rows = np.flatnonzero(bad)
            raise NonFiniteError(
                label,
                f"{rows.size} row(s) contain NaN or infinity (first: row {rows[0]})",
            )
        out.append(arr)
    return out


def _paired(
    positions: Any, velocities: Any
) -> tuple[list[FloatArray], list[FloatArray]]:
    ps = _trajectories("positions", positions)
    vs = _trajectories("velocities", velocities)
    if len(ps) != len(vs):
        raise InvalidShapeError(
            "velocities", f"{len(vs)} trajectories for {len(ps)} position trajectories"
        )
    for i, (p, v) in enumerate(zip(ps, vs, strict=True)):
        if p.shape != v.shape:
            label = "velocities" if len(ps) == 1 else f"velocities[{i}]"
            raise InvalidShapeError(label, f"shape {v.shape} != positions' {p.shape}")
    return ps, vs


def _residuals_one(
    p: FloatArray, v: FloatArray, dt: float, predictor: str
) -> tuple[FloatArray, FloatArray]:
    """Residual velocities of one trajectory and the step index ``t`` of each."""
    steps = (p[1:] - p[:-1]) / dt  # mean velocity over each step
    if predictor == "constant_velocity":
        return steps - v[:-1], np.arange(p.shape[0] - 1)
    if p.shape[0] < 3:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    v_pred = predicted_velocity(v[1:-1], v[:-2])
    return steps[1:] - v_pred, np.arange(1, p.shape[0] - 1)


def _all_residuals(
    positions: Any, velocities: Any, dt: float, predictor: str
) -> tuple[list[FloatArray], list[FloatArray]]:
    dt = positive_scalar("dt", dt)
    _check_predictor(predictor)
    ps, vs = _paired(positions, velocities)
    res, idx = [], []
    for p, v in zip(ps, vs, strict=True):
        r, t = _residuals_one(p, v, dt, predictor)
        res.append(r)
        idx.append(t)
    return res, idx


def noise_residuals(
    positions: Any,
    velocities: Any,
    dt: float,
    predictor: Predictor = "constant_velocity",
) -> FloatArray:
    """Residual velocities ``eps_t`` of one or several trajectories.

    Parameters
    ----------
    positions : array_like, shape (T, 2), or a sequence of (T_i, 2) arrays, [m]
        Positions sampled every ``dt``; one array per vehicle.
    velocities : same structure as ``positions``, [m/s]
        Velocities at the same samples.
    dt : float
        Sampling interval [s], > 0.
    predictor : {"constant_velocity", "constant_acceleration"}
        See the module docstring.

    Returns
    -------
    ndarray, shape (n, 2), [m/s]
        All residuals, trajectories concatenated in order. A trajectory shorter
        than the predictor needs (2 rows, resp. 3) contributes none.

    Raises
    ------
    InvalidArgumentError, InvalidShapeError, NonFiniteError
        For ``dt <= 0``, an unknown predictor, mismatched shapes or NaN rows.
    """
    res, _ = _all_residuals(positions, velocities, dt, predictor)
    return np.concatenate(res, axis=0) if res else np.zeros((0, 2))
