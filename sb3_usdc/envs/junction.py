"""The junction's routes, shared by the traffic model (``traffic.py``), the drivers (``drivers.py``), the measurements
and the scene builder.

Everything here is derived from the road network alone (lane centres, priorities): the routes through the
intersection as :class:`~sb3_usdc.geometry.Polyline` s (:class:`RoutePath`, and the finer :class:`ReferenceLine` of
the ego's reward and observation), and the conflict zones between every pair of routes. None of it reads another
vehicle's internal state; the plane geometry and the travel-time model are :mod:`sb3_usdc.geometry`'s.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import CircularLane
from highway_env.road.road import LaneIndex, RoadNetwork

from sb3_usdc.envs.layout import TASKS
from sb3_usdc.envs.road import route_for
from sb3_usdc.geometry import Polyline, PolylineSet

ARC_SAMPLING = 1.0
"""Sampling of circular lanes in the route polylines (m): a chord error below 2 cm on the 8 m right-turn radius."""
CONFLICT_WIDTH = 3.5
"""Two routes conflict where their centre lines are closer than this (m); adjacent parallel lanes are 4 m apart. A
vehicle occupies a zone from its front's entry to its rear's exit."""
EXIT_MARGIN = 0.0
"""Conflict zones end at most this far into the exit lane (m): beyond it, merged routes are plain car following."""
OFFSET_STEP = 0.25
"""Lateral offsets of :meth:`JunctionMap.first_conflict` are rounded to this (m)."""

TURN_TRACKING_MARGIN = 1.1
"""How far a surrounding vehicle's circles stray from a turning route's centre line inside the box (m): highway-env's
lane-keeping controller cuts the curve (measured: at most 1.06 m in the box; 0.25 m before it, 0.88 m in the first
15 m of the exit lane, 0.06 m on straight routes; ``docs/environment.md``, "Traffic"). The value of the config key
``turn_tracking_margin`` that covers it (default 0: off)."""

POLYLINE_STEP = 0.5
"""Sampling of the reference lines (m)."""

RouteKey = tuple[LaneIndex, ...]


class RoutePath(Polyline):
    """
    The centre line of one route (incoming lane, box lane, exit lane) as a :class:`~sb3_usdc.geometry.Polyline`.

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
        super().__init__(np.array(points))
        self.route = tuple(route)
        self.box_entry = float(lengths[0])
        self.box_exit = float(lengths[0] + lengths[1])
        self.priority = int(network.get_lane(route[1]).priority)
        self.turning = isinstance(network.get_lane(route[1]), CircularLane)
        """Whether the route turns (its box lane is a curve)."""

    def in_turn(self, arcs: np.ndarray) -> np.ndarray:
        """
        Which of ``arcs`` lie inside the box of a turning route (all False on a straight route).

        :param arcs: arc lengths along the route (m), any shape
        :return: boolean mask, the shape of ``arcs``
        """
        arcs = np.asarray(arcs, dtype=np.float64)
        if not self.turning:
            return np.zeros(arcs.shape, dtype=bool)
        return (arcs >= self.box_entry) & (arcs <= self.box_exit)


class ReferenceLine(Polyline):
    """
    A reference line (lane centres along one route) sampled every :data:`POLYLINE_STEP` as a polyline.

    :param network: the road network
    :param route: lane indices of the route
    :param goal: arc length of the arrival point along the line (m)
    """

    def __init__(self, network: RoadNetwork, route: list[LaneIndex], goal: float) -> None:
        points = []
        for k, index in enumerate(route):
            lane = network.get_lane(index)
            s = np.arange(0.0 if k == 0 else POLYLINE_STEP, lane.length, POLYLINE_STEP)
            s = np.append(s, lane.length)
            points.extend(lane.position(si, 0.0) for si in s)
        super().__init__(np.array(points))
        self.goal = goal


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
            for turn in TASKS:
                for lane_id in (0, 1) if turn == "straight" else ({"left": 0, "right": 1}[turn],):
                    route = tuple(route_for(arm, turn, lane_id))
                    self.paths[route] = RoutePath(network, route)
        self.zones: dict[tuple[RouteKey, RouteKey], tuple[float, float]] = {}
        for key_a in self.paths:
            for key_b, zone in self._near_routes(key_a, 0.0).items():
                self.zones[key_a, key_b] = zone
        self.keys = list(self.paths)
        self.index = {key: p for p, key in enumerate(self.keys)}
        self._all_paths = PolylineSet(list(self.paths.values()))
        self.incoming: dict[LaneIndex, list[RouteKey]] = {}
        for key in self.paths:
            self.incoming.setdefault(key[0], []).append(key)
        self._first_conflicts: dict[tuple[RouteKey, int], float] = {}

    def first_conflict(self, route: RouteKey, offset: float = 0.0) -> float:
        """
        Arc length of ``route`` (m) where a point shifted ``offset`` sideways from its centre line (positive to the
        left) first comes within :data:`CONFLICT_WIDTH` of another route's centre line inside the box: with ``offset``
        0 the start of the route's first conflict zone (:attr:`zones`); the box exit where there is none. Offsets are
        taken in steps of :data:`OFFSET_STEP` (cached), rounded away from the centre line (the earlier conflict).

        :param route: a key of :attr:`paths`
        :param offset: lateral offset from the route's centre line (m)
        """
        step = int(math.copysign(math.ceil(abs(offset) / OFFSET_STEP - 1e-9), offset))
        key = (tuple(route), step)
        if key not in self._first_conflicts:
            near = self._near_routes(key[0], step * OFFSET_STEP)
            self._first_conflicts[key] = min((zone[0] for zone in near.values()), default=self.paths[key[0]].box_exit)
        return self._first_conflicts[key]

    def _near_routes(self, route: RouteKey, offset: float) -> dict[RouteKey, tuple[float, float]]:
        """
        Per other route (not sharing ``route``'s incoming lane): the arc interval ``[enter, leave]`` of ``route``, from
        its stop line to :data:`EXIT_MARGIN` into its exit lane, where its centre line shifted ``offset`` sideways
        (positive to the left) is within :data:`CONFLICT_WIDTH` of the other's centre line inside the other's box part;
        routes that never come that near are left out. With ``offset`` 0 these are the conflict zones.
        """
        path = self.paths[route]
        arcs = np.arange(path.box_entry, path.box_exit + EXIT_MARGIN, 0.5)
        samples = path.point_at(arcs)
        if offset:
            tangents = path.tangent_at(arcs)
            samples = samples + offset * np.stack([-tangents[:, 1], tangents[:, 0]], axis=-1)
        near = {}
        for other, other_path in self.paths.items():
            if other[0] == route[0]:
                continue
            arc_b, offset_b, _ = other_path.project(samples)
            in_box = (arc_b >= other_path.box_entry) & (arc_b <= other_path.box_exit + EXIT_MARGIN)
            inside = (np.abs(offset_b) < CONFLICT_WIDTH) & in_box
            if inside.any():
                near[other] = (float(arcs[inside].min()), float(arcs[inside].max()))
        return near

    def project_all(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Project points on every route at once (one vectorised pass; rows in the order of :attr:`keys`).

        :param points: world positions, shape (K, 2)
        :return: arc lengths and centre-line distances, shapes (len(keys), K)
        """
        return self._all_paths.project(points)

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
