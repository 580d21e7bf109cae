"""
What the scripted drivers (``drivers.py``) make of the other vehicles, from what a car's perception and map give:
positions, velocities, headings, the lanes they are on and, from one control step to the next, their yaw rates.

* :func:`route_candidates`: the routes a vehicle may be driving: those its lane allows and, inside the box, those
  whose centre line passes within :data:`ROUTE_MATCH_DISTANCE` of it with a heading within
  :data:`ROUTE_MATCH_HEADING` of its own and, once its yaw rate is tracked (:class:`YawTracker`), a curvature that
  matches it (a car that turns is not going straight on) somewhere along the arc it drove since it was last tracked:
  the tracked rate is the mean over that arc, so a car that is only starting to turn still matches its turn.
* :func:`clears_path`: which of the vehicles on the ego's path ahead are crossing it and will have left it before the
  ego can get there (a driver does not brake for them).

None of it reads another vehicle's route, target speed or any other internal state.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils

from sb3_usdc.envs.junction import JunctionMap, RoutePath
from sb3_usdc.envs.road import BOX_HALF_SIZE
from sb3_usdc.envs.traffic import PATH_HALF_WIDTH
from sb3_usdc.geometry import travel_time

ROUTE_MATCH_DISTANCE = 0.75
"""A vehicle inside the box may drive a route whose centre line is within this distance of its centre (m) ..."""
ROUTE_MATCH_HEADING = np.radians(15.0)
"""... whose heading is within this angle of its own (rad) ..."""
YAW_RATE_TOLERANCE = 0.15
"""... and, once its yaw rate is tracked, whose curvature times its speed is within this of that yaw rate (rad/s)."""
CLEARING_MARGIN = 0.5
"""A vehicle crossing the ego's path ahead is no obstacle when it will have left the path this long before the ego can
reach it (s) ..."""
CLEARING_SPEED = 1.0
"""... crosses it faster than this (m/s) ..."""
HARD_BRAKING = 8.0
"""... and, should it stop on the path after all, the ego can still stop comfortably before it, or it cannot stop
before leaving the path even braking this hard (m/s^2, about the most any car can)."""


class YawTracker:
    """Yaw rates of the other vehicles from their headings at the previous control step (a tracker's estimate)."""

    def __init__(self) -> None:
        self.rates: dict[int, float] = {}
        self.interval = 0.0
        self._seen: dict[int, tuple[float, float]] = {}

    def update(self, time: float, vehicles: list) -> dict[int, float]:
        """
        Track ``vehicles`` at ``time`` (s; 0 starts a new episode).

        :return: yaw rate (rad/s) by ``id`` of every vehicle also seen at most 0.5 s before, the mean over the time
            since then (:attr:`interval`, s; 0 where none was)
        """
        previous = {} if time == 0 else self._seen
        self.rates, self.interval = {}, 0.0
        for vehicle in vehicles:
            seen = previous.get(id(vehicle))
            if seen is not None and 0.0 < time - seen[0] <= 0.5:
                self.interval = time - seen[0]
                self.rates[id(vehicle)] = float(utils.wrap_to_pi(vehicle.heading - seen[1])) / self.interval
        self._seen = {id(vehicle): (time, float(vehicle.heading)) for vehicle in vehicles}
        return self.rates


def curvature(path: RoutePath, arc: float) -> float:
    """Curvature of ``path`` at ``arc`` (1/m, positive where the heading increases), over 2 m."""
    tangents = path.tangent_at(np.array([arc - 1.0, arc + 1.0]))
    angles = np.arctan2(tangents[:, 1], tangents[:, 0])
    return float(utils.wrap_to_pi(angles[1] - angles[0])) / 2.0


def route_candidates(
    junction: JunctionMap, vehicles: list, yaw_rates: dict[int, float] | None = None, interval: float = 0.0
) -> list[list[tuple[RoutePath, float]]]:
    """
    The routes each vehicle may be driving (module docstring), with the arc length of its centre along each (one
    projection of all positions on all routes).

    :param junction: the junction map
    :param vehicles: the vehicles
    :param yaw_rates: tracked yaw rates by ``id`` (:class:`YawTracker`); None or missing: not used
    :param interval: the time the yaw rates are the mean over (s, :attr:`YawTracker.interval`); 0: they are the
        current ones
    :return: per vehicle, its candidate routes and the arc length of its centre on them
    """
    yaw_rates = yaw_rates or {}
    positions = np.array([v.position for v in vehicles]).reshape(-1, 2)
    arcs, distances = junction.project_all(positions)
    candidates = []
    for k, vehicle in enumerate(vehicles):
        keys = list(junction.possible_routes(vehicle.lane_index))
        if np.all(np.abs(vehicle.position) <= BOX_HALF_SIZE):
            yaw_rate = yaw_rates.get(id(vehicle))
            for row, key in enumerate(junction.keys):
                path, arc = junction.paths[key], arcs[row, k]
                if distances[row, k] >= ROUTE_MATCH_DISTANCE or not path.box_entry <= arc <= path.box_exit:
                    continue
                tangent = path.tangent_at(arcs[row, k : k + 1])[0]
                if abs(utils.wrap_to_pi(np.arctan2(tangent[1], tangent[0]) - vehicle.heading)) >= ROUTE_MATCH_HEADING:
                    continue
                # the yaw rate it would have had following the route over the arc it drove in the interval: the
                # route's turn rates at both ends of that arc (the curvatures are ramps and arcs, 2 m smoothed)
                speed = max(float(vehicle.speed), 0.0)
                turns = [speed * curvature(path, arc - speed * interval), speed * curvature(path, arc)]
                if yaw_rate is None or min(turns) - YAW_RATE_TOLERANCE < yaw_rate < max(turns) + YAW_RATE_TOLERANCE:
                    keys.append(key)
        candidates.append([(junction.paths[key], float(arcs[junction.index[key], k])) for key in dict.fromkeys(keys)])
    return candidates


def clears_path(
    gaps: np.ndarray,
    arc: float,
    speed: float,
    acceleration: float,
    top_speed: float,
    deceleration: float,
    circle_arcs: np.ndarray,
    circle_offsets: np.ndarray,
    circle_tangents: np.ndarray,
    velocities: np.ndarray,
) -> np.ndarray:
    """
    Which vehicles on the ego's path ahead cross it and will have left it :data:`CLEARING_MARGIN` before the ego,
    accelerating at ``acceleration`` up to ``top_speed``, could reach them, while the ego could still stop at
    ``deceleration`` before them (plus 1 m) or they could not stop on the path (:data:`HARD_BRAKING`).

    :param gaps: gaps from the ego's front to each vehicle along its path (m; inf: not in the way), shape (n,)
    :param arc: arc length of the ego's centre on its path (m)
    :param speed: the ego's speed (m/s)
    :param circle_arcs: arc lengths of the vehicles' three circles on the ego's path, shape (3 n,)
    :param circle_offsets: their signed offsets from it (positive to the left), shape (3 n,)
    :param circle_tangents: the path's tangents at their arc lengths, shape (3 n, 2)
    :param velocities: the vehicles' velocities, shape (n, 2)
    :return: boolean mask, shape (n,)
    """
    n = len(gaps)
    clears = np.zeros(n, dtype=bool)
    hit = np.flatnonzero(np.isfinite(gaps))
    if not len(hit):
        return clears
    offsets = circle_offsets.reshape(n, 3)[hit]
    tangents = circle_tangents.reshape(n, 3, 2)[hit]
    ahead = circle_arcs.reshape(n, 3)[hit] > arc
    lateral = tangents[..., 0] * velocities[hit, None, 1] - tangents[..., 1] * velocities[hit, None, 0]
    moving = np.abs(lateral) > CLEARING_SPEED
    target = np.sign(lateral) * PATH_HALF_WIDTH  # the side it leaves the path on
    with np.errstate(divide="ignore", invalid="ignore"):
        leave = np.where(moving, np.maximum((target - offsets) / lateral, 0.0), np.inf)
    left_at = np.where(ahead, leave, 0.0).max(axis=1)
    reach = travel_time(gaps[hit], speed, acceleration, top_speed)
    rest = np.where(ahead & moving, np.abs(target - offsets), 0.0).max(axis=1)
    slowest = np.where(moving, np.abs(lateral), np.inf).min(axis=1)
    room = (gaps[hit] > speed**2 / (2.0 * deceleration) + 1.0) | (slowest**2 / (2.0 * HARD_BRAKING) > rest)
    clears[hit] = (left_at + CLEARING_MARGIN < reach) & room
    return clears
