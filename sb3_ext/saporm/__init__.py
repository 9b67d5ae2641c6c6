"""SAPO-RM (paper sec. 3.3, Algorithm 1, app. B) as a stable-baselines3 algorithm."""

from .buffers import SAPORMRolloutBuffer, SAPORMRolloutBufferSamples
from .dual import (
    FeasibilityDual,
    OptimCase,
    SubspaceStep,
    TrustRegionDual,
    select_step,
    solve_feasibility_dual,
    solve_trust_region_dual,
)
from .results import LineSearchResult, PolicyTerms, StepProposal
from .saporm import (
    PAPER_DEFAULTS,
    PAPER_N_TRAJECTORIES,
    PAPER_TRAJECTORY_LENGTH,
    SAPORM,
)

__all__ = [
    "PAPER_DEFAULTS",
    "PAPER_N_TRAJECTORIES",
    "PAPER_TRAJECTORY_LENGTH",
    "SAPORM",
    "FeasibilityDual",
    "LineSearchResult",
    "OptimCase",
    "PolicyTerms",
    "SAPORMRolloutBuffer",
    "SAPORMRolloutBufferSamples",
    "StepProposal",
    "SubspaceStep",
    "TrustRegionDual",
    "select_step",
    "solve_feasibility_dual",
    "solve_trust_region_dual",
]
