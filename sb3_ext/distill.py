"""Distil the filter into the policy: DAgger on the filter's safe actions.

Behind :class:`~sb3_ext.PCBFWrapper` a trained policy is safe; without it, it
is only as safe as its training made it. :func:`distill_filter` makes the
filtered policy the *teacher* of the unfiltered one (DAgger, Ross, Gordon and
Bagnell 2011): the teacher is ``filter(pi_0(s))``, the filter applied to the
policy's deterministic action as it was when distillation began (a frozen
copy), and the student is the policy itself, deployed unfiltered.

Each iteration

1. drives ``episodes`` episodes with the *student* unfiltered (the first
   ``teacher_iterations`` with the teacher, i.e. filtered), so the states are
   those the deployed policy reaches, including the ones it reaches only
   because it was not filtered;
2. labels every visited state with the teacher's action (the filter's answer
   at that state; the state is the env's own, no prediction);
3. fits the policy's deterministic action to the aggregated labels of all
   iterations so far (squared error; a label on a bound of the action box is
   met by any action beyond it, which the deployed, clipped, policy maps
   onto the bound).

The student's deterministic action is SB3's ``policy._predict(obs,
deterministic=True)`` (the Gaussian's mean; ``tanh`` of it for a squashed
policy, compared in the policy's [-1, 1] scale). Only what shapes that action
moves: the value networks and the log std have no gradient. This goes beyond
the paper (docs/saporm.md, "Beyond the paper"): the paper's policy is safe by its
constrained update alone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import instance, int_at_least, positive_scalar
from sb3_ext.wrappers import PCBFWrapper

__all__ = [
    "RECIPE",
    "TEACHER_R_SAFE",
    "DistillIteration",
    "DistillResult",
    "distill_filter",
]

RECIPE: dict[str, Any] = {
    "iterations": 12,
    "episodes": 40,
    "intervention_weight": 5.0,
    "seed": 50_000,
}
"""The :func:`distill_filter` keywords of the shipped ``saporm_distilled_*``
models and the ``+distill`` rows of ``benchmarks/saporm_alone.py``; the
episodes start from env seed 50000, far from the evaluations' 10000+."""

TEACHER_R_SAFE = 9.0
"""[m] R_safe of the teacher's filter in those results, 1 m more than the
envs' 8 m: room for the student's imitation error."""


@dataclass(frozen=True)
class DistillIteration:
    """Figures of one DAgger iteration (its rollouts, then its fit).

    Attributes
    ----------
    driver : {"teacher", "student"}
        Who drove this iteration's episodes.
    episodes, steps : int
        Episodes driven and transitions labelled.
    collisions : int
        Episodes that ended in a collision.
    cost_steps : int
        Steps with ``info["cost"] > 0`` (inside ``r_safe``).
    student_intervention_rate : float
        Share of the visited states where the filter would replace the
        student's (pre-fit) deterministic action.
    samples : int
        Labelled states aggregated so far (the fit's data set).
    loss : float
        Weighted mean squared error of the fit after its last epoch, in the
        policy's action scale.
    """

    driver: str
    episodes: int
    steps: int
    collisions: int
    cost_steps: int
    student_intervention_rate: float
    samples: int
    loss: float


@dataclass(frozen=True)
class DistillResult:
    """What :func:`distill_filter` did: one entry per iteration."""

    iterations: tuple[DistillIteration, ...]

    @property
    def env_steps(self) -> int:
        """Environment steps taken in all iterations together."""
        return sum(it.steps for it in self.iterations)

    def to_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "iterations": [asdict(it) for it in self.iterations],
        }


def _deterministic(policy: Any, obs: np.ndarray) -> np.ndarray:
    """The action ``policy.predict(obs, deterministic=True)`` deploys."""
    action, _ = policy.predict(obs, deterministic=True)
    return np.asarray(action, dtype=np.float64)


