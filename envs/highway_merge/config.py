"""The parameters of HighwayRampMerge-v0 (:class:`HighwayRampMergeConfig`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from highway_env.vehicle.kinematics import Vehicle

from pcbf_filter.errors import InvalidArgumentError
from pcbf_filter.noise import NoiseModel
from pcbf_filter.validation import (
    flag,
    instance,
    integer,
    positive_scalar,
    real,
    real_pair,
)

from .._config import ConfigMixin
from ..noise_presets import resolve_noise
from .road import BEFORE, LANES, PARALLEL

__all__ = ["FIELD_NAMES", "HighwayRampMergeConfig"]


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
        up when its leader leaves); 0 counts on the reported accelerations.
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
        self._check_rates()
        self._check_ego()
        self._check_hosts()
        offset = real("merge_offset", self.merge_offset, low=0.0, high=PARALLEL - 20.0)
        self._put("merge_offset", offset)
        self._each(
            positive_scalar,
            ("r_safe", "w_progress", "w_speed", "collision_penalty"),
            allow_zero=True,
        )
        self._each(integer, ("screen_width", "screen_height"), low=16)

    def _check_rates(self) -> None:
        """Host count, frequencies and the episode's duration."""
        self._put("n_hosts", integer("n_hosts", self.n_hosts, low=0))
        sim = integer("simulation_frequency", self.simulation_frequency, low=1)
        self._put("simulation_frequency", sim)
        policy = integer("policy_frequency", self.policy_frequency)
        if policy < 1 or sim % policy:
            raise InvalidArgumentError(
                "policy_frequency",
                f"must be >= 1 and divide simulation_frequency={sim}, got {policy}",
            )
        self._put("policy_frequency", policy)
        self._put("duration", positive_scalar("duration", self.duration))

    def _check_ego(self) -> None:
        """The ego's acceleration limits, speeds and start."""
        self._each(real, ("u_min", "u_max"))
        if not self.u_min < 0.0 < self.u_max:
            raise InvalidArgumentError(
                "u_min", f"need u_min < 0 < u_max, got {self.u_min}, {self.u_max}"
            )
        self._put("desired_speed", positive_scalar("desired_speed", self.desired_speed))
        # highway-env caps every vehicle's speed at Vehicle.MAX_SPEED.
        max_speed = real(
            "ego_max_speed",
            self.ego_max_speed,
            low=0.0,
            low_open=True,
            high=Vehicle.MAX_SPEED,
        )
        self._put("ego_max_speed", max_speed)
        start = real_pair("ego_start_range", self.ego_start_range, low=0.0)
        if start[1] > BEFORE:
            raise InvalidArgumentError(
                "ego_start_range", f"must lie on the {BEFORE:.0f} m on-ramp"
            )
        self._put("ego_start_range", start)
        ego_speed = real_pair("ego_speed_range", self.ego_speed_range, low=0.0)
        if ego_speed[1] > self.ego_max_speed:
            raise InvalidArgumentError("ego_speed_range", "must be <= ego_max_speed")
        self._put("ego_speed_range", ego_speed)

    def _check_hosts(self) -> None:
        """The hosts' spawn, speeds, lanes and noise."""
        self._put(
            "host_spawn_range", real_pair("host_spawn_range", self.host_spawn_range)
        )
        self._put(
            "host_speed_range",
            real_pair("host_speed_range", self.host_speed_range, low=0.0),
        )
        self._put("host_min_gap", positive_scalar("host_min_gap", self.host_min_gap))
        given = instance("host_lanes", self.host_lanes, Iterable, "a tuple of lane ids")
        lanes = tuple(
            integer(f"host_lanes[{i}]", lane, low=0, high=LANES - 1)
            for i, lane in enumerate(given)
        )
        if not lanes:
            raise InvalidArgumentError(
                "host_lanes", f"needs ids in {list(range(LANES))}, got ()"
            )
        self._put("host_lanes", tuple(sorted(set(lanes))))
        lo, hi = self.host_spawn_range
        # Worst case: every host on one lane, spaced host_min_gap apart.
        if self.n_hosts > 1 and hi - lo < (self.n_hosts - 1) * self.host_min_gap:
            raise InvalidArgumentError(
                "host_spawn_range",
                f"too short for {self.n_hosts} hosts {self.host_min_gap} m apart",
            )
        self._put("host_lane_change", flag("host_lane_change", self.host_lane_change))
        self._each(
            positive_scalar,
            ("host_perturbation_sigma", "host_accel_spread"),
            allow_zero=True,
        )
        # Resolve now so a bad spec fails at construction, not at the first step.
        self._put(
            "host_noise",
            resolve_noise(
                self.host_noise, NoiseModel.isotropic(self.host_perturbation_sigma)
            ),
        )

    @property
    def dt(self) -> float:
        """Policy step [s]."""
        return 1.0 / self.policy_frequency

    @property
    def max_steps(self) -> int:
        """Steps before truncation."""
        return max(1, round(self.duration * self.policy_frequency))


#: Config fields accepted as constructor arguments / env keywords.
FIELD_NAMES = tuple(
    f.name for f in dataclasses.fields(HighwayRampMergeConfig) if f.init
)
