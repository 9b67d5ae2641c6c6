"""Safety filtering for Gymnasium envs and SB3 VecEnvs.

:class:`PCBFWrapper` filters one env's actions; :class:`PCBFVecEnvFilter` filters
all sub-envs of a VecEnv in one batched QP call. Both read only
``env.unwrapped.safety_state()`` and hand it to one
:class:`pcbf_filter.SafetyFilter` (rows, QP, look-ahead).
"""

from __future__ import annotations

import dataclasses
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from pcbf_filter import (
    CBFQP,
    BatchFilterResult,
    FilterConfig,
    FilterResult,
    InvalidArgumentError,
    SafetyFilter,
    SafetyState,
)
from pcbf_filter.noise import NoiseModel

__all__ = ["InterventionCost", "PCBFVecEnvFilter", "PCBFWrapper", "apply_noise_model"]


def _check_box(space: gym.Space[Any], what: str) -> gym.spaces.Box:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise TypeError(
            f"{what}: PCBF filtering needs a 1-D Box action space, got {space!r}"
        )
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise TypeError(f"{what}: the Box action space must have finite bounds")
    return space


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


class _OnlineNoise:
    """Per-env online estimate of the others' velocity noise (``noise_model="online"``).

    Starts from the noise the env declares and adapts from the hosts' observed
    motion, through :class:`pcbf_filter.noise.OnlineNoiseEstimator`.
    """

    def __init__(self) -> None:
        self._est: Any = None

    def reset(self) -> None:
        self._est = None

    def _estimator(self, state: SafetyState) -> Any:
        from pcbf_filter.noise import OnlineNoiseEstimator

        k = state.n_others
        if self._est is None or self._est.n_vehicles != k:
            prior = NoiseModel(
                mean=state.mean_others.mean(axis=0) if k else np.zeros(2),
                cov=state.cov_others.mean(axis=0) if k else np.zeros((2, 2)),
            )
            self._est = OnlineNoiseEstimator(prior, n_vehicles=k)
        return self._est

    def observe(self, state: SafetyState) -> None:
        """Consume the hosts' positions and velocities of one (new) step."""
        self._estimator(state).update(state.p_others, state.v_others, state.dt)

    def apply(self, state: SafetyState) -> SafetyState:
        """``state`` with the current estimates as the others' noise."""
        est = self._estimator(state)
        return dataclasses.replace(
            state, mean_others=est.means(), cov_others=est.covs()
        )


