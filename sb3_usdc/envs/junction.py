"""Junction geometry and timing shared by the traffic model (``traffic.py``) and the rule-based expert (``experts.py``).

Everything here is derived from the road network alone (lane centres, priorities): the routes through the
intersection as polylines with vectorised projection, the conflict zones between every pair of routes, and the
travel-time model used for gap acceptance. None of it reads another vehicle's internal state.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import CircularLane
from highway_env.road.road import LaneIndex, RoadNetwork

from sb3_usdc.envs.road import TURNS, route_for

ARC_SAMPLING = 1.0
"""Sampling of circular lanes in the route polylines (m): a chord error below 2 cm on the 8 m right-turn radius."""
CONFLICT_WIDTH = 3.5
"""Two routes conflict where their centre lines are closer than this (m); adjacent parallel lanes are 4 m apart. A
vehicle occupies a zone from its front's entry to its rear's exit."""
EXIT_MARGIN = 0.0
"""Conflict zones end at most this far into the exit lane (m): beyond it, merged routes are plain car following."""

RouteKey = tuple[LaneIndex, ...]


def travel_time(distance: np.ndarray | float, speed: float, acceleration: float, max_speed: float) -> np.ndarray:
    """
    Time to cover ``distance`` from ``speed`` accelerating at ``acceleration`` up to ``max(max_speed, speed)``.

    :param distance: distance(s) to cover (m); zero or negative distances take no time
    :param speed: current speed (m/s, >= 0)
    :param acceleration: acceleration until the top speed (m/s^2, > 0)
    :param max_speed: top speed (m/s)
    :return: the time(s) (s), shape of ``distance``
    """
    distance = np.maximum(np.asarray(distance, dtype=float), 0.0)
    speed = max(float(speed), 0.0)
    top = max(float(max_speed), speed, 1e-6)
    ramp = (top**2 - speed**2) / (2.0 * acceleration)
    accelerating = (np.sqrt(speed**2 + 2.0 * acceleration * np.minimum(distance, ramp)) - speed) / acceleration
    return accelerating + np.maximum(distance - ramp, 0.0) / top


def project_on_segments(
    points: np.ndarray, starts: np.ndarray, tangents: np.ndarray, lengths: np.ndarray, arcs: np.ndarray, firsts: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """
    Project points on one or several polylines stored as consecutive segments.

    :param points: world positions, shape (K, 2)
    :param starts: segment start points, shape (S, 2)
    :param tangents: unit segment directions, shape (S, 2)
    :param lengths: segment lengths, shape (S,)
    :param arcs: arc length of each segment start along its polyline, shape (S,)
    :param firsts: index of the first segment of each polyline (increasing); the first and last segment of each
        polyline extend beyond its ends
    :return: arc lengths and unsigned distances of the closest points, shapes (P, K) for P polylines
    """
    lasts = [*(first - 1 for first in firsts[1:]), len(lengths) - 1]
    low, high = np.zeros(len(lengths)), lengths.copy()
    low[firsts], high[lasts] = -np.inf, np.inf
    delta = points[:, None, :] - starts[None]
    t = np.clip(delta[..., 0] * tangents[:, 0] + delta[..., 1] * tangents[:, 1], low, high)
    distances = np.hypot(delta[..., 0] - t * tangents[:, 0], delta[..., 1] - t * tangents[:, 1])
    rows = np.arange(len(points))
    out_arcs, out_distances = np.empty((len(firsts), len(points))), np.empty((len(firsts), len(points)))
    for p, (first, last) in enumerate(zip(firsts, lasts, strict=True)):
        nearest = first + np.argmin(distances[:, first : last + 1], axis=1)
        out_arcs[p] = arcs[nearest] + t[rows, nearest]
        out_distances[p] = distances[rows, nearest]
    return out_arcs, out_distances


class RoutePath:
    """
    The centre line of one route (incoming lane, box lane, exit lane) as a polyline with vectorised queries.

    Arc lengths start at the outer end of the incoming lane: the box entry (stop line) is at :attr:`box_entry`, the
    box exit at :attr:`box_exit`.

    :param network: the road network
    :param route: the route's lane indices
    """

    def __init__(self, network: RoadNetwork, route: RouteKey) -> None:
        points: list[np.ndarray] = []
        lengths = []
        for k, index in enumerate(route):
            lane = network.get_lane(index)
            count = max(int(np.ceil(lane.length / ARC_SAMPLING)), 1) if isinstance(lane, CircularLane) else 1
            s = np.linspace(0.0, lane.length, count + 1)
            points.extend(lane.position(si, 0.0) for si in (s if k == 0 else s[1:]))
            lengths.append(lane.length)
        self.route = tuple(route)
        self.points = np.array(points)
        self.starts = self.points[:-1]
        self.vectors = np.diff(self.points, axis=0)
        self.lengths = np.linalg.norm(self.vectors, axis=1)
        self.tangents = self.vectors / self.lengths[:, None]
        self.arcs = np.concatenate(([0.0], np.cumsum(self.lengths)))
        self.length = float(self.arcs[-1])
        self.box_entry = float(lengths[0])
        self.box_exit = float(lengths[0] + lengths[1])
        self.priority = int(network.get_lane(route[1]).priority)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Arc length and distance of the closest point of the path to each point (the end segments extend beyond).

        :param points: world positions, shape (K, 2)
        :return: arc lengths (m) and unsigned lateral distances (m), shapes (K,)
        """
        arcs, laterals = project_on_segments(points, self.starts, self.tangents, self.lengths, self.arcs[:-1], [0])
        return arcs[0], laterals[0]

    def tangent_at(self, arc: np.ndarray) -> np.ndarray:
        """Unit tangents at the given arc lengths, shape (len(arc), 2)."""
        segment = np.clip(np.searchsorted(self.arcs, arc, side="right") - 1, 0, len(self.lengths) - 1)
        return self.tangents[segment]

    def point_at(self, arc: np.ndarray) -> np.ndarray:
        """Points at the given arc lengths (clamped to the path), shape (len(arc), 2)."""
        arc = np.clip(np.asarray(arc, dtype=float), 0.0, self.length)
        return np.stack([np.interp(arc, self.arcs, self.points[:, 0]), np.interp(arc, self.arcs, self.points[:, 1])], axis=1)


