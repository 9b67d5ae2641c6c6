"""Rollout buffer that also keeps the CBF rows of every stored state.

A :class:`sb3_ext.rollouts.CostRolloutBuffer` (costs and their GAE, flattening
and batching of the extra arrays) with three more arrays: created in
``reset``, filled in ``add`` (keyword arguments), returned in an extended
samples ``NamedTuple`` (sb3-contrib's ``MaskableRolloutBuffer`` pattern).
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer

from pcbf_filter.errors import InvalidShapeError, InvalidTypeError
from pcbf_filter.validation import instance, integer

from ..rollouts import CostRolloutBuffer

__all__ = ["N_AXES", "SAPORMRolloutBuffer", "SAPORMRolloutBufferSamples"]

#: The two decoupled CBF axes (paper's J_x, J_y).
N_AXES = 2


class SAPORMRolloutBufferSamples(NamedTuple):
    """A batch of rollout data, the cost GAE and the CBF rows of each state.

    ``cbf_A`` has shape (batch, 2, k, n_a) (axis, vehicle, action), ``cbf_b`` and
    ``cbf_valid`` (batch, 2, k); ``cbf_valid`` is 1.0 on real rows, 0.0 on padding.
    """

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor
    cbf_A: th.Tensor
    cbf_b: th.Tensor
    cbf_valid: th.Tensor


class SAPORMRolloutBuffer(CostRolloutBuffer):
    """``RolloutBuffer`` storing, per step and env, the decoupled CBF rows.

    Rows are ``A a <= b`` in the env's action space for the state the action was
    taken in, split by axis: ``cbf_A[t, e, 0, m]`` is vehicle ``m``'s x row,
    ``cbf_A[t, e, 1, m]`` its y row. The number of other vehicles ``k`` may vary
    between states; the arrays grow to the largest ``k`` seen and pad with
    inactive rows (``valid = 0``).

    It also keeps ``info["cost"]``, the cost critic's values and their GAE for
    SAPORM's optional cost constraint; without one (``cost_value`` and
    ``last_cost_values`` omitted) the cost values and their GAE stay zero.

    Parameters
    ----------
    buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs
        As for :class:`stable_baselines3.common.buffers.RolloutBuffer`.
    n_vehicles : int, default 1
        Initial capacity for the number of other vehicles (grows on demand).
    """

    EXTRA_FIELDS: ClassVar[tuple[str, ...]] = (
        *CostRolloutBuffer.COST_FIELDS,
        "cbf_A",
        "cbf_b",
        "cbf_valid",
    )
    samples_class: ClassVar[type[Any]] = SAPORMRolloutBufferSamples

    cbf_A: np.ndarray
    cbf_b: np.ndarray
    cbf_valid: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space[Any],
        action_space: spaces.Space[Any],
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        n_vehicles: int = 1,
    ):
        instance("action_space", action_space, spaces.Box, "a Box")
        self.n_vehicles = integer("n_vehicles", n_vehicles, low=0)
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device,
            gae_lambda,
            gamma,
            n_envs,
        )

    def reset(self) -> None:
        shape = (self.buffer_size, self.n_envs, N_AXES, self.n_vehicles)
        self.cbf_A = np.zeros((*shape, self.action_dim), dtype=np.float32)
        self.cbf_b = np.ones(shape, dtype=np.float32)
        self.cbf_valid = np.zeros(shape, dtype=np.float32)
        super().reset()

    def _grow(self, k: int) -> None:
        """Enlarge the vehicle axis to ``k`` keeping the stored rows."""
        pad = k - self.n_vehicles
        widths = [(0, 0), (0, 0), (0, 0), (0, pad)]
        self.cbf_A = np.pad(self.cbf_A, [*widths, (0, 0)])
        self.cbf_b = np.pad(self.cbf_b, widths, constant_values=1.0)
        self.cbf_valid = np.pad(self.cbf_valid, widths)
        self.n_vehicles = k

    def add(
        self,
        *args: Any,
        cbf_A: np.ndarray | None = None,
        cbf_b: np.ndarray | None = None,
        cbf_valid: np.ndarray | None = None,
        **kwargs: Any,
    ) -> None:
        """Add one vector step.

        Parameters
        ----------
        *args, **kwargs
            As for ``RolloutBuffer.add`` (obs, action, reward, episode_start,
            value, log_prob).
        cbf_A : ndarray, shape (n_envs, 2, k, n_a)
            Per-axis CBF rows of the states the actions were taken in.
        cbf_b : ndarray, shape (n_envs, 2, k)
        cbf_valid : ndarray of bool, shape (n_envs, 2, k)
        cost : ndarray, shape (n_envs,), optional
            ``info["cost"]`` of the step (bootstrapped on truncation); zeros
            if omitted.
        cost_value : Tensor, shape (n_envs, 1), optional
            The cost critic's ``V_c`` of the stored state; zeros if omitted
            (no cost constraint).
        """
        if kwargs.get("cost") is None:
            kwargs["cost"] = np.zeros(self.n_envs)
        if kwargs.get("cost_value") is None:
            kwargs["cost_value"] = th.zeros(self.n_envs, 1)
        if cbf_A is None or cbf_b is None or cbf_valid is None:
            raise InvalidTypeError("add", "cbf_A, cbf_b and cbf_valid are required")
        A, b, valid = np.asarray(cbf_A), np.asarray(cbf_b), np.asarray(cbf_valid)
        if (
            A.ndim != 4
            or A.shape[:2] != (self.n_envs, N_AXES)
            or A.shape[3] != self.action_dim
        ):
            raise InvalidShapeError(
                "cbf_A",
                f"expected shape ({self.n_envs}, {N_AXES}, k, {self.action_dim}), "
                f"got {A.shape}",
            )
        for name, arr in (("cbf_b", b), ("cbf_valid", valid)):
            if arr.shape != A.shape[:3]:
                raise InvalidShapeError(
                    name, f"expected shape {A.shape[:3]}, got {arr.shape}"
                )
        k = A.shape[2]
        if k > self.n_vehicles:
            self._grow(k)
        self.cbf_A[self.pos] = 0.0
        self.cbf_b[self.pos] = 1.0
        self.cbf_valid[self.pos] = 0.0
        self.cbf_A[self.pos, :, :, :k] = A
        self.cbf_b[self.pos, :, :, :k] = b
        self.cbf_valid[self.pos, :, :, :k] = valid
        super().add(*args, **kwargs)

    def compute_returns_and_advantage(
        self,
        last_values: th.Tensor,
        dones: np.ndarray,
        last_cost_values: th.Tensor | None = None,
    ) -> None:
        """Reward GAE as SB3 computes it, and the cost GAE when
        ``last_cost_values`` is given (without a cost constraint the cost arrays
        stay zero and the second GAE pass is skipped)."""
        if last_cost_values is None:
            RolloutBuffer.compute_returns_and_advantage(self, last_values, dones)
        else:
            super().compute_returns_and_advantage(last_values, dones, last_cost_values)
