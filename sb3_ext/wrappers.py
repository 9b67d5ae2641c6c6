"""Safety filtering for Gymnasium envs and SB3 VecEnvs.

:class:`PCBFWrapper` filters one env's actions; :class:`PCBFVecEnvFilter` filters
all sub-envs of a VecEnv in one batched call. Both find ``safety_state()``
through the wrapper chain (``get_wrapper_attr`` / ``env_method``, as SAPORM
does), take the others' velocity noise from one :class:`_NoiseSource` and hand
the state to one :class:`pcbf_filter.SafetyFilter` (rows, QP, look-ahead).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from pcbf_filter import (
    CBFQP,
    BatchFilterResult,
    FilterConfig,
    FilterResult,
    InvalidArgumentError,
    InvalidTypeError,
    SafetyFilter,
    SafetyState,
)
from pcbf_filter.noise import NoiseModel, OnlineNoiseEstimator
from pcbf_filter.validation import as_finite_array, check_shape, instance, real

__all__ = ["InterventionCost", "PCBFVecEnvFilter", "PCBFWrapper", "apply_noise_model"]


def _check_box(space: gym.Space[Any], what: str) -> gym.spaces.Box:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise InvalidTypeError(
            what, f"PCBF filtering needs a 1-D Box action space, got {space!r}"
        )
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise InvalidTypeError(what, "the Box action space must have finite bounds")
    return space


def _is_highway_env(env: Any) -> bool:
    """Whether ``env.unwrapped`` is a highway-env env (without importing
    highway-env: an env of it exists only once it is imported)."""
    abstract = sys.modules.get("highway_env.envs.common.abstract")
    base = getattr(env, "unwrapped", env)
    return abstract is not None and isinstance(base, abstract.AbstractEnv)


def _has_safety_state(env: gym.Env[Any, Any]) -> bool:
    try:
        return callable(env.get_wrapper_attr("safety_state"))
    except AttributeError:
        return False


def adapted(env: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
    """``env``, or ``env`` behind :class:`envs.highway_adapter.HighwayEnvAdapter`
    if it is a highway-env env without ``safety_state()`` in its chain (the
    adapter raises, naming what to use, for what it cannot filter)."""
    if _has_safety_state(env) or not _is_highway_env(env):
        return env
    from envs.highway_adapter import HighwayEnvAdapter

    return HighwayEnvAdapter(env)


def _safety_state_of(env: gym.Env[Any, Any]) -> Callable[[], SafetyState]:
    """``env``'s ``safety_state`` method, found through its wrapper chain (the
    outermost wrapper that defines one wins, as with SB3's ``env_method``)."""
    try:
        method = env.get_wrapper_attr("safety_state")
    except AttributeError:
        method = None
    if not callable(method):
        raise InvalidTypeError(
            "env",
            f"{type(env.unwrapped).__name__} has no safety_state() method "
            "(on the env or a wrapper); PCBFWrapper needs it to build the CBF rows",
        )
    return method  # type: ignore[no-any-return]


def apply_noise_model(state: SafetyState, model: NoiseModel | None) -> SafetyState:
    """The state with every other vehicle's noise replaced by ``model``."""
    if model is None:
        return state
    k = state.n_others
    return dataclasses.replace(
        state,
        mean_others=np.broadcast_to(model.mean, (k, 2)),
        cov_others=np.broadcast_to(model.cov, (k, 2, 2)),
    )


