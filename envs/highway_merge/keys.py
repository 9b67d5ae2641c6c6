"""highway-env's configuration keys of HighwayRampMerge-v0, and their translation.

``config=``, ``configure()``, ``reset(options={"config": ...})`` and edits of
``env.config`` take :class:`HighwayRampMergeConfig` fields and these keys.
"""

from __future__ import annotations

from typing import Any

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.validation import (
    check_config_keys,
    flag,
    instance,
    positive_scalar,
    real,
)

from .._config import make_config, real_sequence
from .config import FIELD_NAMES, HighwayRampMergeConfig
from .road import AFTER, BEFORE, CONVERGE, LANES, PARALLEL

__all__ = [
    "RENDER_KEYS",
    "build_config",
    "highway_keys",
    "initial_config",
    "translate",
]

# highway-env configuration keys (``config=``, ``configure()``, ``reset(options=
# {"config": ...})`` or ``env.config[key] = ...`` then ``reset()``).
# Same meaning under the same name as a HighwayRampMergeConfig field:
SHARED_KEYS = (
    "simulation_frequency",
    "policy_frequency",
    "duration",
    "screen_width",
    "screen_height",
)
# highway-env name -> field:
ALIAS_KEYS = {"vehicles_count": "n_hosts", "collision_reward": "collision_penalty"}
# Drawing only; kept in the highway-env dict, read by its viewer.
RENDER_KEYS = ("centering_position", "scaling", "show_trajectories", "render_agent")
# Keys that shape the road, the spaces or the reward of this env; a change raises.
FIXED_KEYS = {
    "observation": "the observation is this env's own (see the class docstring)",
    "action": "the action is the longitudinal acceleration (see the class docstring)",
    "other_vehicles_type": "hosts are IDMVehicle (host_lane_change toggles MOBIL)",
    "manual_control": "the ego is driven by the policy",
    "offscreen_rendering": "rendering is offscreen (render_mode='rgb_array')",
    "real_time_rendering": "rendering is offscreen (render_mode='rgb_array')",
    "neighbour_vehicles_connected_lanes": "the road's neighbour search is fixed",
    "lanes_count": f"the road has {LANES} main lanes",
    "before_merge_length": f"the on-ramp is {BEFORE:.0f} m",
    "converge_merge_length": f"the converging section is {CONVERGE:.0f} m",
    "parallel_merge_length": f"the parallel lane is {PARALLEL:.0f} m",
    "after_merge_length": f"the road after the merge is {AFTER:.0f} m",
    "right_lane_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "high_speed_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "reward_speed_range": "the reward uses desired_speed",
    "merging_speed_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "lane_change_reward": "the reward uses w_progress, w_speed, collision_penalty",
}


def highway_keys(cfg: HighwayRampMergeConfig) -> dict[str, Any]:
    """highway-env's keys for the values of ``cfg``."""
    return {
        **{name: getattr(cfg, name) for name in SHARED_KEYS},
        "vehicles_count": cfg.n_hosts,
        "collision_reward": -cfg.collision_penalty,
    }


def translate(
    config: Any, current: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any], dict[str, str]]:
    """Split a highway-env style dict into config fields and drawing keys.

    Parameters
    ----------
    config : dict
        Field names and/or highway-env keys.
    current : dict
        The highway-env dict in force; a fixed key may only repeat its value.

    Returns
    -------
    fields : dict
        :class:`HighwayRampMergeConfig` changes (aliases translated).
    render : dict
        Changes of the drawing keys, validated.
    aliased : dict
        Field name -> the highway-env key it was given as.
    """
    fields: dict[str, Any] = {}
    render: dict[str, Any] = {}
    aliased: dict[str, str] = {}
    for key, value in instance("config", config, dict, "a dict").items():
        if key in FIXED_KEYS:
            if value != current.get(key):
                raise InvalidArgumentError(
                    key,
                    f"cannot change in HighwayRampMerge-v0 ({FIXED_KEYS[key]}); "
                    f"fixed at {current.get(key)!r}, got {value!r}",
                )
        elif key in RENDER_KEYS:
            render[key] = _check_render_key(key, value)
        else:
            name, value = _field(key, value)
            if name in fields and fields[name] != value:
                raise InvalidArgumentError(
                    key, f"conflicts with {name}={fields[name]!r} in the same config"
                )
            fields[name] = value
            if name != key:
                aliased[name] = key
    return fields, render, aliased


def _field(key: str, value: Any) -> tuple[str, Any]:
    """The config field and value a (field or highway-env) key sets; an unknown
    key raises :class:`pcbf_filter.UnknownKeyError`."""
    if key == "collision_reward":
        # The reward of a crash, <= 0.
        return "collision_penalty", -real(key, value, high=0.0)
    if key in ALIAS_KEYS:
        return ALIAS_KEYS[key], value
    check_config_keys(
        HighwayRampMergeConfig, [key], extra=(*ALIAS_KEYS, *RENDER_KEYS, *FIXED_KEYS)
    )
    return key, value


def _check_render_key(key: str, value: Any) -> Any:
    if key == "scaling":
        return positive_scalar(key, value)
    if key == "centering_position":
        # Fractions of the frame's width and height.
        return list(real_sequence(key, value, 2, low=0.0, high=1.0))
    return flag(key, value)


def build_config(
    raw: dict[str, Any], aliased: dict[str, str]
) -> HighwayRampMergeConfig:
    """``HighwayRampMergeConfig(**raw)``; an error in a field given through a
    highway-env key (``aliased``: field -> key) names that key too."""
    try:
        return HighwayRampMergeConfig(**raw)
    except InvalidArgumentError as err:
        if err.argument in aliased:
            key = aliased[err.argument]
            raise InvalidArgumentError(f"{key} ({err.argument})", str(err)) from err
        raise


def initial_config(
    config: Any, overrides: dict[str, Any], defaults: dict[str, Any]
) -> tuple[HighwayRampMergeConfig, dict[str, Any], dict[str, Any]]:
    """The env's config from ``config=`` (a config, a dict of fields and/or
    highway-env keys, or None) and keyword ``overrides`` (fields); also the
    fields as given and the drawing keys of ``config``.

    ``defaults`` is highway-env's dict of the env (a fixed key may only repeat
    its value); a misspelt key raises :class:`pcbf_filter.UnknownKeyError`.
    """
    render: dict[str, Any] = {}
    aliased: dict[str, str] = {}
    what = "a HighwayRampMergeConfig or a dict"
    instance("config", config, (HighwayRampMergeConfig, dict, type(None)), what)
    if isinstance(config, HighwayRampMergeConfig):
        raw = {name: getattr(config, name) for name in FIELD_NAMES}
    elif config is None:
        raw = {}
    else:
        raw, render, aliased = translate(config, defaults)
        config = None
    check_config_keys(HighwayRampMergeConfig, overrides)
    raw = {**raw, **overrides}
    if config is None:
        config = build_config(raw, aliased)
    else:
        config = make_config(HighwayRampMergeConfig, config, overrides)
    return config, raw, render
