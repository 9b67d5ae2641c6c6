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
import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.merge_env import MergeGenericEnv
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from pcbf_filter.errors import InvalidArgumentError

from .._base import check_render_mode, checked_action
from .config import HighwayRampMergeConfig
from .keys import RENDER_KEYS, build_config, highway_keys, initial_config, translate
from .road import (
    AFTER,
    BEFORE,
    CONVERGE,
    LANES,
    MAIN_ROADS,
    PARALLEL,
    X_END,
    X_MERGE_START,
    Y_MERGE_LANE,
)
from .safety import SafetyInterface
from .vehicles import LongitudinalAction, spawn

__all__ = ["HighwayRampMergeEnv"]

# Observation scales: every feature is divided by its scale and clipped to [-1, 1].
_POS_SCALE = 100.0  # [m]
_LAT_SCALE = 20.0  # [m]
_VEL_SCALE = 20.0  # [m/s] relative velocity
_SPEED_SCALE = Vehicle.MAX_SPEED  # [m/s]
_N_EGO_FEATURES = 7
_N_HOST_FEATURES = 4
# A merged ego is within this lateral distance of the main lane's centre [m].
_MERGED_TOLERANCE = 1.0


class _RampKinematics(ObservationType):
    def __init__(self, env: HighwayRampMergeEnv) -> None:
        super().__init__(env)
        self._env = env

    def space(self) -> spaces.Box:
        n = _N_EGO_FEATURES + _N_HOST_FEATURES * self._env.cfg.n_hosts
        return spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return self._env._observation()


class HighwayRampMergeEnv(SafetyInterface, MergeGenericEnv):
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
        :class:`pcbf_filter.UnknownKeyError` (a ``TypeError``).

    Notes
    -----
    **Observation**: ``Box(-1, 1, (7 + 4 n_hosts,), float32)``; each feature is
    scaled and clipped:
    ego ``[(x_end - x) / x_end, (x - x_merge) / x_end, (y - y_lane) / 20 m,
    speed / 40 m/s, sin(heading), merged, t / duration]`` then, nearest host first,
    ``[dx / 100 m, dy / 20 m, dvx / 20 m/s, dvy / 20 m/s]`` (host minus ego).

    **Action**: ``Box(-1, 1, (1,), float32)``: longitudinal acceleration
    ``u = (u_max + u_min) / 2 + a (u_max - u_min) / 2`` along the heading.

    **Reward**: ``w_progress * dx / (desired_speed dt) - w_speed |v - v_d| /
    v_d`` per step, minus ``collision_penalty`` on a crash.

    **Episode end**: terminates on a crash (highway-env's) or when the ego passes
    the end of the parallel lane (x = 310 m); truncates after ``duration``.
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
        config, raw, render = initial_config(config, kwargs, defaults)
        check_render_mode(render_mode, self.metadata)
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
            config={**highway_keys(config), **render}, render_mode=render_mode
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
                "lanes_count": LANES,
                "before_merge_length": BEFORE,
                "converge_merge_length": CONVERGE,
                "parallel_merge_length": PARALLEL,
                "after_merge_length": AFTER,
                "offscreen_rendering": True,
                "centering_position": [0.3, 0.5],
                "scaling": 3.0,
                "other_vehicles_type": "envs.highway_merge.vehicles.HostVehicle",
                **highway_keys(HighwayRampMergeConfig()),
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
            changes, render, aliased = translate(config, self._config_seen)
            raw = {**self._raw, **changes}
            self._next_cfg = build_config(raw, aliased)
            self._raw = raw
            update = {**highway_keys(self._next_cfg), **render}
            drawn = ("screen_width", "screen_height", *RENDER_KEYS)
            if any(k in update and update[k] != self.config.get(k) for k in drawn):
                self._viewer_stale = True
            config = update
        super().configure(config)
        self._config_seen = copy.deepcopy(self.config)

    def define_spaces(self) -> None:
        self.action_type = LongitudinalAction(self)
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
        self.vehicle, self.hosts = spawn(self.road, self.np_random, self.cfg)
        self._host_eps = np.zeros((self.cfg.n_hosts, 2))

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
        a = checked_action(action, 1)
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
        if lane_index is None or lane_index[:2] not in MAIN_ROADS:
            return False
        if lane_index[2] >= LANES:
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
        self._reached_end = bool(self.vehicle.position[0] >= X_END)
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
            (X_END - x) / X_END,
            (x - (X_MERGE_START + c.merge_offset)) / X_END,
            (y - Y_MERGE_LANE) / _LAT_SCALE,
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
