"""PPO-Lagrangian: SB3's PPO with a cost critic and a Lagrange multiplier.

The constrained problem ``max_pi J_r(pi)`` s.t. ``J_c(pi) <= d`` (``J_c`` the
expected per-episode sum of ``info["cost"]``, ``d = cost_limit``) is relaxed to
``min_{lam >= 0} max_pi J_r - lam (J_c - d)``, as in OpenAI's
safety-starter-agents and OmniSafe's ``PPOLag``:

1. **multiplier** (once per rollout, before the policy update; projected
   gradient ascent on ``lam``)::

       lam <- clip(lam + lagrangian_lr * (J_c - d), 0, max_multiplier)

   with ``J_c`` the mean cost of the episodes that ended in this rollout (the
   last ``stats_window_size`` episodes if none did);
2. **policy**: PPO's clipped surrogate on the penalised advantage::

       A = (A_r - lam A_c) / (1 + lam)

   with ``A_r`` standardised over the rollout (if ``normalize_advantage``) and
   ``A_c`` centred, both GAE(``gamma``, ``gae_lambda``) estimates; PPO then
   standardises ``A`` per minibatch as usual;
3. **cost critic**: a separate network ``V_c(s)`` (same hidden sizes as the
   value network, on the detached features) regressed on the cost
   TD(lambda) returns for ``n_epochs`` epochs of ``batch_size`` minibatches.

The costs are collected into :class:`CostRolloutBuffer` (sb3-contrib's
``MaskableRolloutBuffer`` pattern: extra arrays, the same GAE code).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator
from functools import partial
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.utils import obs_as_tensor, safe_mean
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch import nn

from pcbf_filter.errors import InvalidArgumentError

__all__ = [
    "CostActorCriticPolicy",
    "CostRolloutBuffer",
    "CostRolloutBufferSamples",
    "PPOLagrangian",
]


class CostRolloutBufferSamples(NamedTuple):
    """PPO's rollout batch plus the cost value and TD(lambda) cost return."""

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    old_cost_values: th.Tensor
    cost_returns: th.Tensor


class CostRolloutBuffer(RolloutBuffer):
    """``RolloutBuffer`` that also keeps per-step costs and their GAE.

    Extra arrays, shape (n_steps, n_envs): ``costs``, ``cost_values``,
    ``cost_advantages``, ``cost_returns``. :meth:`add` takes ``cost=`` and
    ``cost_value=`` keywords; :meth:`compute_returns_and_advantage` takes
    ``last_cost_values=``.
    """

    COST_FIELDS: ClassVar[tuple[str, ...]] = (
        "costs",
        "cost_values",
        "cost_advantages",
        "cost_returns",
    )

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
            raise TypeError("add: cost and cost_value are required keywords")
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
            raise TypeError("compute_returns_and_advantage: last_cost_values required")
        super().compute_returns_and_advantage(last_values, dones)
        reward_arrays = (self.rewards, self.values, self.advantages, self.returns)
        # SB3's GAE reads rewards/values and writes advantages/returns: run it
        # once more with the cost arrays in their place.
        self.rewards, self.values = self.costs, self.cost_values
        self.advantages = np.zeros_like(self.costs)
        super().compute_returns_and_advantage(last_cost_values, dones)
        self.cost_advantages, self.cost_returns = self.advantages, self.returns
        self.rewards, self.values, self.advantages, self.returns = reward_arrays

    def get(  # type: ignore[override]
        self, batch_size: int | None = None
    ) -> Generator[CostRolloutBufferSamples, None, None]:
        if not self.generator_ready:
            for name in self.COST_FIELDS:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> CostRolloutBufferSamples:
        data = (
            self.observations[batch_inds],
            self.actions[batch_inds],
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
            self.cost_values[batch_inds].flatten(),
            self.cost_returns[batch_inds].flatten(),
        )
        return CostRolloutBufferSamples(*map(self.to_torch, data))


