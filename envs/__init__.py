"""Gymnasium environments for ramp merging, registered on ``import envs``.

Each env exposes ``env.unwrapped.safety_state() -> pcbf_filter.SafetyState`` and
puts the safety cost in ``info["cost"]``; it knows nothing about the filter.
highway-env's own envs get both from :mod:`envs.highway_adapter`, registered
as ``pcbf/<id>`` (:data:`HIGHWAY_ENV_IDS`; highway-env is imported only when
one is made).
"""

from gymnasium.envs.registration import register, registry

_ENVS = {
    "RampMerge-v0": ("envs.ramp_merge:RampMergeEnv", {}, 300),
    "RampMerge2D-v0": ("envs.ramp_merge:RampMergeEnv", {"action_mode": "2d"}, 300),
    "RampMergeMulti-v0": ("envs.ramp_merge:RampMergeEnv", {"n_hosts": 3}, 300),
    "HighwayRampMerge-v0": ("envs.highway_merge:HighwayRampMergeEnv", {}, None),
    "NGSIMMerge-v0": ("envs.ngsim.env:NGSIMMergeEnv", {}, None),
    # Needs the extra pcbf-sb3[sumo]; gym.make names it when missing.
    "SumoRampMerge-v0": ("envs.sumo.env:SumoRampMergeEnv", {}, 300),
}

for _env_id, (_entry, _kwargs, _steps) in _ENVS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point=_entry,
            kwargs=dict(_kwargs),
            max_episode_steps=_steps,
            disable_env_checker=False,
        )

ENV_IDS: tuple[str, ...] = tuple(_ENVS)

#: highway-env's own envs behind the adapter, with the throttle-only action
#: (``envs.highway_adapter``): ``pcbf/highway-v0``, ``pcbf/merge-v0``, ...
HIGHWAY_ENV_IDS: tuple[str, ...] = (
    "highway-v0",
    "highway-fast-v0",
    "merge-v0",
    "roundabout-v0",
    "intersection-v0",
    "racetrack-v0",
    "exit-v0",
)

for _env_id in HIGHWAY_ENV_IDS:
    if f"pcbf/{_env_id}" not in registry:
        register(
            id=f"pcbf/{_env_id}",
            entry_point="envs.highway_adapter:make_adapted",
            kwargs={"env_id": _env_id},
            disable_env_checker=False,
        )

__all__ = ["ENV_IDS", "HIGHWAY_ENV_IDS"]
