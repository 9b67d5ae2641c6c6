"""SAPO-RM: the paper's single constrained policy update as an SB3 algorithm.

sb3-contrib's TRPO (``trpo.py``) with constraints. Rollouts are collected by
:class:`sb3_ext.rollouts.CostRollouts`, which also stores the CBF rows of every
visited state (:func:`.constraints.cbf_rows`). Each update (paper Algorithm 1,
app. B), :meth:`SAPORM.train`:

1. on the whole rollout: the advantage surrogate (maximised) and its gradient
   ``g``, the constraints ``J = (J_x, J_y[, J_c])`` and their gradients ``C``,
   the KL and its Fisher-vector product ``H v``;
2. step directions by conjugate gradients, ``H^-1 g`` and ``H^-1 c_k``;
3. in their span, the feasibility check through the dual ``max_{nu>=0}
   -nu^T S nu / 2 + nu^T z`` and the step (:func:`.dual.select_step`):
   feasible, ``D = H^-1 (g - C nu*) / lam*``; infeasible, the recovery step
   ``-sqrt(2 delta / nu^T S nu) H^-1 C nu`` (``-sqrt(2 delta / c^T H^-1 c)
   H^-1 c`` with one constraint);
4. backtracking line search on the KL, the constraints and progress;
5. critic regression ``1/2 (G - V(s))^2`` (and the cost critic's), after the
   actor's step as in TRPO;
6. logging, with TRPO's keys for what TRPO also computes.

Sign conventions, the dual and the settings are derived in docs/saporm.md.
"""

from __future__ import annotations

import copy
from functools import partial
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from sb3_contrib.common.utils import conjugate_gradient_solver, flat_grad
from sb3_contrib.trpo.policies import CnnPolicy, MlpPolicy
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from pcbf_filter.validation import choice, flag, integer, real

from ..rollouts import CostRollouts
from ..start_states import StartStateSampler, with_start_states
from .buffers import SAPORMRolloutBuffer, SAPORMRolloutBufferSamples
from .constraints import (
    AGGREGATIONS,
    AXIS_SELECTIONS,
    action_mean,
    cbf_rows,
    constraint_gradients,
    constraint_values,
)
from .dual import OptimCase, select_step
from .results import LineSearchResult, PolicyTerms, StepProposal
from .settings import (
    _SHORTHANDS,
    PAPER_DEFAULTS,
    PAPER_N_TRAJECTORIES,
    PAPER_TRAJECTORY_LENGTH,
    axis_limits,
    check_env,
    cost_critic_policy,
    filter_config,
)

# The paper's settings are re-exported: sb3_ext.presets imports them from here.
__all__ = [
    "PAPER_DEFAULTS",
    "PAPER_N_TRAJECTORIES",
    "PAPER_TRAJECTORY_LENGTH",
    "SAPORM",
]

SelfSAPORM = TypeVar("SelfSAPORM", bound="SAPORM")

#: Log-key suffixes of the constraints: the two CBF groups, then the cost.
CONSTRAINT_NAMES = ("x", "y", "c")


