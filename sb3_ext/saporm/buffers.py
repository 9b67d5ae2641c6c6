"""Rollout buffer that also keeps the CBF rows of every stored state.

Follows sb3-contrib's ``MaskableRolloutBuffer`` pattern: extra arrays created in
``reset``, filled in ``add`` (keyword arguments), flattened in ``get`` and returned
in an extended samples ``NamedTuple``.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.vec_env import VecNormalize

from ..ppo_lagrangian import CostRolloutBuffer

__all__ = ["N_AXES", "SAPORMRolloutBuffer", "SAPORMRolloutBufferSamples"]

#: The two decoupled CBF axes (paper's J_x, J_y).
N_AXES = 2


class SAPORMRolloutBufferSamples(NamedTuple):
    """A batch of rollout data plus the CBF rows of each state.

    ``cbf_A`` has shape (batch, 2, k, n_a) (axis, vehicle, action), ``cbf_b`` and
    ``cbf_valid`` (batch, 2, k); ``cbf_valid`` is 1.0 on real rows, 0.0 on padding.
    ``on_policy`` (batch,) is 1.0 where the action was sampled from the policy,
    0.0 where it was the policy's mean (SAPORM's ``deterministic_episodes``).
    """

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cbf_A: th.Tensor
    cbf_b: th.Tensor
    cbf_valid: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor
    on_policy: th.Tensor


class SAPORMRolloutBuffer(CostRolloutBuffer):
    """``RolloutBuffer`` storing, per step and env, the decoupled CBF rows.

    Rows are ``A a <= b`` in the env's action space for the state the action was
    taken in, split by axis: ``cbf_A[t, e, 0, m]`` is vehicle ``m``'s x row,
    ``cbf_A[t, e, 1, m]`` its y row. The number of other vehicles ``k`` may vary
    between states; the arrays grow to the largest ``k`` seen and pad with
    inactive rows (``valid = 0``).

    It also keeps ``info["cost"]``, the cost critic's values and their GAE
    (:class:`sb3_ext.ppo_lagrangian.CostRolloutBuffer`) for SAPORM's optional
    cost constraint; without one they are zeros.

    Parameters
    ----------
    buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs
        As for :class:`stable_baselines3.common.buffers.RolloutBuffer`.
    n_vehicles : int, default 1
        Initial capacity for the number of other vehicles (grows on demand).
    """

    #: Per-step arrays, flattened together by :meth:`get`.
    ARRAY_FIELDS: ClassVar[tuple[str, ...]] = (
        "observations",
        "actions",
        "values",
        "log_probs",
        "advantages",
        "returns",
        "cbf_A",
        "cbf_b",
        "cbf_valid",
        "on_policy",
        *CostRolloutBuffer.COST_FIELDS,
    )

    cbf_A: np.ndarray
    cbf_b: np.ndarray
    cbf_valid: np.ndarray
    on_policy: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        n_vehicles: int = 1,
    ):
        if not isinstance(action_space, spaces.Box):
            raise TypeError(
                "action_space: SAPORMRolloutBuffer needs a Box, "
                f"got {type(action_space).__name__}"
            )
        if int(n_vehicles) < 0:
            raise ValueError(f"n_vehicles: must be >= 0, got {n_vehicles}")
        self.n_vehicles = int(n_vehicles)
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
        self.on_policy = np.ones((self.buffer_size, self.n_envs), dtype=np.float32)
        super().reset()

    def _grow(self, k: int) -> None:
        """Enlarge the vehicle axis to ``k`` keeping the stored rows."""
        pad = k - self.n_vehicles
        widths = [(0, 0), (0, 0), (0, 0), (0, pad)]
        self.cbf_A = np.pad(self.cbf_A, [*widths, (0, 0)])
        self.cbf_b = np.pad(self.cbf_b, widths, constant_values=1.0)
        self.cbf_valid = np.pad(self.cbf_valid, widths)
        self.n_vehicles = k

    def add(  # type: ignore[override]
        self,
        *args: Any,
        cbf_A: np.ndarray | None = None,
        cbf_b: np.ndarray | None = None,
        cbf_valid: np.ndarray | None = None,
        on_policy: np.ndarray | None = None,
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
            if omitted (no cost constraint).
        cost_value : Tensor, shape (n_envs, 1), optional
            The cost critic's ``V_c`` of the stored state; zeros if omitted.
        on_policy : ndarray of bool, shape (n_envs,), optional
            False where the action is the policy's mean rather than a sample
            from it; all True if omitted.
        """
        if kwargs.get("cost") is None:
            kwargs["cost"] = np.zeros(self.n_envs)
        if kwargs.get("cost_value") is None:
            kwargs["cost_value"] = th.zeros(self.n_envs, 1)
        if cbf_A is None or cbf_b is None or cbf_valid is None:
            raise TypeError("add: cbf_A, cbf_b and cbf_valid are required keywords")
        A = np.asarray(cbf_A)
        b = np.asarray(cbf_b)
        valid = np.asarray(cbf_valid)
        if (
            A.ndim != 4
            or A.shape[:2] != (self.n_envs, N_AXES)
            or A.shape[3] != self.action_dim
        ):
            raise ValueError(
                f"cbf_A: expected shape ({self.n_envs}, {N_AXES}, k, "
                f"{self.action_dim}), got {A.shape}"
            )
        k = A.shape[2]
        if b.shape != A.shape[:3]:
            raise ValueError(f"cbf_b: expected shape {A.shape[:3]}, got {b.shape}")
        if valid.shape != A.shape[:3]:
            raise ValueError(
                f"cbf_valid: expected shape {A.shape[:3]}, got {valid.shape}"
            )
        if k > self.n_vehicles:
            self._grow(k)
        self.cbf_A[self.pos] = 0.0
        self.cbf_b[self.pos] = 1.0
        self.cbf_valid[self.pos] = 0.0
        self.cbf_A[self.pos, :, :, :k] = A
        self.cbf_b[self.pos, :, :, :k] = b
        self.cbf_valid[self.pos, :, :, :k] = valid
        self.on_policy[self.pos] = 1.0 if on_policy is None else np.asarray(on_policy)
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

    def get(  # type: ignore[override]
        self, batch_size: int | None = None
    ) -> Generator[SAPORMRolloutBufferSamples, None, None]:
        assert self.full, "the buffer must be full before sampling"
        # SB3 seeds the global numpy RNG (set_random_seed); use it like RolloutBuffer.
        indices = np.random.permutation(self.buffer_size * self.n_envs)  # noqa: NPY002
        if not self.generator_ready:
            for name in self.ARRAY_FIELDS:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True

        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs

        start_idx = 0
        while start_idx < self.buffer_size * self.n_envs:
            yield self._get_samples(indices[start_idx : start_idx + batch_size])
            start_idx += batch_size

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> SAPORMRolloutBufferSamples:
        data = (
            self.observations[batch_inds],
            self.actions[batch_inds],
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
            self.cbf_A[batch_inds],
            self.cbf_b[batch_inds],
            self.cbf_valid[batch_inds],
            self.cost_advantages[batch_inds].flatten(),
            self.cost_returns[batch_inds].flatten(),
            self.on_policy[batch_inds].flatten(),
        )
        return SAPORMRolloutBufferSamples(*map(self.to_torch, data))
