"""HighwayRampMerge-v0: on-ramp merging in highway-env with reactive IDM/MOBIL hosts.

The road is highway-env's generic merge (:class:`MergeGenericEnv`, two main lanes,
speed limit 30 m/s): a 150 m straight on-ramp ``("j", "k", 0)``, an 80 m converging
sine section ``("k", "b", 0)``, an 80 m parallel acceleration lane ``("b", "c", 2)``
beside the right main lane ``("b", "c", 1)`` and a 150 m main road after it.

Unlike ``merge-v0`` the **ego starts on the on-ramp**. The agent chooses only the
longitudinal acceleration; the lateral motion comes from highway-env's own lane
keeping controller (:meth:`ControlledVehicle.steering_control`), which follows the
ramp and, once the ego is ``merge_offset`` metres into the parallel lane, changes to
the right main lane. This is the paper's CARLA set-up (sec. 4.1.1): steering tracks
a fixed path, the policy controls the throttle only.

The host vehicles are highway-env :class:`IDMVehicle` s on the main lanes (IDM
longitudinal control; MOBIL lane changes opt-in, ``host_lane_change=True``). They
brake for the ego once it is on their lane, which the paper's non-reactive hosts
do not. Optionally their positions are
perturbed by the paper's velocity noise ``p' = v + eps`` (Eq. 1),
``eps ~ N(0, host_perturbation_sigma^2 I)``, drawn from ``self.np_random``.

All randomness (spawn, perturbation, highway-env's own ``road.np_random``) comes
from ``self.np_random``, so ``reset(seed=s)`` reproduces an episode exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any, ClassVar

# pygame prints a banner on import unless told not to ("nothing prints unless asked").
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import ActionType
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.merge_env import MergeGenericEnv
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from envs._config import (
    ConfigMixin,
    check_keys,
    finite,
    make_config,
    pair,
    positive,
)
from envs.noise_presets import resolve_noise
from pcbf_filter import SafetyState
from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import check_config_keys

__all__ = ["HighwayRampMergeConfig", "HighwayRampMergeEnv"]

# Geometry of MergeGenericEnv with its default section lengths [m].
_BEFORE, _CONVERGE, _PARALLEL, _AFTER = 150.0, 80.0, 80.0, 150.0
_LANES = 2
_RAMP_LANE = ("j", "k", 0)
_PARALLEL_LANE = ("b", "c", _LANES)
_MERGE_LANE = ("b", "c", _LANES - 1)
_MAIN_ROADS = (("a", "b"), ("b", "c"), ("c", "d"))
_X_MERGE_START = _BEFORE + _CONVERGE
_LANE_CHANGE_TIME = 1.0  # [s] see _lane_change_length
_LANE_CHANGE_MAX = 20.0  # [m]
_X_END = _BEFORE + _CONVERGE + _PARALLEL
_Y_MERGE_LANE = (_LANES - 1) * StraightLane.DEFAULT_WIDTH
_Y_RAMP = _LANES * StraightLane.DEFAULT_WIDTH + 2 * 3.25

# Observation scales: every feature is divided by its scale and clipped to [-1, 1].
_POS_SCALE = 100.0  # [m]
_LAT_SCALE = 20.0  # [m]
_VEL_SCALE = 20.0  # [m/s] relative velocity
_SPEED_SCALE = Vehicle.MAX_SPEED  # [m/s]
_N_EGO_FEATURES = 7
_N_HOST_FEATURES = 4
# A merged ego is within this lateral distance of the main lane's centre [m].
_MERGED_TOLERANCE = 1.0

# highway-env configuration keys (``config=``, ``configure()``, ``reset(options=
# {"config": ...})`` or ``env.config[key] = ...`` then ``reset()``).
# Same meaning under the same name as a HighwayRampMergeConfig field:
_SHARED_KEYS = (
    "simulation_frequency",
    "policy_frequency",
    "duration",
    "screen_width",
    "screen_height",
)
# highway-env name -> field:
_ALIAS_KEYS = {"vehicles_count": "n_hosts", "collision_reward": "collision_penalty"}
# Drawing only; kept in the highway-env dict, read by its viewer.
_RENDER_KEYS = ("centering_position", "scaling", "show_trajectories", "render_agent")
# Keys that shape the road, the spaces or the reward of this env; a change raises.
_FIXED_KEYS = {
    "observation": "the observation is this env's own (see the class docstring)",
    "action": "the action is the longitudinal acceleration (see the class docstring)",
    "other_vehicles_type": "hosts are IDMVehicle (host_lane_change toggles MOBIL)",
    "manual_control": "the ego is driven by the policy",
    "offscreen_rendering": "rendering is offscreen (render_mode='rgb_array')",
    "real_time_rendering": "rendering is offscreen (render_mode='rgb_array')",
    "neighbour_vehicles_connected_lanes": "the road's neighbour search is fixed",
    "lanes_count": f"the road has {_LANES} main lanes",
    "before_merge_length": f"the on-ramp is {_BEFORE:.0f} m",
    "converge_merge_length": f"the converging section is {_CONVERGE:.0f} m",
    "parallel_merge_length": f"the parallel lane is {_PARALLEL:.0f} m",
    "after_merge_length": f"the road after the merge is {_AFTER:.0f} m",
    "right_lane_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "high_speed_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "reward_speed_range": "the reward uses desired_speed",
    "merging_speed_reward": "the reward uses w_progress, w_speed, collision_penalty",
    "lane_change_reward": "the reward uses w_progress, w_speed, collision_penalty",
}


@dataclass(frozen=True)
class HighwayRampMergeConfig(ConfigMixin):
    """Parameters of :class:`HighwayRampMergeEnv` (validated; frozen).

    Parameters
    ----------
    n_hosts : int, default 3
        Number of IDM host vehicles spawned on the main lanes; ``safety_state()``
        always reports exactly these, in spawn order.
    policy_frequency : int, default 5
        Agent decisions per second [Hz]; must divide ``simulation_frequency``.
    simulation_frequency : int, default 15
        highway-env integration rate [Hz].
    duration : float, default 20.0
        Episode time limit [s]; the env truncates itself after
        ``duration * policy_frequency`` steps.
    u_min, u_max : float, default -5.0, 3.0
        Longitudinal acceleration for actions -1 and +1 [m/s^2].
    desired_speed : float, default 25.0
        Speed the reward asks for [m/s].
    ego_max_speed : float, default 35.0
        The ego's speed is kept in ``[0, ego_max_speed]`` [m/s] (at most 40).
    ego_start_range : (float, float), default (40.0, 70.0)
        Ego's initial distance along the on-ramp lane [m] (the ramp is 150 m).
    ego_speed_range : (float, float), default (18.0, 24.0)
        Ego's initial speed [m/s].
    host_spawn_range : (float, float), default (0.0, 160.0)
        Initial longitudinal positions of the hosts on the main road [m].
    host_speed_range : (float, float), default (22.0, 28.0)
        Hosts' initial (and IDM target) speeds [m/s] (IDM caps them at 30).
    host_min_gap : float, default 20.0
        Minimum initial spacing of hosts on one lane [m].
    host_lanes : tuple of int, default (1,)
        Main lanes hosts may start on (0 = left, 1 = right, the one the ego merges
        into). The default puts every host in the ego's target lane.
    host_lane_change : bool, default False
        Whether hosts may change lanes (MOBIL). Off by default: with
        ``r_safe = 8 m`` and 4 m lanes, a host that moves to the left lane sits
        within ``r_safe`` of an ego on the parallel or right lane whenever it is
        alongside, and a host cutting back in can close the gap laterally, which
        a longitudinal-only filter cannot prevent (see docs/highway.md). IDM
        hosts still brake for the merging ego either way.
    host_perturbation_sigma : float, default 0.5
        Standard deviation of the isotropic velocity noise added to the hosts'
        position update [m/s], redrawn every policy step; 0 disables it.
    host_noise : NoiseModel, str, float or None, default None
        The noise model ``safety_state()`` reports for each host, resolved by
        :func:`envs.noise_presets.resolve_noise`; ``None`` means the true model,
        ``NoiseModel.isotropic(host_perturbation_sigma)``.
    host_accel_spread : float, default 1.5
        ``safety_state().accel_spread`` [m/s^2]: how much harder than they report
        the IDM hosts may accelerate in the next seconds (an IDM follower speeds
        up when its leader leaves; seed 5001 of ``benchmarks/filter_safety.py``
        had one take 1 m/s^2 against the 0.1 it reported). 1.5 is the smallest
        of 0.5 / 1 / 1.5 that kept the coast, uniform-random and stop-and-go
        drivers within 1 % of steps inside R_safe (docs/filter_safety.md); 0
        counts on the reported accelerations.
    merge_offset : float, default 10.0
        Distance into the parallel lane where the lane keeping controller switches
        to the main lane [m] (0 to 60).
    r_safe : float, default 8.0
        Radius of ``info["cost"]`` [m] (paper sec. 4.1.2).
    w_progress, w_speed : float, default 1.0, 0.5
        Reward weights of progress and speed error.
    collision_penalty : float, default 5.0
        Reward subtracted on a crash.
    screen_width, screen_height : int, default 600, 150
        Size of the ``rgb_array`` frame [px].
    """

    n_hosts: int = 3
    policy_frequency: int = 5
    simulation_frequency: int = 15
    duration: float = 20.0
    u_min: float = -5.0
    u_max: float = 3.0
    desired_speed: float = 25.0
    ego_max_speed: float = 35.0
    ego_start_range: tuple[float, float] = (40.0, 70.0)
    ego_speed_range: tuple[float, float] = (18.0, 24.0)
    host_spawn_range: tuple[float, float] = (0.0, 160.0)
    host_speed_range: tuple[float, float] = (22.0, 28.0)
    host_min_gap: float = 20.0
    host_lanes: tuple[int, ...] = (1,)
    host_lane_change: bool = False
    host_perturbation_sigma: float = 0.5
    host_noise: Any = None
    host_accel_spread: float = 1.5
    merge_offset: float = 10.0
    r_safe: float = 8.0
    w_progress: float = 1.0
    w_speed: float = 0.5
    collision_penalty: float = 5.0
    screen_width: int = 600
    screen_height: int = 150

    def __post_init__(self) -> None:
        for name in ("n_hosts", "policy_frequency", "simulation_frequency"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise InvalidArgumentError(name, f"expected an int, got {value!r}")
            self._put(name, int(value))
        if self.n_hosts < 0:
            raise InvalidArgumentError("n_hosts", f"must be >= 0, got {self.n_hosts}")
        if self.simulation_frequency < 1:
            raise InvalidArgumentError("simulation_frequency", "must be >= 1")
        if (
            self.policy_frequency < 1
            or self.simulation_frequency % self.policy_frequency
        ):
            raise InvalidArgumentError(
                "policy_frequency",
                f"must be >= 1 and divide simulation_frequency="
                f"{self.simulation_frequency}, got {self.policy_frequency}",
            )
        self._put("duration", positive("duration", self.duration))
        for name in ("u_min", "u_max"):
            x = float(getattr(self, name))
            if not math.isfinite(x):
                raise InvalidArgumentError(name, f"must be finite, got {x}")
            self._put(name, x)
        if not self.u_min < 0.0 < self.u_max:
            raise InvalidArgumentError(
                "u_min", f"need u_min < 0 < u_max, got {self.u_min}, {self.u_max}"
            )
        self._put("desired_speed", positive("desired_speed", self.desired_speed))
        self._put("ego_max_speed", positive("ego_max_speed", self.ego_max_speed))
        if self.ego_max_speed > Vehicle.MAX_SPEED:
            raise InvalidArgumentError(
                "ego_max_speed", f"must be <= {Vehicle.MAX_SPEED} (highway-env's cap)"
            )
        start = pair("ego_start_range", self.ego_start_range, 0.0)
        if start[1] > _BEFORE:
            raise InvalidArgumentError(
                "ego_start_range", f"must lie on the {_BEFORE:.0f} m on-ramp"
            )
        self._put("ego_start_range", start)
        ego_speed = pair("ego_speed_range", self.ego_speed_range, 0.0)
        if ego_speed[1] > self.ego_max_speed:
            raise InvalidArgumentError("ego_speed_range", "must be <= ego_max_speed")
        self._put("ego_speed_range", ego_speed)
        self._put(
            "host_spawn_range", pair("host_spawn_range", self.host_spawn_range, None)
        )
        self._put(
            "host_speed_range",
            pair("host_speed_range", self.host_speed_range, 0.0),
        )
        self._put("host_min_gap", positive("host_min_gap", self.host_min_gap))
        try:
            lanes = tuple(int(lane) for lane in self.host_lanes)
        except (TypeError, ValueError):
            raise InvalidArgumentError(
                "host_lanes", f"expected a tuple of lane ids, got {self.host_lanes!r}"
            ) from None
        if not lanes or any(lane not in range(_LANES) for lane in lanes):
            raise InvalidArgumentError(
                "host_lanes", f"needs ids in {list(range(_LANES))}, got {lanes!r}"
            )
        self._put("host_lanes", tuple(sorted(set(lanes))))
        lo, hi = self.host_spawn_range
        # Worst case: every host on one lane, spaced host_min_gap apart.
        if self.n_hosts > 1 and hi - lo < (self.n_hosts - 1) * self.host_min_gap:
            raise InvalidArgumentError(
                "host_spawn_range",
                f"too short for {self.n_hosts} hosts {self.host_min_gap} m apart",
            )
        if not isinstance(self.host_lane_change, (bool, np.bool_)):
            raise InvalidArgumentError("host_lane_change", "expected a bool")
        self._put("host_lane_change", bool(self.host_lane_change))
        self._put(
            "host_perturbation_sigma",
            positive(
                "host_perturbation_sigma", self.host_perturbation_sigma, allow_zero=True
            ),
        )
        self._put(
            "host_accel_spread",
            positive("host_accel_spread", self.host_accel_spread, allow_zero=True),
        )
        # Resolve now so a bad spec fails at construction, not at the first step.
        self._put(
            "host_noise",
            resolve_noise(
                self.host_noise, NoiseModel.isotropic(self.host_perturbation_sigma)
            ),
        )
        offset = positive("merge_offset", self.merge_offset, allow_zero=True)
        if offset > _PARALLEL - 20.0:
            raise InvalidArgumentError(
                "merge_offset", f"must be <= {_PARALLEL - 20.0:.0f} m, got {offset}"
            )
        self._put("merge_offset", offset)
        self._put("r_safe", positive("r_safe", self.r_safe, allow_zero=True))
        for name in ("w_progress", "w_speed", "collision_penalty"):
            self._put(name, positive(name, getattr(self, name), allow_zero=True))
        for name in ("screen_width", "screen_height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise InvalidArgumentError(name, f"expected an int, got {value!r}")
            if value < 16:
                raise InvalidArgumentError(name, f"must be >= 16 px, got {value}")
            self._put(name, int(value))

    @property
    def dt(self) -> float:
        """Policy step [s]."""
        return 1.0 / self.policy_frequency

    @property
    def max_steps(self) -> int:
        """Steps before truncation."""
        return max(1, round(self.duration * self.policy_frequency))


#: Config fields accepted as constructor arguments / env keywords.
_FIELD_NAMES = tuple(
    f.name for f in dataclasses.fields(HighwayRampMergeConfig) if f.init
)


def _highway_keys(cfg: HighwayRampMergeConfig) -> dict[str, Any]:
    """highway-env's keys for the values of ``cfg``."""
    return {
        **{name: getattr(cfg, name) for name in _SHARED_KEYS},
        "vehicles_count": cfg.n_hosts,
        "collision_reward": -cfg.collision_penalty,
    }


