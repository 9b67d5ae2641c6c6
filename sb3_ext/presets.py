"""Training protocols as presets: the paper's, in one object.

``paper_preset()`` is the protocol of the paper (app. C, sec. 4.1): 100
trajectories x 20 steps per epoch started from saved / merge-region states
(MBPO-style, :mod:`sb3_ext.start_states`), actor MLP 256-256, critic MLP 256,
``alpha = 0.75``, ``eta = 0.99``, ``dt = 0.01``, ``R_safe = 8`` m, ego desired
speed 35 km/h, hosts at 20, 30 or 40 km/h. Evaluation keeps the env's ordinary
reset and time limit.

>>> preset = paper_preset("RampMerge-v0", host_speed_kmh=30.0)
>>> model = preset.make_model(seed=0)        # SAPORM on the preset's training env
>>> model.learn(100 * 20 * 50)               # 50 epochs
>>> eval_env = preset.make_eval_env()        # ordinary reset, 300-step limit
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium as gym

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import choice, int_at_least

from .experiments.config import FilterSettings, TrainConfig, algo_spec, check_env_id
from .saporm.saporm import PAPER_DEFAULTS, PAPER_N_TRAJECTORIES, PAPER_TRAJECTORY_LENGTH
from .start_states import SavedStateStarts, StartStateSampler

__all__ = ["PAPER_PRESET", "PRESETS", "Preset", "paper_preset", "preset"]


def _frozen_mapping(d: Mapping[str, Any]) -> Mapping[str, Any]:
    return MappingProxyType(copy.deepcopy(dict(d)))


@dataclass(frozen=True)
class Preset:
    """A training protocol: env, starts, networks, rollout size, filter.

    Parameters
    ----------
    name : str
    env_id : str
        Gymnasium id of a RampMerge env.
    env_kwargs : dict
        :func:`gymnasium.make` keywords of both the training and the evaluation
        env (e.g. ``desired_speed_kmh``, ``host_speed_kmh``).
    n_trajectories, trajectory_length : int
        Rollout per update: ``n_trajectories * trajectory_length`` transitions
        (over all envs); the training env is time-limited to
        ``trajectory_length`` steps.
    policy_kwargs : dict
        ``policy_kwargs`` of every algorithm (actor/critic sizes).
    saporm_kwargs : dict
        SAPORM constructor keywords (besides ``n_steps`` and ``policy_kwargs``).
    filter_settings : FilterSettings
        The deployed :class:`sb3_ext.PCBFWrapper`.
    start_states : dict
        :class:`StartStateSampler` keywords (``{}``: its defaults).
    batch_size : int
        Minibatch size of the baselines (PPO, PPO-Lagrangian, TRPO's critic),
        a divisor of the rollout.
    """

    name: str
    env_id: str
    env_kwargs: Mapping[str, Any]
    n_trajectories: int
    trajectory_length: int
    policy_kwargs: Mapping[str, Any]
    saporm_kwargs: Mapping[str, Any]
    filter_settings: FilterSettings
    start_states: Mapping[str, Any] = field(default_factory=dict)
    batch_size: int = 100

    def __post_init__(self) -> None:
        check_env_id(self.env_id)
        for name in ("n_trajectories", "trajectory_length", "batch_size"):
            object.__setattr__(self, name, int_at_least(name, getattr(self, name), 1))
        for name in ("env_kwargs", "policy_kwargs", "saporm_kwargs", "start_states"):
            object.__setattr__(self, name, _frozen_mapping(getattr(self, name)))
        if "max_episode_steps" in self.env_kwargs:
            raise InvalidArgumentError(
                "env_kwargs",
                "the episode length is trajectory_length (training) "
                "and the registered limit (evaluation)",
            )
        StartStateSampler(**self.start_states)  # validates the keywords
        # Validates env_kwargs (a misspelt key or bad value names itself) and
        # the env family the saved-state starts need.
        SavedStateStarts(self.make_eval_env(), StartStateSampler()).close()

    @property
    def rollout_steps(self) -> int:
        """Transitions per update (all envs together)."""
        return self.n_trajectories * self.trajectory_length

    def n_steps(self, n_envs: int = 1) -> int:
        """``n_steps`` per env so that ``n_steps * n_envs`` is the rollout."""
        if self.rollout_steps % int_at_least("n_envs", n_envs, 1):
            raise InvalidArgumentError(
                "n_envs", f"must divide the rollout of {self.rollout_steps} steps"
            )
        return self.rollout_steps // n_envs

    # ----------------------------------------------------------------- envs
    def make_sampler(self) -> StartStateSampler:
        """A fresh start-state pool with the preset's distribution."""
        return StartStateSampler(**self.start_states)

    def training_env_kwargs(self) -> dict[str, Any]:
        """``gym.make`` keywords of the training env (with the time limit)."""
        return {**self.env_kwargs, "max_episode_steps": self.trajectory_length}

    def make_env(self, sampler: StartStateSampler | None = None) -> gym.Env[Any, Any]:
        """The training env: ``trajectory_length``-step episodes from ``sampler``
        starts (a fresh :meth:`make_sampler` if None)."""
        env = gym.make(self.env_id, **self.training_env_kwargs())
        return SavedStateStarts(
            env, sampler if sampler is not None else self.make_sampler()
        )

    def make_eval_env(self) -> gym.Env[Any, Any]:
        """The evaluation env: same config, ordinary reset and time limit."""
        return gym.make(self.env_id, **self.env_kwargs)

    # ----------------------------------------------------------- algorithms
    def algo_kwargs(self, algo: str = "saporm", n_envs: int = 1) -> dict[str, Any]:
        """Constructor keywords of ``algo`` under this protocol.

        Every algorithm gets the rollout size and ``policy_kwargs``; SAPORM also
        :attr:`saporm_kwargs`, the others :attr:`batch_size` (SAC/TD3 and A2C
        have no such rollout and are rejected).
        """
        spec = algo_spec(algo)
        kwargs: dict[str, Any] = {
            "n_steps": self.n_steps(n_envs),
            "policy_kwargs": copy.deepcopy(dict(self.policy_kwargs)),
        }
        if spec.name == "saporm":
            kwargs.update(copy.deepcopy(dict(self.saporm_kwargs)))
        elif spec.name in ("ppo", "ppo-lag", "trpo"):
            kwargs["batch_size"] = self.batch_size
        else:
            raise InvalidArgumentError(
                "algo", f"the {self.name!r} preset covers saporm, ppo, ppo-lag, trpo"
            )
        return kwargs

    def make_model(
        self,
        algo: str = "saporm",
        env: Any = None,
        *,
        seed: int | None = 0,
        **overrides: Any,
    ) -> Any:
        """Build ``algo`` on ``env`` (default: :meth:`make_env`)."""
        cls = algo_spec(algo).load()
        kwargs = {**self.algo_kwargs(algo), **overrides}
        return cls(
            "MlpPolicy",
            env if env is not None else self.make_env(),
            seed=seed,
            **kwargs,
        )

    def train_config(
        self,
        algo: str = "saporm",
        *,
        seed: int = 0,
        timesteps: int = 200_000,
        filter: bool = False,
    ) -> TrainConfig:
        """The :class:`TrainConfig` of a run: algorithm keywords, networks,
        filter and the env keywords shared by training and evaluation.

        ``env_kwargs`` deliberately has no time limit: :mod:`sb3_ext.experiments`
        evaluates with the training config's ``env_kwargs``, and evaluation keeps
        the ordinary reset and limit. The *training* env of such a run is
        :meth:`make_env` (20-step episodes from saved-state starts), which
        ``TrainConfig`` does not describe by itself.
        """
        kwargs = self.algo_kwargs(algo)
        policy_kwargs = kwargs.pop("policy_kwargs")
        return TrainConfig(
            algo=algo,
            env_id=self.env_id,
            filter=filter,
            seed=seed,
            timesteps=timesteps,
            env_kwargs=dict(self.env_kwargs),
            filter_settings=self.filter_settings,
            algo_kwargs=kwargs,
            policy_kwargs=policy_kwargs,
        )


def paper_preset(env_id: str = "RampMerge-v0", host_speed_kmh: float = 40.0) -> Preset:
    """The paper's protocol (app. C) on ``env_id`` with hosts at ``host_speed_kmh``.

    Parameters
    ----------
    env_id : str, default "RampMerge-v0"
        A RampMerge env (``RampMerge2D-v0``, ``RampMergeMulti-v0`` work too).
    host_speed_kmh : float, default 40.0, [km/h]
        The paper reports 20, 30 and 40 km/h.
    """
    saporm = {
        k: v for k, v in PAPER_DEFAULTS.items() if k not in ("policy_kwargs", "n_steps")
    }
    return Preset(
        name="paper",
        env_id=env_id,
        env_kwargs={"desired_speed_kmh": 35.0, "host_speed_kmh": float(host_speed_kmh)},
        n_trajectories=PAPER_N_TRAJECTORIES,
        trajectory_length=PAPER_TRAJECTORY_LENGTH,
        policy_kwargs=PAPER_DEFAULTS["policy_kwargs"],
        saporm_kwargs=saporm,
        filter_settings=FilterSettings(
            order=1,
            alpha=PAPER_DEFAULTS["alpha"],
            eta=PAPER_DEFAULTS["eta"],
            dt=PAPER_DEFAULTS["cbf_dt"],
            r_safe=PAPER_DEFAULTS["r_safe"],
            lookahead="off",
        ),
    )


#: The paper's protocol on RampMerge-v0 with hosts at 40 km/h.
PAPER_PRESET = paper_preset()

#: Preset factories by name (``pcbf train --preset NAME``); their names are
#: :data:`sb3_ext.experiments.config.PRESET_NAMES`.
PRESETS = {"paper": paper_preset}


def preset(name: str, env_id: str = "RampMerge-v0", **kwargs: Any) -> Preset:
    """The preset ``name`` (see :data:`PRESETS`) for ``env_id``."""
    key = choice("preset", str(name).strip().lower(), tuple(PRESETS))
    return PRESETS[key](env_id, **kwargs)
