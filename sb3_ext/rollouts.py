"""Rollouts with per-step costs: SB3's collection loop, written once.

Shared by :class:`sb3_ext.saporm.SAPORM` and
:class:`sb3_ext.ppo_lagrangian.PPOLagrangian` through the mixin
:class:`CostRollouts`, whose :meth:`~CostRollouts.collect_rollouts` is SB3's
``OnPolicyAlgorithm.collect_rollouts`` with, per vector step:

1. the algorithm's extra buffer data of the states the actions are taken in,
   built *before* ``env.step`` (:meth:`~CostRollouts._step_extras`: SAPORM's
   CBF rows from ``safety_state()``; nothing for PPO-Lagrangian);
2. the policy's action, value and log-probability, and the cost critic's
   ``V_c(s)`` (:meth:`~CostRollouts._predict_costs`; ``None`` without one);
3. ``env.step``, then ``info["cost"]`` (a missing key counts 0), summed per
   episode before any bootstrapping (:meth:`~CostRollouts.episode_cost`);
4. truncated episodes bootstrapped with ``gamma V(s_T)`` on the reward and
   ``gamma V_c(s_T)`` on the cost (SB3 #633);
5. after the last step, the reward GAE and (with a cost critic) the same GAE
   on the costs.

:class:`CostRolloutBuffer` keeps the costs (sb3-contrib's
``MaskableRolloutBuffer`` pattern: extra arrays created in ``reset``, filled in
``add``, flattened in ``get`` and returned in an extended samples tuple).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs

from pcbf_filter.errors import InvalidTypeError
from pcbf_filter.validation import instance

__all__ = ["CostRolloutBuffer", "CostRolloutBufferSamples", "CostRollouts"]


class CostRolloutBufferSamples(NamedTuple):
    """SB3's rollout batch plus the cost GAE advantages and TD(lambda) returns."""

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


