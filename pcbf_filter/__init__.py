"""Chance-constrained CBF-QP safety filter (SAPO-RM, Udatha et al.).

numpy / scipy / osqp only: this package imports neither gymnasium nor torch.

Main entry points
-----------------
pairwise_constraints
    Probabilistic CBF rows ``A u <= b`` (paper Eq. 3).
CBFQP
    The QP of paper App. A Eq. 5, solved with OSQP or an exact batched solver.
SafetyFilter
    Rows, QP and the look-ahead backup check put together (what wrappers call).
SafetyState, FilterConfig, constraints_from_state
    The interface environments expose and the one place rows are built from it.
"""

from .constraints import noise_quantile, pairwise_constraints, rows_per_vehicle
from .errors import (
    InfeasibleSafetyError,
    InvalidArgumentError,
    InvalidShapeError,
    InvalidTypeError,
    NonFiniteError,
    PCBFError,
    UnknownKeyError,
)
from .filter import SafetyFilter
from .lookahead import LookaheadChoice, backup_names, lookahead_margins
from .noise import (
    CoverageReport,
    NoiseModel,
    OnlineNoiseEstimator,
    calibrate_noise_model,
    coverage_check,
    fit_noise_model,
    noise_residuals,
    residual_coverage,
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
    "CoverageReport",
    "FilterConfig",
    "FilterResult",
    "FilterStatus",
    "InfeasibleSafetyError",
    "InvalidArgumentError",
    "InvalidShapeError",
    "InvalidTypeError",
    "LookaheadChoice",
    "NoiseModel",
    "NonFiniteError",
    "OnlineNoiseEstimator",
    "PCBFError",
    "SafetyFilter",
    "SafetyState",
    "UnknownKeyError",
    "backup_names",
    "calibrate_noise_model",
    "constraints_from_state",
    "constraints_from_states",
    "coverage_check",
    "fit_noise_model",
    "lookahead_margins",
    "noise_quantile",
    "noise_residuals",
    "pairwise_constraints",
    "residual_coverage",
    "rows_per_vehicle",
]

__version__ = "0.1.0"
