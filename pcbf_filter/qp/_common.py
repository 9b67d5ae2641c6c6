"""Constants and checks shared by the QP's backends."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError
from ..validation import FloatArray

EXACT_MAX_ROWS = 6
"""Largest row count the exact backend accepts (its infeasible-case enumeration
grows like 2^rows)."""

Backend = Literal["auto", "osqp", "exact"]
BoolArray = NDArray[np.bool_]
Box = tuple[FloatArray, FloatArray, float]
"""``(lo, hi, tol)``: the action bounds, shape (n,), and the feasibility
tolerance [action units] of a QP."""

# Feasibility tolerance on unit-normalised rows (i.e. in action units), relative
# to the box scale ``max(1, |a_min|, |a_max|)``: the answer lies in the box, so
# that is the size of the numbers whose round-off the tolerance must absorb.
_FEAS_REL = 1e-9
# Tolerance of the checks of OSQP's answers (its eps_abs), relative to the box
# scale as well.
_OSQP_REL = 1e-6
# Nominal actions and bounds beyond this magnitude [action units] are rejected:
# OSQP takes 1e30 for infinity, and squares of such numbers must not overflow.
_MAGNITUDE_MAX = 1e20
# Unit rows' right-hand sides are clipped to +-this: beyond the box and the
# nominal by orders of magnitude, a row never binds (or is hopeless either
# way), while its square would overflow the relaxed objective.
_RHS_MAX = 1e25
# Rows with |A_i| below this (relative to 1) are treated as action-independent.
_ZERO_ROW = 1e-12
_INTERVENTION_TOL = 1e-9


def _check_magnitude(name: str, arr: FloatArray) -> None:
    """Reject entries beyond :data:`_MAGNITUDE_MAX`."""
    if arr.size and float(np.max(np.abs(arr))) > _MAGNITUDE_MAX:
        raise InvalidArgumentError(
            name,
            f"entries up to {float(np.max(np.abs(arr))):.3g} exceed "
            f"{_MAGNITUDE_MAX:g} [action units]",
        )
