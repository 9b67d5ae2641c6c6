"""SAPO-RM (paper sec. 3.3, Algorithm 1, app. B) as a stable-baselines3 algorithm."""

from .buffers import SAPORMRolloutBuffer, SAPORMRolloutBufferSamples
from .dual import (
    FeasibilityDual,
    TrustRegionDual,
    solve_feasibility_dual,
    solve_trust_region_dual,
)
from .saporm import (
    PAPER_DEFAULTS,
    PAPER_N_TRAJECTORIES,
    PAPER_TRAJECTORY_LENGTH,
    SAPORM,
    OptimCase,
    StepProposal,
)

__all__ = [
    "PAPER_DEFAULTS",
    "PAPER_N_TRAJECTORIES",
    "PAPER_TRAJECTORY_LENGTH",
    "SAPORM",
    "FeasibilityDual",
    "OptimCase",
    "SAPORMRolloutBuffer",
    "SAPORMRolloutBufferSamples",
    "StepProposal",
    "TrustRegionDual",
    "solve_feasibility_dual",
    "solve_trust_region_dual",
]
