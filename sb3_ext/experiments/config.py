"""Experiment configuration: the algorithm registry and frozen run configs.

Everything here is plain data (no torch import at module level) so the CLI can
validate arguments before anything heavy is imported.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.state import FilterConfig
from pcbf_filter.validation import (
    check_config_keys,
    choice,
    flag,
    instance,
    int_at_least,
)

__all__ = [
    "ALGOS",
    "EVAL_SEED_BASE",
    "PRESET_NAMES",
    "AlgoSpec",
    "EvalConfig",
    "FilterSettings",
    "TrainConfig",
    "algo_spec",
    "check_env_id",
]

#: Evaluation episodes use env seeds ``EVAL_SEED_BASE + i``, shared by every run,
#: so filtered and unfiltered agents face the same initial states.
EVAL_SEED_BASE = 10_000

#: Names of the training protocols in :data:`sb3_ext.presets.PRESETS` (kept
#: here so this module need not import the presets, which import it).
PRESET_NAMES: tuple[str, ...] = ("paper",)


@dataclass(frozen=True)
class AlgoSpec:
    """How to build one algorithm.

    Parameters
    ----------
    name : str
        Registry key (``--algo``).
    target : str
        ``"module:Class"`` of the SB3-style algorithm.
    defaults : dict
        Constructor keywords used unless the caller overrides them; chosen for
        the short budgets of the ramp-merge comparisons (the SB3 defaults assume
        millions of steps).
    filter_in_training : bool
        True if ``--filter`` trains through :class:`sb3_ext.PCBFWrapper`. SAPORM
        builds the safety rows itself, so it is trained once, unwrapped, and only
        its deployment is evaluated with and without the wrapper.
    """

    name: str
    target: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    filter_in_training: bool = True

    def load(self) -> type:
        """Import and return the algorithm class."""
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


#: Off-policy defaults: a short warm-up and a buffer that holds a whole
#: comparison run.
_REPLAY_DEFAULTS = {"learning_starts": 256, "buffer_size": 100_000}

ALGOS: dict[str, AlgoSpec] = {
    spec.name: spec
    for spec in (
        AlgoSpec("ppo", "stable_baselines3:PPO", {"n_steps": 512, "batch_size": 64}),
        AlgoSpec("a2c", "stable_baselines3:A2C", {}),
        AlgoSpec("sac", "stable_baselines3:SAC", dict(_REPLAY_DEFAULTS)),
        AlgoSpec("td3", "stable_baselines3:TD3", dict(_REPLAY_DEFAULTS)),
        AlgoSpec("trpo", "sb3_contrib:TRPO", {"n_steps": 512, "batch_size": 128}),
        AlgoSpec(
            "ppo-lag",
            "sb3_ext.ppo_lagrangian:PPOLagrangian",
            {"n_steps": 512, "batch_size": 64},
        ),
        AlgoSpec(
            "saporm",
            "sb3_ext.saporm:SAPORM",
            {"n_steps": 512, "batch_size": 128},
            filter_in_training=False,
        ),
    )
}


def algo_spec(name: str) -> AlgoSpec:
    """Return the registry entry for ``name`` (case-insensitive).

    Raises
    ------
    InvalidArgumentError
        If ``name`` is not a registered algorithm.
    """
    return ALGOS[choice("algo", str(name).strip().lower(), tuple(ALGOS))]


def check_env_id(env_id: str) -> str:
    """Validate that ``env_id`` is a registered Gymnasium id.

    ``"module:Env-v0"`` ids import ``module`` first, as :func:`gymnasium.make`
    does. Importing :mod:`envs` registers the project's environments.

    Raises
    ------
    InvalidArgumentError
        If the id is not registered (the message lists the project's envs).
    """
    import gymnasium as gym

    import envs

    instance("env", env_id, str, "a Gymnasium id (str)")
    if not env_id:
        raise InvalidArgumentError("env", "must be a non-empty string, got ''")
    name = env_id
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise InvalidArgumentError(
                "env", f"cannot import {module!r} for {env_id!r}: {exc}"
            ) from exc
    if name not in gym.registry:
        raise InvalidArgumentError(
            "env",
            f"unknown environment {env_id!r}; project envs: {', '.join(envs.ENV_IDS)}",
        )
    return env_id


@dataclass(frozen=True)
class FilterSettings(FilterConfig):
    """What the experiments deploy: a :class:`pcbf_filter.FilterConfig` (every
    field, validated there) plus the QP ``backend`` of
    :class:`sb3_ext.PCBFWrapper`.

    Parameters
    ----------
    **FilterConfig fields
        ``r_safe``, ``eta``, ``order``, ``alpha1``, ``alpha2``, ``lookahead``, ...
        with :class:`pcbf_filter.FilterConfig`'s defaults (order-2 rows and the
        look-ahead guard); ``order=1, lookahead="off"`` is the paper's filter.
    backend : {"auto", "osqp", "exact"}
    """

    backend: str = "auto"

    def __post_init__(self) -> None:
        super().__post_init__()
        choice("backend", self.backend, ("auto", "osqp", "exact"))

    @property
    def filter_config(self) -> FilterConfig:
        """The plain :class:`pcbf_filter.FilterConfig` (every field but ``backend``)."""
        return FilterConfig(
            **{
                f.name: getattr(self, f.name)
                for f in dataclasses.fields(FilterConfig)
                if f.init
            }
        )

    def wrap(self, env: Any) -> Any:
        """``env`` behind :class:`sb3_ext.PCBFWrapper` with these settings."""
        from ..wrappers import PCBFWrapper

        return PCBFWrapper(env, self.filter_config, backend=self.backend)

    def as_kwargs(self) -> dict[str, Any]:
        """Every setting as a JSON-ready mapping (run records)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FilterSettings:
        """Build from a mapping; misspelt keys raise
        :class:`~pcbf_filter.UnknownKeyError`."""
        return cls(**_checked_keys(cls, d))


