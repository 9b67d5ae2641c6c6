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

The rollouts (``info["cost"]``, ``V_c(s)``, the episode costs behind ``J_c``)
are collected by :class:`sb3_ext.rollouts.CostRollouts` into a
:class:`sb3_ext.rollouts.CostRolloutBuffer`, as SAPORM's are.
"""

from __future__ import annotations

from functools import partial
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from torch import nn

from pcbf_filter.errors import InvalidTypeError
from pcbf_filter.validation import real

from .rollouts import CostRolloutBuffer, CostRollouts

__all__ = ["CostActorCriticPolicy", "PPOLagrangian"]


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


class PPOLagrangian(CostRollouts, PPO):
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
        self.cost_limit = real("cost_limit", cost_limit)
        self.lagrangian_lr = real("lagrangian_lr", lagrangian_lr, low=0.0)
        self.lagrange_multiplier = real(
            "initial_multiplier", initial_multiplier, low=0.0
        )
        self.max_multiplier = (
            None
            if max_multiplier is None
            else real("max_multiplier", max_multiplier, low=self.lagrange_multiplier)
        )
        super().__init__(policy, env, _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if isinstance(self.observation_space, spaces.Dict):
            raise InvalidTypeError("env", "PPOLagrangian takes no Dict observations")
        super()._setup_model()
        if not isinstance(self.policy, CostActorCriticPolicy):
            raise InvalidTypeError(
                "policy", "PPOLagrangian needs a CostActorCriticPolicy (a cost critic)"
            )

    # ------------------------------------------------------------------ update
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
                loss.backward()
                th.nn.utils.clip_grad_norm_(cost_params, self.max_grad_norm)
                self.policy.optimizer.step()
                losses.append(loss.item())
        return float(np.mean(losses))
