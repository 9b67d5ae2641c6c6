"""SB3 callback logging the safety filter's behaviour and the episodes' cost."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from pcbf_filter import FilterStatus
from pcbf_filter.validation import int_at_least

__all__ = ["SafetyLoggingCallback"]

_INFEASIBLE = FilterStatus.INFEASIBLE_RELAXED.value


class SafetyLoggingCallback(BaseCallback):
    """Log safety statistics through the SB3 logger at the end of each rollout.

    Parameters
    ----------
    window : int, default 100
        Number of recent episodes the episode statistics average over (SB3's
        ``stats_window_size`` default).
    verbose : int, default 0

    Notes
    -----
    The keys it logs:

    ``safety/intervention_rate``
        Fraction of this rollout's steps where the filter changed the action.
    ``safety/qp_infeasible_rate``
        Fraction of this rollout's steps whose safety QP was infeasible.
    ``safety/fallback_rate``
        Fraction of this rollout's steps where the look-ahead replaced the QP's
        action (``info["pcbf"]["fallback"]`` not empty).
    ``rollout/ep_cost_mean``
        Mean per-episode sum of ``info["cost"]`` over the last ``window`` episodes.
    ``safety/min_distance``
        Mean over the last ``window`` episodes of each episode's minimum distance
        [m] (from ``info["min_distance"]``).
    ``safety/collision_rate``
        Fraction of the last ``window`` episodes that ended in a collision.

    The filter rates are logged only when the env is filtered (``info["pcbf"]``
    present).
    """

    def __init__(self, window: int = 100, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.window = int_at_least("window", window, 1)
        self.ep_costs: deque[float] = deque(maxlen=self.window)
        self.ep_min_distances: deque[float] = deque(maxlen=self.window)
        self.ep_collisions: deque[bool] = deque(maxlen=self.window)
        self._reset_rollout()
        self._cost: np.ndarray = np.zeros(0)
        self._min_d: np.ndarray = np.zeros(0)
        self._collided: np.ndarray = np.zeros(0, dtype=bool)

    def _reset_rollout(self) -> None:
        self._steps = 0
        self._filtered_steps = 0
        self._interventions = 0
        self._infeasible = 0
        self._fallbacks = 0

    def _init_callback(self) -> None:
        n = self.training_env.num_envs if self.training_env is not None else 1
        self._cost = np.zeros(n)
        self._min_d = np.full(n, np.inf)
        self._collided = np.zeros(n, dtype=bool)

    def _on_rollout_start(self) -> None:
        self._reset_rollout()

    def _on_step(self) -> bool:
        infos: list[dict[str, Any]] = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        for i, info in enumerate(infos):
            self._steps += 1
            pcbf = info.get("pcbf")
            if pcbf is not None:
                self._filtered_steps += 1
                self._interventions += bool(pcbf["intervened"])
                self._infeasible += pcbf["status"] == _INFEASIBLE
                self._fallbacks += bool(pcbf.get("fallback"))
            self._cost[i] += float(info.get("cost", 0.0))
            if "min_distance" in info:
                self._min_d[i] = min(self._min_d[i], float(info["min_distance"]))
            self._collided[i] |= bool(info.get("collision", False))
            if dones[i]:
                self.ep_costs.append(float(self._cost[i]))
                if np.isfinite(self._min_d[i]):
                    self.ep_min_distances.append(float(self._min_d[i]))
                self.ep_collisions.append(bool(self._collided[i]))
                self._cost[i] = 0.0
                self._min_d[i] = np.inf
                self._collided[i] = False
        return True

    def _on_rollout_end(self) -> None:
        if self._filtered_steps:
            self.logger.record(
                "safety/intervention_rate", self._interventions / self._filtered_steps
            )
            self.logger.record(
                "safety/qp_infeasible_rate", self._infeasible / self._filtered_steps
            )
            self.logger.record(
                "safety/fallback_rate", self._fallbacks / self._filtered_steps
            )
        if self.ep_costs:
            self.logger.record("rollout/ep_cost_mean", float(np.mean(self.ep_costs)))
            self.logger.record(
                "safety/collision_rate", float(np.mean(self.ep_collisions))
            )
        if self.ep_min_distances:
            self.logger.record(
                "safety/min_distance", float(np.mean(self.ep_min_distances))
            )