class _NoiseSource:
    """The others' velocity noise the filter assumes, for one env.

    ``noise_model``: ``None`` keeps what the env declares; a
    :class:`~pcbf_filter.noise.NoiseModel` replaces every other vehicle's;
    ``"online"`` estimates it from the hosts' observed motion
    (:class:`~pcbf_filter.noise.OnlineNoiseEstimator`, starting from the
    noise the env declares), one observation per env step.
    """

    def __init__(self, noise_model: Any) -> None:
        if not (noise_model is None or isinstance(noise_model, NoiseModel)) and (
            noise_model != "online"
        ):
            raise InvalidArgumentError(
                "noise_model",
                "expected None (use the env's), a NoiseModel or 'online', "
                f"got {noise_model!r}",
            )
        self.online = isinstance(noise_model, str)
        self._fixed = None if self.online else noise_model
        self._est: OnlineNoiseEstimator | None = None

    def reset(self) -> None:
        """Forget the online estimate (a new episode has new hosts)."""
        self._est = None

    def _estimator(self, state: SafetyState) -> OnlineNoiseEstimator:
        k = state.n_others
        if self._est is None or self._est.n_vehicles != k:
            prior = NoiseModel(
                mean=state.mean_others.mean(axis=0) if k else np.zeros(2),
                cov=state.cov_others.mean(axis=0) if k else np.zeros((2, 2)),
            )
            self._est = OnlineNoiseEstimator(prior, n_vehicles=k)
        return self._est

    def observe(self, state: SafetyState) -> None:
        """Take the hosts' positions and velocities of a new step (online only)."""
        if self.online:
            self._estimator(state).update(state.p_others, state.v_others, state.dt)

    def apply(self, state: SafetyState) -> SafetyState:
        """``state`` with this source's noise as the others'."""
        if not self.online:
            return apply_noise_model(state, self._fixed)
        est = self._estimator(state)
        return dataclasses.replace(
            state, mean_others=est.means(), cov_others=est.covs()
        )


def _filter_parts(
    box: gym.spaces.Box,
    config: FilterConfig | None,
    overrides: dict[str, Any],
    backend: str,
    strict: bool,
) -> SafetyFilter:
    """The safety filter over the action Box ``box``: ``config`` (default
    :class:`FilterConfig`) with ``overrides`` applied (unknown keys raise)."""
    if config is None:
        config = FilterConfig()
    instance("config", config, FilterConfig, "a FilterConfig or None")
    if overrides:
        config = config.replace(**overrides)
    qp = CBFQP(box.shape[0], box.low, box.high, backend=backend, strict=strict)  # type: ignore[arg-type]
    return SafetyFilter(config, qp)


def _info_entry(res: FilterResult) -> dict[str, Any]:
    return {
        "nominal_action": res.nominal.copy(),
        "safe_action": res.action.copy(),
        "intervened": res.intervened,
        "status": res.status.value,
        "violation": res.violation,
        "fallback": res.fallback,
        "backup_margin": res.backup_margin,
    }