def _noise_handler(noise_model: Any) -> tuple[NoiseModel | None, bool]:
    """Validate ``noise_model``: returns (fixed model or None, online?)."""
    if noise_model is None:
        return None, False
    if isinstance(noise_model, NoiseModel):
        return noise_model, False
    if noise_model == "online":
        return None, True
    raise InvalidArgumentError(
        "noise_model",
        f"expected None (use the env's), a NoiseModel or 'online', got {noise_model!r}",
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
    elif not isinstance(config, FilterConfig):
        raise TypeError(f"config: expected a FilterConfig or None, got {config!r}")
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

    Parameters
    ----------
    env : gym.Env
        An env whose ``unwrapped`` exposes ``safety_state() -> SafetyState`` and
        whose action space is a finite 1-D ``Box``.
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
        a misspelt name raises :class:`pcbf_filter.InvalidArgumentError`.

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
        gym.ActionWrapper.__init__(self, env)
        box = _check_box(env.action_space, "env.action_space")
        if not callable(getattr(env.unwrapped, "safety_state", None)):
            raise TypeError(
                f"env: {type(env.unwrapped).__name__} has no safety_state() method; "
                "PCBFWrapper needs it to build the CBF rows"
            )
        self.safety_filter = _filter_parts(box, config, overrides, backend, strict)
        self.config = self.safety_filter.config
        self.qp = self.safety_filter.qp
        self._fixed_noise, online = _noise_handler(noise_model)
        self._online = _OnlineNoise() if online else None
        self.last_result: FilterResult | None = None
        # Looked up once: each step would otherwise walk the wrapper chain.
        self._base: Any = env.unwrapped
        self._dtype = box.dtype

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._online is not None:
            self._online.reset()
        self.last_result = None
        return self.env.reset(**kwargs)

    def current_state(self) -> SafetyState:
        """The env's safety state with this wrapper's noise model applied."""
        state: SafetyState = self._base.safety_state()
        if self._online is not None:
            return self._online.apply(state)
        return apply_noise_model(state, self._fixed_noise)

    def filter(self, action: Any) -> FilterResult:
        """Filter ``action`` at the current state without stepping."""
        return self.safety_filter.filter(self.current_state(), action)

    def action(self, action: Any) -> Any:
        res = self.filter(action)
        self.last_result = res
        return res.action.astype(self._dtype, copy=False)

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._online is not None:
            # One observation per step: the state this action is taken in.
            self._online.observe(self._base.safety_state())
        res = self.filter(action)
        self.last_result = res
        safe = res.action.astype(self._dtype, copy=False)
        obs, reward, terminated, truncated, info = self.env.step(safe)
        info = dict(info)
        info["pcbf"] = _info_entry(res)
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
                raise TypeError(
                    f"env: InterventionCost needs a PCBFWrapper inside, got {env!r}"
                )
            inner = inner.env
        if isinstance(weight, bool) or not isinstance(
            weight, (int, float, np.integer, np.floating)
        ):
            raise TypeError(f"weight: expected a float, got {weight!r}")
        if not (np.isfinite(weight) and weight > 0):
            raise InvalidArgumentError(
                "weight", f"must be finite and > 0, got {weight}"
            )
        self.weight = float(weight)

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info["pcbf"]["intervened"]:
            info["cost"] = float(info.get("cost", 0.0)) + self.weight
        return obs, reward, terminated, truncated, info


class PCBFVecEnvFilter(VecEnvWrapper):
    """Filter all sub-envs' actions in one batched QP call per vector step.

    Works with ``DummyVecEnv`` and ``SubprocVecEnv``: the states are fetched with
    ``env_method("safety_state")``. Parameters are those of :class:`PCBFWrapper`;
    results equal the per-env wrapper's (padding rows for envs that see fewer
    vehicles are inactive).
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
        if not venv.has_attr("safety_state"):
            raise TypeError("venv: every sub-env must expose safety_state()")
        self.safety_filter = _filter_parts(box, config, overrides, backend, strict)
        self.config = self.safety_filter.config
        self.qp = self.safety_filter.qp
        self._fixed_noise, online = _noise_handler(noise_model)
        self._online = (
            [_OnlineNoise() for _ in range(self.num_envs)] if online else None
        )
        self.last_result: BatchFilterResult | None = None

    def _states(self) -> list[SafetyState]:
        states: list[SafetyState] = self.venv.env_method("safety_state")
        if self._online is not None:
            for est, s in zip(self._online, states, strict=True):
                est.observe(s)
            return [est.apply(s) for est, s in zip(self._online, states, strict=True)]
        return [apply_noise_model(s, self._fixed_noise) for s in states]

    def reset(self) -> Any:
        if self._online is not None:
            for est in self._online:
                est.reset()
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        try:
            nominal = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(
                "actions", f"expected {self.num_envs} numeric actions ({exc})"
            ) from None
        self.last_result = self.safety_filter.filter_batch(self._states(), nominal)
        safe = self.last_result.action.astype(self.action_space.dtype, copy=False)
        self.venv.step_async(safe.reshape(np.shape(actions)))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        res = self.last_result
        if res is None:
            raise RuntimeError("step_wait called before step_async")
        for i, info in enumerate(infos):
            info["pcbf"] = _info_entry(res[i])
            if dones[i] and self._online is not None:
                self._online[i].reset()
        return obs, rewards, dones, infos
