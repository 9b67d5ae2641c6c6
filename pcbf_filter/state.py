"""The safety interface between environments and the filter.

An environment that wants to be filtered exposes ``env.unwrapped.safety_state()``
returning a :class:`SafetyState` (:mod:`pcbf_filter.safety_state`); the filter's
parameters are a :class:`FilterConfig` (:mod:`pcbf_filter.config`). This module
puts the two together: :func:`constraints_from_state` and
:func:`constraints_from_states` are the one place rows are built from states,
for the filter, the gym wrapper, the VecEnv filter and SAPORM alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from .config import FilterConfig
from .constraints import rows_per_vehicle
from .errors import InvalidArgumentError
from .rows import rows_unchecked
from .safety_state import SafetyState
from .validation import FloatArray, instance

__all__ = [
    "FilterConfig",
    "SafetyState",
    "constraints_from_state",
    "constraints_from_states",
]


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
    arrays = (
        state.p_ego,
        state.v_ego,
        state.p_others,
        state.v_others,
        state.mean_ego,
        state.cov_ego,
        cast(FloatArray, state.mean_others),  # set to arrays in __post_init__
        cast(FloatArray, state.cov_others),
    )
    c = config
    gains = (c.r_safe, c.gain, c.alpha2, c.quantile, c.dt)
    M, u0, ao = state.action_matrix, state.action_offset, state.accel_others
    return rows_unchecked(arrays, gains, c.order, c.mode, M, u0, cast(FloatArray, ao))


def constraints_from_states(
    states: Sequence[SafetyState], config: FilterConfig
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Batched rows for ``N`` states in one vectorized call.

    States may see different numbers of other vehicles; the batch is padded to the
    largest ``k`` with inactive rows (``0 a <= 1``) and a mask says which rows are
    real. All states must share ``n_a``.

    1. The states are checked (:func:`_check_states`).
    2. Their others' fields are stacked, padded to the largest ``k``
       (:func:`_stacked_others`), the ego's fields stacked.
    3. The rows of the batch: :func:`pcbf_filter.rows.rows_unchecked`.
    4. Padding rows become ``0 a <= 1``.

    Returns
    -------
    A : ndarray, shape (N, rows, n_a)
    b : ndarray, shape (N, rows)
    valid : ndarray of bool, shape (N, rows)
        ``False`` on padding rows.
    """
    _check_states(states)
    ks = [s.n_others for s in states]
    (p_o, v_o, m_o, c_o, a_o), present = _stacked_others(states, ks)
    arrays = (
        _stack([s.p_ego for s in states]),
        _stack([s.v_ego for s in states]),
        p_o,
        v_o,
        _stack([s.mean_ego for s in states]),
        _stack([s.cov_ego for s in states]),
        m_o,
        c_o,
    )
    M = _stack([s.action_matrix for s in states])
    u0 = _stack([s.action_offset for s in states])
    c = config
    gains = (c.r_safe, c.gain, c.alpha2, c.quantile, c.dt)
    A, b = rows_unchecked(arrays, gains, c.order, c.mode, M, u0, a_o)
    valid = np.tile(present, (1, rows_per_vehicle(config.mode)))
    if min(ks) < max(ks):
        A[~valid] = 0.0
        b[~valid] = 1.0
    return A, b, valid


def _check_states(states: Sequence[SafetyState]) -> None:
    """Raise unless ``states`` holds at least one :class:`SafetyState`, all of
    one action dimension."""
    if len(states) == 0:
        raise InvalidArgumentError("states", "needs at least one SafetyState")
    for s in states:
        instance("states", s, SafetyState, "SafetyState entries")
    n_a = states[0].n_actions
    if any(s.n_actions != n_a for s in states):
        raise InvalidArgumentError(
            "states", "all states must share the action dimension"
        )


def _stacked_others(
    states: Sequence[SafetyState], ks: list[int]
) -> tuple[tuple[FloatArray, ...], NDArray[np.bool_]]:
    """The others' positions, velocities, noise means, covariances and
    accelerations of ``N`` states, stacked to (N, k_max, ...), and which of
    the ``k_max`` vehicles each state has (the rest: padding)."""
    n, k_max = len(states), max(ks)
    if min(ks) == k_max:  # the usual case: one stack per field, no padding
        stacked = (
            _stack([s.p_others for s in states]),
            _stack([s.v_others for s in states]),
            _stack([s.mean_others for s in states]),
            _stack([s.cov_others for s in states]),
            _stack([s.accel_others for s in states]),
        )
        return stacked, np.ones((n, k_max), dtype=bool)
    p_o = np.empty((n, k_max, 2))
    v_o = np.zeros((n, k_max, 2))
    m_o = np.zeros((n, k_max, 2))
    c_o = np.zeros((n, k_max, 2, 2))
    a_o = np.zeros((n, k_max, 2))
    present = np.zeros((n, k_max), dtype=bool)
    for i, s in enumerate(states):
        k = s.n_others
        # Padding vehicles sit far away; their rows are overwritten.
        p_o[i] = s.p_ego + 1e4
        p_o[i, :k] = s.p_others
        v_o[i, :k] = s.v_others
        m_o[i, :k] = s.mean_others
        c_o[i, :k] = s.cov_others
        a_o[i, :k] = s.accel_others
        present[i, :k] = True
    return (p_o, v_o, m_o, c_o, a_o), present


def _stack(arrays: list[Any]) -> FloatArray:
    """Stack equal-shape float arrays (``np.array`` on a list is a few times
    faster than ``np.stack`` for the small arrays of a state)."""
    return np.array(arrays, dtype=np.float64)
