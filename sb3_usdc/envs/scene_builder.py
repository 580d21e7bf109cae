"""The safety filter's view of one step of the intersection: a :class:`~sb3_usdc.scene.Scene` from the measurements."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.junction import JunctionMap, RoutePath
from sb3_usdc.envs.measurements import Measurements
from sb3_usdc.envs.traffic import CIRCLE_OFFSETS, CIRCLE_RADIUS
from sb3_usdc.scene import Scene

PREDICTION_TIMES = tuple(0.25 * k for k in range(25))
"""Times of the obstacle predictions of a scene: 0 to 6 s (s)."""


def first_conflict(junction: JunctionMap, path: RoutePath, ego: Vehicle) -> float:
    """
    Where the ego's front circle would first come near another route (m, arc length of ``path``): for each of its
    circles, the first conflict of its route at the circle's own lateral offset from the centre line
    (:meth:`~sb3_usdc.envs.junction.JunctionMap.first_conflict`), less the circle's distance behind the front circle;
    the smallest. An ego that cuts a corner meets the next route earlier than its centre line does.
    """
    offsets = ego.REAR_AXLE_OFFSET + CIRCLE_OFFSETS
    circles = np.asarray(ego.rear_axle) + offsets[:, None] * np.array([np.cos(ego.heading), np.sin(ego.heading)])
    arcs, laterals, _ = path.project(circles)
    front = float(arcs.max())
    pairs = zip(arcs.tolist(), laterals.tolist(), strict=True)
    return min(junction.first_conflict(path.route, lateral) + front - arc for arc, lateral in pairs)


def build_scene(
    ego: Vehicle,
    measurements: Measurements,
    junction: JunctionMap,
    perception_distance: float,
    action_low: np.ndarray,
    action_high: np.ndarray,
    dt: float,
) -> Scene:
    """
    Plain description of the current step for the safety filter (conventions in ``sb3_usdc/scene.py``).

    Obstacles: three circles (radius :data:`~sb3_usdc.envs.traffic.CIRCLE_RADIUS`) per surrounding vehicle within
    ``perception_distance``, with the velocity over ground of each circle centre. Boundary points: for every kerb
    element (8 straight kerbs, 4 corner arcs) its closest point to each ego circle centre, kept when within
    ``boundary_radius`` (``measurements.boundary``). Path: the centre line of the ego's route
    (:class:`~sb3_usdc.envs.junction.RoutePath`), the arc lengths of its box entry (stop line) and of its first
    conflict zone, for the filter's path rows. Predictions at :data:`PREDICTION_TIMES`, at each vehicle's current
    speed along the routes its lane allows (perception, not the vehicle's own route): before the box one trajectory
    per manoeuvre of its lane (straight on and a turn), in the box and after it the one route its lane is on
    (``prediction_owners`` names the circle of each trajectory).

    :param ego: the ego vehicle (``route_key`` names its route)
    :param measurements: the measurements of the current state
    :param junction: the junction's routes
    :param perception_distance: vehicles farther from the ego are not in the scene (m)
    :param action_low: physical lower bounds ``[a_lon, delta_f]`` of the action
    :param action_high: physical upper bounds of the action
    :param dt: duration of one control step (s)
    """
    path = junction.paths[ego.route_key]
    others = measurements.others
    near = [i for i, v in enumerate(others) if np.linalg.norm(v.position - ego.position) < perception_distance]
    centres, velocities = measurements.other_circles[near], measurements.other_velocities[near]
    times = np.asarray(PREDICTION_TIMES)
    trajectories, owners = [], []
    for k, i in enumerate(near):
        vehicle = others[i]
        # every manoeuvre its lane allows before the box (straight on or turning), the one its lane tells after
        routes = junction.incoming.get(vehicle.lane_index) or junction.possible_routes(vehicle.lane_index)[:1]
        for key in routes:
            route = junction.paths[key]
            arc = route.project(vehicle.position[None])[0][0] + vehicle.speed * times
            trajectories.append(route.point_at((arc[:, None] + CIRCLE_OFFSETS[None]).ravel()).reshape(-1, 3, 2))
        if not routes:  # off every route: constant velocity
            trajectories.append(centres[k][None] + times[:, None, None] * velocities[k][None])
        owners.extend([3 * k + np.arange(3)] * max(len(routes), 1))
    predictions = np.concatenate(trajectories, axis=1) if trajectories else np.zeros((len(times), 0, 2))
    return Scene(
        ego_state=np.array([*ego.rear_axle, ego.speed, ego.heading]),
        wheelbase=ego.WHEELBASE,
        ego_circle_offsets=ego.REAR_AXLE_OFFSET + CIRCLE_OFFSETS,
        ego_radius=CIRCLE_RADIUS,
        obstacle_centers=centres.reshape(-1, 2),
        obstacle_radii=np.full(3 * len(near), CIRCLE_RADIUS),
        obstacle_velocities=velocities.reshape(-1, 2),
        boundary_points=np.unique(measurements.boundary, axis=0),
        action_low=action_low,
        action_high=action_high,
        dt=dt,
        path_points=path.points,
        path_box_entry=path.box_entry,
        path_first_conflict=first_conflict(junction, path, ego),
        prediction_times=times,
        obstacle_predictions=predictions,
        prediction_owners=np.concatenate(owners) if owners else np.zeros(0, dtype=int),
    )