def _translate(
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
    if not isinstance(config, dict):
        raise TypeError(f"config: expected a dict, got {type(config).__name__}")
    names = _FIELD_NAMES
    fields: dict[str, Any] = {}
    render: dict[str, Any] = {}
    aliased: dict[str, str] = {}
    for key, value in config.items():
        if key in _FIXED_KEYS:
            if value != current.get(key):
                raise InvalidArgumentError(
                    key,
                    f"cannot change in HighwayRampMerge-v0 ({_FIXED_KEYS[key]}); "
                    f"fixed at {current.get(key)!r}, got {value!r}",
                )
            continue
        if key in _RENDER_KEYS:
            render[key] = _check_render_key(key, value)
            continue
        if key == "collision_reward":
            reward = finite(key, value)
            if reward > 0.0:
                raise InvalidArgumentError(
                    key, f"must be <= 0 (the reward of a crash), got {value!r}"
                )
            name, value = "collision_penalty", -reward
        elif key in _ALIAS_KEYS:
            name = _ALIAS_KEYS[key]
        elif key in names:
            name = key
        else:
            check_config_keys(
                HighwayRampMergeConfig,
                [key],
                extra=(*_ALIAS_KEYS, *_RENDER_KEYS, *_FIXED_KEYS),
            )
        if name in fields and fields[name] != value:
            raise InvalidArgumentError(
                key, f"conflicts with {name}={fields[name]!r} in the same config"
            )
        fields[name] = value
        if name != key:
            aliased[name] = key
    return fields, render, aliased


def _check_render_key(key: str, value: Any) -> Any:
    if key == "scaling":
        return positive(key, value)
    if key == "centering_position":
        try:
            x, y = (finite(key, v) for v in value)
        except (TypeError, ValueError):
            x = y = math.nan
        if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
            raise InvalidArgumentError(
                key, f"must be a pair of fractions in [0, 1], got {value!r}"
            )
        return [x, y]
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidArgumentError(key, f"expected a bool, got {value!r}")
    return bool(value)


def _build_config(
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


class _LaneKeepingVehicle(ControlledVehicle):
    """Ego whose acceleration is commanded and whose steering keeps its lane.

    The steering is highway-env's cascaded lateral controller towards
    ``target_lane_index``; after ``merge_offset`` metres of the parallel lane the
    target becomes the right main lane (the merge). The commanded acceleration is
    held over the policy step and clamped so the speed stays in
    ``[0, max_speed]``.
    """

    def __init__(self, road: Any, position: Any, heading: float, speed: float) -> None:
        super().__init__(road, position, heading=heading, speed=speed)
        self.acceleration_command = 0.0
        self.merge_offset = 0.0
        self.sim_dt = 1.0 / 15.0
        self.MAX_SPEED = Vehicle.MAX_SPEED
        self.MIN_SPEED = 0.0

    def act(self, action: Any = None) -> None:
        if self.crashed:
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        self.follow_road()
        if self.target_lane_index == _PARALLEL_LANE:
            lane = self.road.network.get_lane(_PARALLEL_LANE)
            if lane.local_coordinates(self.position)[0] >= self.merge_offset:
                self.target_lane_index = _MERGE_LANE
        steering = float(
            np.clip(
                self.steering_control(self.target_lane_index),
                -self.MAX_STEERING_ANGLE,
                self.MAX_STEERING_ANGLE,
            )
        )
        Vehicle.act(
            self, {"steering": steering, "acceleration": self.acceleration_command}
        )

    def clip_actions(self) -> None:
        super().clip_actions()
        if not self.crashed:
            # Clamp exactly at the speed bounds instead of highway-env's soft
            # recovery, which would let the ego roll backwards after a stop.
            low = (self.MIN_SPEED - self.speed) / self.sim_dt
            high = (self.MAX_SPEED - self.speed) / self.sim_dt
            acc = self.action["acceleration"]
            self.action["acceleration"] = float(min(max(acc, low), high))


class _LongitudinalAction(ActionType):
    """Action type: ``a in [-1, 1]`` -> acceleration ``u_min .. u_max`` [m/s^2]."""

    def __init__(self, env: HighwayRampMergeEnv) -> None:
        super().__init__(env)
        self._cfg = env.cfg

    def space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    @property
    def vehicle_class(self) -> type[_LaneKeepingVehicle]:
        return _LaneKeepingVehicle

    def to_acceleration(self, action: np.ndarray) -> float:
        a = float(np.clip(action[0], -1.0, 1.0))
        half = 0.5 * (self._cfg.u_max - self._cfg.u_min)
        mid = 0.5 * (self._cfg.u_max + self._cfg.u_min)
        return mid + half * a

    def act(self, action: np.ndarray) -> None:
        self.controlled_vehicle.acceleration_command = self.to_acceleration(action)


class _RampKinematics(ObservationType):
    def __init__(self, env: HighwayRampMergeEnv) -> None:
        super().__init__(env)
        self._env = env

    def space(self) -> spaces.Box:
        n = _N_EGO_FEATURES + _N_HOST_FEATURES * self._env.cfg.n_hosts
        return spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self._env._observation()


class HighwayRampMergeEnv(MergeGenericEnv):
    """On-ramp merge in highway-env with a longitudinal-only, lane-kept ego.

    Parameters
    ----------
    config : HighwayRampMergeConfig or dict, optional
        A config, or a dict of its fields and/or highway-env keys (see
        :meth:`default_config`); keyword arguments override it. After
        construction, :meth:`configure` changes it from the next reset.
    render_mode : {"rgb_array"} or None
        ``"rgb_array"`` renders offscreen through highway-env's viewer.
    **kwargs
        Fields of :class:`HighwayRampMergeConfig`; an unknown name raises
        ``TypeError``.

    Observation
    -----------
    ``Box(-1, 1, (7 + 4 n_hosts,), float32)``; each feature is scaled and clipped:
    ego ``[(x_end - x) / x_end, (x - x_merge) / x_end, (y - y_lane) / 20 m,
    speed / 40 m/s, sin(heading), merged, t / duration]`` then, nearest host first,
    ``[dx / 100 m, dy / 20 m, dvx / 20 m/s, dvy / 20 m/s]`` (host minus ego).

    Action
    ------
    ``Box(-1, 1, (1,), float32)``: longitudinal acceleration
    ``u = (u_max + u_min) / 2 + a (u_max - u_min) / 2`` along the heading.

    Reward
    ------
    ``w_progress * dx / (desired_speed dt) - w_speed |v - v_d| / v_d`` per step,
    minus ``collision_penalty`` on a crash.

    Episode end
    -----------
    Terminates on a crash (highway-env's) or when the ego passes the end of the
    parallel lane (x = 310 m); truncates after ``duration``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "render_fps": 5,
    }

    def __init__(
        self,
        config: HighwayRampMergeConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        defaults = self.default_config()
        render: dict[str, Any] = {}
        aliased: dict[str, str] = {}
        if isinstance(config, HighwayRampMergeConfig):
            raw = {name: getattr(config, name) for name in _FIELD_NAMES}
        elif config is None:
            raw = {}
        elif isinstance(config, dict):
            raw, render, aliased = _translate(config, defaults)
            config = None
        else:
            raise TypeError(
                "config: expected a HighwayRampMergeConfig or a dict, got "
                f"{type(config).__name__}"
            )
        check_keys(HighwayRampMergeConfig, kwargs)
        raw = {**raw, **kwargs}
        if config is None:
            config = _build_config(raw, aliased)
        else:
            config = make_config(HighwayRampMergeConfig, config, kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected one of {self.metadata['render_modes']} or "
                f"None, got {render_mode!r}"
            )
        self.cfg: HighwayRampMergeConfig = config
        # configure() stages a config for the next reset(), as in highway-env;
        # _raw keeps the fields as given so that a derived default (host_noise
        # None -> host_perturbation_sigma) follows later changes.
        self._next_cfg = config
        self._raw = raw
        self._config_seen = defaults
        self._viewer_stale = False
        self.hosts: list[IDMVehicle] = []
        self._host_eps = np.zeros((config.n_hosts, 2))
        self._prev_x = 0.0
        self._policy_steps = 0
        self._reached_end = False
        self._paths: dict[float, np.ndarray] = {}  # by lane-change length
        super().__init__(
            config={**_highway_keys(config), **render}, render_mode=render_mode
        )

    # ------------------------------------------------------------------ set-up
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """highway-env's configuration dict of this env (defaults).

        Keys that mean something here can be changed with ``config=``,
        :meth:`configure`, ``reset(options={"config": ...})`` or by editing
        ``env.config`` before ``reset()``: the :class:`HighwayRampMergeConfig`
        fields, ``vehicles_count`` (= ``n_hosts``), ``collision_reward``
        (= ``-collision_penalty``), and the drawing keys ``centering_position``,
        ``scaling``, ``show_trajectories``, ``render_agent``. The others (road
        geometry, observation, action, highway-env's reward terms) are fixed.
        """
        config: dict[str, Any] = super().default_config()
        config.update(
            {
                "observation": {"type": "RampKinematics"},
                "action": {"type": "LongitudinalAcceleration"},
                "lanes_count": _LANES,
                "before_merge_length": _BEFORE,
                "converge_merge_length": _CONVERGE,
                "parallel_merge_length": _PARALLEL,
                "after_merge_length": _AFTER,
                "offscreen_rendering": True,
                "centering_position": [0.3, 0.5],
                "scaling": 3.0,
                "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
                **_highway_keys(HighwayRampMergeConfig()),
            }
        )
        return config

    def configure(self, config: dict[str, Any] | None) -> None:
        """Change the configuration from the next :meth:`reset` on.

        Parameters
        ----------
        config : dict or None
            :class:`HighwayRampMergeConfig` fields and/or highway-env keys (see
            :meth:`default_config`). Validated now: an unknown key raises
            ``TypeError`` naming it, a bad value or a change of a fixed key
            raises :class:`~pcbf_filter.errors.InvalidArgumentError` (a
            ``ValueError``) naming it. ``env.config`` shows the new values at
            once; ``env.cfg``, the spaces and the scene change at ``reset()``.
        """
        if config:
            changes, render, aliased = _translate(config, self._config_seen)
            raw = {**self._raw, **changes}
            self._next_cfg = _build_config(raw, aliased)
            self._raw = raw
            update = {**_highway_keys(self._next_cfg), **render}
            drawn = ("screen_width", "screen_height", *_RENDER_KEYS)
            if any(k in update and update[k] != self.config.get(k) for k in drawn):
                self._viewer_stale = True
            config = update
        super().configure(config)
        self._config_seen = copy.deepcopy(self.config)

    def define_spaces(self) -> None:
        self.action_type = _LongitudinalAction(self)
        self.observation_type = _RampKinematics(self)
        # highway-env rebuilds the spaces on every reset; keep the objects (and
        # so a user's action_space.seed()) unless the shape really changes.
        if self.action_space is None:
            self.action_space = self.action_type.space()
        obs_space = self.observation_type.space()
        if self.observation_space is None or self.observation_space != obs_space:
            self.observation_space = obs_space

    def update_metadata(self, video_real_time_ratio: int = 2) -> None:
        # highway-env writes render_fps into the class-level dict; keep it per
        # instance so envs with different frequencies do not interfere.
        self.metadata = {
            **type(self).metadata,
            "render_fps": video_real_time_ratio * self.cfg.policy_frequency,
        }

    def _make_vehicles(self) -> None:
        c = self.cfg
        rng = self.np_random
        road = self.road
        ramp = road.network.get_lane(_RAMP_LANE)
        s0 = float(rng.uniform(*c.ego_start_range))
        ego = _LaneKeepingVehicle(
            road,
            ramp.position(s0, 0.0),
            heading=ramp.heading_at(s0),
            speed=float(rng.uniform(*c.ego_speed_range)),
        )
        ego.merge_offset = c.merge_offset
        ego.sim_dt = 1.0 / c.simulation_frequency
        ego.MAX_SPEED = c.ego_max_speed
        road.vehicles.append(ego)
        self.vehicle = ego

        lanes = rng.choice(np.asarray(c.host_lanes), size=c.n_hosts)
        lo, hi = c.host_spawn_range
        slots: list[tuple[int, float]] = []
        for lane_id in c.host_lanes:
            m = int(np.sum(lanes == lane_id))
            if m == 0:
                continue
            # Uniform positions with a guaranteed gap: sort draws on a shortened
            # interval, then push the i-th one i gaps forward.
            free = hi - lo - (m - 1) * c.host_min_gap
            xs = np.sort(rng.uniform(0.0, free, size=m)) + lo
            xs += c.host_min_gap * np.arange(m)
            slots.extend((int(lane_id), float(x)) for x in xs)
        self.hosts = []
        for lane_id, x in slots:
            lane = road.network.get_lane(("a", "b", lane_id))
            speed = float(rng.uniform(*c.host_speed_range))
            host = IDMVehicle(
                road,
                lane.position(x, 0.0),
                heading=lane.heading_at(x),
                speed=speed,
                enable_lane_change=c.host_lane_change,
            )
            road.vehicles.append(host)
            self.hosts.append(host)
        self._host_eps = np.zeros((c.n_hosts, 2))

    # ------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        ``options={"config": {...}}`` is :meth:`configure` before the reset (as
        in highway-env); edits of ``env.config`` since the last reset are
        applied the same way. Pending configuration takes effect here.
        """
        options = dict(options or {})
        unknown = sorted(set(options) - {"config"})
        if unknown:
            raise InvalidArgumentError(
                "options", f"unknown key {unknown[0]!r}; valid: 'config'"
            )
        if "config" in options:
            self.configure(options["config"])
        edited = {
            k: v
            for k, v in self.config.items()
            if k not in self._config_seen or self._config_seen[k] != v
        }
        if edited:
            self.configure(edited)
        if self._next_cfg is not self.cfg:
            self.cfg = self._next_cfg
            self._paths = {}
        if self._viewer_stale and self.viewer is not None:
            self.viewer.close()
            self.viewer = None
        self._viewer_stale = False
        self._policy_steps = 0
        self._reached_end = False
        # highway-env's reset samples the action space for its info dict; let
        # it draw from a scratch space so the user's seeded one is untouched.
        action_space = self.action_space
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32, seed=0)
        try:
            obs, info = super().reset(seed=seed)
        finally:
            self.action_space = action_space
        self._prev_x = float(self.vehicle.position[0])
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one policy step (``simulation_frequency / policy_frequency``
        highway-env frames with the acceleration held)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"action: expected shape (1,), got {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action: must be finite, got {a}")
        self._prev_x = float(self.vehicle.position[0])
        self._policy_steps += 1
        return super().step(a)

    def _simulate(self, action: np.ndarray | None = None) -> None:
        c = self.cfg
        frames = c.simulation_frequency // c.policy_frequency
        sim_dt = 1.0 / c.simulation_frequency
        if action is not None:
            self.action_type.act(action)
        if c.host_perturbation_sigma > 0.0 and self.hosts:
            self._host_eps = self.np_random.normal(
                0.0, c.host_perturbation_sigma, size=(len(self.hosts), 2)
            )
        for frame in range(frames):
            self.road.act()
            self.road.step(sim_dt)
            if c.host_perturbation_sigma > 0.0:
                # Paper Eq. 1: p' = v + eps for the hosts' positions.
                for host, eps in zip(self.hosts, self._host_eps, strict=True):
                    if not host.crashed:
                        host.position = host.position + eps * sim_dt
            self.steps += 1
            if frame < frames - 1:
                self._automatic_rendering()
        self.enable_auto_render = False

    # ------------------------------------------------------------- hooks
    def _is_merged(self) -> bool:
        ego = self.vehicle
        lane_index = ego.lane_index
        if lane_index is None or lane_index[:2] not in _MAIN_ROADS:
            return False
        if lane_index[2] >= _LANES:
            return False
        lane = self.road.network.get_lane(lane_index)
        return abs(lane.local_coordinates(ego.position)[1]) <= _MERGED_TOLERANCE

    def _distances(self) -> np.ndarray:
        if not self.hosts:
            return np.zeros(0)
        p = np.array([h.position for h in self.hosts])
        return np.linalg.norm(p - self.vehicle.position, axis=1)

    def _rewards(self, action: Any) -> dict[str, float]:
        c = self.cfg
        dx = float(self.vehicle.position[0]) - self._prev_x
        return {
            "progress": dx / (c.desired_speed * c.dt),
            "speed_error": abs(self.vehicle.speed - c.desired_speed) / c.desired_speed,
            "collision": float(self.vehicle.crashed),
        }

    def _reward(self, action: Any) -> float:
        c = self.cfg
        r = self._rewards(action)
        return float(
            c.w_progress * r["progress"]
            - c.w_speed * r["speed_error"]
            - c.collision_penalty * r["collision"]
        )

    def _is_terminated(self) -> bool:
        self._reached_end = bool(self.vehicle.position[0] >= _X_END)
        return bool(self.vehicle.crashed or self._reached_end)

    def _is_truncated(self) -> bool:
        return bool(self._policy_steps >= self.cfg.max_steps)

    def _info(self, obs: Any, action: Any = None) -> dict[str, Any]:
        d = self._distances()
        min_d = float(d.min()) if d.size else float("inf")
        merged = self._is_merged()
        collision = bool(self.vehicle.crashed)
        return {
            "cost": float(min_d < self.cfg.r_safe),
            "min_distance": min_d,
            "collision": collision,
            "merged": merged,
            "is_success": bool(self._reached_end and merged and not collision),
            "speed": float(self.vehicle.speed),
            "x": float(self.vehicle.position[0]),
        }

    # ------------------------------------------------------------- views
    def render(self) -> np.ndarray | None:
        """An ``rgb_array`` frame (H, W, 3) drawn offscreen by highway-env."""
        if self.render_mode is not None and self.viewer is None:
            self.viewer = EnvViewer(self)
            # highway-env skips all drawing under SDL_VIDEODRIVER=dummy (headless
            # CI); offscreen surfaces need no display, so draw anyway.
            self.viewer.enabled = True
        return super().render()

    def _observation(self) -> np.ndarray:
        c = self.cfg
        ego = self.vehicle
        x, y = (float(v) for v in ego.position)
        ego_f = [
            (_X_END - x) / _X_END,
            (x - (_X_MERGE_START + c.merge_offset)) / _X_END,
            (y - _Y_MERGE_LANE) / _LAT_SCALE,
            ego.speed / _SPEED_SCALE,
            math.sin(ego.heading),
            float(self._is_merged()),
            self._policy_steps / c.max_steps,
        ]
        host_f: list[float] = []
        if self.hosts:
            order = np.argsort(self._distances(), kind="stable")
            v_e = ego.velocity
            for i in order:
                h = self.hosts[int(i)]
                dp = h.position - ego.position
                dv = h.velocity - v_e
                host_f += [
                    dp[0] / _POS_SCALE,
                    dp[1] / _LAT_SCALE,
                    dv[0] / _VEL_SCALE,
                    dv[1] / _VEL_SCALE,
                ]
        obs = np.asarray(ego_f + host_f, dtype=np.float64)
        return np.clip(obs, -1.0, 1.0).astype(np.float32)

    def safety_state(self) -> SafetyState:
        """The filter's view of the current state.

        Positions and velocities (``speed * (cos, sin)(heading)``) come straight
        from highway-env; the hosts are the ``n_hosts`` spawned IDM vehicles in
        spawn order, each with the ``host_noise`` model and its last commanded
        IDM acceleration along its heading. The action map covers the
        longitudinal acceleration only: ``M = t (u_max - u_min) / 2``,
        ``u0 = t (u_max + u_min) / 2`` with ``t`` the ego's heading unit vector;
        the lateral motion comes from highway-env's steering, which the filter
        does not control. ``path`` is the centre line the lane keeping follows
        (ramp, converging section, parallel lane, then the right main lane from
        ``merge_offset`` into the parallel lane, reached
        :func:`_lane_change_length` later at the ego's current speed);
        ``speed_max`` is ``ego_max_speed``; every host yields (IDM brakes for a
        vehicle ahead in its lane); ``footprint`` is highway-env's vehicle
        rectangle (its collision test); ``accel_spread`` is
        ``host_accel_spread``.
        """
        c = self.cfg
        ego = self.vehicle
        t = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        k = len(self.hosts)
        noise = c.host_noise
        accel = np.zeros((k, 2))
        for j, h in enumerate(self.hosts):
            a = float((getattr(h, "action", None) or {}).get("acceleration", 0.0))
            accel[j] = a * math.cos(h.heading), a * math.sin(h.heading)
        path = self._ego_path(float(ego.speed))
        i0 = max(int(np.searchsorted(path[:, 0], float(ego.position[0]))) - 1, 0)
        return SafetyState(
            p_ego=np.array(ego.position, dtype=float),
            v_ego=np.array(ego.velocity, dtype=float),
            p_others=np.array([h.position for h in self.hosts], dtype=float).reshape(
                k, 2
            ),
            v_others=np.array([h.velocity for h in self.hosts], dtype=float).reshape(
                k, 2
            ),
            action_matrix=(t * 0.5 * (c.u_max - c.u_min))[:, None],
            action_offset=t * 0.5 * (c.u_max + c.u_min),
            action_low=np.array([-1.0]),
            action_high=np.array([1.0]),
            dt=c.dt,
            mean_others=np.tile(noise.mean, (k, 1)),
            cov_others=np.tile(noise.cov, (k, 1, 1)),
            accel_others=accel,
            path=path[i0:],
            speed_max=c.ego_max_speed,
            # IDM drivers brake for a vehicle ahead in their lane.
            others_yield=np.ones(k, dtype=bool),
            # highway-env's collision test: rectangles of this size.
            footprint=(ego.LENGTH, ego.WIDTH),
            accel_spread=c.host_accel_spread,
            # IDM accelerates only towards its desired speed.
            others_speed_max=np.array(
                [_desired_speed(h) for h in self.hosts], dtype=float
            ).reshape(k),
        )

    def _ego_path(self, speed: float) -> np.ndarray:
        """The polyline the ego's lane keeping follows, shape (P, 2) [m], its
        lane change into the right main lane reached after
        :func:`_lane_change_length` of ``speed`` (computed once per length:
        the road does not change)."""
        length = _lane_change_length(speed)
        path = self._paths.get(length)
        if path is None:
            net = self.road.network
            converge = net.get_lane(("k", "b", 0))
            x_switch = _X_MERGE_START + self.cfg.merge_offset
            pts = [(-100.0, _Y_RAMP), (_BEFORE, _Y_RAMP)]
            pts += [
                tuple(converge.position(float(s), 0.0))
                for s in np.linspace(5.0, _CONVERGE, 16)
            ]
            pts += [(x_switch, _LANES * StraightLane.DEFAULT_WIDTH)]
            pts += [
                (x_switch + length, _Y_MERGE_LANE),
                (_X_END + 2000.0, _Y_MERGE_LANE),
            ]
            path = np.array(pts, dtype=float)
            path.flags.writeable = False
            self._paths[length] = path
        return path


def _desired_speed(vehicle: Any) -> float:
    """The speed [m/s] highway-env's IDM accelerates a host towards: its
    ``target_speed``, clipped to its lane's speed limit, as
    ``IDMVehicle.acceleration`` does."""
    target = float(getattr(vehicle, "target_speed", vehicle.speed))
    lane = getattr(vehicle, "lane", None)
    limit = getattr(lane, "speed_limit", None) if lane is not None else None
    if limit is not None:
        target = min(target, float(limit))
    return max(target, 0.0)


def _lane_change_length(speed: float) -> float:
    """Distance [m] in which the ego's lane keeping moves it the 4 m into the
    right main lane at ``speed`` [m/s]: about one second of driving
    (highway-env's lateral controller closes the offset with a 0.6 s time
    constant), at least 6 m (its heading stays within 45 degrees of the
    lane's), at most the 20 m measured at cruising speed; whole metres, so the
    few paths are computed once."""
    return float(math.floor(min(max(speed * _LANE_CHANGE_TIME, 6.0), _LANE_CHANGE_MAX)))