class PCBFWrapper(gym.ActionWrapper[Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Filter every action through the chance-constrained CBF-QP and look-ahead.

    :meth:`action` is the one place that filters (the ``ActionWrapper`` hook,
    called once per step); :meth:`step` adds the result to ``info``.

    Parameters
    ----------
    env : gym.Env
        An env exposing ``safety_state() -> SafetyState`` (itself or a wrapper
        in its chain: found with ``get_wrapper_attr``, so a wrapper that
        changes the state is seen) and whose action space is a finite 1-D
        ``Box``. A highway-env env without one is put behind
        :class:`envs.highway_adapter.HighwayEnvAdapter` first (it needs
        ``config={"action": {"type": "ContinuousAction", "lateral": False}}``
        and says so otherwise); ``self.env`` is then the adapter.
    config : FilterConfig, optional
        Filter parameters; ``None`` is :class:`pcbf_filter.FilterConfig`'s
        defaults (order-2 rows, look-ahead guard, ``r_safe=8`` [m],
        ``eta=0.99``).
    backend : {"auto", "osqp", "exact"}
        QP solver, see :class:`pcbf_filter.CBFQP`.
    strict : bool
        Raise on an infeasible safety QP instead of applying the fallback.
    noise_model : None, NoiseModel or "online"
        ``None`` uses the noise the env declares; a ``NoiseModel`` replaces every
        other vehicle's; ``"online"`` estimates it from the observed hosts.
    **overrides
        :class:`pcbf_filter.FilterConfig` fields applied on top of ``config``
        (e.g. ``alpha=0.75, order=1, dt=0.01`` for the paper's one-step rows);
        a misspelt name raises :class:`pcbf_filter.UnknownKeyError`.

    Notes
    -----
    A nominal action with NaN or infinity, or beyond ``1e20``, raises
    :class:`pcbf_filter.InvalidArgumentError` naming ``action`` (``actions``
    for the VecEnv filter); finite ones of any other size are filtered exactly
    (one far outside the box lands on its boundary).

    ``info["pcbf"]`` carries ``nominal_action``, ``safe_action``, ``intervened``,
    ``status`` (of the QP), ``violation`` (of the rows by the applied action),
    ``fallback`` (``""``, or the backup that certifies an action the look-ahead
    put in place of the QP's) and ``backup_margin`` [m] for the step (a lower
    bound where the look-ahead's broad phase kept the action: see
    :attr:`pcbf_filter.FilterResult.backup_margin`);
    :attr:`last_result` the full :class:`pcbf_filter.FilterResult`.

    Examples
    --------
    >>> import gymnasium as gym, envs
    >>> env = PCBFWrapper(gym.make("RampMerge-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, r, term, trunc, info = env.step(env.action_space.sample())
    >>> sorted(info["pcbf"])[:3]
    ['backup_margin', 'fallback', 'intervened']
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        config: FilterConfig | None = None,
        *,
        backend: str = "auto",
        strict: bool = False,
        noise_model: Any = None,
        **overrides: Any,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            config=config,
            backend=backend,
            strict=strict,
            noise_model=noise_model,
            **overrides,
        )
        env = adapted(env)
        gym.ActionWrapper.__init__(self, env)
        box = _check_box(env.action_space, "env.action_space")
        # Looked up once: the chain below this wrapper does not change.
        self._safety_state = _safety_state_of(env)
        self.safety_filter = _filter_parts(box, config, overrides, backend, strict)
        self.config = self.safety_filter.config
        self.qp = self.safety_filter.qp
        self._noise = _NoiseSource(noise_model)
        #: The ``noise_model`` argument, as given.
        self.noise_model = noise_model
        self.last_result: FilterResult | None = None
        self._dtype, self._shape = box.dtype, box.shape

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._noise.reset()
        self.last_result = None
        return self.env.reset(seed=seed, options=options)

    def current_state(self) -> SafetyState:
        """The env's safety state with this wrapper's noise model applied."""
        return self._noise.apply(self._safety_state())

    def filter(self, action: Any) -> FilterResult:
        """Filter ``action`` at the current state without stepping."""
        return self.safety_filter.filter(self.current_state(), action)

    def action(self, action: Any) -> Any:
        """The safe action to apply this step (stored in :attr:`last_result`).

        ``action`` must be real numbers of the action space's shape:
        :class:`~pcbf_filter.InvalidTypeError` or
        :class:`~pcbf_filter.InvalidShapeError` naming ``action`` otherwise."""
        action = as_finite_array("action", action)
        check_shape("action", action, self._shape)
        state = self._safety_state()
        # One observation per step: the state this action is taken in.
        self._noise.observe(state)
        self.last_result = self.safety_filter.filter(self._noise.apply(state), action)
        return self.last_result.action.astype(self._dtype, copy=False)

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        # ActionWrapper.step called action(), which set last_result.
        info = {**info, "pcbf": _info_entry(cast(FilterResult, self.last_result))}
        return obs, reward, terminated, truncated, info


class InterventionCost(
    gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs
):
    """Count the filter's interventions as cost: ``info["cost"] += weight`` on
    each step where the :class:`PCBFWrapper` inside replaced the action.

    For training a constrained agent (``SAPORM(cost_limit=...)``,
    :class:`sb3_ext.PPOLagrangian`) *behind* the filter: behind it the agent
    rarely comes inside ``r_safe``, so the env's own cost says little, while
    what the filter replaces is what the agent would have to avoid without
    it. The learner keeps its own (nominal) actions, as with any action
    wrapper.

    Parameters
    ----------
    env : gym.Env
        Must contain a :class:`PCBFWrapper` (its ``info["pcbf"]`` is read).
    weight : float, default 1.0
        Cost of one intervention (the env's R_safe cost counts 1 per step).
    """

    def __init__(self, env: gym.Env[Any, Any], weight: float = 1.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight)
        gym.Wrapper.__init__(self, env)
        inner: Any = env
        while not isinstance(inner, PCBFWrapper):
            if not isinstance(inner, gym.Wrapper):
                raise InvalidTypeError(
                    "env", f"InterventionCost needs a PCBFWrapper inside, got {env!r}"
                )
            inner = inner.env
        self.weight = real("weight", weight, low=0.0, low_open=True)

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info["pcbf"]["intervened"]:
            info["cost"] = float(info.get("cost", 0.0)) + self.weight
        return obs, reward, terminated, truncated, info


def _adapt_sub_envs(venv: VecEnv) -> None:
    """Put highway-env sub-envs without ``safety_state()`` behind the adapter
    (:func:`adapted`): in place for a ``DummyVecEnv``; a ``SubprocVecEnv``'s
    live in other processes, so it raises, naming how to make them adapted."""
    if venv.has_attr("safety_state"):
        return
    inner = venv.unwrapped
    if isinstance(inner, DummyVecEnv):
        inner.envs = [adapted(env) for env in inner.envs]
        return
    entries = [str(getattr(spec, "entry_point", "")) for spec in venv.get_attr("spec")]
    if any(entry.startswith("highway_env") for entry in entries):
        raise InvalidTypeError(
            "venv",
            "its sub-envs are highway-env envs without safety_state(); make each "
            "behind the adapter: make_vec_env(id, wrapper_class=envs.highway_adapter."
            "HighwayEnvAdapter, ...) or use the pcbf/<id> ids (e.g. 'pcbf/highway-v0')",
        )


class PCBFVecEnvFilter(VecEnvWrapper):
    """Filter all sub-envs' actions in one batched call per vector step.

    Works with ``DummyVecEnv`` and ``SubprocVecEnv``: the states are fetched with
    ``env_method("safety_state")`` (through each sub-env's wrapper chain). The
    highway-env sub-envs of a ``DummyVecEnv`` get the adapter as with
    :class:`PCBFWrapper`; a ``SubprocVecEnv``'s must be made with it
    (``wrapper_class=HighwayEnvAdapter`` or the ``pcbf/<id>`` ids).
    Parameters are those of :class:`PCBFWrapper`; results equal the per-env
    wrapper's (padding rows for envs that see fewer vehicles are inactive).
    """

    def __init__(
        self,
        venv: VecEnv,
        config: FilterConfig | None = None,
        *,
        backend: str = "auto",
        strict: bool = False,
        noise_model: Any = None,
        **overrides: Any,
    ) -> None:
        super().__init__(venv)
        box = _check_box(venv.action_space, "venv.action_space")
        _adapt_sub_envs(venv)
        if not venv.has_attr("safety_state"):
            raise InvalidTypeError("venv", "every sub-env must expose safety_state()")
        self.safety_filter = _filter_parts(box, config, overrides, backend, strict)
        self.config = self.safety_filter.config
        self.qp = self.safety_filter.qp
        self._noise = [_NoiseSource(noise_model) for _ in range(self.num_envs)]
        self.last_result: BatchFilterResult | None = None

    def _states(self) -> list[SafetyState]:
        """Each sub-env's state this step, with its noise source's noise."""
        states: list[SafetyState] = self.venv.env_method("safety_state")
        for source, state in zip(self._noise, states, strict=True):
            source.observe(state)
        return [s.apply(x) for s, x in zip(self._noise, states, strict=True)]

    def reset(self) -> Any:
        for source in self._noise:
            source.reset()
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        nominal = as_finite_array("actions", actions)
        check_shape("actions", nominal, (self.num_envs, *self.action_space.shape))
        self.last_result = self.safety_filter.filter_batch(self._states(), nominal)
        self.venv.step_async(
            self.last_result.action.astype(self.action_space.dtype, copy=False)
        )

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        res = self.last_result
        if res is None:
            raise RuntimeError("step_wait called before step_async")
        for i, info in enumerate(infos):
            info["pcbf"] = _info_entry(res[i])
            if dones[i]:
                self._noise[i].reset()
        return obs, rewards, dones, infos
