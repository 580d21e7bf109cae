"""
The environment's measurements of one state: what the observation, the reward, the termination and the safety
filter's scene read (distances, reference-line projection, arrival), taken once per control step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.junction import ReferenceLine
from sb3_usdc.envs.road import BOX_HALF_SIZE, LANE_WIDTH, DrivableArea, rotation
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS, CIRCLE_RADIUS
from sb3_usdc.envs.vehicles import EGO_DYNAMICS

# Reward E33 weights of the paper on the tracking error [x, y, v_x, v_y, phi, omega]
Q_WEIGHTS = np.array([400.0, 400.0, 30.0, 30.0, 2.0, 0.5])


@dataclass(frozen=True)
class Measurements:
    """
    One state of the intersection, measured (``docs/environment.md``, "Observation" and "Reward").

    :param others: the surrounding vehicles on the road
    :param other_circles: their three circle centres each, shape (len(others), 3, 2) (m)
    :param other_velocities: the velocities over ground of those centres, shape (len(others), 3, 2) (m/s)
    :param ego_circles: the ego's three circle centres, shape (3, 2) (m)
    :param d_veh: smallest gap between an ego circle and a surrounding vehicle's circle (m; inf without traffic)
    :param d_road: smallest gap between an ego circle and the drivable area's edge (m)
    :param boundary: the edge points within ``boundary_radius`` of an ego circle, shape (n, 2) (m)
    :param on_road: all four corners of the ego's rectangle are on the drivable area
    :param arrived: the ego's centre is in the arrival zone of its exit arm
    :param r_ref: the weighted tracking error of E33 to the closest reference line
    :param line: that reference line
    :param arc: the ego's arc length along it (m)
    :param remaining: distance left to its goal (m, >= 0)
    """

    others: list[Vehicle]
    other_circles: np.ndarray
    other_velocities: np.ndarray
    ego_circles: np.ndarray
    d_veh: float
    d_road: float
    boundary: np.ndarray
    on_road: bool
    arrived: bool
    r_ref: float
    line: ReferenceLine
    arc: float
    remaining: float


def vehicle_circles(vehicles: list[Vehicle]) -> tuple[np.ndarray, np.ndarray]:
    """
    Three circle centres per vehicle and their velocities over ground.

    :param vehicles: the vehicles (the ego's models, or highway-env's kinematic model)
    :return: centres and velocities, shapes (len(vehicles), 3, 2)
    """
    if not vehicles:
        return np.zeros((0, 3, 2)), np.zeros((0, 3, 2))
    centres, velocities = [], []
    for v in vehicles:
        direction = v.direction
        normal = np.array([-direction[1], direction[0]])
        if isinstance(v, tuple(EGO_DYNAMICS.values())):
            centre_velocity, yaw_rate = v.velocity, v.yaw_rate
        else:  # highway-env's kinematic model: the centre moves along heading + slip angle beta
            beta = np.arctan(0.5 * np.tan(v.action["steering"]))
            centre_velocity = v.speed * np.array([np.cos(v.heading + beta), np.sin(v.heading + beta)])
            yaw_rate = v.speed * np.sin(beta) / (v.LENGTH / 2)
        centres.append(v.position + CIRCLE_OFFSETS[:, None] * direction)
        velocities.append(centre_velocity + (yaw_rate * CIRCLE_OFFSETS)[:, None] * normal)
    return np.array(centres), np.array(velocities)


def measure(
    ego: Vehicle,
    vehicles: list[Vehicle],
    drivable_area: DrivableArea,
    reference_lines: list[ReferenceLine],
    exit_arm: int,
    config: dict,
) -> Measurements:
    """
    Measure the current state.

    :param ego: the ego vehicle
    :param vehicles: every vehicle on the road (the ego included)
    :param drivable_area: the road's drivable area
    :param reference_lines: the reference lines of the ego's task
    :param exit_arm: the arm the ego's task leaves by
    :param config: the environment's configuration (``arrival_distance``, ``boundary_radius``, ``reference_speed``,
        ``reward_position_scale``, ``reward_speed_scale``)
    """
    others = [v for v in vehicles if v is not ego]
    ego_circles = ego.position + CIRCLE_OFFSETS[:, None] * ego.direction
    other_circles, other_velocities = vehicle_circles(others)
    if others:
        gaps = np.linalg.norm(ego_circles[None, :, None] - other_circles[:, None, :], axis=-1) - 2 * CIRCLE_RADIUS
        d_veh = float(gaps.min())
    else:
        d_veh = np.inf
    boundary, boundary_distances = drivable_area.closest_points(ego_circles)
    d_road = float(boundary_distances.min()) - CIRCLE_RADIUS
    corners = ego.polygon()[:4]
    on_road = bool(np.all(drivable_area.contains(corners)))
    local = rotation(exit_arm).T @ ego.position
    arrived = bool(local[1] >= BOX_HALF_SIZE + config["arrival_distance"] and -2 * LANE_WIDTH <= local[0] <= 0.0)

    errors, projections = [], []
    yaw_rate = ego.yaw_rate
    for line in reference_lines:
        arc, _, tangent = line.project(ego.position)
        point, heading = line.point_at(arc), np.arctan2(tangent[1], tangent[0])
        error = np.array(
            [
                (point[0] - ego.position[0]) / config["reward_position_scale"],
                (point[1] - ego.position[1]) / config["reward_position_scale"],
                (config["reference_speed"] - ego.speed) / config["reward_speed_scale"],
                (0.0 - ego.lateral_speed) / config["reward_speed_scale"],
                utils.wrap_to_pi(heading - ego.heading),
                0.0 - yaw_rate,
            ]
        )
        errors.append(float(error @ (Q_WEIGHTS * error)))
        projections.append(arc)
    best = int(np.argmin(errors))
    line = reference_lines[best]
    return Measurements(
        others=others,
        other_circles=other_circles,
        other_velocities=other_velocities,
        ego_circles=ego_circles,
        d_veh=d_veh,
        d_road=d_road,
        boundary=boundary.reshape(-1, 2)[boundary_distances.ravel() <= config["boundary_radius"]],
        on_road=on_road,
        arrived=arrived,
        r_ref=errors[best],
        line=line,
        arc=float(projections[best]),
        remaining=float(max(line.goal - projections[best], 0.0)),
    )