class JunctionMap:
    """
    Every route through the intersection and the conflict zones between them.

    A conflict zone of route ``a`` with route ``b`` is the arc interval ``[enter, leave]`` of ``a`` (from the stop line
    to :data:`EXIT_MARGIN` into the exit lane) where ``a``'s centre line is within :data:`CONFLICT_WIDTH` of ``b``'s.
    Routes that share their incoming lane have no zone: they are car following until they part.

    :param network: the road network (``road.make_network``)
    """

    def __init__(self, network: RoadNetwork) -> None:
        self.paths: dict[RouteKey, RoutePath] = {}
        for arm in range(4):
            for turn in TURNS:
                for lane_id in (0, 1) if turn == "straight" else ({"left": 0, "right": 1}[turn],):
                    route = tuple(route_for(arm, turn, lane_id))
                    self.paths[route] = RoutePath(network, route)
        self.zones: dict[tuple[RouteKey, RouteKey], tuple[float, float]] = {}
        for key_a, path_a in self.paths.items():
            arcs = np.arange(path_a.box_entry, path_a.box_exit + EXIT_MARGIN, 0.5)
            samples = path_a.point_at(arcs)
            for key_b, path_b in self.paths.items():
                if key_a[0] == key_b[0]:
                    continue
                arc_b, lateral = path_b.project(samples)
                inside = (lateral < CONFLICT_WIDTH) & (arc_b >= path_b.box_entry) & (arc_b <= path_b.box_exit + EXIT_MARGIN)
                if inside.any():
                    self.zones[key_a, key_b] = (float(arcs[inside].min()), float(arcs[inside].max()))
        self.keys = list(self.paths)
        self.index = {key: p for p, key in enumerate(self.keys)}
        paths = list(self.paths.values())
        self._starts = np.concatenate([path.starts for path in paths])
        self._tangents = np.concatenate([path.tangents for path in paths])
        self._lengths = np.concatenate([path.lengths for path in paths])
        self._arcs = np.concatenate([path.arcs[:-1] for path in paths])
        self._firsts = list(np.cumsum([0] + [len(path.lengths) for path in paths[:-1]]))
        self.incoming: dict[LaneIndex, list[RouteKey]] = {}
        for key in self.paths:
            self.incoming.setdefault(key[0], []).append(key)

    def project_all(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Project points on every route at once (one vectorised pass; rows in the order of :attr:`keys`).

        :param points: world positions, shape (K, 2)
        :return: arc lengths and centre-line distances, shapes (len(keys), K)
        """
        return project_on_segments(points, self._starts, self._tangents, self._lengths, self._arcs, self._firsts)

    def zone(self, route_a: RouteKey, route_b: RouteKey) -> tuple[float, float] | None:
        """Conflict zone ``[enter, leave]`` (arc lengths of ``route_a``, m) of ``route_a`` with ``route_b``, or None."""
        return self.zones.get((route_a, route_b))

    def possible_routes(self, lane_index: LaneIndex) -> list[RouteKey]:
        """
        Routes a vehicle on ``lane_index`` may be driving, as its lane tells (an incoming lane allows its turns).

        :param lane_index: a lane of the network
        """
        if lane_index in self.incoming:
            return self.incoming[lane_index]
        return [key for key in self.paths if lane_index in key[1:]]