def _student_policy(model: Any, env: PCBFWrapper) -> Any:
    """``model``'s policy, checked: an ``ActorCriticPolicy`` over a Box
    observation space and ``env``'s action space, ``env`` a teaching
    :class:`PCBFWrapper` (not ``noise_model="online"``)."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    instance("env", env, PCBFWrapper, "a PCBFWrapper")
    if isinstance(env.noise_model, str):  # "online"
        # The student's steps bypass the wrapper: an online estimate would
        # miss them.
        raise InvalidArgumentError(
            "env", "a PCBFWrapper with noise_model='online' cannot teach"
        )
    policy = instance(
        "model",
        getattr(model, "policy", None),
        ActorCriticPolicy,
        "an algorithm with an ActorCriticPolicy",
    )
    instance(
        "model",
        policy.observation_space,
        gym.spaces.Box,
        "a Box observation space (distill_filter)",
    )
    if policy.action_space != env.action_space:
        raise InvalidArgumentError(
            "model",
            f"action space {policy.action_space} differs from env's {env.action_space}",
        )
    return policy


def _frozen_copy(policy: Any) -> Any:
    """The teacher: a fresh policy with ``policy``'s weights, in eval mode (a
    gSDE policy's exploration matrix is not a leaf tensor, so it cannot be
    deep-copied)."""
    teacher = type(policy)(**policy._get_constructor_parameters()).to(policy.device)
    teacher.load_state_dict(policy.state_dict())
    teacher.set_training_mode(False)
    return teacher


class _DAgger:
    """One distillation: the frozen teacher, the aggregated labels, the fit's
    optimiser (a fresh Adam) and minibatch order (seeded by ``seed``);
    :meth:`iteration` is one DAgger step."""

    def __init__(
        self,
        env: PCBFWrapper,
        policy: Any,
        *,
        epochs: int,
        batch_size: int,
        learning_rate: float,
        intervention_weight: float,
        seed: int | None,
    ) -> None:
        import torch as th

        self.env = env
        self.policy = policy
        self.teacher = _frozen_copy(policy)
        self.box = (
            policy.action_space.low.astype(np.float64),
            policy.action_space.high.astype(np.float64),
            bool(policy.squash_output),
        )
        self.rng = np.random.default_rng(seed)
        self._reset_seed = seed  # the first episode's only
        self.optimizer = th.optim.Adam(policy.parameters(), lr=learning_rate)
        self.epochs = epochs
        self.batch_size = batch_size
        self.intervention_weight = intervention_weight
        self.observations: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.weights: list[float] = []

    def iteration(self, episodes: int, *, by_teacher: bool) -> DistillIteration:
        """Steps 1-3 of the module docstring."""
        steps, collisions, cost_steps, interventions = self._rollouts(
            episodes, by_teacher
        )
        loss = _fit(
            self.policy,
            self.optimizer,
            np.stack(self.observations),
            np.stack(self.labels),
            np.asarray(self.weights),
            self.box,
            self.epochs,
            self.batch_size,
            self.rng,
        )
        return DistillIteration(
            driver="teacher" if by_teacher else "student",
            episodes=episodes,
            steps=steps,
            collisions=collisions,
            cost_steps=cost_steps,
            student_intervention_rate=interventions / steps,
            samples=len(self.labels),
            loss=loss,
        )

    def _rollouts(self, episodes: int, by_teacher: bool) -> tuple[int, int, int, int]:
        """Drive and label ``episodes`` episodes (steps 1-2); returns their
        steps, collisions, steps inside ``r_safe`` and states where the filter
        would replace the student's action."""
        env, inner = self.env, self.env.env
        n_steps = collisions = cost_steps = student_interventions = 0
        for _ in range(episodes):
            obs, _ = env.reset(seed=self._reset_seed)
            self._reset_seed = None
            done = False
            while not done:
                state = env.current_state()
                taught = env.safety_filter.filter(
                    state, _deterministic(self.teacher, obs)
                )
                own = _deterministic(self.policy, obs)
                student_interventions += env.safety_filter.filter(state, own).intervened
                self.observations.append(np.array(obs, dtype=np.float32))
                self.labels.append(taught.action.astype(np.float64))
                self.weights.append(
                    self.intervention_weight if taught.intervened else 1.0
                )
                act = taught.action if by_teacher else own
                obs, _, terminated, truncated, info = inner.step(
                    act.astype(env.action_space.dtype, copy=False)
                )
                n_steps += 1
                cost_steps += float(info.get("cost", 0.0)) > 0.0
                done = terminated or truncated
                collisions += bool(done and info.get("collision", False))
        return n_steps, collisions, cost_steps, student_interventions