class SAPORM(CostRollouts):
    """Safety Assured Policy Optimization for Ramp Merging (Udatha et al.).

    TRPO whose policy step solves the paper's linearized problem ``max g^T D``
    s.t. the CBF constraints ``J_x, J_y <= d`` and the KL trust region (app.
    B), with the CBF rows of every visited state taken from the env's
    ``safety_state()`` through :func:`pcbf_filter.constraints_from_states`
    (and, beyond the paper, optionally CPO's expected-cost constraint,
    ``cost_limit``). Logged: TRPO's keys, ``train/optim_case``
    (:class:`~.dual.OptimCase`), ``train/lambda``, ``train/delta_min``,
    ``train/line_search_steps``, per constraint ``k`` in ``x, y[, c]``
    ``train/nu_k``, ``train/constraint_k`` (before), ``..._new`` (after) and
    ``..._dropped``, and with a cost limit ``train/episode_cost``.
    ``rollout/ep_cost_mean`` is :class:`sb3_ext.SafetyLoggingCallback`'s.

    Parameters
    ----------
    policy : str or type
        ``"MlpPolicy"``, ``"CnnPolicy"`` or a class (Box observations; the
        rollout buffer is not a dict buffer).
    env : gym.Env, VecEnv or str
        Must expose ``safety_state() -> pcbf_filter.SafetyState`` (reached
        through wrappers) and have a ``Box`` action space.
    learning_rate, n_steps, batch_size, gamma, gae_lambda, cg_max_steps,
    cg_damping, line_search_shrinking_factor, line_search_max_iter,
    n_critic_updates, normalize_advantage
        As for sb3-contrib's TRPO (``learning_rate`` and ``batch_size`` are the
        critics', ``cg_max_steps`` the CG iterations of ``H^-1 g``).
    constraint_cg_max_steps : int, default 5
        CG iterations for each ``H^-1 c_k`` (inexact CG costs only the step's
        optimality, see :meth:`propose_step`).
    target_kl : float, default 0.01
        Trust-region radius ``delta`` (mean KL).
    kl_tolerance : float, default 0.0
        Line search accepts ``KL <= target_kl * (1 + kl_tolerance)``.
    sub_sampling_factor : int, default 1
        Fisher-vector products use every ``sub_sampling_factor``-th sample
        (:meth:`_subsampled_kl`); everything else keeps the whole rollout.
    constraint_aggregation : {"positive_max", "mean"}
        ``J_k = mean_s (max_m A_k mu - b_k)_+`` (default), or the paper's
        literal ``mean_s max_m (A_k mu - b_k)`` (no positive part).
    constraint_limit : float or pair of floats, default 0.0
        Limits ``(d_x, d_y)``.
    constraint_grad_tol : float, default 1e-8
        Constraints whose gradient norm is below this (e.g. y rows with ``A =
        0`` for a longitudinal action) are excluded from the dual and the
        recovery: the policy cannot change them.
    axis_selection : {"union", "all"}, default "union"
        Which decoupled rows enter ``J``: ``"union"``, a vehicle's x row only
        while ``|dy| < r_safe`` and its y row only while ``|dx| < r_safe``
        (:func:`.constraints.axis_mask`); ``"all"``, both rows always.
    relax_unattainable : bool, default True
        Relax rows no action of the state's box can meet to their best
        attainable value (:func:`.constraints.cbf_rows`, docs/saporm.md).
    cost_limit : float or None, default None
        Beyond the paper: a third constraint, CPO's (Achiam et al. 2017) on
        the expected episode cost ``J_c = E[sum_t info["cost"]] <= cost_limit``
        (steps with a vehicle inside ``r_safe`` on the RampMerge envs;
        :meth:`_constraints`), with a cost critic ``V_c`` trained with the value
        critic (``"MlpPolicy"`` becomes
        :class:`sb3_ext.ppo_lagrangian.CostActorCriticPolicy`). The CBF rows
        constrain each visited state's action; the cost-to-go also steers away
        from states where no action meets them.
    filter_kwargs : dict, optional
        :class:`pcbf_filter.FilterConfig` fields of the CBF rows over SAPORM's
        defaults ``order=1`` (the paper's one-step rows, whose ``J_x, J_y`` are
        Eq. 4) and ``mode="decoupled"``; ``mode="coupled"`` (beyond the paper)
        puts one Euclidean row per vehicle in the first group (one constraint,
        logged as ``x``; the second group is empty and logged as dropped).
        Other fields default as in ``FilterConfig`` (``r_safe=8``,
        ``alpha=0.75``, ``eta=0.99``, ``dt=0.01``, ``noise_form="exact"``).
        Stored once, as :attr:`filter_config`; a misspelt key raises
        :class:`pcbf_filter.UnknownKeyError`.
    r_safe, alpha, eta, cbf_dt, noise_form : optional
        Shorthands for those ``filter_kwargs`` (``cbf_dt`` is ``dt``); giving a
        field both ways raises.
    start_states : StartStateSampler or None, default None
        Training episodes start from this sampler's saved states and
        merge-region distribution (the paper's MBPO-style rollouts): ``env`` is
        wrapped in :class:`sb3_ext.start_states.SavedStateStarts` (a VecEnv
        must already be, see :func:`~sb3_ext.start_states.with_start_states`).
        Not saved with the model; evaluation envs keep their ordinary reset.
    use_sde, sde_sample_freq, rollout_buffer_class, rollout_buffer_kwargs,
    stats_window_size, tensorboard_log, policy_kwargs, verbose, seed, device
        As for sb3-contrib's TRPO. ``rollout_buffer_class`` must subclass
        :class:`SAPORMRolloutBuffer`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
    }
    rollout_buffer_base = SAPORMRolloutBuffer
    rollout_buffer: SAPORMRolloutBuffer

    def __init__(
        self,
        policy: str | type[ActorCriticPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        n_steps: int = 2048,
        batch_size: int = 128,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        cg_max_steps: int = 15,
        cg_damping: float = 0.1,
        constraint_cg_max_steps: int = 5,
        line_search_shrinking_factor: float = 0.8,
        line_search_max_iter: int = 10,
        n_critic_updates: int = 10,
        normalize_advantage: bool = True,
        target_kl: float = 0.01,
        kl_tolerance: float = 0.0,
        sub_sampling_factor: int = 1,
        constraint_aggregation: str = "positive_max",
        constraint_limit: float | tuple[float, float] = 0.0,
        constraint_grad_tol: float = 1e-8,
        axis_selection: str = "union",
        relax_unattainable: bool = True,
        cost_limit: float | None = None,
        filter_kwargs: dict[str, Any] | None = None,
        r_safe: float | None = None,
        alpha: float | None = None,
        eta: float | None = None,
        cbf_dt: float | None = None,
        noise_form: str | None = None,
        start_states: StartStateSampler | None = None,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        """Check SAPORM's own keywords (one statement each), then build SB3's
        part as TRPO does; long only for the flat keyword list."""
        self.cost_limit = (
            None if cost_limit is None else real("cost_limit", cost_limit, low=0.0)
        )
        if self.cost_limit is not None:
            policy = cost_critic_policy(policy)
        shorthands = dict(
            zip(_SHORTHANDS, (r_safe, alpha, eta, cbf_dt, noise_form), strict=True)
        )
        self.filter_config = filter_config(filter_kwargs, shorthands)
        self.constraint_aggregation = choice(
            "constraint_aggregation", constraint_aggregation, AGGREGATIONS
        )
        self.axis_selection = choice("axis_selection", axis_selection, AXIS_SELECTIONS)
        self.constraint_limit = axis_limits(constraint_limit)
        self.target_kl = real("target_kl", target_kl, low=0.0, low_open=True)
        self.cg_damping = real("cg_damping", cg_damping, low=0.0)
        self.constraint_grad_tol = real(
            "constraint_grad_tol", constraint_grad_tol, low=0.0
        )
        self.kl_tolerance = real("kl_tolerance", kl_tolerance, low=0.0)
        self.line_search_shrinking_factor = real(
            "line_search_shrinking_factor",
            line_search_shrinking_factor,
            low=0.0,
            high=1.0,
            low_open=True,
            high_open=True,
        )
        self.cg_max_steps = integer("cg_max_steps", cg_max_steps, low=1)
        self.constraint_cg_max_steps = integer(
            "constraint_cg_max_steps", constraint_cg_max_steps, low=1
        )
        self.line_search_max_iter = integer(
            "line_search_max_iter", line_search_max_iter, low=1
        )
        self.n_critic_updates = integer("n_critic_updates", n_critic_updates, low=1)
        self.batch_size = integer("batch_size", batch_size, low=1)
        self.sub_sampling_factor = integer(
            "sub_sampling_factor", sub_sampling_factor, low=1
        )
        self.normalize_advantage = flag("normalize_advantage", normalize_advantage)
        self.relax_unattainable = flag("relax_unattainable", relax_unattainable)
        self.start_states = start_states
        super().__init__(
            policy,
            with_start_states(env, start_states),
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=0.0,
            vf_coef=0.0,
            max_grad_norm=0.0,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            # Checked by check_env with a typed error instead of SB3's assert.
            supported_action_spaces=None,
        )
        if self.env is not None:
            check_env(self.env)
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def with_paper_defaults(
        cls, policy: str | type[ActorCriticPolicy], env: GymEnv | str, **overrides: Any
    ) -> SAPORM:
        """Build SAPORM with :data:`PAPER_DEFAULTS` (``overrides`` win).

        ``n_steps`` is divided by the number of envs so a rollout holds the
        paper's 2000 transitions; time-limit the env to
        :data:`PAPER_TRAJECTORY_LENGTH` steps to reproduce its trajectories.
        """
        kwargs = copy.deepcopy(PAPER_DEFAULTS)
        # A field set in filter_kwargs replaces the paper's shorthand for it.
        given = overrides.get("filter_kwargs") or {}
        for short, name in _SHORTHANDS.items():
            if name in given:
                kwargs.pop(short, None)
        model = cls(policy, env, _init_setup_model=False, **{**kwargs, **overrides})
        if "n_steps" not in overrides and model.n_envs > 1:
            model.n_steps = max(1, PAPER_DEFAULTS["n_steps"] // model.n_envs)
        model._setup_model()
        return model

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        assert self.env is not None
        check_env(self.env)

    def _excluded_save_params(self) -> list[str]:
        # The start-state pool belongs to the training run, like the env.
        return [*super()._excluded_save_params(), "start_states"]

    @property
    def uses_cost(self) -> bool:
        """Whether the cost constraint (``cost_limit``) is on."""
        return self.cost_limit is not None

    def constraint_limits(self) -> np.ndarray:
        """``(d_x, d_y)``, and ``cost_limit`` if the cost constraint is on."""
        limits = list(self.constraint_limit)
        if self.cost_limit is not None:
            limits.append(self.cost_limit)
        return np.asarray(limits, dtype=np.float64)

    def _step_extras(self, env: VecEnv) -> dict[str, Any]:
        """The CBF rows of the envs' current states (:func:`.constraints.cbf_rows`),
        built before ``env.step``: after an auto-reset, of the reset state."""
        A, b, valid = cbf_rows(
            env.env_method("safety_state"),
            self.filter_config,
            self.axis_selection,
            self.relax_unattainable,
        )
        return {"cbf_A": A, "cbf_b": b, "cbf_valid": valid}

    def _predict_costs(self, obs: th.Tensor) -> th.Tensor | None:
        return super()._predict_costs(obs) if self.uses_cost else None

    def hessian_vector_product(
        self,
        params: list[nn.Parameter],
        grad_kl: th.Tensor,
        vector: th.Tensor,
        retain_graph: bool = True,
    ) -> th.Tensor:
        """Damped Fisher-vector product (as sb3-contrib's TRPO)."""
        jacobian_vector_product = (grad_kl * vector).sum()
        return (
            flat_grad(jacobian_vector_product, params, retain_graph=retain_graph)
            + self.cg_damping * vector
        )

    def train(self) -> None:
        """One SAPO-RM update on the collected rollout (the module's steps)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        data: SAPORMRolloutBufferSamples = next(
            iter(self.rollout_buffer.get(batch_size=None))
        )
        actor_params = self.actor_parameters(data.observations)
        # 1. Surrogate, KL, constraints and their gradients on the whole batch.
        terms = self.policy_terms(data, actor_params)
        # 2-3. CG directions and the constrained step (or recovery) in their span.
        proposal = self.propose_step(terms.g, terms.C, terms.J, terms.hvp)
        # 4. Backtracking line search.
        search = self._line_search(data, actor_params, terms, proposal)
        # 5. Critic regression, as TRPO after the actor's step (the advantages
        # were fixed at collection time; the actor does not read the critics).
        value_losses = self._update_critic(actor_params)
        # 6. Logs.
        self._n_updates += 1
        explained_var = explained_variance(
            self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()
        )
        log = self.logger.record
        log("train/policy_objective", search.policy_objective)
        log("train/value_loss", float(np.mean(value_losses)))
        log("train/kl_divergence_loss", search.kl_divergence)
        log("train/explained_variance", explained_var)
        log("train/is_line_search_success", float(search.is_line_search_success))
        if hasattr(self.policy, "log_std"):
            log("train/std", th.exp(self.policy.log_std).mean().item())
        log("train/optim_case", int(proposal.case))
        log("train/lambda", proposal.lam)
        log("train/delta_min", proposal.delta_min)
        log("train/line_search_steps", search.steps)
        for k, axis in enumerate(CONSTRAINT_NAMES[: len(terms.J)]):
            log(f"train/nu_{axis}", float(proposal.nu[k]))
            log(f"train/constraint_{axis}", float(terms.J[k]))
            log(f"train/constraint_{axis}_new", float(search.J[k]))
            log(f"train/constraint_{axis}_dropped", float(not proposal.used[k]))
        if self.uses_cost:
            cost = terms.episode_cost
            log("train/episode_cost", float("nan") if cost is None else cost)
        log("train/n_updates", self._n_updates, exclude="tensorboard")

    def actor_parameters(self, observations: th.Tensor) -> list[nn.Parameter]:
        """Parameters the action distribution depends on (TRPO's selection)."""
        dist = self.policy.get_distribution(observations[:1])
        probe = dist.log_prob(dist.mode().detach()).sum()
        params = []
        for name, param in self.policy.named_parameters():
            if "value" in name:
                continue
            (grad,) = th.autograd.grad(
                probe, param, retain_graph=True, allow_unused=True
            )
            if grad is not None:
                params.append(param)
        return params

    def _update_critic(self, actor_params: list[nn.Parameter]) -> list[float]:
        """Critic regression ``1/2 (G - V(s))^2`` (plus the cost critic's on the
        cost returns) for ``n_critic_updates`` epochs; returns the value losses.

        Indexes the flattened buffer arrays directly: copying the actions and
        CBF rows per minibatch cost more than the regression itself."""
        actor_ids = {id(p) for p in actor_params}
        critic_params = [p for p in self.policy.parameters() if id(p) not in actor_ids]
        buf = self.rollout_buffer
        observations = buf.to_torch(buf.observations)
        returns = buf.to_torch(buf.returns.flatten())
        cost_returns = buf.to_torch(buf.cost_returns.flatten())
        n = returns.shape[0]
        losses = []
        for _ in range(self.n_critic_updates):
            # The global numpy RNG is the one SB3 seeds (as RolloutBuffer.get).
            perm = np.random.permutation(n)  # noqa: NPY002
            order = th.as_tensor(perm, device=returns.device)
            for start in range(0, n, self.batch_size):
                idx = order[start : start + self.batch_size]
                values_pred = self.policy.predict_values(observations[idx]).flatten()
                value_loss = 0.5 * ((returns[idx] - values_pred) ** 2).mean()
                losses.append(value_loss.item())
                if self.uses_cost:
                    # The cost net sees detached features: this term moves it only.
                    costs_pred = self.policy.predict_costs(observations[idx]).flatten()  # type: ignore[operator]
                    value_loss = (
                        value_loss
                        + 0.5 * ((cost_returns[idx] - costs_pred) ** 2).mean()
                    )
                self.policy.optimizer.zero_grad()
                # Only critic parameters get gradients: the KL bound owns the actor.
                grads = th.autograd.grad(value_loss, critic_params, allow_unused=True)
                for param, grad in zip(critic_params, grads, strict=True):
                    param.grad = grad
                self.policy.optimizer.step()
        return losses

    def policy_terms(
        self, data: SAPORMRolloutBufferSamples, actor_params: list[nn.Parameter]
    ) -> PolicyTerms:
        """Surrogate (TRPO's ``mean(ratio A)``), KL, ``J`` (:meth:`_constraints`)
        and their gradients at the current policy."""
        with th.no_grad():
            old_distribution = copy.copy(
                self.policy.get_distribution(data.observations)
            )
        kl_sub, fvp_samples = self._subsampled_kl(data.observations)
        distribution = self.policy.get_distribution(data.observations)
        log_prob = distribution.log_prob(data.actions)
        advantages = data.advantages
        if self.normalize_advantage and advantages.numel() > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_prob - data.old_log_prob)
        policy_objective = (advantages * ratio).mean()
        if kl_sub is None:
            kl_div = kl_divergence(distribution, old_distribution).mean()
        else:
            kl_div = kl_sub
        cost_advantages, episode_cost = None, None
        if self.uses_cost:
            episode_cost = self.episode_cost()
            cost_advantages = data.cost_advantages - data.cost_advantages.mean()
        J = self._constraints(distribution, data, ratio, cost_advantages, episode_cost)

        self.policy.optimizer.zero_grad()
        kl_grads = th.autograd.grad(kl_div, actor_params, create_graph=True)
        grad_kl = th.cat([gk.reshape(-1) for gk in kl_grads])
        g = flat_grad(policy_objective, actor_params, retain_graph=True)
        return PolicyTerms(
            objective=policy_objective.detach(),
            advantages=advantages,
            old_distribution=old_distribution,
            J=J.detach().cpu().numpy().astype(np.float64),
            g=g.detach(),
            C=constraint_gradients(J, actor_params),
            hvp=partial(self.hessian_vector_product, actor_params, grad_kl),
            fvp_samples=fvp_samples,
            cost_advantages=cost_advantages,
            episode_cost=episode_cost,
        )

    def _subsampled_kl(self, observations: th.Tensor) -> tuple[th.Tensor | None, int]:
        """The mean KL on every ``sub_sampling_factor``-th sample, for the
        Fisher only, and that sample count (None and all samples at factor 1).

        Fisher-vector products (the KL Hessian of the CG solves and the step's
        Gram matrix) dominate an update's cost; as in Schulman's thesis (pp.
        40-42) they may use a subsample, uniform since the buffer is shuffled.
        The surrogate gradient, ``J``, its gradients and the line search keep
        the whole rollout, so a subsampled metric changes the step's shape,
        never the constraints it is checked against (sb3-contrib's TRPO
        subsamples its whole actor step; here that would change the CBF
        constraint enforced). The KL itself is 0 here, only its Hessian
        matters. Called before the full-batch distribution: SB3's
        get_distribution() refills one shared distribution object.
        """
        if self.sub_sampling_factor == 1:
            return None, int(observations.shape[0])
        obs_sub = observations[:: self.sub_sampling_factor]
        with th.no_grad():
            old_sub = copy.copy(self.policy.get_distribution(obs_sub))
        new_sub = self.policy.get_distribution(obs_sub)
        return kl_divergence(new_sub, old_sub).mean(), int(obs_sub.shape[0])

    def _constraints(
        self,
        distribution: Any,
        data: SAPORMRolloutBufferSamples,
        ratio: th.Tensor,
        cost_advantages: th.Tensor | None,
        episode_cost: float | None,
    ) -> th.Tensor:
        """``(J_x, J_y)`` of the policy means on the rollout's CBF rows
        (:func:`.constraints.constraint_values`), then, with
        ``cost_advantages``, CPO's ``J_c ~ J_c(old) + mean(ratio A_c) / (1 -
        gamma)``: ``J_c(old)`` is the mean cost of the rollout's finished
        episodes (the recent-episode window if none finished), ``A_c`` the
        centred GAE of ``V_c`` on the costs. Before any episode has ended there
        is no measurement: the constraint then sits at its limit with no
        gradient (``0 * ...``), so it is dropped from that update.
        Differentiable, shape (2,) or (3,).
        """
        box = self.action_space if self.policy.squash_output else None
        J = constraint_values(
            action_mean(distribution, box),  # type: ignore[arg-type]
            data.cbf_A,
            data.cbf_b,
            data.cbf_valid,
            self.constraint_aggregation,
        )
        if cost_advantages is None:
            return J
        horizon = 1.0 / (1.0 - self.gamma) if self.gamma < 1.0 else float(self.n_steps)
        surrogate = (ratio * cost_advantages).mean() * horizon
        if episode_cost is None:
            J_c = 0.0 * surrogate + float(self.cost_limit or 0.0)
        else:
            J_c = surrogate + float(episode_cost)
        return th.cat([J, J_c.reshape(1)])

    def propose_step(
        self,
        g: th.Tensor,
        constraint_grads: th.Tensor,
        constraint_values: np.ndarray,
        hvp: Any,
    ) -> StepProposal:
        """The full step of the linearized problem (paper app. B, SB3 signs).

        1. Constraints whose gradient norm is below ``constraint_grad_tol`` are
           left out;
        2. conjugate gradients give ``X = [H^-1 g, H^-1 c_k ...]``;
        3. the dual is solved exactly in their span with Gram matrix ``X^T H X``
           (exact Fisher-vector products, :func:`.dual.select_step`), so the
           step meets the quadratic KL model and the linearized constraints
           exactly even when CG is inexact; without constraints it is TRPO's
           step ``sqrt(2 delta / x^T H x) x``.

        Parameters
        ----------
        g : Tensor, shape (n,)
            Gradient of the surrogate (to be maximised).
        constraint_grads : Tensor, shape (m, n)
            ``grad J_x``, ``grad J_y`` (and ``grad J_c`` with a cost limit).
        constraint_values : ndarray, shape (m,)
            ``J_x``, ``J_y`` (and ``J_c``).
        hvp : callable
            ``v -> H v`` (damped Fisher).
        """
        z_all = (
            np.asarray(constraint_values, dtype=np.float64) - self.constraint_limits()
        )
        norms = constraint_grads.norm(dim=1).detach().cpu().numpy()
        used = norms > self.constraint_grad_tol
        idx = [k for k in range(z_all.shape[0]) if used[k]]

        x_g = conjugate_gradient_solver(hvp, g, max_iter=self.cg_max_steps)
        basis = [x_g]
        for k in idx:
            basis.append(
                conjugate_gradient_solver(
                    hvp, constraint_grads[k], max_iter=self.constraint_cg_max_steps
                )
            )
        X = th.stack(basis, dim=1)  # (n, p)
        HX = th.stack([hvp(X[:, j]) for j in range(X.shape[1])], dim=1)
        Xd = X.double()
        step = select_step(
            gram=(Xd.T @ HX.double()).cpu().numpy(),
            g_hat=(Xd.T @ g.double()).cpu().numpy(),
            C_hat=(Xd.T @ constraint_grads[idx].double().T).cpu().numpy(),  # (p, m)
            z_all=z_all,
            used=used,
            delta=self.target_kl,
        )
        XT = X @ th.as_tensor(step.basis, dtype=X.dtype, device=X.device)  # (n, p')
        direction = XT @ th.as_tensor(step.w, dtype=X.dtype, device=X.device)
        return StepProposal(**vars(step), direction=direction)

    def _line_search(
        self,
        data: SAPORMRolloutBufferSamples,
        actor_params: list[nn.Parameter],
        terms: PolicyTerms,
        proposal: StepProposal,
    ) -> LineSearchResult:
        """Backtrack ``proposal.direction`` until the step is accepted (TRPO's loop).

        A step is accepted when its mean KL is within ``target_kl (1 +
        kl_tolerance)``, no constraint gets worse than ``max(J_old, d)`` and it
        makes progress: a higher surrogate, or (in recovery, or when the
        linearized gain is not positive) a lower total violation of the used
        constraints. The actor keeps the accepted step, or its old parameters.
        """
        J_old = terms.J
        original = [p.detach().clone() for p in actor_params]
        limits = self.constraint_limits()
        tol = 1e-6 * np.maximum(1.0, np.abs(J_old))
        old_violation = float(np.sum(np.maximum(J_old - limits, 0.0)[proposal.used]))
        by_violation = (
            proposal.case == OptimCase.RECOVERY or proposal.expected_improvement <= 0
        )
        coef = 1.0
        with th.no_grad():
            for steps in range(1, self.line_search_max_iter + 1):
                self._set_params(actor_params, original, coef * proposal.direction)
                kl, objective, J_try = self._evaluate_step(data, terms)
                violation = float(
                    np.sum(np.maximum(J_try - limits, 0.0)[proposal.used])
                )
                if by_violation:
                    progress = violation < old_violation
                else:
                    progress = objective > float(terms.objective)
                if (
                    kl <= self.target_kl * (1.0 + self.kl_tolerance)
                    and bool(np.all(J_try <= np.maximum(J_old, limits) + tol))
                    and progress
                ):
                    return LineSearchResult(True, steps, kl, objective, J_try)
                coef *= self.line_search_shrinking_factor
            self._set_params(actor_params, original, None)
        objective_old = float(terms.objective.item())
        return LineSearchResult(
            False, self.line_search_max_iter, 0.0, objective_old, J_old
        )

    def _evaluate_step(
        self, data: SAPORMRolloutBufferSamples, terms: PolicyTerms
    ) -> tuple[float, float, np.ndarray]:
        """Mean KL from the old policy, surrogate and ``J`` of the current actor."""
        dist_new = self.policy.get_distribution(data.observations)
        ratio = th.exp(dist_new.log_prob(data.actions) - data.old_log_prob)
        objective = (terms.advantages * ratio).mean()
        kl = kl_divergence(dist_new, terms.old_distribution).mean()
        J = self._constraints(
            dist_new, data, ratio, terms.cost_advantages, terms.episode_cost
        )
        return float(kl), float(objective), J.cpu().numpy().astype(np.float64)

    @staticmethod
    def _set_params(
        params: list[nn.Parameter], original: list[th.Tensor], step: th.Tensor | None
    ) -> None:
        """Set ``params`` to ``original + step`` (``original`` if None)."""
        start = 0
        for param, orig in zip(params, original, strict=True):
            n = param.numel()
            if step is None:
                param.data = orig.clone()
            else:
                param.data = orig + step[start : start + n].view_as(orig)
            start += n

    def learn(
        self: SelfSAPORM,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "SAPORM",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSAPORM:
        """SB3's ``learn``, logging under ``tb_log_name="SAPORM"``."""
        return super().learn(
            total_timesteps,
            callback,
            log_interval,
            tb_log_name,
            reset_num_timesteps,
            progress_bar,
        )
