"""What a training run records while it runs.

:class:`CostMonitor` (SB3's Monitor with the episode's summed cost, the
``monitor.csv`` of a run), :class:`EpisodeRecorderCallback` (the per-episode
training log, ``episodes.csv``) and the progress reports of a running job.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = [
    "EPISODE_FIELDS",
    "CostMonitor",
    "EpisodeRecorderCallback",
    "ProgressCallback",
    "callback_base",
]

#: Columns of the per-episode training log (``episodes.csv``).
EPISODE_FIELDS = (
    "timesteps",
    "episode",
    "return",
    "cost",
    "length",
    "collision",
    "success",
)


def _monitor_base() -> type:
    from stable_baselines3.common.monitor import Monitor

    return Monitor


def callback_base() -> type:
    """SB3's ``BaseCallback`` (imported when a callback class is defined)."""
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


class _EpisodeCostTotal(gym.Wrapper):  # type: ignore[type-arg]
    """Hands :class:`CostMonitor` the episode's summed ``info["cost"]``.

    At the last step of an episode the info it returns is a copy whose ``cost``
    is the episode total; the per-step value is kept in ``last_step_cost`` so
    :class:`CostMonitor` can put it back before anything else sees the info.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.total = 0.0
        self.last_step_cost = 0.0

    def reset(self, **kwargs: Any) -> Any:
        self.total = 0.0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.last_step_cost = float(info.get("cost", 0.0))
        self.total += self.last_step_cost
        if terminated or truncated:
            info = {**info, "cost": self.total}
        return obs, reward, terminated, truncated, info


class CostMonitor(_monitor_base()):  # type: ignore[misc]
    """SB3's :class:`~stable_baselines3.common.monitor.Monitor` whose ``cost``
    column is the episode's summed ``info["cost"]`` (steps inside R_safe).

    ``Monitor(info_keywords=("cost",))`` alone would log the *last* step's cost.
    Here an inner wrapper gives Monitor the episode total at the episode's last
    step; the info returned to the agent keeps the per-step ``cost`` (so
    callbacks that sum it per step are unaffected) and
    ``info["episode"]["cost"]`` holds the total. The CSV is what
    :func:`stable_baselines3.common.monitor.load_results` reads (column
    ``cost``).

    Parameters
    ----------
    env : gymnasium.Env
    filename : str, optional
        As for Monitor (a directory gets ``monitor.csv``).
    info_keywords : tuple of str
        Further per-episode keys, logged as Monitor does (last step's value).
    **kwargs
        Other Monitor keywords (``override_existing``, ...).
    """

    def __init__(
        self,
        env: gym.Env,
        filename: str | None = None,
        info_keywords: tuple[str, ...] = (),
        **kwargs: Any,
    ) -> None:
        self._cost_total = _EpisodeCostTotal(env)
        keys = ("cost", *(k for k in info_keywords if k != "cost"))
        super().__init__(self._cost_total, filename, info_keywords=keys, **kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = super().step(action)
        if terminated or truncated:
            info["cost"] = self._cost_total.last_step_cost
        return obs, reward, terminated, truncated, info


class EpisodeRecorderCallback(callback_base()):  # type: ignore[misc]
    """Records return and safety cost of every finished training episode.

    Works for on- and off-policy algorithms: both expose ``rewards``, ``dones``
    and ``infos`` in the rollout locals. ``rows`` holds one dict per episode
    with the keys of :data:`EPISODE_FIELDS`; the cost is the episode sum of
    ``info["cost"]`` (steps inside R_safe).
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.rows: list[dict[str, Any]] = []
        self._ret = np.zeros(0)
        self._cost = np.zeros(0)
        self._len = np.zeros(0, dtype=np.int64)
        self._hit = np.zeros(0, dtype=bool)

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._ret = np.zeros(n)
        self._cost = np.zeros(n)
        self._len = np.zeros(n, dtype=np.int64)
        self._hit = np.zeros(n, dtype=bool)

    def _on_step(self) -> bool:
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64).reshape(-1)
        dones = np.asarray(self.locals["dones"], dtype=bool).reshape(-1)
        for i, info in enumerate(self.locals["infos"]):
            self._ret[i] += rewards[i]
            self._cost[i] += float(info.get("cost", 0.0))
            self._len[i] += 1
            self._hit[i] |= bool(info.get("collision", False))
            if dones[i]:
                self._finish(i, info)
        return True

    def _finish(self, i: int, info: dict[str, Any]) -> None:
        """Log env ``i``'s finished episode and start its next one at zero."""
        self.rows.append(
            {
                "timesteps": int(self.num_timesteps),
                "episode": len(self.rows),
                "return": float(self._ret[i]),
                "cost": float(self._cost[i]),
                "length": int(self._len[i]),
                "collision": bool(self._hit[i]),
                "success": bool(info.get("is_success", False)),
            }
        )
        self._ret[i] = self._cost[i] = 0.0
        self._len[i] = 0
        self._hit[i] = False


class ProgressCallback(callback_base()):  # type: ignore[misc]
    """Calls ``report(num_timesteps, total)`` at most every ``interval`` s."""

    def __init__(
        self, report: Callable[[int, int], None], total: int, interval: float = 0.5
    ) -> None:
        super().__init__(0)
        self.report = report
        self.total = total
        self.interval = interval
        self._last = -float("inf")

    def _on_step(self) -> bool:
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self.report(int(self.num_timesteps), self.total)
        return True

    def _on_training_end(self) -> None:
        self.report(int(self.num_timesteps), self.total)
