"""Gymnasium environments for ramp merging, registered on ``import envs``.

Each env exposes ``env.unwrapped.safety_state() -> pcbf_filter.SafetyState`` and
puts the safety cost in ``info["cost"]``; it knows nothing about the filter.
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

__all__ = ["ENV_IDS"]
