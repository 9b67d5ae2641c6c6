"""The lane-kept ego: the policy's acceleration, highway-env's steering.

``ContinuousAction(lateral=False)`` gives highway-env's plain kinematic
:class:`~highway_env.vehicle.kinematics.Vehicle` a zero steering angle, so on a
curved road the ego drives straight off its lane. :func:`install_ego` replaces
it, after every reset, by a :class:`LaneKeptEgo` at the same position, heading
and speed: the acceleration still comes from ``ContinuousAction`` (set once per
policy step and held over its ``simulation_frequency / policy_frequency``
frames, so the action map is exact over a step), the steering from
highway-env's own lateral controller,
:meth:`~highway_env.vehicle.controller.ControlledVehicle.steering_control`,
recomputed every frame towards the lane the ego is on and, at the lane's end,
the next lane of its route (:mod:`.path` plans it).
"""

from __future__ import annotations

from typing import Any

from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

__all__ = ["LaneKeptEgo", "install_ego"]


class LaneKeptEgo(ControlledVehicle):
    """highway-env's controlled vehicle with a commanded acceleration.

    ``act({"acceleration": a, ...})`` (what ``ContinuousAction`` sends once per
    policy step) stores ``a`` [m/s^2]; every frame's ``act()`` steers towards
    ``target_lane_index`` and applies the stored acceleration. The speed is
    clamped exactly to ``[0, MAX_SPEED]`` within the frame it would cross it
    (highway-env's own soft recovery lets a braking car roll backwards down to
    ``MIN_SPEED = -40`` m/s).
    """

    def __init__(
        self, road: Any, position: Any, heading: float, speed: float, sim_dt: float
    ) -> None:
        super().__init__(road, position, heading=heading, speed=speed)
        self.acceleration_command = 0.0
        self.sim_dt = sim_dt
        self.MIN_SPEED = 0.0
        self.MAX_SPEED = Vehicle.MAX_SPEED

    def act(self, action: Any = None) -> None:
        if isinstance(action, dict):
            self.acceleration_command = float(action.get("acceleration", 0.0))
        if self.crashed:
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        self.follow_road()
        self.update_target_lane()
        steering = min(
            max(
                self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE
            ),
            self.MAX_STEERING_ANGLE,
        )
        Vehicle.act(
            self, {"steering": steering, "acceleration": self.acceleration_command}
        )

    def update_target_lane(self) -> None:
        """Hook, called each frame before steering: none here (the lane the
        ego is on); a subclass may switch lanes along its route."""

    def clip_actions(self) -> None:
        super().clip_actions()
        if not self.crashed:
            low = (max(self.MIN_SPEED, 0.0) - self.speed) / self.sim_dt
            high = (self.MAX_SPEED - self.speed) / self.sim_dt
            acc = self.action["acceleration"]
            self.action["acceleration"] = float(min(max(acc, low), high))


def install_ego(base: Any) -> LaneKeptEgo:
    """Replace ``base``'s (a highway-env env's) only controlled vehicle by a
    :class:`LaneKeptEgo` in the same state, in the road's vehicle list and as
    ``base.vehicle``; its target lane is the lane it is on. Returns it."""
    old = base.vehicle
    if isinstance(old, LaneKeptEgo):
        return old
    ego = LaneKeptEgo(
        base.road,
        old.position.copy(),
        heading=float(old.heading),
        speed=float(old.speed),
        sim_dt=1.0 / float(base.config["simulation_frequency"]),
    )
    ego.MAX_SPEED = float(old.MAX_SPEED)
    ego.crashed = bool(old.crashed)
    if hasattr(old, "color"):
        ego.color = old.color
    vehicles = base.road.vehicles
    vehicles[vehicles.index(old)] = ego
    base.vehicle = ego
    return ego