class CostActorCriticPolicy(ActorCriticPolicy):
    """SB3's ``ActorCriticPolicy`` with a separate cost critic ``cost_net``.

    The cost critic is an MLP with the value network's hidden sizes
    (``net_arch["vf"]``, or the list ``net_arch``) and activation, on the value
    features *detached* (a trainable shared extractor is left to the actor and
    the value function). Its parameters are in ``policy.optimizer`` (so they are
    saved with the policy); only the cost loss gives them gradients.
    """

    cost_net: nn.Sequential

    def _build_mlp_extractor(self) -> None:
        super()._build_mlp_extractor()
        arch = self.net_arch["vf"] if isinstance(self.net_arch, dict) else self.net_arch
        layers: list[nn.Module] = []
        last = self.features_dim
        for size in arch:
            layers += [nn.Linear(last, size), self.activation_fn()]
            last = size
        layers.append(nn.Linear(last, 1))
        # Built before ActorCriticPolicy._build creates the optimizer.
        self.cost_net = nn.Sequential(*layers)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        if self.ortho_init:  # the gains SB3 gives the value network
            self.cost_net.apply(partial(self.init_weights, gain=np.sqrt(2)))
            self.init_weights(self.cost_net[-1], gain=1.0)

    def predict_costs(self, obs: th.Tensor) -> th.Tensor:
        """Cost value ``V_c(s)`` [cost units per episode remainder], shape (n, 1)."""
        features = BasePolicy.extract_features(self, obs, self.vf_features_extractor)
        out: th.Tensor = self.cost_net(features.detach())
        return out


