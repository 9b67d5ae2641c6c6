"""SAPORM's settings: the paper's values and the checks of the keywords that
need more than one :mod:`pcbf_filter.validation` call.

- :data:`PAPER_DEFAULTS` (app. C, sec. 4.1.2), :data:`PAPER_TRAJECTORY_LENGTH`,
  :data:`PAPER_N_TRAJECTORIES`;
- :func:`filter_config`: the one :class:`pcbf_filter.FilterConfig` of the CBF
  rows, from ``filter_kwargs`` and the keyword shorthands (``_SHORTHANDS``);
- :func:`axis_limits`, :func:`cost_critic_policy`, :func:`check_env`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from pcbf_filter import FilterConfig
from pcbf_filter.errors import InvalidArgumentError, InvalidShapeError, InvalidTypeError
from pcbf_filter.validation import as_finite_array, instance

from ..ppo_lagrangian import CostActorCriticPolicy
from .buffers import N_AXES

__all__ = [
    "PAPER_DEFAULTS",
    "PAPER_N_TRAJECTORIES",
    "PAPER_TRAJECTORY_LENGTH",
    "axis_limits",
    "check_env",
    "cost_critic_policy",
    "filter_config",
]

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
PAPER_N_TRAJECTORIES = 100
#: SAPORM's keyword shorthands -> the FilterConfig field each one sets.
_SHORTHANDS = {
    "r_safe": "r_safe",
    "alpha": "alpha",
    "eta": "eta",
    "cbf_dt": "dt",
    "noise_form": "noise_form",
}


def filter_config(
    filter_kwargs: dict[str, Any] | None, shorthands: dict[str, Any]
) -> FilterConfig:
    """The CBF rows' config: ``order=1``, ``mode="decoupled"``, then
    ``filter_kwargs``, then each shorthand given (``{shorthand: value or
    None}``); a field given both ways raises :class:`InvalidArgumentError`."""
    given = instance(
        "filter_kwargs",
        {} if filter_kwargs is None else filter_kwargs,
        dict,
        "a dict of FilterConfig fields or None",
    )
    kw: dict[str, Any] = {"order": 1, "mode": "decoupled", **given}
    for short, value in shorthands.items():
        name = _SHORTHANDS[short]
        if value is None:
            continue
        if name in given:
            raise InvalidArgumentError(
                short, f"given both as a keyword and in filter_kwargs[{name!r}]"
            )
        kw[name] = value
    return FilterConfig.from_dict(kw)


def axis_limits(value: Any) -> tuple[float, float]:
    """``(d_x, d_y)`` from one finite float or a pair."""
    limits = as_finite_array("constraint_limit", value)
    if limits.shape not in ((), (1,), (N_AXES,)):
        raise InvalidShapeError(
            "constraint_limit", f"expected a float or a pair, got {value!r}"
        )
    d_x, d_y = (float(v) for v in np.broadcast_to(limits, (N_AXES,)))
    return d_x, d_y


def cost_critic_policy(policy: Any) -> Any:
    """The policy of a cost constraint: ``"MlpPolicy"`` becomes
    :class:`CostActorCriticPolicy`; a class must have ``predict_costs``."""
    if policy == "MlpPolicy":
        return CostActorCriticPolicy
    if not (isinstance(policy, type) and hasattr(policy, "predict_costs")):
        raise InvalidTypeError(
            "policy",
            "a cost constraint needs a policy with a cost critic "
            "(predict_costs), e.g. 'MlpPolicy' or CostActorCriticPolicy",
        )
    return policy


def check_env(env: VecEnv) -> None:
    """:class:`InvalidTypeError` unless the envs have a Box action space (the
    CBF rows live in action space) and ``safety_state`` (through wrappers)."""
    if not isinstance(env.action_space, spaces.Box):
        raise InvalidTypeError(
            "env",
            "SAPORM needs a Box action space (CBF rows live in action space), "
            f"got {type(env.action_space).__name__}",
        )
    try:
        has = env.env_method("has_wrapper_attr", "safety_state")
    except AttributeError:
        has = [env.has_attr("safety_state")]
    if not all(bool(h) for h in has):
        raise InvalidTypeError(
            "env",
            "SAPORM needs envs exposing safety_state() -> "
            "pcbf_filter.SafetyState (reachable through the wrappers)",
        )
