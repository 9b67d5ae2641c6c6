"""The filter on highway-env's own environments: an adapter for any
``AbstractEnv`` with one controlled vehicle.

``PCBFWrapper(gym.make("highway-v0", config={"action": {"type":
"ContinuousAction", "lateral": False}}))`` applies :class:`HighwayEnvAdapter`
by itself; the ``pcbf/<id>`` ids (``pcbf/highway-v0``, ``pcbf/merge-v0``, ...:
:data:`SUPPORTED`) make the adapted env with that action, for unfiltered runs
with the same dynamics, VecEnvs and the CLI. See ``docs/highway.md``.

Modules
-------
config
    :class:`HighwayAdapterConfig`, the adapter's parameters.
checks
    What the adapter can filter, and the errors for the rest.
ego
    The lane-kept ego (the policy's acceleration, highway-env's steering).
path
    The ego's path along its lane and route.
state
    The safety state from highway-env's objects.
wrapper
    :class:`HighwayEnvAdapter`.
"""

import os

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from typing import Any

import gymnasium as gym
from gymnasium.wrappers import TimeLimit

from .. import HIGHWAY_ENV_IDS
from .checks import LONGITUDINAL_ACTION, check_action_config, highway_base
from .config import HighwayAdapterConfig
from .ego import LaneKeptEgo
from .wrapper import HighwayEnvAdapter

__all__ = [
    "DEFAULT_DURATION",
    "LONGITUDINAL_ACTION",
    "SUPPORTED",
    "HighwayAdapterConfig",
    "HighwayEnvAdapter",
    "LaneKeptEgo",
    "check_action_config",
    "highway_base",
    "make_adapted",
]

#: highway-env ids the adapter is tested on (registered as ``pcbf/<id>``).
SUPPORTED: tuple[str, ...] = HIGHWAY_ENV_IDS


#: Episode length [s] of the ``pcbf/<id>`` envs that have no ``"duration"``
#: of their own (merge-v0 ends only at the ramp's end or in a crash: an ego
#: that stops would never finish).
DEFAULT_DURATION = 40.0


def make_adapted(
    env_id: str,
    config: dict[str, Any] | None = None,
    render_mode: str | None = None,
    **kwargs: Any,
) -> gym.Env[Any, Any]:
    """highway-env's ``env_id`` with the throttle-only action, adapted.

    Parameters
    ----------
    env_id : str
        A highway-env id (e.g. ``"highway-v0"``).
    config : dict, optional
        highway-env's configuration; its ``"action"`` keys go on top of
        :data:`LONGITUDINAL_ACTION` (e.g. ``{"acceleration_range": [-6, 3]}``).
    render_mode : str, optional
    **kwargs
        :class:`HighwayAdapterConfig` fields.

    Returns
    -------
    gym.Env
        The :class:`HighwayEnvAdapter`; behind a ``TimeLimit`` of
        :data:`DEFAULT_DURATION` seconds if the env has no ``"duration"``.
    """
    import highway_env  # noqa: F401  (registers highway-env's ids)

    config = dict(config or {})
    config["action"] = {**LONGITUDINAL_ACTION, **dict(config.get("action") or {})}
    env = gym.make(
        env_id, config=config, render_mode=render_mode, disable_env_checker=True
    )
    adapter = HighwayEnvAdapter(env, **kwargs)
    base = adapter.unwrapped
    if "duration" in base.config:
        return adapter
    steps = round(DEFAULT_DURATION * base.config["policy_frequency"])
    return TimeLimit(adapter, max_episode_steps=steps)
