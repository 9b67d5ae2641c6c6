"""The adapter as a wrapper: :class:`HighwayEnvAdapter`."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium.error import ResetNeeded

from pcbf_filter import SafetyState

from .._config import make_config
from .checks import check_action_config, highway_base
from .config import HighwayAdapterConfig
from .ego import LaneKeptEgo, install_ego
from .state import clearances, footprint_of, lane_change_crash, safety_state

__all__ = ["HighwayEnvAdapter"]


class HighwayEnvAdapter(
    gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs
):
    """A highway-env env as the filter needs it: ``safety_state()``, lane
    keeping, ``info["cost"]``.

    :class:`sb3_ext.PCBFWrapper` applies it by itself to a highway-env env;
    wrap explicitly for a VecEnv (``make_vec_env(id,
    wrapper_class=HighwayEnvAdapter)``) or to run the same dynamics unfiltered.

    Parameters
    ----------
    env : gym.Env
        A highway-env env (``env.unwrapped`` an ``AbstractEnv``) with one
        controlled vehicle and ``config={"action": {"type":
        "ContinuousAction", "lateral": False}}``; anything else raises
        (:mod:`.checks`: discrete, steering, multi-agent and dynamic-model
        actions, goal-conditioned envs), each error naming what to use.
    config : HighwayAdapterConfig, optional
    **kwargs
        Its fields (``sensor_range``, ``cost_clearance``, ...); a misspelt one
        raises :class:`pcbf_filter.UnknownKeyError`.

    Notes
    -----
    After every reset the ego is a :class:`.ego.LaneKeptEgo`: the action sets
    its acceleration, highway-env's lateral controller keeps it in its lane
    along the route the safety state's ``path`` shows, and its speed stays in
    ``[0, MAX_SPEED]``. ``env.unwrapped.safety_state`` is this wrapper's
    :meth:`safety_state`, so tools that read the base env see it too.

    ``info`` gains, where the env does not set them: ``cost`` (1.0 while some
    vehicle's footprint is within ``cost_clearance`` of the ego's),
    ``min_distance`` (the smallest footprint clearance [m], ``inf`` with no
    vehicle in range), ``collision`` (highway-env's ``crashed``) and
    ``collision_lane_change`` (the crash partner was changing into the ego's
    lane: :func:`.state.lane_change_crash`).

    Examples
    --------
    >>> import gymnasium as gym
    >>> from envs.highway_adapter import HighwayEnvAdapter
    >>> env = HighwayEnvAdapter(gym.make("highway-v0", config={
    ...     "action": {"type": "ContinuousAction", "lateral": False}}))
    >>> obs, info = env.reset(seed=0)
    >>> env.safety_state().dt
    1.0
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        config: HighwayAdapterConfig | None = None,
        **kwargs: Any,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, config=config, **kwargs)
        gym.Wrapper.__init__(self, env)
        self.base = highway_base(env)
        check_action_config(self.base.config["action"])
        self.cfg: HighwayAdapterConfig = make_config(
            HighwayAdapterConfig, config, kwargs
        )
        # The project's tools read the state on the base env (env.unwrapped).
        self.base.safety_state = self.safety_state

    @property
    def ego(self) -> LaneKeptEgo:
        """The lane-kept ego (raises ``ResetNeeded`` before the first reset)."""
        ego = self.base.vehicle
        if not isinstance(ego, LaneKeptEgo):
            raise ResetNeeded(
                "HighwayEnvAdapter: call reset() first (the lane-kept ego is "
                "installed at every reset)"
            )
        return ego

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        check_action_config(self.base.config["action"])
        highway_base(self.env)
        ego = install_ego(self.base)
        speeds = self.base.config["action"].get("speed_range")
        if speeds is not None:
            ego.MAX_SPEED = float(speeds[1])
        return obs, self._info(info)

    def step(
        self, action: Any
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        _ = self.ego  # refuses a step before reset, as gymnasium's envs do
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._info(info)

    def safety_state(self) -> SafetyState:
        """The filter's view of the current step (:mod:`.state`)."""
        _ = self.ego
        return safety_state(self.base, self.cfg)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        """``info`` with ``cost``, ``min_distance``, ``collision`` and
        ``collision_lane_change`` where the env has none."""
        ego = self.base.vehicle
        others = self.base.road.close_vehicles_to(
            ego, self.cfg.sensor_range, sort=False
        )
        gaps = clearances(ego, others, footprint_of([ego, *others]))
        gap = float(gaps.min()) if len(gaps) else math.inf
        extra = {
            "cost": float(gap < self.cfg.cost_clearance),
            "min_distance": gap,
            "collision": bool(ego.crashed),
            "collision_lane_change": lane_change_crash(ego, others, gaps),
        }
        return {**extra, **info}
