"""What one SAPO-RM update computes: its terms, its step and its line search."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th

from .dual import SubspaceStep

__all__ = ["LineSearchResult", "PolicyTerms", "StepProposal"]


@dataclass
class PolicyTerms:
    """Quantities of one update evaluated at the pre-update policy.

    ``g`` and ``C`` (shape (m, n)) are flattened over the actor parameters;
    ``hvp`` is ``v -> H v`` for the damped Fisher ``H`` estimated on
    ``fvp_samples`` samples; ``J`` is ``(J_x, J_y)``, then ``J_c`` with a cost
    limit (whose centred cost advantages and measured episode cost are kept
    for the line search).
    """

    objective: th.Tensor
    advantages: th.Tensor
    old_distribution: Any
    J: np.ndarray
    g: th.Tensor
    C: th.Tensor
    hvp: Callable[[th.Tensor], th.Tensor]
    fvp_samples: int
    cost_advantages: th.Tensor | None = None
    episode_cost: float | None = None


@dataclass(frozen=True)
class StepProposal(SubspaceStep):
    """The full (line-search coefficient 1) step of one update: the
    :class:`~sb3_ext.saporm.dual.SubspaceStep` (case, ``lam``, ``nu``, used
    constraints, ``delta_min``, ``expected_improvement = g^T D``) and

    Attributes
    ----------
    direction : Tensor, shape (n_params,)
        The step ``D`` in flattened actor-parameter space.
    """

    direction: th.Tensor


@dataclass(frozen=True)
class LineSearchResult:
    """Outcome of :meth:`SAPORM._line_search`.

    Attributes
    ----------
    is_line_search_success : bool
        Whether a step was accepted (TRPO's name).
    steps : int
        Tries used.
    kl_divergence : float
        Mean KL of the accepted step (0 if rejected).
    policy_objective : float
        Surrogate after the update (the old one if rejected).
    J : ndarray, shape (m,)
        The constraints after the update (the old ones if rejected).
    """

    is_line_search_success: bool
    steps: int
    kl_divergence: float
    policy_objective: float
    J: np.ndarray
