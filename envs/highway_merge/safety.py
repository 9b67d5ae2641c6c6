"""What the filter sees of HighwayRampMerge-v0: the safety state."""

from __future__ import annotations

import math

import numpy as np

from pcbf_filter import SafetyState

from .road import ego_path, host_desired_speed, lane_change_length

__all__ = ["SafetyInterface"]


class SafetyInterface:
    """The filter's interface of :class:`envs.highway_merge.HighwayRampMergeEnv`
    (a mixin: it reads the env's vehicles and road)."""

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
        :func:`.road.lane_change_length` later at the ego's current speed);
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
                [host_desired_speed(h) for h in self.hosts], dtype=float
            ).reshape(k),
        )

    def _ego_path(self, speed: float) -> np.ndarray:
        """:func:`.road.ego_path` at ``speed`` [m/s], computed once per
        lane-change length (the road does not change)."""
        length = lane_change_length(speed)
        path = self._paths.get(length)
        if path is None:
            path = ego_path(self.road.network, self.cfg.merge_offset, length)
            self._paths[length] = path
        return path
