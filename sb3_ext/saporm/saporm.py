"""SAPO-RM: the paper's single constrained policy update as an SB3 algorithm.

Shaped like sb3-contrib's TRPO. Each iteration (paper Algorithm 1, app. B):

1. critic regression ``1/2 (G - V(s))^2``;
2. ``g`` = gradient of the advantage surrogate (maximised), ``C = [grad J_x,
   grad J_y]``, Fisher-vector products and conjugate gradients;
3. feasibility check through the dual ``max_{nu>=0} -nu^T S nu / 2 + nu^T z``;
4. feasible: ``D = H^-1 (g - C nu*) / lam*``; infeasible: the recovery step
   ``-sqrt(2 delta / nu^T S nu) H^-1 C nu`` (``-sqrt(2 delta / c^T H^-1 c) H^-1 c``
   with one constraint);
5. backtracking line search (:meth:`SAPORM._line_search`).

The layout follows sb3-contrib's ``trpo.py``: ``train`` runs the steps,
``hessian_vector_product`` is TRPO's, the log keys TRPO also writes keep its
names (``train/kl_divergence_loss``, ``train/is_line_search_success``, ...);
the numpy part of steps 3-4 (subspace, feasibility, case) is
:func:`.dual.select_step`. ``rollout/ep_cost_mean`` is
:class:`sb3_ext.SafetyLoggingCallback`'s.

Sign conventions, the dual and the settings are derived in docs/saporm.md.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.utils import conjugate_gradient_solver, flat_grad
from sb3_contrib.trpo.policies import CnnPolicy, MlpPolicy
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance, obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from pcbf_filter import FilterConfig, constraints_from_states
from pcbf_filter.errors import InvalidArgumentError

from ..ppo_lagrangian import CostActorCriticPolicy
from ..start_states import StartStateSampler, with_start_states
from .buffers import N_AXES, SAPORMRolloutBuffer, SAPORMRolloutBufferSamples
from .dual import OptimCase, select_step

__all__ = [
    "PAPER_DEFAULTS",
    "SAPORM",
    "LineSearchResult",
    "OptimCase",
    "PolicyTerms",
    "StepProposal",
]

SelfSAPORM = TypeVar("SelfSAPORM", bound="SAPORM")


def _recent_mean(rollout: list[float], window: deque[float]) -> float | None:
    """Mean episode cost of the last rollout, else of the window, else None."""
    if rollout:
        return float(np.mean(rollout))
    if window:
        return float(np.mean(window))
    return None


AXIS_NAMES = ("x", "y")
#: Log-key suffixes of the constraints: the two CBF groups, then the cost.
CONSTRAINT_NAMES = (*AXIS_NAMES, "c")
AGGREGATIONS = ("positive_max", "mean", "worst_state")
AXIS_SELECTIONS = ("union", "all")

#: Settings reported in the paper (app. C, sec. 4.1.2). The paper's "100
#: trajectories of length 20 per epoch" is ``n_steps * n_envs = 2000`` with the
#: environment time-limited to 20 steps (e.g. ``gym.make(id,
#: max_episode_steps=20)``); the algorithm cannot impose episode length itself.
PAPER_DEFAULTS: dict[str, Any] = {
    "policy_kwargs": {"net_arch": {"pi": [256, 256], "vf": [256]}},
    "n_steps": 2000,
    "alpha": 0.75,
    "eta": 0.99,
    "cbf_dt": 0.01,
    "r_safe": 8.0,
}
PAPER_TRAJECTORY_LENGTH = 20
#: SAPORM's keyword shorthands -> the FilterConfig field each one sets.
_SHORTHANDS = {
    "r_safe": "r_safe",
    "alpha": "alpha",
    "eta": "eta",
    "cbf_dt": "dt",
    "noise_form": "noise_form",
}
PAPER_N_TRAJECTORIES = 100


@dataclass(frozen=True)
class StepProposal:
    """The full (line-search coefficient 1) step of one update.

    Attributes
    ----------
    direction : Tensor, shape (n_params,)
        Step in flattened actor-parameter space.
    case : OptimCase
    lam : float
        Trust-region multiplier ``lam*`` (0 in recovery).
    nu : ndarray, shape (2,)
        Multipliers of (J_x, J_y); 0 for constraints excluded from the dual.
    used : ndarray of bool, shape (2,)
        Constraints that entered the dual (non-negligible gradient).
    delta_min : float
        Optimal value of the feasibility problem.
    expected_improvement : float
        ``g^T D`` (linearized surrogate gain).
    linearized : ndarray, shape (2,)
        ``z + C^T D`` for the used constraints (nan for the others).
    """

    direction: th.Tensor
    case: OptimCase
    lam: float
    nu: np.ndarray
    used: np.ndarray
    delta_min: float
    expected_improvement: float
    linearized: np.ndarray


@dataclass(frozen=True)
class LineSearchResult:
    """Outcome of :meth:`SAPORM._line_search`.

    Attributes
    ----------
    is_line_search_success : bool
        Whether a step was accepted (TRPO's name).
    steps : int
        Tries used.
    coefficient : float
        Fraction of the full step taken (0 if rejected).
    kl_divergence : float
        Mean KL of the accepted step (0 if rejected).
    policy_objective : float
        Surrogate after the update (the old one if rejected).
    J : ndarray, shape (2,)
        ``(J_x, J_y)`` after the update (the old ones if rejected).
    """

    is_line_search_success: bool
    steps: int
    coefficient: float
    kl_divergence: float
    policy_objective: float
    J: np.ndarray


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


class SAPORM(OnPolicyAlgorithm):
    """Safety Assured Policy Optimization for Ramp Merging (Udatha et al.).

    A TRPO-style on-policy algorithm whose policy step solves the paper's
    linearized problem ``max g^T D`` s.t. the two CBF constraints
    ``J_x, J_y <= d`` and the KL trust region (app. B), with the CBF rows of every
    visited state taken from the env's ``safety_state()`` through
    :func:`pcbf_filter.constraints_from_states` in ``mode="decoupled"`` (and,
    beyond the paper, optionally CPO's expected-cost constraint, ``cost_limit``).

    Parameters
    ----------
    policy : str or type
        ``"MlpPolicy"``, ``"CnnPolicy"`` or a class (Box observations; the
        rollout buffer is not a dict buffer).
    env : gym.Env, VecEnv or str
        Must expose ``safety_state() -> pcbf_filter.SafetyState`` (reached through
        wrappers) and have a ``Box`` action space.
    learning_rate : float or schedule, default 1e-3
        Critic learning rate.
    n_steps : int, default 2048
        Steps per env per update.
    batch_size : int, default 128
        Critic minibatch size.
    gamma, gae_lambda : float
        Discount and GAE factor.
    cg_max_steps : int, default 15
        Conjugate-gradient iterations for ``H^-1 g`` (as TRPO).
    constraint_cg_max_steps : int, default 5
        CG iterations for each ``H^-1 c_k``. The dual is solved exactly in the
        span of the CG solutions, so a shorter solve only costs optimality of the
        step, never the KL model or the linearized constraints.
    cg_damping : float, default 0.1
        Damping added to the Fisher-vector product.
    line_search_shrinking_factor : float, default 0.8
    line_search_max_iter : int, default 10
    n_critic_updates : int, default 10
        Critic epochs per update.
    normalize_advantage : bool, default True
    target_kl : float, default 0.01
        Trust-region radius ``delta`` (mean KL).
    kl_tolerance : float, default 0.0
        Line search accepts ``KL <= target_kl * (1 + kl_tolerance)``.
    sub_sampling_factor : int, default 1
        Fisher-vector products (the KL Hessian of the CG solves and the step's
        Gram matrix) use every ``sub_sampling_factor``-th sample of the
        (shuffled) rollout, as in Schulman's thesis (pp. 40-42): they dominate
        the cost of an update. The surrogate gradient, the constraints ``J``
        and their gradients and the line search's KL and ``J`` checks keep the
        whole rollout, so a subsampled metric changes the step's shape, never
        the constraints it is checked against. (sb3-contrib's TRPO subsamples
        its whole actor step; here that would also change the CBF constraint
        being enforced.) ``1`` uses every sample.
    constraint_aggregation : {"positive_max", "mean", "worst_state"}
        Default ``"positive_max"``:
        ``J_k = mean_s (max_m A_k mu - b_k)_+``, the paper's literal
        ``J_k = mean_s max_m (A_k mu - b_k)`` (no positive part), or (beyond
        the paper) ``J_k = max_s (max_m A_k mu - b_k)_+``: the worst state of
        the rollout instead of the mean over states.
    constraint_limit : float or pair of floats, default 0.0
        Limits ``(d_x, d_y)``.
    constraint_grad_tol : float, default 1e-8
        Constraints whose gradient norm is below this (e.g. y rows with ``A = 0``
        for a longitudinal action) are excluded from the dual and the recovery:
        the policy cannot change them. Logged as ``train/constraint_x_dropped``.
    axis_selection : {"union", "all"}, default "union"
        Which decoupled rows enter ``J``. ``"union"``: a vehicle is clear if it
        is ``r_safe`` away along either axis, so its x row counts only while
        ``|dy| < r_safe`` and its y row only while ``|dx| < r_safe``. ``"all"``:
        both rows always (a vehicle within ``r_safe`` along one axis counts
        however far away it is along the other).
    relax_unattainable : bool, default True
        Raise each row's ``b`` to ``min_{a in box} A a`` when no action of the
        state's action box (``SafetyState.action_low/high``) meets it, so ``J``
        measures only the violation the policy can avoid (see docs/saporm.md).
    cost_limit : float or None, default None
        Beyond the paper: a third constraint, CPO's (Achiam et al. 2017) on the
        expected episode cost ``J_c = E[sum_t info["cost"]]`` (steps with a
        vehicle inside ``r_safe`` on the RampMerge envs), ``J_c <= cost_limit``.
        ``J_c`` of the rollout's finished episodes (the recent-episode window
        if none finished) plus the surrogate ``mean(ratio A_c) / (1 - gamma)``
        of the cost advantages of a cost critic (``V_c``, trained with the value
        critic on TD(lambda) cost returns; ``"MlpPolicy"`` becomes
        :class:`sb3_ext.ppo_lagrangian.CostActorCriticPolicy`). The CBF rows
        constrain the action of each visited state; the cost-to-go also steers
        away from states where no action meets them. ``None``: the paper's two
        constraints only.
    filter_kwargs : dict, optional
        :class:`pcbf_filter.FilterConfig` fields of the CBF rows, over SAPORM's
        defaults ``order=1`` (the paper's one-step rows, whose ``J_x, J_y`` are
        Eq. 4) and ``mode="decoupled"``; ``mode="coupled"`` (beyond the paper)
        puts one Euclidean row per vehicle in the first group (one constraint,
        logged as ``x``; ``axis_selection`` does not apply, the second group is
        empty and logged as dropped); the other
        fields default as in ``FilterConfig`` (``r_safe=8``, ``alpha=0.75``,
        ``eta=0.99``, ``dt=0.01``, ``noise_form="exact"``). Stored once, as
        :attr:`filter_config`. A misspelt key raises
        :class:`pcbf_filter.UnknownKeyError`.
    r_safe, alpha, eta, cbf_dt, noise_form : optional
        Shorthands for those ``filter_kwargs`` (``cbf_dt`` is ``dt``): each one
        given overrides the config's field; giving a field both ways raises.
    deterministic_episodes : float, default 0.0
        Beyond the paper: the share of training episodes (drawn per episode,
        from the global numpy RNG SB3 seeds) driven by the policy's *mean*
        action, the policy a user deploys with ``predict(obs,
        deterministic=True)``. Their states add CBF rows to ``J`` (so the rows
        bind where the deployed policy goes, not only where the exploring one
        does); they are left out of the surrogate and the critics, which stay
        on-policy. With ``cost_limit``, ``J_c``'s measured value is the larger
        of the sampled and the mean-action episodes' costs (the gradient stays
        the sampled one's). ``0``: every episode samples its actions (the
        paper). In ``[0, 1)``.
    log_std_final : float or None, default None
        Beyond the paper: anneal the Gaussian policy's log standard deviation
        linearly over the training run, from its initial value
        (``policy_kwargs["log_std_init"]``, SB3's 0 by default) to this one,
        instead of learning it. The env clips a sample to the action box, so
        with the std near its initial 1 the exploring policy drives milder
        actions than its clipped mean, which ``predict(obs,
        deterministic=True)`` deploys (``benchmarks/saporm_deployed.py``);
        annealing lets the last updates see, and constrain, nearly the
        deployed behaviour while the first still explore. Set at the start of
        each rollout; ``log_std`` is left out of the trust-region step. Needs
        a policy with a state-independent ``log_std`` (not ``use_sde``).
    start_states : StartStateSampler or None, default None
        Training episodes start from this sampler's saved states and merge-region
        distribution (the paper's MBPO-style rollouts): ``env`` is wrapped in
        :class:`sb3_ext.start_states.SavedStateStarts` (a VecEnv must already be,
        see :func:`~sb3_ext.start_states.with_start_states`). Not saved with the
        model; evaluation envs keep their ordinary reset.
    use_sde, sde_sample_freq, rollout_buffer_class, rollout_buffer_kwargs,
    stats_window_size, tensorboard_log, policy_kwargs, verbose, seed, device
        As for sb3-contrib's TRPO. ``rollout_buffer_class`` must subclass
        :class:`SAPORMRolloutBuffer`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
    }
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
        deterministic_episodes: float = 0.0,
        log_std_final: float | None = None,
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
        # Validate our own settings before SB3 builds anything.
        if cost_limit is not None:
            if isinstance(cost_limit, bool) or not isinstance(
                cost_limit, (int, float, np.integer, np.floating)
            ):
                raise TypeError(
                    f"cost_limit: expected a float or None, got {cost_limit!r}"
                )
            if not (np.isfinite(cost_limit) and cost_limit >= 0):
                raise InvalidArgumentError(
                    "cost_limit", f"must be finite and >= 0, got {cost_limit!r}"
                )
            if policy == "MlpPolicy":
                policy = CostActorCriticPolicy
            elif not (isinstance(policy, type) and hasattr(policy, "predict_costs")):
                raise TypeError(
                    "policy: a cost constraint needs a policy with a cost critic "
                    "(predict_costs), e.g. 'MlpPolicy' or CostActorCriticPolicy"
                )
        shorthands = (r_safe, alpha, eta, cbf_dt, noise_form)
        self.filter_config = self._make_filter_config(
            filter_kwargs,
            dict(zip(_SHORTHANDS, shorthands, strict=True)),
        )
        if constraint_aggregation not in AGGREGATIONS:
            raise ValueError(
                f"constraint_aggregation: must be one of {AGGREGATIONS}, "
                f"got {constraint_aggregation!r}"
            )
        if axis_selection not in AXIS_SELECTIONS:
            raise ValueError(
                f"axis_selection: must be one of {AXIS_SELECTIONS}, "
                f"got {axis_selection!r}"
            )
        limits = np.broadcast_to(
            np.asarray(constraint_limit, dtype=np.float64), (N_AXES,)
        )
        if not np.all(np.isfinite(limits)):
            raise ValueError(
                f"constraint_limit: must be finite, got {constraint_limit!r}"
            )
        for name, value, strict in (
            ("target_kl", target_kl, True),
            ("cg_damping", cg_damping, False),
            ("constraint_grad_tol", constraint_grad_tol, False),
            ("kl_tolerance", kl_tolerance, False),
        ):
            ok = np.isfinite(value) and (value > 0 if strict else value >= 0)
            if not ok:
                bound = "> 0" if strict else ">= 0"
                raise ValueError(f"{name}: must be finite and {bound}, got {value}")
        if not 0.0 < line_search_shrinking_factor < 1.0:
            raise ValueError(
                "line_search_shrinking_factor: must be in (0, 1), "
                f"got {line_search_shrinking_factor}"
            )
        for name, ivalue in (
            ("cg_max_steps", cg_max_steps),
            ("constraint_cg_max_steps", constraint_cg_max_steps),
            ("line_search_max_iter", line_search_max_iter),
            ("n_critic_updates", n_critic_updates),
            ("batch_size", batch_size),
        ):
            if int(ivalue) < 1:
                raise ValueError(f"{name}: must be >= 1, got {ivalue}")
        if isinstance(sub_sampling_factor, bool) or not isinstance(
            sub_sampling_factor, (int, np.integer)
        ):
            raise TypeError(
                "sub_sampling_factor: expected an int, got "
                f"{type(sub_sampling_factor).__name__}"
            )
        if sub_sampling_factor < 1:
            raise InvalidArgumentError(
                "sub_sampling_factor", f"must be >= 1, got {sub_sampling_factor}"
            )

        if isinstance(deterministic_episodes, bool) or not isinstance(
            deterministic_episodes, (int, float, np.integer, np.floating)
        ):
            raise TypeError(
                "deterministic_episodes: expected a float, "
                f"got {type(deterministic_episodes).__name__}"
            )
        if not 0.0 <= float(deterministic_episodes) < 1.0:
            raise InvalidArgumentError(
                "deterministic_episodes",
                f"must be in [0, 1), got {deterministic_episodes!r}",
            )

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
            # Checked below with a TypeError instead of SB3's assert.
            supported_action_spaces=None,
        )
        if self.env is not None:
            self._check_env(self.env)

        self.normalize_advantage = normalize_advantage
        self.batch_size = int(batch_size)
        self.cg_max_steps = int(cg_max_steps)
        self.constraint_cg_max_steps = int(constraint_cg_max_steps)
        self.cg_damping = float(cg_damping)
        self.line_search_shrinking_factor = float(line_search_shrinking_factor)
        self.line_search_max_iter = int(line_search_max_iter)
        self.n_critic_updates = int(n_critic_updates)
        self.target_kl = float(target_kl)
        self.kl_tolerance = float(kl_tolerance)
        self.sub_sampling_factor = int(sub_sampling_factor)
        self.constraint_aggregation = constraint_aggregation
        self.constraint_limit = tuple(float(v) for v in limits)
        self.constraint_grad_tol = float(constraint_grad_tol)
        self.axis_selection = axis_selection
        self.relax_unattainable = bool(relax_unattainable)
        self.cost_limit = None if cost_limit is None else float(cost_limit)
        self.deterministic_episodes = float(deterministic_episodes)
        if log_std_final is not None:
            if isinstance(log_std_final, bool) or not isinstance(
                log_std_final, (int, float, np.integer, np.floating)
            ):
                raise TypeError(
                    "log_std_final: expected a float or None, "
                    f"got {type(log_std_final).__name__}"
                )
            if not np.isfinite(log_std_final):
                raise InvalidArgumentError(
                    "log_std_final", f"must be finite, got {log_std_final!r}"
                )
            if use_sde:
                raise InvalidArgumentError(
                    "log_std_final", "needs a state-independent std (use_sde=False)"
                )
            log_std_final = float(log_std_final)
        self.log_std_final = log_std_final

        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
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

    @staticmethod
    def _make_filter_config(
        filter_kwargs: dict[str, Any] | None, shorthands: dict[str, Any]
    ) -> FilterConfig:
        """``filter_config`` from ``filter_kwargs`` and the keyword shorthands
        (``{shorthand: value or None}``)."""
        if filter_kwargs is None:
            filter_kwargs = {}
        elif not isinstance(filter_kwargs, dict):
            raise TypeError(
                "filter_kwargs: expected a dict of FilterConfig fields or None, "
                f"got {type(filter_kwargs).__name__}"
            )
        kw: dict[str, Any] = {"order": 1, "mode": "decoupled", **filter_kwargs}
        for short, value in shorthands.items():
            name = _SHORTHANDS[short]
            if value is None:
                continue
            if name in filter_kwargs:
                raise InvalidArgumentError(
                    short, f"given both as a keyword and in filter_kwargs[{name!r}]"
                )
            kw[name] = value
        config = FilterConfig.from_dict(kw)
        return config

    @staticmethod
    def _check_env(env: VecEnv) -> None:
        """TypeError unless every env has ``safety_state`` and a Box action space."""
        if not isinstance(env.action_space, spaces.Box):
            raise TypeError(
                "env: SAPORM needs a Box action space (CBF rows live in action space), "
                f"got {type(env.action_space).__name__}"
            )
        try:
            has = env.env_method("has_wrapper_attr", "safety_state")
        except AttributeError:
            has = [env.has_attr("safety_state")]
        if not all(bool(h) for h in has):
            raise TypeError(
                "env: SAPORM needs envs exposing safety_state() -> "
                "pcbf_filter.SafetyState (reachable through the wrappers)"
            )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        assert self.env is not None
        self._check_env(self.env)

    def _setup_model(self) -> None:
        if self.rollout_buffer_class is None:
            self.rollout_buffer_class = SAPORMRolloutBuffer
        if not (
            isinstance(self.rollout_buffer_class, type)
            and issubclass(self.rollout_buffer_class, SAPORMRolloutBuffer)
        ):
            raise TypeError(
                "rollout_buffer_class: must subclass SAPORMRolloutBuffer, "
                f"got {self.rollout_buffer_class!r}"
            )
        super()._setup_model()
        self._ep_cost_running = np.zeros(self.n_envs)
        # Which env's current episode drives the policy's mean (drawn when
        # it starts; the first ones at the first rollout, after seeding).
        self._mean_episode: np.ndarray | None = None
        self._rollout_ep_costs: list[float] = []
        self._cost_window: deque[float] = deque(maxlen=self._stats_window_size)
        # The same for the mean-action episodes (deterministic_episodes).
        self._rollout_mean_costs: list[float] = []
        self._mean_cost_window: deque[float] = deque(maxlen=self._stats_window_size)
        self._log_std_start: float | None = None
        if self.log_std_final is not None:
            log_std = getattr(self.policy, "log_std", None)
            if not isinstance(log_std, th.Tensor):
                raise TypeError(
                    "log_std_final: the policy has no state-independent log_std "
                    f"({type(self.policy).__name__})"
                )
            self._log_std_start = float(log_std.detach().mean())

    def _anneal_log_std(self) -> None:
        """Set ``policy.log_std`` to this point of the ``log_std_final``
        schedule (linear in the progress SB3 tracks, ``1 -> 0``)."""
        if self.log_std_final is None or self._log_std_start is None:
            return
        done = 1.0 - self._current_progress_remaining
        value = self._log_std_start + done * (self.log_std_final - self._log_std_start)
        with th.no_grad():
            self.policy.log_std.fill_(value)  # type: ignore[operator]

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

    def episode_cost(self) -> float | None:
        """Mean ``info["cost"]`` sum of the episodes that ended in the last
        rollout (the recent-episode window if none ended; None before any);
        with ``deterministic_episodes``, the larger of that and the same mean
        over the mean-action episodes."""
        sampled = _recent_mean(self._rollout_ep_costs, self._cost_window)
        deployed = _recent_mean(self._rollout_mean_costs, self._mean_cost_window)
        if sampled is None or deployed is None:
            return sampled
        # The deployed (mean-action) policy's cost counts when it is the larger.
        return max(sampled, deployed)

    # ---------------------------------------------------------------- rollouts
    def _cbf_rows(self, env: VecEnv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-axis rows of the envs' current states, shapes (n_envs, 2, k, n_a).

        With ``axis_selection="union"`` a vehicle's row of one axis is valid
        only while the other axis gives no clearance (see :meth:`axis_mask`);
        with ``relax_unattainable`` a row no action of the state's box can meet
        is relaxed to its best attainable value ``min_{a in box} A a``.
        """
        states = env.env_method("safety_state")
        A, b, valid = constraints_from_states(states, self.filter_config)
        n, rows, n_a = A.shape
        if self.filter_config.mode == "coupled":
            # One Euclidean row per vehicle: group 0, group 1 empty.
            A = np.concatenate([A, np.zeros_like(A)], axis=1)
            b = np.concatenate([b, np.zeros_like(b)], axis=1)
            valid = np.concatenate([valid, np.zeros_like(valid)], axis=1)
            rows = 2 * rows
        k = rows // N_AXES
        # Decoupled row order is [x rows of vehicles 0..k-1, y rows of 0..k-1].
        valid = valid.reshape(n, N_AXES, k)
        if (
            self.axis_selection == "union"
            and k > 0
            and self.filter_config.mode == "decoupled"
        ):
            # States may see different numbers of vehicles (padding rows stay
            # invalid whatever the mask says).
            dp = np.zeros((n, k, 2))
            for i, st in enumerate(states):
                dp[i, : st.n_others] = st.p_ego[None, :] - st.p_others
            valid = valid & self.axis_mask(dp, self.filter_config.r_safe)
        if self.relax_unattainable and rows > 0:
            low = np.stack([s.action_low for s in states])[:, None, :]
            high = np.stack([s.action_high for s in states])[:, None, :]
            best = np.minimum(A * low, A * high).sum(axis=2)  # min over the box
            b = np.maximum(b, best)
        return A.reshape(n, N_AXES, k, n_a), b.reshape(n, N_AXES, k), valid

    @staticmethod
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

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's rollout loop, also storing the CBF rows.

        The rows are built from ``safety_state()`` *before* ``env.step`` so they
        belong to the state ``self._last_obs`` was observed in (after an
        auto-reset that is the reset state).
        """
        assert self._last_obs is not None, "No previous observation was provided"
        if not isinstance(rollout_buffer, SAPORMRolloutBuffer):
            raise TypeError("rollout_buffer: SAPORM needs a SAPORMRolloutBuffer")
        self.policy.set_training_mode(False)

        n_steps = 0
        rollout_buffer.reset()
        self._anneal_log_std()
        self._rollout_ep_costs = []
        self._rollout_mean_costs = []
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)

        callback.on_rollout_start()
        if self._mean_episode is None:
            self._mean_episode = self._draw_mean_episodes(env.num_envs)

        while n_steps < n_rollout_steps:
            if (
                self.use_sde
                and self.sde_sample_freq > 0
                and n_steps % self.sde_sample_freq == 0
            ):
                self.policy.reset_noise(env.num_envs)

            cbf_A, cbf_b, cbf_valid = self._cbf_rows(env)

            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs = self.policy(obs_tensor)
                mean_episode = self._mean_episode
                if mean_episode.any():
                    mean_actions = self.policy.get_distribution(obs_tensor).mode()
                    pick = th.as_tensor(mean_episode, device=actions.device)
                    actions = th.where(pick[:, None], mean_actions, actions)
                cost_values = (
                    self.policy.predict_costs(obs_tensor)  # type: ignore[operator]
                    if self.uses_cost
                    else None
                )
            actions = actions.cpu().numpy()

            clipped_actions = actions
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
            n_steps += 1
            costs = np.array([float(info.get("cost", 0.0)) for info in infos])
            self._ep_cost_running += costs
            on_policy = ~mean_episode
            for idx in np.flatnonzero(dones):
                ep_cost = float(self._ep_cost_running[idx])
                if mean_episode[idx]:
                    self._rollout_mean_costs.append(ep_cost)
                    self._mean_cost_window.append(ep_cost)
                else:
                    self._rollout_ep_costs.append(ep_cost)
                    self._cost_window.append(ep_cost)
                self._ep_cost_running[idx] = 0.0
            if dones.any():
                mean_episode = mean_episode.copy()
                mean_episode[dones] = self._draw_mean_episodes(int(dones.sum()))
                self._mean_episode = mean_episode

            # Bootstrap truncated episodes with the critics (SB3 #633).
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
                        terminal_value = self.policy.predict_values(terminal_obs)[0]  # type: ignore[arg-type]
                        if self.uses_cost:
                            terminal_cost = self.policy.predict_costs(terminal_obs)[0]  # type: ignore[operator]
                            costs[idx] += self.gamma * float(terminal_cost)
                    rewards[idx] += self.gamma * terminal_value

            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
                cbf_A=cbf_A,
                cbf_b=cbf_b,
                cbf_valid=cbf_valid,
                cost=costs,
                cost_value=cost_values,
                on_policy=on_policy,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        with th.no_grad():
            obs_tensor = obs_as_tensor(new_obs, self.device)  # type: ignore[arg-type]
            values = self.policy.predict_values(obs_tensor)
            last_cost_values = (
                self.policy.predict_costs(obs_tensor)  # type: ignore[operator]
                if self.uses_cost
                else None
            )

        rollout_buffer.compute_returns_and_advantage(
            last_values=values, dones=dones, last_cost_values=last_cost_values
        )

        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _draw_mean_episodes(self, n: int) -> np.ndarray:
        """Whether each of ``n`` starting episodes drives the policy's mean."""
        if self.deterministic_episodes <= 0.0:
            return np.zeros(n, dtype=bool)
        # The global numpy RNG is the one SB3 seeds (as RolloutBuffer.get).
        return np.random.random(n) < self.deterministic_episodes  # noqa: NPY002

    # ------------------------------------------------------------- constraints
    def _action_mean(self, distribution: Any) -> th.Tensor:
        """Policy mean in env action space, *before* SB3's clipping to the Box.

        For the diagonal Gaussian this is the distribution mean; with
        ``squash_output`` the tanh-squashed mode rescaled to the Box.
        """
        mean = distribution.mode()
        if self.policy.squash_output:
            low = th.as_tensor(
                self.action_space.low, dtype=mean.dtype, device=mean.device
            )
            high = th.as_tensor(
                self.action_space.high, dtype=mean.dtype, device=mean.device
            )
            mean = low + 0.5 * (mean + 1.0) * (high - low)
        return mean.reshape(mean.shape[0], -1)

    def constraint_values(
        self, mean: th.Tensor, cbf_A: th.Tensor, cbf_b: th.Tensor, cbf_valid: th.Tensor
    ) -> th.Tensor:
        """``(J_x, J_y)`` for action means ``mean`` (differentiable).

        Parameters
        ----------
        mean : Tensor, shape (N, n_a)
            Policy means in env action space.
        cbf_A : Tensor, shape (N, 2, k, n_a)
        cbf_b, cbf_valid : Tensor, shape (N, 2, k)

        Returns
        -------
        Tensor, shape (2,)
            ``positive_max``: ``mean_s (max_m A mu - b)_+``; ``mean``:
            ``mean_s max_m (A mu - b)`` over the states that have rows;
            ``worst_state``: ``max_s (max_m A mu - b)_+``.
        """
        viol = th.einsum("nakd,nd->nak", cbf_A, mean) - cbf_b
        valid = cbf_valid > 0.5
        # Padding rows must never win the max.
        viol = th.where(valid, viol, th.full_like(viol, -1e30))
        worst = viol.max(dim=2).values if viol.shape[2] > 0 else viol.sum(dim=2) - 1e30
        has_rows = valid.any(dim=2)
        if self.constraint_aggregation == "positive_max":
            return th.relu(worst).mean(dim=0)
        if self.constraint_aggregation == "worst_state":
            return th.relu(worst).max(dim=0).values
        worst = th.where(has_rows, worst, th.zeros_like(worst))
        count = has_rows.sum(dim=0).clamp(min=1)
        return worst.sum(dim=0) / count

    # ------------------------------------------------------------------ update
    def hessian_vector_product(
        self,
        params: list[nn.Parameter],
        grad_kl: th.Tensor,
        vector: th.Tensor,
        retain_graph: bool = True,
    ) -> th.Tensor:
        """Damped Fisher-vector product (same as sb3-contrib TRPO)."""
        jacobian_vector_product = (grad_kl * vector).sum()
        return (
            flat_grad(jacobian_vector_product, params, retain_graph=retain_graph)
            + self.cg_damping * vector
        )

    def actor_parameters(self, observations: th.Tensor) -> list[nn.Parameter]:
        """Parameters the action distribution depends on (TRPO's selection)."""
        dist = self.policy.get_distribution(observations[:1])
        probe = dist.log_prob(dist.mode().detach()).sum()
        params = []
        for name, param in self.policy.named_parameters():
            if "value" in name:
                continue
            if name == "log_std" and self.log_std_final is not None:
                continue  # on a schedule (log_std_final), not learnt
            (grad,) = th.autograd.grad(
                probe, param, retain_graph=True, allow_unused=True
            )
            if grad is not None:
                params.append(param)
        return params

    def _update_critic(self, actor_params: list[nn.Parameter]) -> list[float]:
        """Critic regression ``1/2 (G - V(s))^2`` for ``n_critic_updates`` epochs.

        Indexes the (already flattened) buffer arrays directly: the critic needs
        neither actions nor the CBF rows, and copying those per minibatch cost
        more than the regression itself.
        """
        actor_ids = {id(p) for p in actor_params}
        critic_params = [p for p in self.policy.parameters() if id(p) not in actor_ids]
        buf = self.rollout_buffer
        observations = buf.to_torch(buf.observations)
        returns = buf.to_torch(buf.returns.flatten())
        cost_returns = buf.to_torch(buf.cost_returns.flatten())
        # The critics are the sampling policy's: mean-action episodes' returns
        # are another policy's (deterministic_episodes).
        sampled = np.flatnonzero(buf.on_policy.flatten() > 0.5)
        n = sampled.shape[0]
        losses = []
        for _ in range(self.n_critic_updates):
            # The global numpy RNG is the one SB3 seeds (as RolloutBuffer.get).
            perm = np.random.permutation(n)  # noqa: NPY002
            if n < returns.shape[0]:
                perm = sampled[perm]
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

    def propose_step(
        self,
        g: th.Tensor,
        constraint_grads: th.Tensor,
        constraint_values: np.ndarray,
        hvp: Any,
    ) -> StepProposal:
        """The full step of the linearized problem (paper app. B, SB3 signs).

        The dual is solved exactly in the subspace spanned by the CG solutions
        ``X = [H^-1 g, H^-1 c_k ...]`` with Gram matrix ``X^T H X`` (exact
        Fisher-vector products), so the returned step meets the quadratic KL
        model and the linearized constraints exactly even when CG is inexact;
        without constraints it is TRPO's step ``sqrt(2 delta / x^T H x) x``.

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
        return StepProposal(
            direction=XT @ th.as_tensor(step.w, dtype=X.dtype, device=X.device),
            case=step.case,
            lam=step.lam,
            nu=step.nu,
            used=step.used,
            delta_min=step.delta_min,
            expected_improvement=step.expected_improvement,
            linearized=step.linearized,
        )

    def policy_terms(
        self, data: SAPORMRolloutBufferSamples, actor_params: list[nn.Parameter]
    ) -> PolicyTerms:
        """Surrogate, KL, ``(J_x, J_y)`` and their gradients at the current policy."""
        actions = data.actions
        with th.no_grad():
            old_distribution = copy.copy(
                self.policy.get_distribution(data.observations)
            )
        fvp_samples = int(actions.shape[0])
        kl_sub = None
        if self.sub_sampling_factor > 1:
            # The Fisher of a subsample (the buffer is shuffled, so a strided
            # slice is a uniform one); the KL itself is 0 here, only its
            # Hessian matters. Built before the full-batch distribution: SB3's
            # get_distribution() refills one shared distribution object.
            obs_sub = data.observations[:: self.sub_sampling_factor]
            fvp_samples = int(obs_sub.shape[0])
            with th.no_grad():
                old_sub = copy.copy(self.policy.get_distribution(obs_sub))
            new_sub = self.policy.get_distribution(obs_sub)
            kl_sub = kl_divergence(new_sub, old_sub).mean()
        distribution = self.policy.get_distribution(data.observations)
        log_prob = distribution.log_prob(actions)
        advantages = data.advantages
        # Samples of the mean-action episodes (deterministic_episodes) take
        # part in J and the KL only: weight 0 here, and the others 1 / share,
        # so the means below are over the sampled actions.
        on = data.on_policy > 0.5
        all_on = bool(on.all())
        if self.normalize_advantage:
            a_on = advantages if all_on else advantages[on]
            if a_on.numel() > 1:
                advantages = (advantages - a_on.mean()) / (a_on.std() + 1e-8)
        weight = None
        if not all_on:
            share = on.float().mean()
            weight = on.float() / share.clamp(min=1e-12)
            advantages = advantages * weight
        ratio = th.exp(log_prob - data.old_log_prob)
        policy_objective = (advantages * ratio).mean()
        if kl_sub is None:
            kl_div = kl_divergence(distribution, old_distribution).mean()
        else:
            kl_div = kl_sub
        J = self.constraint_values(
            self._action_mean(distribution), data.cbf_A, data.cbf_b, data.cbf_valid
        )
        cost_advantages = None
        if self.uses_cost:
            episode_cost = self.episode_cost()
            c_adv = data.cost_advantages
            cost_advantages = c_adv - (c_adv if all_on else c_adv[on]).mean()
            if weight is not None:
                cost_advantages = cost_advantages * weight
            J_c = self._cost_surrogate(ratio, cost_advantages, episode_cost)
            J = th.cat([J, J_c.reshape(1)])

        self.policy.optimizer.zero_grad()
        grad_kl = th.cat(
            [
                gk.reshape(-1)
                for gk in th.autograd.grad(kl_div, actor_params, create_graph=True)
            ]
        )
        g = flat_grad(policy_objective, actor_params, retain_graph=True)
        c_rows = []
        for k in range(J.shape[0]):
            grads = th.autograd.grad(
                J[k], actor_params, retain_graph=True, allow_unused=True
            )
            c_rows.append(
                th.cat(
                    [
                        (th.zeros_like(p) if gr is None else gr).reshape(-1)
                        for gr, p in zip(grads, actor_params, strict=True)
                    ]
                )
            )

        def hvp(vector: th.Tensor) -> th.Tensor:
            return self.hessian_vector_product(actor_params, grad_kl, vector)

        return PolicyTerms(
            objective=policy_objective.detach(),
            advantages=advantages,
            old_distribution=old_distribution,
            J=J.detach().cpu().numpy().astype(np.float64),
            g=g.detach(),
            C=th.stack(c_rows).detach(),
            hvp=hvp,
            fvp_samples=fvp_samples,
            cost_advantages=cost_advantages,
            episode_cost=self.episode_cost() if self.uses_cost else None,
        )

    def _cost_surrogate(
        self, ratio: th.Tensor, cost_advantages: th.Tensor, episode_cost: float | None
    ) -> th.Tensor:
        """CPO's ``J_c(theta) ~ J_c(old) + mean(ratio A_c) / (1 - gamma)``.

        ``A_c`` is centred, so the value at the rollout policy is the measured
        episode cost. Before any episode has ended there is no measurement: the
        constraint then has no gradient (``0 * ...``) and sits at its limit,
        so it is dropped from that update.
        """
        horizon = 1.0 / (1.0 - self.gamma) if self.gamma < 1.0 else float(self.n_steps)
        surrogate = (ratio * cost_advantages).mean() * horizon
        if episode_cost is None:
            return 0.0 * surrogate + float(self.cost_limit or 0.0)
        return surrogate + float(episode_cost)

    def train(self) -> None:
        """One SAPO-RM update on the collected rollout."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        data: SAPORMRolloutBufferSamples = next(
            iter(self.rollout_buffer.get(batch_size=None))
        )
        actor_params = self.actor_parameters(data.observations)

        # 1. Critic regression (advantages were fixed at collection time).
        value_losses = self._update_critic(actor_params)

        # 2. Surrogate, KL, constraints and their gradients on the whole batch.
        terms = self.policy_terms(data, actor_params)
        J_old = terms.J

        # 3-4. Feasibility check, dual, step or recovery.
        proposal = self.propose_step(terms.g, terms.C, J_old, terms.hvp)

        # 5. Backtracking line search.
        search = self._line_search(data, actor_params, terms, proposal)

        self._n_updates += 1
        explained_var = explained_variance(
            self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()
        )

        log = self.logger.record
        log("train/optim_case", int(proposal.case))
        log("train/lambda", proposal.lam)
        log("train/delta_min", proposal.delta_min)
        log("train/kl_divergence_loss", search.kl_divergence)
        log("train/value_loss", float(np.mean(value_losses)))
        log("train/policy_objective", search.policy_objective)
        log("train/line_search_steps", search.steps)
        log("train/is_line_search_success", float(search.is_line_search_success))
        log("train/explained_variance", explained_var)
        for k, axis in enumerate(CONSTRAINT_NAMES[: len(J_old)]):
            log(f"train/nu_{axis}", float(proposal.nu[k]))
            log(f"train/constraint_{axis}", float(J_old[k]))
            log(f"train/constraint_{axis}_new", float(search.J[k]))
            log(f"train/constraint_{axis}_dropped", float(not proposal.used[k]))
        if self.uses_cost:
            cost = terms.episode_cost
            log("train/episode_cost", float("nan") if cost is None else cost)
        if hasattr(self.policy, "log_std"):
            log("train/std", th.exp(self.policy.log_std).mean().item())
        if self.deterministic_episodes > 0.0:
            log("train/sampled_share", float(data.on_policy.mean()))
        log("train/n_updates", self._n_updates, exclude="tensorboard")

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
        coef = 1.0
        steps = 0
        with th.no_grad():
            for _ in range(self.line_search_max_iter):
                steps += 1
                self._set_params(actor_params, original, coef * proposal.direction)
                dist_new = self.policy.get_distribution(data.observations)
                ratio = th.exp(dist_new.log_prob(data.actions) - data.old_log_prob)
                new_obj_t = (terms.advantages * ratio).mean()
                kl_t = kl_divergence(dist_new, terms.old_distribution).mean()
                J_t = self.constraint_values(
                    self._action_mean(dist_new), data.cbf_A, data.cbf_b, data.cbf_valid
                )
                if terms.cost_advantages is not None:
                    J_c = self._cost_surrogate(
                        ratio, terms.cost_advantages, terms.episode_cost
                    )
                    J_t = th.cat([J_t, J_c.reshape(1)])
                J_try = J_t.cpu().numpy().astype(np.float64)
                kl_ok = float(kl_t) <= self.target_kl * (1.0 + self.kl_tolerance)
                not_worse = bool(np.all(J_try <= np.maximum(J_old, limits) + tol))
                violation = float(
                    np.sum(np.maximum(J_try - limits, 0.0)[proposal.used])
                )
                if (
                    proposal.case == OptimCase.RECOVERY
                    or proposal.expected_improvement <= 0
                ):
                    progress = violation < old_violation
                else:
                    progress = float(new_obj_t) > float(terms.objective)
                if kl_ok and not_worse and progress:
                    return LineSearchResult(
                        is_line_search_success=True,
                        steps=steps,
                        coefficient=coef,
                        kl_divergence=float(kl_t),
                        policy_objective=float(new_obj_t),
                        J=J_try,
                    )
                coef *= self.line_search_shrinking_factor
            self._set_params(actor_params, original, None)
        return LineSearchResult(
            is_line_search_success=False,
            steps=steps,
            coefficient=0.0,
            kl_divergence=0.0,
            policy_objective=float(terms.objective.item()),
            J=J_old,
        )

    @staticmethod
    def _set_params(
        params: list[nn.Parameter], original: list[th.Tensor], step: th.Tensor | None
    ) -> None:
        start = 0
        for param, orig in zip(params, original, strict=True):
            n = param.numel()
            if step is None:
                param.data = orig.clone()
            else:
                param.data = orig + step[start : start + n].view_as(orig)
            start += n

    def _excluded_save_params(self) -> list[str]:
        # The start-state pool belongs to the training run, like the env.
        return [
            *super()._excluded_save_params(),
            "start_states",
            "_cost_window",
            "_ep_cost_running",
            "_rollout_ep_costs",
            "_mean_episode",
            "_rollout_mean_costs",
            "_mean_cost_window",
        ]

    def learn(
        self: SelfSAPORM,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "SAPORM",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSAPORM:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