def _checked_keys(cls: type, d: Mapping[str, Any]) -> dict[str, Any]:
    check_config_keys(cls, d)
    return dict(d)


def _set_checked(obj: Any, name: str, check: Callable[..., Any], *args: Any) -> None:
    """Store ``check(name, value, *args)`` back on the frozen ``obj``: the field
    then holds the checked value (an ``int``, not a ``numpy.int64``: it goes
    into the JSON digest)."""
    object.__setattr__(obj, name, check(name, getattr(obj, name), *args))


def _json_mapping(argument: str, value: Any) -> dict[str, Any]:
    out = dict(instance(argument, value, Mapping, "a mapping"))
    try:
        json.dumps(out, sort_keys=True)
    except TypeError as exc:
        raise InvalidArgumentError(
            argument, f"must be JSON-serialisable: {exc}"
        ) from exc
    return out


def _start_states(argument: str, value: Any, preset: str | None) -> dict[str, Any]:
    """``TrainConfig.start_states`` checked: no preset beside it, JSON-ready
    :class:`~sb3_ext.start_states.StartStateSampler` keywords of valid values."""
    if preset is not None:
        raise InvalidArgumentError(argument, "a preset brings its own start states")
    starts = _json_mapping(argument, value)
    from sb3_ext.start_states import StartStateSampler

    check_config_keys(StartStateSampler, starts, label=argument)
    StartStateSampler(**starts)  # a bad value names its keyword
    return starts


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Parameters
    ----------
    algo : str
        Key of :data:`ALGOS`.
    env_id : str
        Gymnasium id (e.g. ``"RampMerge-v0"``).
    filter : bool
        Train through :class:`sb3_ext.PCBFWrapper` (ignored by algorithms with
        ``filter_in_training=False``: they are never wrapped during training).
    seed : int
        Seeds numpy/torch/random, the training env and the action space.
    timesteps : int
        Environment steps of training.
    env_kwargs : dict
        Extra keywords for :func:`gymnasium.make`.
    filter_settings : FilterSettings
    algo_kwargs : dict
        Overrides of the algorithm's constructor keywords (merged over the
        registry defaults).
    policy_kwargs : dict
        ``policy_kwargs`` of the algorithm (e.g. ``{"net_arch": [16]}``).
    preset : str, optional
        A training protocol of :mod:`sb3_ext.presets` (``"paper"``): training
        episodes are the preset's (``trajectory_length`` steps from saved-state
        starts) on ``env_kwargs``; evaluation keeps ``env_kwargs`` with the
        env's ordinary reset and limit. The algorithm and network keywords are
        in ``algo_kwargs``/``policy_kwargs`` (see ``Preset.train_config``).
    start_states : dict, optional
        :class:`sb3_ext.start_states.StartStateSampler` keywords: whole training
        episodes (the env's own limit) start from that sampler's mixture of the
        ordinary reset, saved states and merge-region states (RampMerge family
        only; not with ``preset``, which has its own). Evaluation keeps the
        ordinary reset.
    """

    algo: str
    env_id: str = "RampMerge-v0"
    filter: bool = False
    seed: int = 0
    timesteps: int = 10_000
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    filter_settings: FilterSettings = field(default_factory=FilterSettings)
    algo_kwargs: Mapping[str, Any] = field(default_factory=dict)
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    preset: str | None = None
    start_states: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "algo", algo_spec(self.algo).name)
        _set_checked(self, "seed", int_at_least, 0)
        _set_checked(self, "timesteps", int_at_least, 1)
        _set_checked(self, "filter", flag)
        instance(
            "filter_settings", self.filter_settings, FilterSettings, "FilterSettings"
        )
        for name in ("env_kwargs", "algo_kwargs", "policy_kwargs"):
            _set_checked(self, name, _json_mapping)
        if self.preset is not None:
            choice("preset", self.preset, PRESET_NAMES)
        if self.start_states is not None:
            _set_checked(self, "start_states", _start_states, self.preset)

    @property
    def spec(self) -> AlgoSpec:
        return ALGOS[self.algo]

    @property
    def train_filtered(self) -> bool:
        """Whether training actually goes through the wrapper."""
        return self.filter and self.spec.filter_in_training

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["env_kwargs"] = dict(self.env_kwargs)
        d["algo_kwargs"] = dict(self.algo_kwargs)
        d["policy_kwargs"] = dict(self.policy_kwargs)
        if self.start_states is None:
            # Configs without it keep the digest they had before the field.
            del d["start_states"]
        else:
            d["start_states"] = dict(self.start_states)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; misspelt keys raise."""
        kw = _checked_keys(cls, d)
        if "filter_settings" in kw and not isinstance(
            kw["filter_settings"], FilterSettings
        ):
            kw["filter_settings"] = FilterSettings.from_dict(kw["filter_settings"])
        return cls(**kw)

    def digest(self) -> str:
        """Short stable hash of the config (used to validate resumed runs)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol, shared by every run of a comparison.

    Parameters
    ----------
    episodes : int
        Number of evaluation episodes; episode ``i`` resets with seed
        ``seed_base + i``.
    seed_base : int
    deterministic : bool
        Use the policy's deterministic action.
    record_episodes : int
        How many of the first episodes keep a per-step trace (for plots).
    """

    episodes: int = 10
    seed_base: int = EVAL_SEED_BASE
    deterministic: bool = True
    record_episodes: int = 1

    def __post_init__(self) -> None:
        _set_checked(self, "episodes", int_at_least, 1)
        _set_checked(self, "seed_base", int_at_least, 0)
        _set_checked(self, "record_episodes", int_at_least, 0)
        _set_checked(self, "deterministic", flag)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalConfig:
        return cls(**_checked_keys(cls, d))
