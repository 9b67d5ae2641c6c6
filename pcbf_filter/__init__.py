"""Chance-constrained CBF-QP safety filter (SAPO-RM, Udatha et al.).

numpy / scipy / osqp only: this package imports neither gymnasium nor torch.

Main entry points
-----------------
pairwise_constraints
    Probabilistic CBF rows ``A u <= b`` (paper Eq. 3).
CBFQP
    The QP of paper App. A Eq. 5, solved with OSQP or an exact batched solver.
SafetyState, FilterConfig, constraints_from_state
    The interface environments expose and the one place rows are built from it.
"""

from .constraints import noise_quantile, pairwise_constraints, rows_per_vehicle
from .errors import (
    InfeasibleSafetyError,
    InvalidArgumentError,
    InvalidShapeError,
    NonFiniteError,
    PCBFError,
)
from .qp import CBFQP, BatchFilterResult, FilterResult, FilterStatus
from .state import (
    FilterConfig,
    SafetyState,
    constraints_from_state,
    constraints_from_states,
)

__all__ = [
    "CBFQP",
    "BatchFilterResult",
    "FilterConfig",
    "FilterResult",
    "FilterStatus",
    "InfeasibleSafetyError",
    "InvalidArgumentError",
    "InvalidShapeError",
    "NonFiniteError",
    "PCBFError",
    "SafetyState",
    "constraints_from_state",
    "constraints_from_states",
    "noise_quantile",
    "pairwise_constraints",
    "rows_per_vehicle",
]

__version__ = "0.1.0"