class PPOLagrangian(PPO):
    """PPO with a Lagrangian penalty on ``info["cost"]`` (see the module doc).

    Parameters
    ----------
    policy : str or type
        ``"MlpPolicy"`` (:class:`CostActorCriticPolicy`) or a subclass of it.
    env : gym.Env, VecEnv or str
        Puts the per-step cost in ``info["cost"]`` (missing keys count 0).
    cost_limit : float, default 1.0
        ``d``: allowed expected cost **per episode** (on RampMerge: steps with a
        host inside R_safe).
    lagrangian_lr : float, default 0.05
        Step size of the multiplier's projected gradient ascent.
    initial_multiplier : float, default 0.0
        ``lam`` before the first update (>= 0).
    max_multiplier : float or None, default None
        Upper clip of ``lam`` (None: unbounded).
    **kwargs
        Every :class:`stable_baselines3.PPO` keyword (``n_steps``,
        ``batch_size``, ``n_epochs``, ``learning_rate``, ``seed``, ...).
        ``rollout_buffer_class`` must subclass :class:`CostRolloutBuffer`.

    Notes
    -----
    Logged: ``train/lagrange_multiplier`` (after the update),
    ``train/episode_cost`` (the ``J_c`` used), ``train/cost_value_loss``.
    ``rollout/ep_cost_mean`` is left to :class:`sb3_ext.SafetyLoggingCallback`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": CostActorCriticPolicy,
    }
    policy: CostActorCriticPolicy
    rollout_buffer: CostRolloutBuffer

    def __init__(
        self,
        policy: str | type[CostActorCriticPolicy],
        env: Any,
        cost_limit: float = 1.0,
        lagrangian_lr: float = 0.05,
        initial_multiplier: float = 0.0,
        max_multiplier: float | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        for name, value, low in (
            ("cost_limit", cost_limit, -np.inf),
            ("lagrangian_lr", lagrangian_lr, 0.0),
            ("initial_multiplier", initial_multiplier, 0.0),
        ):
            if not (np.isfinite(value) and value >= low):
                raise InvalidArgumentError(
                    name,
                    f"must be finite{f' and >= {low}' if low == 0 else ''}, "
                    f"got {value!r}",
                )
        if max_multiplier is not None and not (
            np.isfinite(max_multiplier) and max_multiplier >= initial_multiplier
        ):
            raise InvalidArgumentError(
                "max_multiplier",
                f"must be None or finite and >= initial_multiplier, got "
                f"{max_multiplier!r}",
            )
        self.cost_limit = float(cost_limit)
        self.lagrangian_lr = float(lagrangian_lr)
        self.max_multiplier = None if max_multiplier is None else float(max_multiplier)
        self.lagrange_multiplier = float(initial_multiplier)
        super().__init__(policy, env, _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if isinstance(self.observation_space, spaces.Dict):
            raise TypeError("env: PPOLagrangian does not support Dict observations")
        if self.rollout_buffer_class is None:
            self.rollout_buffer_class = CostRolloutBuffer
        if not (
            isinstance(self.rollout_buffer_class, type)
            and issubclass(self.rollout_buffer_class, CostRolloutBuffer)
        ):
            raise TypeError(
                "rollout_buffer_class: must subclass CostRolloutBuffer, "
                f"got {self.rollout_buffer_class!r}"
            )
        super()._setup_model()
        if not isinstance(self.policy, CostActorCriticPolicy):
            raise TypeError(
                "policy: PPOLagrangian needs a CostActorCriticPolicy (a cost critic)"
            )
        self._ep_cost_running = np.zeros(self.n_envs)
        self._rollout_ep_costs: list[float] = []
        self.ep_cost_buffer: deque[float] = deque(maxlen=self._stats_window_size)

    # ---------------------------------------------------------------- rollouts
    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's rollout loop, also storing ``info["cost"]`` and ``V_c(s)``."""
        assert self._last_obs is not None, "No previous observation was provided"
        if not isinstance(rollout_buffer, CostRolloutBuffer):
            raise TypeError("rollout_buffer: PPOLagrangian needs a CostRolloutBuffer")
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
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
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs = self.policy(obs_tensor)
                cost_values = self.policy.predict_costs(obs_tensor)  # type: ignore[arg-type]
            actions = actions.cpu().numpy()
            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                if self.policy.squash_output:
                    clipped_actions = self.policy.unscale_action(clipped_actions)
                else:
                    clipped_actions = np.clip(
                        actions, self.action_space.low, self.action_space.high
                    )

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            costs = np.array([float(info.get("cost", 0.0)) for info in infos])
            self._update_cost_stats(costs, dones)
            n_steps += 1
            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)

            # Bootstrap truncated episodes with both critics (SB3 #633).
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
                        terminal_cost = self.policy.predict_costs(terminal_obs)[0]  # type: ignore[arg-type]
                    rewards[idx] += self.gamma * terminal_value
                    costs[idx] += self.gamma * float(terminal_cost)

            rollout_buffer.add(
                self._last_obs,
                actions,
                rewards,
                self._last_episode_starts,
                values,
                log_probs,
                cost=costs,
                cost_value=cost_values,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        with th.no_grad():
            obs_tensor = obs_as_tensor(new_obs, self.device)  # type: ignore[arg-type]
            values = self.policy.predict_values(obs_tensor)
            last_cost_values = self.policy.predict_costs(obs_tensor)  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(
            last_values=values, dones=dones, last_cost_values=last_cost_values
        )
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _update_cost_stats(self, costs: np.ndarray, dones: np.ndarray) -> None:
        """Sum the (un-bootstrapped) costs per episode."""
        self._ep_cost_running += costs
        for idx in np.flatnonzero(dones):
            ep_cost = float(self._ep_cost_running[idx])
            self._rollout_ep_costs.append(ep_cost)
            self.ep_cost_buffer.append(ep_cost)
            self._ep_cost_running[idx] = 0.0

    # ------------------------------------------------------------------ update
    def episode_cost(self) -> float | None:
        """``J_c``: mean cost of the episodes ended in the last rollout (the
        recent-episode window if none ended; None before any episode ended)."""
        if self._rollout_ep_costs:
            return float(np.mean(self._rollout_ep_costs))
        if self.ep_cost_buffer:
            return float(safe_mean(list(self.ep_cost_buffer)))
        return None

    def update_multiplier(self, episode_cost: float) -> float:
        """One projected ascent step ``lam <- clip(lam + lr (J_c - d), 0, max)``."""
        lam = self.lagrange_multiplier + self.lagrangian_lr * (
            float(episode_cost) - self.cost_limit
        )
        upper = np.inf if self.max_multiplier is None else self.max_multiplier
        self.lagrange_multiplier = float(np.clip(lam, 0.0, upper))
        return self.lagrange_multiplier

    def penalized_advantages(self) -> np.ndarray:
        """``(A_r - lam A_c) / (1 + lam)`` over the rollout, shape (n_steps, n_envs)."""
        buf = self.rollout_buffer
        adv_r = buf.advantages.astype(np.float64)
        if self.normalize_advantage and adv_r.size > 1:
            adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
        adv_c = buf.cost_advantages - buf.cost_advantages.mean()
        lam = self.lagrange_multiplier
        out: np.ndarray = ((adv_r - lam * adv_c) / (1.0 + lam)).astype(np.float32)
        return out

    def train(self) -> None:
        """Multiplier step, PPO's update on the penalised advantage, cost critic."""
        j_c = self.episode_cost()
        if j_c is not None:
            self.update_multiplier(j_c)
            self.logger.record("train/episode_cost", j_c)
        self.logger.record("train/lagrange_multiplier", self.lagrange_multiplier)
        self.rollout_buffer.advantages = self.penalized_advantages()
        super().train()
        self.logger.record("train/cost_value_loss", self._train_cost_critic())

    def _train_cost_critic(self) -> float:
        """Regress ``V_c`` on the cost returns; returns the mean minibatch loss."""
        cost_params = list(self.policy.cost_net.parameters())
        losses = []
        for _ in range(self.n_epochs):
            for data in self.rollout_buffer.get(self.batch_size):
                pred = self.policy.predict_costs(data.observations).flatten()
                loss = 0.5 * ((data.cost_returns - pred) ** 2).mean()
                self.policy.optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                th.nn.utils.clip_grad_norm_(cost_params, self.max_grad_norm)
                self.policy.optimizer.step()
                losses.append(loss.item())
        return float(np.mean(losses))