class CostRolloutBuffer(RolloutBuffer):
    """``RolloutBuffer`` that also keeps per-step costs and their GAE.

    Extra arrays, shape (n_steps, n_envs): ``costs``, ``cost_values``,
    ``cost_advantages``, ``cost_returns``. :meth:`add` takes ``cost=`` and
    ``cost_value=`` keywords; :meth:`compute_returns_and_advantage` takes
    ``last_cost_values=``. A subclass adds arrays by naming them in
    :attr:`EXTRA_FIELDS` and in its :attr:`samples_class`.
    """

    COST_FIELDS: ClassVar[tuple[str, ...]] = (
        "costs",
        "cost_values",
        "cost_advantages",
        "cost_returns",
    )
    #: Per-step arrays beside SB3's, flattened with them by :meth:`get`.
    EXTRA_FIELDS: ClassVar[tuple[str, ...]] = COST_FIELDS
    #: The batch type; its fields after SB3's six name arrays of this buffer.
    samples_class: ClassVar[type[Any]] = CostRolloutBufferSamples

    costs: np.ndarray
    cost_values: np.ndarray
    cost_advantages: np.ndarray
    cost_returns: np.ndarray

    def reset(self) -> None:
        for name in self.COST_FIELDS:
            setattr(
                self, name, np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
            )
        super().reset()

    def add(
        self,
        *args: Any,
        cost: np.ndarray | None = None,
        cost_value: th.Tensor | None = None,
        **kwargs: Any,
    ) -> None:
        """``RolloutBuffer.add`` plus ``cost`` (n_envs,) and ``cost_value``
        (n_envs, 1) of the stored state."""
        if cost is None or cost_value is None:
            raise InvalidTypeError("add", "cost and cost_value are required keywords")
        self.costs[self.pos] = np.asarray(cost, dtype=np.float32).reshape(self.n_envs)
        self.cost_values[self.pos] = cost_value.clone().cpu().numpy().flatten()
        super().add(*args, **kwargs)

    def compute_returns_and_advantage(
        self,
        last_values: th.Tensor,
        dones: np.ndarray,
        last_cost_values: th.Tensor | None = None,
    ) -> None:
        """Reward GAE as SB3 computes it, then the same code on the costs."""
        if last_cost_values is None:
            raise InvalidTypeError(
                "last_cost_values", "compute_returns_and_advantage needs it"
            )
        super().compute_returns_and_advantage(last_values, dones)
        reward_arrays = (self.rewards, self.values, self.advantages, self.returns)
        # SB3's GAE reads rewards/values and writes advantages/returns: run it
        # once more with the cost arrays in their place.
        self.rewards, self.values = self.costs, self.cost_values
        self.advantages = np.zeros_like(self.costs)
        super().compute_returns_and_advantage(last_cost_values, dones)
        self.cost_advantages, self.cost_returns = self.advantages, self.returns
        self.rewards, self.values, self.advantages, self.returns = reward_arrays

    def get(self, batch_size: int | None = None) -> Generator[Any, None, None]:
        if not self.generator_ready:
            for name in self.EXTRA_FIELDS:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        yield from super().get(batch_size)

    def _get_samples(
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> Any:
        """SB3's six tensors, then this buffer's arrays named by the
        :attr:`samples_class` fields; a per-step scalar (stored (n_steps,
        n_envs)) comes back flat, shape (batch,), as SB3's values do."""
        base = super()._get_samples(batch_inds, env)
        names = self.samples_class._fields[len(base) :]
        extra = [self.__dict__[name][batch_inds] for name in names]
        flat = [a.flatten() if a.ndim == 2 else a for a in extra]
        return self.samples_class(*base, *map(self.to_torch, flat))


class CostRollouts(OnPolicyAlgorithm):
    """An on-policy algorithm collecting costed rollouts (module docstring).

    SAPORM's base; PPOLagrangian puts it before ``PPO`` in its bases (as a
    mixin). A subclass sets :attr:`rollout_buffer_base` and may override the
    hooks :meth:`_step_extras` and :meth:`_predict_costs`. Keeps the cost sums
    of the episodes that ended in the last rollout and a window of the last
    ``stats_window_size`` ones (training-run state: not saved with the model).
    """

    #: The buffer ``rollout_buffer_class`` must subclass (and its default).
    rollout_buffer_base: ClassVar[type[CostRolloutBuffer]] = CostRolloutBuffer

    _ep_cost_running: np.ndarray
    _rollout_ep_costs: list[float]
    _cost_window: deque[float]

    def _setup_model(self) -> None:
        base = self.rollout_buffer_base
        if self.rollout_buffer_class is None:
            self.rollout_buffer_class = base
        if not (
            isinstance(self.rollout_buffer_class, type)
            and issubclass(self.rollout_buffer_class, base)
        ):
            raise InvalidTypeError(
                "rollout_buffer_class",
                f"must subclass {base.__name__}, got {self.rollout_buffer_class!r}",
            )
        super()._setup_model()
        self._ep_cost_running = np.zeros(self.n_envs)
        self._rollout_ep_costs = []
        self._cost_window = deque(maxlen=self._stats_window_size)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_ep_cost_running",
            "_rollout_ep_costs",
            "_cost_window",
        ]

    def _step_extras(self, env: VecEnv) -> dict[str, Any]:
        """Extra ``rollout_buffer.add`` keywords of the envs' current states."""
        return {}

    def _predict_costs(self, obs: th.Tensor) -> th.Tensor | None:
        """The cost critic's ``V_c(obs)``, shape (n, 1)."""
        out: th.Tensor = self.policy.predict_costs(obs)  # type: ignore[operator]
        return out

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's rollout loop plus the costs (module docstring, steps 1-5)."""
        assert self._last_obs is not None, "No previous observation was provided"
        base = self.rollout_buffer_base
        buf: CostRolloutBuffer = instance(
            "rollout_buffer", rollout_buffer, base, f"a {base.__name__}"
        )
        self.policy.set_training_mode(False)
        n_steps = 0
        buf.reset()
        self._rollout_ep_costs = []
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)
        callback.on_rollout_start()

        while n_steps < n_rollout_steps:
            if (
                self.use_sde
                and self.sde_sample_freq > 0
                and n_steps % self.sde_sample_freq == 0
            ):
                self.policy.reset_noise(env.num_envs)
            extras = self._step_extras(env)
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs = self.policy(obs_tensor)
                cost_values = self._predict_costs(obs_tensor)  # type: ignore[arg-type]
            actions = actions.cpu().numpy()
            clipped_actions = self._env_actions(actions)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)
            costs = self._step_costs(rewards, dones, infos)
            buf.add(
                self._last_obs,
                actions,
                rewards,
                self._last_episode_starts,
                values,
                log_probs,
                cost=costs,
                cost_value=cost_values,
                **extras,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        self._compute_returns(buf, new_obs, dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _env_actions(self, actions: np.ndarray) -> np.ndarray:
        """SB3's action for ``env.step``: unsquashed, or clipped to the Box."""
        if not isinstance(self.action_space, spaces.Box):
            return actions
        out: np.ndarray
        if self.policy.squash_output:
            out = self.policy.unscale_action(actions)
        else:
            out = np.clip(actions, self.action_space.low, self.action_space.high)
        return out

    def _step_costs(
        self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> np.ndarray:
        """The step's ``info["cost"]`` (shape (n_envs,)), summed into the
        episode costs; then each time-limited episode's last reward (in place)
        and cost get ``gamma V(s_T)`` and ``gamma V_c(s_T)`` (SB3 #633)."""
        costs = np.array([float(info.get("cost", 0.0)) for info in infos])
        self._ep_cost_running += costs
        for ended in np.flatnonzero(dones):
            ep_cost = float(self._ep_cost_running[ended])
            self._rollout_ep_costs.append(ep_cost)
            self._cost_window.append(ep_cost)
            self._ep_cost_running[ended] = 0.0
        for idx, done in enumerate(dones):
            if (
                done
                and infos[idx].get("terminal_observation") is not None
                and infos[idx].get("TimeLimit.truncated", False)
            ):
                terminal_obs = self.policy.obs_to_tensor(
                    infos[idx]["terminal_observation"]
                )[0]
                with th.no_grad():
                    terminal_value = self.policy.predict_values(terminal_obs)[0]
                    terminal_cost = self._predict_costs(terminal_obs)  # type: ignore[arg-type]
                rewards[idx] += self.gamma * terminal_value
                if terminal_cost is not None:
                    costs[idx] += self.gamma * float(terminal_cost[0])
        return costs

    def _compute_returns(
        self, buf: CostRolloutBuffer, last_obs: VecEnvObs, dones: np.ndarray
    ) -> None:
        """The reward GAE, and the cost GAE with a cost critic, bootstrapped
        from the critics' values of the observation after the last step."""
        with th.no_grad():
            obs_tensor = obs_as_tensor(last_obs, self.device)  # type: ignore[arg-type]
            values = self.policy.predict_values(obs_tensor)
            last_cost_values = self._predict_costs(obs_tensor)  # type: ignore[arg-type]
        buf.compute_returns_and_advantage(
            last_values=values, dones=dones, last_cost_values=last_cost_values
        )

    def episode_cost(self) -> float | None:
        """``J_c``: mean cost of the episodes that ended in the last rollout
        (the recent-episode window if none did; None before any ended)."""
        if self._rollout_ep_costs:
            return float(np.mean(self._rollout_ep_costs))
        if self._cost_window:
            return float(np.mean(self._cost_window))
        return None
