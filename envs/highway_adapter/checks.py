"""Which highway-env envs the adapter can filter, and the errors for the rest.

The adapter filters one controlled vehicle driven by highway-env's
``ContinuousAction`` with throttle only (``"lateral": False``): the policy
commands the longitudinal acceleration, highway-env's own lane keeping steers
(:mod:`.ego`). Everything else is refused at construction and at every reset
(``configure()`` may change the action between episodes), each with an error
that says what to use instead.
"""

from __future__ import annotations

from typing import Any

from highway_env.envs.common.abstract import AbstractEnv

from pcbf_filter.errors import InvalidArgumentError, InvalidTypeError

__all__ = ["LONGITUDINAL_ACTION", "check_action_config", "highway_base"]

#: The action config the adapter filters (highway-env's keys).
LONGITUDINAL_ACTION = {
    "type": "ContinuousAction",
    "longitudinal": True,
    "lateral": False,
}

_USE = 'gym.make(id, config={"action": {"type": "ContinuousAction", "lateral": False}})'


def highway_base(env: Any) -> AbstractEnv:
    """``env.unwrapped`` if it is a highway-env env the adapter can serve:
    an :class:`AbstractEnv`, not goal-conditioned, one controlled vehicle.

    Raises
    ------
    InvalidTypeError
        Naming ``env``, for anything else.
    """
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, AbstractEnv):
        raise InvalidTypeError(
            "env",
            f"expected a highway-env env (AbstractEnv), got {type(base).__name__}",
        )
    if hasattr(base, "compute_reward"):
        raise InvalidTypeError(
            "env",
            f"{type(base).__name__} is goal-conditioned (parking): the ego has no "
            "lane to keep, so a longitudinal filter has nothing to act on",
        )
    n = max(
        int(base.config.get("controlled_vehicles", 1)), len(base.controlled_vehicles)
    )
    if n > 1 or base.config["action"].get("type") == "MultiAgentAction":
        raise InvalidTypeError(
            "env",
            f"{type(base).__name__} has {n} controlled vehicles; the filter keeps "
            'one ego safe: set config={"controlled_vehicles": 1} and a '
            "single-agent action",
        )
    return base


def check_action_config(config: Any) -> dict[str, Any]:
    """The highway-env action ``config`` (``env.config["action"]``) if the
    adapter can filter it: ``ContinuousAction`` with ``longitudinal`` on,
    ``lateral`` and ``dynamical`` off, a ``speed_range`` from 0.

    Raises
    ------
    InvalidTypeError
        Naming ``env.action_space`` for discrete, steering or multi-agent
        actions and the dynamic bicycle model (each message says what to use).
    InvalidArgumentError
        Naming ``speed_range`` or ``acceleration_range`` for bad ranges.
    """
    kind = config.get("type")
    if kind in ("DiscreteMetaAction", "DiscreteAction"):
        raise InvalidTypeError(
            "env.action_space",
            f"highway-env's {kind} is discrete; PCBF filtering needs continuous "
            f"accelerations: {_USE}",
        )
    if kind != "ContinuousAction":
        raise InvalidTypeError(
            "env.action_space", f"expected highway-env's ContinuousAction, got {kind!r}"
        )
    if not config.get("longitudinal", True):
        raise InvalidTypeError(
            "env.action_space",
            "ContinuousAction steers only (longitudinal=False): the filter acts "
            f'on the acceleration; set "longitudinal": True, "lateral": False: {_USE}',
        )
    if config.get("lateral", True):
        raise InvalidTypeError(
            "env.action_space",
            "ContinuousAction with steering (lateral=True): highway-env's steering "
            "angle moves the car by about speed^2 x angle, far from the filter's "
            "affine action model; filter the throttle and let the adapter keep the "
            f"lane: {_USE}",
        )
    if config.get("dynamical", False):
        raise InvalidTypeError(
            "env.action_space",
            "ContinuousAction(dynamical=True) drives highway-env's dynamic bicycle "
            "model (tyre slip, no lane keeping); the adapter needs the kinematic "
            'one: "dynamical": False',
        )
    _check_ranges(config)
    return config


def _check_ranges(config: dict[str, Any]) -> None:
    """``acceleration_range`` must straddle 0; ``speed_range`` must start at 0."""
    acc = config.get("acceleration_range")
    if acc is not None and not (len(acc) == 2 and float(acc[0]) < 0.0 < float(acc[1])):
        raise InvalidArgumentError(
            "acceleration_range", f"expected (low < 0, high > 0) [m/s^2], got {acc!r}"
        )
    speeds = config.get("speed_range")
    if speeds is not None and not (
        len(speeds) == 2 and float(speeds[0]) == 0.0 < float(speeds[1])
    ):
        raise InvalidArgumentError(
            "speed_range",
            f"expected (0, high > 0) [m/s]: the filter's ego brakes to a stop and "
            f"never reverses, got "
            f"{speeds!r}",
        )