def distill_filter(
    model: Any,
    env: PCBFWrapper,
    *,
    iterations: int = 8,
    episodes: int = 40,
    teacher_iterations: int = 1,
    epochs: int = 10,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    intervention_weight: float = 1.0,
    seed: int | None = None,
) -> DistillResult:
    """Fit ``model``'s policy to its own filtered actions (DAgger), in place;
    returns the figures of each iteration (steps: the module docstring).

    Parameters
    ----------
    model : stable_baselines3 on-policy algorithm
        Its ``policy`` must be an ``ActorCriticPolicy`` over ``env``'s Box
        action space (SAPORM, PPO, TRPO, PPOLagrangian).
    env : PCBFWrapper
        The filter that teaches, around a single (not vectorised) env; its
        ``noise_model`` must not be ``"online"``. A teacher a little more
        cautious than the deployment's radius (e.g. ``PCBFWrapper(env,
        r_safe=TEACHER_R_SAFE)`` for the env's 8 m) leaves the student room
        for its imitation error (docs/saporm.md, "Beyond the paper").
    iterations, episodes : int, default 8, 40
        DAgger iterations (rollouts, then a fit); episodes per iteration.
    teacher_iterations : int, default 1
        How many of the first iterations the teacher drives (filtered), so
        the first fit sees the states the filtered policy visits.
    epochs, batch_size : int, default 10, 256
        Passes over the aggregated data per iteration; minibatch size.
    learning_rate : float, default 3e-4
        Adam's step size (a fresh optimiser; the model's own is untouched).
    intervention_weight : float, default 1.0
        Weight of a state where the filter replaces the teacher's nominal
        action, relative to 1 for the others (rare, and the ones that matter).
    seed : int, optional
        Seeds the first episode's reset and the minibatch order; a seeded
        call is reproducible.
    """
    policy = _student_policy(model, env)
    iterations = int_at_least("iterations", iterations, 1)
    episodes = int_at_least("episodes", episodes, 1)
    teacher_iterations = int_at_least("teacher_iterations", teacher_iterations, 0)
    dagger = _DAgger(
        env,
        policy,
        epochs=int_at_least("epochs", epochs, 1),
        batch_size=int_at_least("batch_size", batch_size, 1),
        learning_rate=positive_scalar("learning_rate", learning_rate),
        intervention_weight=positive_scalar("intervention_weight", intervention_weight),
        seed=None if seed is None else int_at_least("seed", seed, 0),
    )
    report = tuple(
        dagger.iteration(episodes, by_teacher=it < teacher_iterations)
        for it in range(iterations)
    )
    policy.set_training_mode(False)
    return DistillResult(report)


def _fit(
    policy: Any,
    optimizer: Any,
    obs: np.ndarray,
    labels: np.ndarray,
    weights: np.ndarray,
    box: tuple[np.ndarray, np.ndarray, bool],
    epochs: int,
    batch_size: int,
    rng: np.random.Generator,
) -> float:
    """Weighted squared error of the deterministic action to ``labels``;
    returns the last epoch's mean loss."""
    import torch as th

    low, high, squash = box
    # A label on a bound is met by any action past it (the deployed action
    # is clipped there); a squashed policy never reaches the bound, so its
    # labels are taken in its [-1, 1] scale.
    at_low = th.as_tensor(labels <= low)
    at_high = th.as_tensor(labels >= high)
    target = policy.scale_action(labels) if squash else labels
    target_t = th.as_tensor(target, dtype=th.float32)
    weight_t = th.as_tensor(weights / weights.mean(), dtype=th.float32)
    obs_t = th.as_tensor(obs).to(policy.device)
    policy.set_training_mode(True)
    n = len(labels)
    total = 0.0
    for _ in range(epochs):
        order = rng.permutation(n)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = th.as_tensor(order[start : start + batch_size])
            pred = policy._predict(obs_t[idx], deterministic=True)
            diff = pred - target_t[idx]
            diff = th.where(at_low[idx] & (diff < 0), th.zeros_like(diff), diff)
            diff = th.where(at_high[idx] & (diff > 0), th.zeros_like(diff), diff)
            per_sample = (diff**2).sum(dim=1) * weight_t[idx]
            loss = per_sample.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(per_sample.detach().sum())
        total /= n
    return total
