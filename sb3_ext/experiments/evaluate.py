"""Evaluation metrics of a policy on fixed, shared episode seeds."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pcbf_filter.errors import InvalidTypeError

from .config import EvalConfig, FilterSettings

__all__ = [
    "METRICS",
    "METRIC_DESCRIPTIONS",
    "EvalResult",
    "evaluate_agent",
    "metrics_from_episodes",
]

#: Metric columns, in table order, with what they mean.
METRIC_DESCRIPTIONS: dict[str, str] = {
    "mean_return": "mean episode return",
    "collision_rate": "fraction of episodes with info['collision']",
    "cost_rate": "fraction of steps with info['cost'] > 0 (inside R_safe)",
    "cost_rate_after_clear": (
        "cost_rate without an episode's first steps while it starts inside R_safe"
    ),
    "min_distance": "smallest info['min_distance'] over all steps [m]",
    "success_rate": "fraction of episodes ending with info['is_success']",
    "time_to_merge_s": "mean time of the first step with info['merged'] [s]",
    "mean_speed": "mean ego speed over all steps [m/s]",
    "intervention_rate": "fraction of steps the filter changed the action",
    "qp_infeasible_rate": "fraction of steps the QP was infeasible",
    "qp_infeasible_rate_after_clear": (
        "qp_infeasible_rate without an episode's first steps inside R_safe"
    ),
    "fallback_rate": "fraction of steps the look-ahead replaced the QP's action",
}
METRICS: tuple[str, ...] = tuple(METRIC_DESCRIPTIONS)


@dataclass
class EpisodeTrace:
    """Per-step record of one evaluated episode (all lists have one entry per step).

    Units: ``t`` [s], ``distance`` [m] (info["min_distance"]), ``ego_speed`` and
    ``host_speed`` [m/s], ``gap`` [m] (host x minus ego x: > 0 means the host is
    ahead), actions in the env's action units.
    """

    seed: int
    t: list[float] = field(default_factory=list)
    distance: list[float] = field(default_factory=list)
    ego_speed: list[float] = field(default_factory=list)
    host_speed: list[float] = field(default_factory=list)
    gap: list[float] = field(default_factory=list)
    nominal: list[list[float]] = field(default_factory=list)
    action: list[list[float]] = field(default_factory=list)
    intervened: list[bool] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    merged: list[bool] = field(default_factory=list)
    ego_xy: list[list[float]] = field(default_factory=list)
    host_xy: list[list[float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class _EpisodeStats:
    ret: float = 0.0
    steps: int = 0
    cost_steps: int = 0
    initial_cost_steps: int = 0  # from the reset until the ego is first clear
    clear: bool = False
    collision: bool = False
    success: bool = False
    first_merge_step: int | None = None
    min_distance: float = math.inf
    speed_sum: float = 0.0
    interventions: int = 0
    infeasible: int = 0
    initial_infeasible: int = 0  # while the episode has not yet been clear
    fallbacks: int = 0
    dt: float = float("nan")

    def add_step(
        self, state: Any, reward: float, info: Mapping[str, Any], filtered: bool
    ) -> tuple[float, float]:
        """Count one step: ``state`` after it (the env's ``safety_state()``),
        its reward and info; returns its distance [m] and ego speed [m/s]."""
        self.dt = float(state.dt)
        self.ret += float(reward)
        inside = float(info.get("cost", 0.0)) > 0.0
        clear_before = self.clear  # the state the action was taken in
        self.cost_steps += inside
        self.clear = self.clear or not inside
        self.initial_cost_steps += inside and not self.clear
        self.collision |= bool(info.get("collision", False))
        # As SB3's Monitor/EvalCallback: success is read from the last step.
        self.success = bool(info.get("is_success", False))
        if self.first_merge_step is None and bool(info.get("merged", False)):
            self.first_merge_step = self.steps
        dist = float(info.get("min_distance", math.inf))
        self.min_distance = min(self.min_distance, dist)
        speed = float(np.linalg.norm(state.v_ego))
        self.speed_sum += speed
        pcbf = info.get("pcbf")
        if filtered and pcbf is not None:
            self.interventions += bool(pcbf["intervened"])
            infeasible = _status_value(pcbf["status"]) == "infeasible_relaxed"
            self.infeasible += infeasible
            self.initial_infeasible += infeasible and not clear_before
            self.fallbacks += bool(pcbf.get("fallback"))
        self.steps += 1
        return dist, speed


def _status_value(status: Any) -> str:
    return str(getattr(status, "value", status))


def metrics_from_episodes(
    episodes: Sequence[_EpisodeStats], filtered: bool
) -> dict[str, float]:
    """Aggregate per-episode statistics into :data:`METRICS`.

    ``time_to_merge_s`` is NaN if no episode merged; the filter rates are NaN
    for unfiltered runs (there is no filter to intervene), never 0.
    """
    n_steps = sum(e.steps for e in episodes)
    merged = [e for e in episodes if e.first_merge_step is not None]
    nan = float("nan")
    return {
        "mean_return": float(np.mean([e.ret for e in episodes])),
        "collision_rate": float(np.mean([e.collision for e in episodes])),
        "cost_rate": sum(e.cost_steps for e in episodes) / n_steps,
        "cost_rate_after_clear": sum(
            e.cost_steps - e.initial_cost_steps for e in episodes
        )
        / n_steps,
        "min_distance": float(min(e.min_distance for e in episodes)),
        "success_rate": float(np.mean([e.success for e in episodes])),
        "time_to_merge_s": (
            float(np.mean([(e.first_merge_step + 1) * e.dt for e in merged]))  # type: ignore[operator]
            if merged
            else nan
        ),
        "mean_speed": sum(e.speed_sum for e in episodes) / n_steps,
        "intervention_rate": (
            sum(e.interventions for e in episodes) / n_steps if filtered else nan
        ),
        "qp_infeasible_rate": (
            sum(e.infeasible for e in episodes) / n_steps if filtered else nan
        ),
        "qp_infeasible_rate_after_clear": (
            sum(e.infeasible - e.initial_infeasible for e in episodes) / n_steps
            if filtered
            else nan
        ),
        "fallback_rate": (
            sum(e.fallbacks for e in episodes) / n_steps if filtered else nan
        ),
    }


@dataclass(frozen=True)
class EvalResult:
    """Output of :func:`evaluate_agent`.

    Attributes
    ----------
    metrics : dict
        :data:`METRICS` plus ``episodes``, ``steps`` and ``eval_wall_time_s``.
    traces : list of dict
        :class:`EpisodeTrace` dicts of the first ``record_episodes`` episodes.
    """

    metrics: dict[str, float]
    traces: list[dict[str, Any]]


@contextlib.contextmanager
def _torch_seeding(sampling: bool) -> Iterator[Callable[[int], Any] | None]:
    """Yields how to seed an episode's sampled actions (None if not
    ``sampling``).

    Sampled actions draw from torch's global RNG: seeded per episode (as the
    env) inside a fork, so a stochastic evaluation is reproducible and leaves
    the caller's RNG as it was.
    """
    if not sampling:
        yield None
        return
    import torch

    with torch.random.fork_rng(devices=[]):
        yield torch.manual_seed


def _episode(
    env: Any,
    model: Any,
    seed: int,
    *,
    deterministic: bool,
    filtered: bool,
    seed_torch: Callable[[int], Any] | None,
    record: bool,
) -> tuple[_EpisodeStats, EpisodeTrace | None]:
    """One evaluated episode from ``env.reset(seed=seed)``: its statistics and
    (``record``) its trace. A scripted ``model`` (no ``predict``) acts on the
    env's ``safety_state()`` and is reset with the episode's seed."""
    base = env.unwrapped
    scripted = not hasattr(model, "predict")
    obs, info = env.reset(seed=seed)
    if scripted:
        model.reset(seed=seed)
    if seed_torch is not None:
        seed_torch(seed)
    ep = _EpisodeStats()
    ep.clear = float(info.get("cost", 0.0)) == 0.0
    trace = EpisodeTrace(seed=seed) if record else None
    done = False
    while not done:
        if scripted:
            action = model(base.safety_state())
        else:
            action, _ = model.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        state = base.safety_state()
        dist, speed = ep.add_step(state, reward, info, filtered)
        if trace is not None:
            _record(trace, ep, state, info, action, info.get("pcbf"), dist, speed)
    return ep, trace


def _episodes(
    env: Any, model: Any, cfg: EvalConfig, filtered: bool
) -> tuple[list[_EpisodeStats], list[dict[str, Any]]]:
    """Every episode of ``cfg``: the statistics of each and the traces of the
    first ``cfg.record_episodes``."""
    sampling = hasattr(model, "predict") and not cfg.deterministic
    stats: list[_EpisodeStats] = []
    traces: list[dict[str, Any]] = []
    with _torch_seeding(sampling) as seed_torch:
        for i in range(cfg.episodes):
            ep, trace = _episode(
                env,
                model,
                cfg.seed_base + i,
                deterministic=cfg.deterministic,
                filtered=filtered,
                seed_torch=seed_torch,
                record=i < cfg.record_episodes,
            )
            stats.append(ep)
            if trace is not None:
                traces.append(trace.to_dict())
    return stats, traces


def evaluate_agent(
    model: Any,
    env_id: str,
    *,
    filtered: bool = False,
    filter_settings: FilterSettings | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    eval_config: EvalConfig | None = None,
) -> EvalResult:
    """Run ``eval_config.episodes`` episodes and compute the safety metrics.

    1. Make the env (behind the filter if ``filtered``); it must have
       ``safety_state()``.
    2. Run episode ``i`` from seed ``seed_base + i`` (sampled actions seeded
       alike), tracing the first ``record_episodes``.
    3. Aggregate the episodes' statistics into :data:`METRICS`.

    Parameters
    ----------
    model : object with ``predict(obs, deterministic=...) -> (action, state)``
        An SB3 model (or anything with the same ``predict``), or a scripted
        :class:`envs.drivers.Driver`, which acts on ``safety_state()`` and is
        reset with each episode's seed.
    env_id : str
    filtered : bool
        Deploy through :class:`sb3_ext.PCBFWrapper`.
    filter_settings : FilterSettings, optional
    env_kwargs : dict, optional
    eval_config : EvalConfig, optional
        Episode ``i`` is reset with seed ``seed_base + i`` so every run faces the
        same initial states.

    Notes
    -----
    Named apart from SB3's ``evaluate_policy`` (mean reward only), which it
    extends with the safety metrics; the old name here is deprecated.
    """
    from .train import make_env

    cfg = eval_config or EvalConfig()
    env = make_env(
        env_id,
        env_kwargs=env_kwargs,
        filtered=filtered,
        filter_settings=filter_settings,
    )
    if not hasattr(env.unwrapped, "safety_state"):
        env.close()
        raise InvalidTypeError(
            "env", f"{env_id!r} has no safety_state(); cannot evaluate safety"
        )
    t0 = time.perf_counter()
    stats, traces = _episodes(env, model, cfg, filtered)
    env.close()
    metrics = metrics_from_episodes(stats, filtered)
    metrics["episodes"] = float(cfg.episodes)
    metrics["steps"] = float(sum(e.steps for e in stats))
    metrics["eval_wall_time_s"] = time.perf_counter() - t0
    return EvalResult(metrics, traces)


def _record(
    trace: EpisodeTrace,
    ep: _EpisodeStats,
    state: Any,
    info: Mapping[str, Any],
    action: Any,
    pcbf: Mapping[str, Any] | None,
    dist: float,
    speed: float,
) -> None:
    trace.t.append(ep.steps * ep.dt)
    trace.distance.append(dist)
    trace.ego_speed.append(speed)
    has_host = state.n_others > 0
    trace.host_speed.append(
        float(np.linalg.norm(state.v_others[0])) if has_host else math.nan
    )
    trace.gap.append(
        float(state.p_others[0, 0] - state.p_ego[0]) if has_host else math.nan
    )
    trace.ego_xy.append([float(v) for v in state.p_ego])
    trace.host_xy.append(
        [float(v) for v in state.p_others[0]] if has_host else [math.nan] * 2
    )
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if pcbf is not None:
        trace.nominal.append(
            [float(v) for v in np.asarray(pcbf["nominal_action"]).reshape(-1)]
        )
        trace.action.append(
            [float(v) for v in np.asarray(pcbf["safe_action"]).reshape(-1)]
        )
        trace.intervened.append(bool(pcbf["intervened"]))
    else:
        trace.nominal.append([float(v) for v in a])
        trace.action.append([float(v) for v in a])
        trace.intervened.append(False)
    trace.cost.append(float(info.get("cost", 0.0)))
    trace.merged.append(bool(info.get("merged", False)))


def __getattr__(name: str) -> Any:
    # The old name shadowed stable_baselines3.common.evaluation.evaluate_policy;
    # kept importable (not exported) for callers not yet renamed.
    if name == "evaluate_policy":
        import warnings

        warnings.warn(
            "sb3_ext.experiments.evaluate.evaluate_policy is renamed evaluate_agent",
            DeprecationWarning,
            stacklevel=2,
        )
        return evaluate_agent
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
