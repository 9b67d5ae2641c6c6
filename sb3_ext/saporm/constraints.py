"""SAPO-RM's constraints: the CBF rows of visited states and ``(J_x, J_y)``.

1. :func:`cbf_rows`: each state's rows ``A a <= b`` (env action space) from
   :func:`pcbf_filter.constraints_from_states`, grouped by axis, with the
   ``axis_selection`` mask (:func:`axis_mask`) and the ``relax_unattainable``
   relaxation applied; stored per step by the rollout buffer.
2. :func:`constraint_values`: the differentiable ``J_k`` of the policy's
   action means (:func:`action_mean`) on those rows, aggregated over the
   states;
3. :func:`constraint_gradients`: the rows ``C`` of their gradients.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from pcbf_filter import FilterConfig, SafetyState, constraints_from_states

from .buffers import N_AXES

__all__ = [
    "AGGREGATIONS",
    "AXIS_SELECTIONS",
    "axis_mask",
    "cbf_rows",
    "constraint_values",
]

AGGREGATIONS = ("positive_max", "mean")
AXIS_SELECTIONS = ("union", "all")


def cbf_rows(
    states: Sequence[SafetyState],
    config: FilterConfig,
    axis_selection: str,
    relax_unattainable: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis rows of ``states``, shapes (n, 2, k, n_a), (n, 2, k), (n, 2, k).

    With ``config.mode="coupled"`` the one Euclidean row per vehicle fills
    group 0 and group 1 is empty. With ``axis_selection="union"`` (decoupled
    rows) a vehicle's row of one axis is valid only while the other axis gives
    no clearance (:func:`axis_mask`); with ``relax_unattainable`` a row no
    action of the state's box (``action_low/high``) can meet is relaxed to its
    best attainable value ``b = min_{a in box} A a``, so ``J`` measures only the
    violation the policy can avoid.
    """
    A, b, valid = constraints_from_states(states, config)
    n, rows, n_a = A.shape
    if config.mode == "coupled":
        A = np.concatenate([A, np.zeros_like(A)], axis=1)
        b = np.concatenate([b, np.zeros_like(b)], axis=1)
        valid = np.concatenate([valid, np.zeros_like(valid)], axis=1)
        rows = 2 * rows
    k = rows // N_AXES
    # Decoupled row order is [x rows of vehicles 0..k-1, y rows of 0..k-1].
    valid = valid.reshape(n, N_AXES, k)
    if axis_selection == "union" and k > 0 and config.mode == "decoupled":
        # States may see different numbers of vehicles (padding rows stay
        # invalid whatever the mask says).
        dp = np.zeros((n, k, 2))
        for i, st in enumerate(states):
            dp[i, : st.n_others] = st.p_ego[None, :] - st.p_others
        valid = valid & axis_mask(dp, config.r_safe)
    if relax_unattainable and rows > 0:
        low = np.stack([s.action_low for s in states])[:, None, :]
        high = np.stack([s.action_high for s in states])[:, None, :]
        best = np.minimum(A * low, A * high).sum(axis=2)  # min over the box
        b = np.maximum(b, best)
    return A.reshape(n, N_AXES, k, n_a), b.reshape(n, N_AXES, k), valid


def axis_mask(dp: np.ndarray, r_safe: float) -> np.ndarray:
    """Which decoupled rows are enforced under ``axis_selection="union"``.

    A vehicle is clear when it is ``r_safe`` away along *either* axis: the
    safe set of the decoupled barriers is the union ``{h_x >= 0} u {h_y >=
    0}`` (the outside of a square around the vehicle, inside the safe set
    of the Euclidean cost). Axis ``k``'s row is therefore enforced only
    while the other axis gives no clearance (``h_other < 0``): then it is
    the barrier keeping (or bringing) the vehicle out of the square.
    Requiring both rows always would make a host 100 m ahead "unsafe"
    whenever the lanes are less than ``r_safe`` apart.

    Parameters
    ----------
    dp : ndarray, shape (N, k, 2), [m]
        ``p_ego - p_other``.
    r_safe : float, [m]

    Returns
    -------
    ndarray of bool, shape (N, 2, k)
        ``[:, 0]`` x rows (enforced iff ``|dy| < r_safe``), ``[:, 1]`` y rows
        (enforced iff ``|dx| < r_safe``).
    """
    inside = np.abs(dp) < r_safe  # (N, k, 2): h_x < 0, h_y < 0
    return np.stack([inside[..., 1], inside[..., 0]], axis=1)


def constraint_values(
    mean: th.Tensor,
    cbf_A: th.Tensor,
    cbf_b: th.Tensor,
    cbf_valid: th.Tensor,
    aggregation: str,
) -> th.Tensor:
    """``(J_x, J_y)`` for action means ``mean`` (differentiable).

    Parameters
    ----------
    mean : Tensor, shape (N, n_a)
        Policy means in env action space.
    cbf_A : Tensor, shape (N, 2, k, n_a)
    cbf_b, cbf_valid : Tensor, shape (N, 2, k)
    aggregation : {"positive_max", "mean"}
        ``"positive_max"``: ``J_k = mean_s (max_m A_k mu - b_k)_+``;
        ``"mean"`` (the paper's literal form): ``J_k = mean_s max_m (A_k mu -
        b_k)`` over the states that have rows.

    Returns
    -------
    Tensor, shape (2,)
    """
    viol = th.einsum("nakd,nd->nak", cbf_A, mean) - cbf_b
    valid = cbf_valid > 0.5
    # Padding rows must never win the max.
    viol = th.where(valid, viol, th.full_like(viol, -1e30))
    worst = viol.max(dim=2).values if viol.shape[2] > 0 else viol.sum(dim=2) - 1e30
    if aggregation == "positive_max":
        return th.relu(worst).mean(dim=0)
    has_rows = valid.any(dim=2)
    worst = th.where(has_rows, worst, th.zeros_like(worst))
    count = has_rows.sum(dim=0).clamp(min=1)
    return worst.sum(dim=0) / count


def action_mean(distribution: Any, squashed_to: spaces.Box | None) -> th.Tensor:
    """Policy mean in env action space, *before* SB3's clipping to the Box:
    the Gaussian's mean, or (``squashed_to`` a Box: a policy with
    ``squash_output``) the tanh-squashed mode rescaled to it; shape (N, n_a)."""
    mean: th.Tensor = distribution.mode()
    if squashed_to is not None:
        low, high = (
            th.as_tensor(bound, dtype=mean.dtype, device=mean.device)
            for bound in (squashed_to.low, squashed_to.high)
        )
        mean = low + 0.5 * (mean + 1.0) * (high - low)
    return mean.reshape(mean.shape[0], -1)


def constraint_gradients(J: th.Tensor, params: list[nn.Parameter]) -> th.Tensor:
    """``C``: the gradient of each ``J_k`` over ``params`` flattened, shape (m,
    n_params) (zeros for the parameters a constraint does not depend on)."""
    rows = []
    for k in range(J.shape[0]):
        grads = th.autograd.grad(J[k], params, retain_graph=True, allow_unused=True)
        flat = [
            (th.zeros_like(p) if gr is None else gr).reshape(-1)
            for gr, p in zip(grads, params, strict=True)
        ]
        rows.append(th.cat(flat))
    return th.stack(rows).detach()
