"""Vehicles of the intersection: the E23 kinematic-bicycle ego and the default surrounding-vehicle behaviour."""

from __future__ import annotations

import copy

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.dynamics import BicycleVehicle
from highway_env.vehicle.kinematics import Vehicle


class IntersectionIDMVehicle(IDMVehicle):
    """
    IDM vehicle with the parameters highway-env's intersection sets on ``IDMVehicle`` at every reset.

    highway-env mutates the library class; a subclass keeps other environments in the same process untouched.
    Yielding (stopping for conflicts predicted by the road's right-of-way checks) is done by the road.
    """

    DISTANCE_WANTED = 7.0
    COMFORT_ACC_MAX = 6.0
    COMFORT_ACC_MIN = -3.0


def _clip(value: float, low: float, high: float) -> float:
    """``np.clip`` for one scalar (same value, without numpy's call overhead)."""
    return min(max(value, low), high)


class KinematicBicycleVehicle(Vehicle):
    """
    Ego vehicle driven by the kinematic bicycle of the paper (E23), referenced at the rear axle.

    State ``[x, y, v, phi]`` of the rear axle; with ``a = action["acceleration"]`` and ``delta = action["steering"]``
    every simulation frame of length ``dt`` applies E23::

        x   += dt * v * cos(phi)
        y   += dt * v * sin(phi)
        v   += dt * a                    (then clipped to [0, MAX_SPEED]: the ego never reverses)
        phi += dt * v * tan(delta) / L   (with the speed before the update)

    ``position`` (used by highway-env for rendering, lanes and collisions) is the centre of the 5 m x 2 m rectangle,
    :attr:`REAR_AXLE_OFFSET` ahead of the rear axle along the heading.
    """

    LENGTH = 5.0
    WIDTH = 2.0
    WHEELBASE = 3.0
    """Wheelbase ``L`` (m)."""
    REAR_AXLE_OFFSET = 1.5
    """Distance from the rear axle (E23 reference point) to the rectangle centre (m)."""
    MAX_SPEED = 15.0
    MIN_SPEED = 0.0

    @property
    def rear_axle(self) -> np.ndarray:
        """World position of the E23 reference point (m)."""
        return self.position - self.REAR_AXLE_OFFSET * self.direction

    @property
    def yaw_rate(self) -> float:
        """``phi_dot = v tan(delta) / L`` (rad/s)."""
        return self.speed * np.tan(self.action["steering"]) / self.WHEELBASE

    @property
    def lateral_speed(self) -> float:
        """Lateral (body-frame) velocity of the rectangle centre, ``REAR_AXLE_OFFSET * phi_dot`` (m/s)."""
        return self.REAR_AXLE_OFFSET * self.yaw_rate

    @property
    def velocity(self) -> np.ndarray:
        """Velocity of the rectangle centre over ground: rear-axle velocity plus yaw rate times the offset (m/s)."""
        normal = np.array([-self.direction[1], self.direction[0]])
        return self.speed * self.direction + self.yaw_rate * self.REAR_AXLE_OFFSET * normal

    def step(self, dt: float) -> None:
        """
        Integrate E23 over ``dt`` and update the lane.

        :param dt: integration step (s)
        """
        self._integrate(dt)
        self.on_state_update()

    def _integrate(self, dt: float) -> None:
        if self.crashed:  # as highway-env's Vehicle: straight and braking to a stop
            self.action = {"steering": 0.0, "acceleration": -1.0 * self.speed}
        acceleration = float(self.action["acceleration"])
        steering = float(self.action["steering"])
        heading = self.heading
        rear = self.position - self.REAR_AXLE_OFFSET * np.array([np.cos(heading), np.sin(heading)])
        rear = rear + dt * self.speed * np.array([np.cos(heading), np.sin(heading)])
        self.heading = heading + dt * self.speed * np.tan(steering) / self.WHEELBASE
        self.speed = float(_clip(self.speed + dt * acceleration, self.MIN_SPEED, self.MAX_SPEED))
        self.position = rear + self.REAR_AXLE_OFFSET * np.array([np.cos(self.heading), np.sin(self.heading)])
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None

    def predict_constant_steering(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """
        Positions and headings at ``times`` under zero acceleration and the current steering angle.

        Bit-identical to highway-env's ``Vehicle.predict_trajectory_constant_speed`` (which deep-copies the vehicle
        together with its road and steps the copy), without the copy of the road or the lane updates.

        :param times: increasing prediction times (s)
        """
        clone = copy.copy(self)
        clone.position = self.position.copy()
        clone.action = {"acceleration": 0.0, "steering": self.action["steering"]}
        positions, headings = [], []
        for dt in np.diff(np.concatenate(([0.0], times))):
            clone._integrate(dt)
            positions.append(clone.position.copy())
            headings.append(clone.heading)
        return positions, headings


class DynamicBicycleVehicle(BicycleVehicle):
    """
    highway-env's dynamic bicycle (tyre forces, RK4) as an alternative ego, for robustness studies of the filter.

    It exposes the same geometry as :class:`KinematicBicycleVehicle` (``rear_axle``, ``WHEELBASE``,
    ``REAR_AXLE_OFFSET``), so the scene still describes it with E23 parameters: the filter's model then differs from
    the plant. Its speed is kept non-negative by highway-env's soft clipping towards ``MIN_SPEED``.
    """

    WHEELBASE = KinematicBicycleVehicle.WHEELBASE
    REAR_AXLE_OFFSET = KinematicBicycleVehicle.REAR_AXLE_OFFSET
    MAX_SPEED = KinematicBicycleVehicle.MAX_SPEED
    MIN_SPEED = 0.0

    @property
    def rear_axle(self) -> np.ndarray:
        """World position of the reference point handed to the filter (m)."""
        return self.position - self.REAR_AXLE_OFFSET * self.direction

    @property
    def velocity(self) -> np.ndarray:
        """Velocity of the centre over ground, from the longitudinal and lateral body speeds (m/s)."""
        normal = np.array([-self.direction[1], self.direction[0]])
        return self.speed * self.direction + self.lateral_speed * normal


EGO_DYNAMICS = {"kinematic": KinematicBicycleVehicle, "dynamic": DynamicBicycleVehicle}
"""Ego models by ``ego_dynamics``: E23's kinematic bicycle, or highway-env's dynamic bicycle."""
