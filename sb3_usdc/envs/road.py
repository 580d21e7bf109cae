"""Road of the four-lane unsignalized intersection, its drivable area, and fast drop-in replacements for hot paths.

Geometry (world frame of highway-env, metres; arm ``c`` is arm 0 rotated by ``c * 90`` degrees):

* Arm 0 (south) holds, in its own frame, two incoming lanes at ``x = +w/2`` (id 0, inner) and ``x = +3w/2``
  (id 1, outer) driving towards ``-y`` from ``y = D + A`` to ``y = D``, and two outgoing lanes at ``x = -w/2``
  (id 0) and ``x = -3w/2`` (id 1) driving away from the box. ``w`` is the lane width (4 m), ``D`` the half size of
  the central box (:data:`BOX_HALF_SIZE`) and ``A`` the arm length (:data:`ARM_LENGTH`).
* Inside the box: left turns from the inner lane into the inner outgoing lane of arm ``c + 1``, right turns from the
  outer lane into the outer outgoing lane of arm ``c - 1``, straight from both lanes into the same lane of arm
  ``c + 2``.
* Node names follow highway-env's intersection: ``o{c}`` (outer end of arm ``c``), ``ir{c}`` (box entry of arm
  ``c``), ``il{c}`` (box exit into arm ``c``). Priorities as highway-env: 3 for the horizontal (major) road straight
  and right, 2 for its left turns, 1 for the vertical road straight and right, 0 for its left turns.
* The drivable area is the union of the two road strips (``|x| <= 2w`` or ``|y| <= 2w``) and the box, minus the
  four kerb discs of radius ``D - 2w`` centred on the box corners.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.objects import Landmark

LANE_WIDTH = AbstractLane.DEFAULT_WIDTH
"""Lane width ``w`` (m)."""
BOX_HALF_SIZE = 14.0
"""Half size ``D`` of the central square (m): kerb radius ``D - 2w`` = 6 m, right-turn lane radius 8 m."""
ARM_LENGTH = 100.0
"""Length ``A`` of every incoming and outgoing lane (m)."""
SPEED_LIMIT = 10.0
"""Speed limit of every lane (m/s), the IDM target speed."""
KERB_RADIUS = BOX_HALF_SIZE - 2 * LANE_WIDTH
"""Radius of the kerb arcs at the four box corners (m)."""

TURNS = ("left", "straight", "right")
"""Manoeuvres, in the order of the one-hot task block."""


def rotation(arm: int) -> np.ndarray:
    """Rotation matrix from the frame of arm 0 to the frame of ``arm``."""
    angle = np.radians(90 * arm)
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def exit_arm(arm: int, turn: str) -> int:
    """Arm reached from ``arm`` by ``turn`` (left: ``arm + 1``, straight: ``arm + 2``, right: ``arm - 1``)."""
    return (arm + {"left": 1, "straight": 2, "right": -1}[turn]) % 4


def route_for(arm: int, turn: str, lane_id: int) -> list[LaneIndex]:
    """
    Lane indices (all explicit) of a route entering from ``arm`` on lane ``lane_id`` and performing ``turn``.

    :param arm: incoming arm (0-3)
    :param turn: ``"left"`` (needs lane 0), ``"straight"`` (lane 0 or 1) or ``"right"`` (needs lane 1)
    :param lane_id: incoming lane id
    """
    if (turn == "left" and lane_id != 0) or (turn == "right" and lane_id != 1):
        raise ValueError(f"a {turn} turn cannot start from lane {lane_id}")
    out = exit_arm(arm, turn)
    box_id = lane_id if turn == "straight" else 0
    return [(f"o{arm}", f"ir{arm}", lane_id), (f"ir{arm}", f"il{out}", box_id), (f"il{out}", f"o{out}", lane_id)]


def make_network(network_class: type[RoadNetwork] = RoadNetwork) -> RoadNetwork:
    """
    Build the road network of the bidirectional four-lane intersection (see the module docstring).

    :param network_class: :class:`RoadNetwork` or a subclass such as :class:`FastRoadNetwork`
    """
    w, d, a = LANE_WIDTH, BOX_HALF_SIZE, ARM_LENGTH
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    net = network_class()
    for arm in range(4):
        rot = rotation(arm)
        angle = np.radians(90 * arm)
        priority = 3 if arm % 2 else 1
        incoming_lines = ([c, s], [n, c])
        outgoing_lines = ([n, s], [n, c])
        for lane_id in range(2):
            x = (lane_id + 0.5) * w
            lane = StraightLane(
                rot @ [x, d + a], rot @ [x, d], line_types=incoming_lines[lane_id], priority=priority, speed_limit=SPEED_LIMIT
            )
            net.add_lane(f"o{arm}", f"ir{arm}", lane)
        # Left turn from the inner lane into the inner outgoing lane of arm + 1
        net.add_lane(
            f"ir{arm}",
            f"il{(arm + 1) % 4}",
            CircularLane(
                rot @ [-d, d],
                d + w / 2,
                angle,
                angle - np.pi / 2,
                clockwise=False,
                line_types=[n, n],
                priority=priority - 1,
                speed_limit=SPEED_LIMIT,
            ),
        )
        # Right turn from the outer lane into the outer outgoing lane of arm - 1 (its right side is the kerb)
        net.add_lane(
            f"ir{arm}",
            f"il{(arm - 1) % 4}",
            CircularLane(
                rot @ [d, d],
                d - 1.5 * w,
                angle + np.pi,
                angle + 1.5 * np.pi,
                line_types=[n, c],
                priority=priority,
                speed_limit=SPEED_LIMIT,
            ),
        )
        for lane_id in range(2):
            x = (lane_id + 0.5) * w
            net.add_lane(
                f"ir{arm}",
                f"il{(arm + 2) % 4}",
                StraightLane(rot @ [x, d], rot @ [x, -d], line_types=[n, n], priority=priority, speed_limit=SPEED_LIMIT),
            )
        for lane_id in range(2):
            x = -(lane_id + 0.5) * w
            net.add_lane(
                f"il{arm}",
                f"o{arm}",
                StraightLane(
                    rot @ [x, d],
                    rot @ [x, d + a],
                    line_types=outgoing_lines[lane_id],
                    priority=priority,
                    speed_limit=SPEED_LIMIT,
                ),
            )
    return net


class DrivableArea:
    """
    Drivable area of the intersection and its boundary (kerbs), with vectorised distance queries.

    The boundary is made of 8 straight kerb segments (both sides of every arm, from the box to the arm end) and
    4 quarter-circle kerb arcs at the box corners.
    """

    def __init__(self) -> None:
        w, d, a = 2 * LANE_WIDTH, BOX_HALF_SIZE, ARM_LENGTH
        starts, ends = [], []
        for arm in range(4):
            rot = rotation(arm)
            for x in (w, -w):
                starts.append(rot @ [x, d])
                ends.append(rot @ [x, d + a])
        self.segment_starts = np.array(starts)
        self.segment_ends = np.array(ends)
        self.corner_signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
        self.arc_centers = d * self.corner_signs
        self.road_half_width = w
        self.extent = d + a

    def contains(self, points: np.ndarray) -> np.ndarray:
        """
        Whether each point is on the drivable area.

        :param points: world positions, shape (K, 2)
        :return: boolean array, shape (K,)
        """
        ax, ay = np.abs(points[:, 0]), np.abs(points[:, 1])
        in_strips = ((ax <= self.road_half_width) & (ay <= self.extent)) | ((ay <= self.road_half_width) & (ax <= self.extent))
        corner = np.stack([np.sign(points[:, 0]), np.sign(points[:, 1])], axis=1) * BOX_HALF_SIZE
        in_box = (ax <= BOX_HALF_SIZE) & (ay <= BOX_HALF_SIZE) & (np.linalg.norm(points - corner, axis=1) >= KERB_RADIUS)
        return in_strips | in_box

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Closest point of every boundary element (8 segments, then 4 arcs) to every query point.

        :param points: query positions, shape (K, 2)
        :return: closest boundary points, shape (K, 12, 2), and their distances, shape (K, 12)
        """
        p = points[:, None, :]
        seg = self.segment_ends - self.segment_starts
        t = np.clip(np.sum((p - self.segment_starts) * seg, axis=-1) / np.sum(seg * seg, axis=-1), 0.0, 1.0)
        on_segments = self.segment_starts + t[..., None] * seg
        rel = p - self.arc_centers
        radius = np.linalg.norm(rel, axis=-1, keepdims=True)
        on_circle = self.arc_centers + KERB_RADIUS * rel / np.maximum(radius, 1e-9)
        # The arc at corner (sx D, sy D) spans the quarter pointing towards the box centre: (-sx, -sy) quadrant
        inside_span = np.all(rel * -self.corner_signs >= 0.0, axis=-1)
        end_x = self.arc_centers - KERB_RADIUS * self.corner_signs * [1.0, 0.0]
        end_y = self.arc_centers - KERB_RADIUS * self.corner_signs * [0.0, 1.0]
        nearer_x = np.linalg.norm(p - end_x, axis=-1) <= np.linalg.norm(p - end_y, axis=-1)
        endpoints = np.where(nearer_x[..., None], end_x, end_y)
        on_arcs = np.where(inside_span[..., None], on_circle, endpoints)
        closest = np.concatenate([on_segments, on_arcs], axis=1)
        return closest, np.linalg.norm(closest - p, axis=-1)


class FastRoadNetwork(RoadNetwork):
    """
    :class:`RoadNetwork` whose closest-lane search is a branch-and-bound over lane bounding boxes.

    The Euclidean distance from a position to a lane's bounding box is a lower bound of highway-env's
    ``distance_with_heading`` to that lane (an L1 distance to the centre curve plus a non-negative heading term), so
    lanes are evaluated with the stock scalar distance in increasing bound order until the bound exceeds the best
    distance found: the result (ties included) is exactly the stock one. Lanes must not be added after the first query.
    """

    BOX_PADDING = 1e-3  # [m] covers the sampling of circular lanes' bounding boxes

    def __init__(self) -> None:
        super().__init__()
        self._lanes: list | None = None

    def _build(self) -> None:
        indexes, lanes = zip(*self.lanes_dict().items(), strict=True)
        if not all(isinstance(lane, StraightLane | CircularLane) for lane in lanes):
            raise TypeError("FastRoadNetwork supports straight and circular lanes only")
        boxes = []
        for lane in lanes:
            s = np.linspace(0.0, lane.length, 2 if isinstance(lane, StraightLane) else 400)
            points = np.array([lane.position(si, 0.0) for si in s])
            boxes.append((points.min(axis=0) - self.BOX_PADDING, points.max(axis=0) + self.BOX_PADDING))
        self._indexes = list(indexes)
        self._lanes = list(lanes)
        self._box_min = np.array([box[0] for box in boxes])
        self._box_max = np.array([box[1] for box in boxes])
        self._rows = {index: row for row, index in enumerate(indexes)}

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        """Index of the lane closest to ``position`` (weighting the heading error), identical to the stock search."""
        if self._lanes is None:
            self._build()
        outside = np.maximum(np.maximum(self._box_min - position, position - self._box_max), 0.0)
        bounds = np.sqrt(np.sum(outside * outside, axis=1))
        best, best_row = np.inf, -1
        for row in np.argsort(bounds, kind="stable"):
            if bounds[row] - 1e-9 > best:
                break
            distance = self._lanes[row].distance_with_heading(position, heading)
            if distance < best or (distance == best and row < best_row):
                best, best_row = distance, row
        return self._indexes[best_row]

    def on_lane_candidates(self, lane_index: LaneIndex, positions: np.ndarray, margin: float) -> np.ndarray:
        """
        Rows of ``positions`` that may be on the lane (``AbstractLane.on_lane`` with ``margin``), a vectorised superset.

        :param lane_index: the lane
        :param positions: world positions, shape (K, 2)
        :param margin: lateral margin of the on-lane test (m)
        """
        if self._lanes is None:
            self._build()
        lane = self._lanes[self._rows[lane_index]]
        if isinstance(lane, StraightLane):
            delta = positions - lane.start
            s = delta @ lane.direction
            lateral = delta @ lane.direction_lateral
        else:
            delta = positions - lane.center
            phi = np.arctan2(delta[:, 1], delta[:, 0])
            phi = lane.start_phase + (phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi
            s = lane.direction * (phi - lane.start_phase) * lane.radius
            lateral = lane.direction * (lane.radius - np.linalg.norm(delta, axis=1))
        slack = 1e-6
        keep = (
            (np.abs(lateral) <= lane.width_at(0.0) / 2 + margin + slack)
            & (s >= -lane.VEHICLE_LENGTH - slack)
            & (s < lane.length + lane.VEHICLE_LENGTH + slack)
        )
        return np.flatnonzero(keep)


class IntersectionRoad(RegulatedRoad):
    """
    highway-env's :class:`RegulatedRoad` with a configurable prediction horizon for the right-of-way checks.

    Every pair of vehicles is checked at times ``0.25, 0.5, ..., horizon`` s with highway-env's own
    ``is_conflict_possible`` (each check predicts both trajectories again).

    :param yield_horizon: prediction horizon of the conflict checks (s)
    """

    PREDICTION_STEP = 0.25

    def __init__(self, *args, yield_horizon: float = 2.0, traffic=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.yield_horizon = yield_horizon
        self.traffic = traffic

    def act(self) -> None:
        """Update the junction traffic model (when there is one), then let every vehicle decide its action."""
        if self.traffic is not None:
            self.traffic.update(self.vehicles)
        super().act()

    def enforce_road_rules(self) -> None:
        """highway-env's right-of-way rules, unless the junction traffic model (``traffic.py``) decides yielding."""
        if self.traffic is None:
            super().enforce_road_rules()

    def is_conflict_possible(self, v1: ControlledVehicle, v2: ControlledVehicle) -> bool:
        """Stock conflict check, with the horizon extended by one step so that ``yield_horizon`` is included."""
        return RegulatedRoad.is_conflict_possible(
            v1, v2, horizon=self.yield_horizon + self.PREDICTION_STEP, step=self.PREDICTION_STEP
        )


class FastIntersectionRoad(IntersectionRoad):
    """
    :class:`IntersectionRoad` without the wasted work of highway-env's hot paths, with bit-identical results.

    * Right-of-way checks predict each trajectory once per check instead of once per pair, with the same functions:
      controlled vehicles use their own ``predict_trajectory_constant_speed``; vehicles exposing
      ``predict_constant_steering`` (the ego) use it instead of highway-env's default, which deep-copies the vehicle
      together with the whole road. Pairs are pre-screened with a vectorised distance test, and the remaining time
      steps go through highway-env's exact tests in the stock order.
    * The collision loop and the front/rear vehicle search pre-screen with vectorised tests that reject only what the
      stock tests reject, then run the stock tests on the rest (needs a :class:`FastRoadNetwork`).
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._act_positions: np.ndarray | None = None
        self._search_cache: dict[LaneIndex, list[tuple[LaneIndex, float]]] = {}

    def act(self) -> None:
        """Decide the actions of each vehicle; positions are frozen meanwhile, so they are gathered once."""
        self._act_positions = np.array([o.position for o in self.vehicles + self.objects]).reshape(-1, 2)
        try:
            super().act()
        finally:
            self._act_positions = None

    def step(self, dt: float) -> None:
        """
        Stock ``RegulatedRoad.step`` with the pairwise collision loop pre-screened by a vectorised distance test.

        Pairs skipped are exactly those that highway-env's ``_is_colliding`` rejects with its own spherical
        pre-check (without side effects); the others go through the stock ``handle_collisions`` in the stock order.
        """
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        for vehicle in self.vehicles:
            vehicle.step(dt)
        if not self.vehicles:
            return
        positions = np.array([v.position for v in self.vehicles])
        reach = np.array([v.diagonal / 2 for v in self.vehicles])
        speeds = np.array([v.speed for v in self.vehicles])
        gaps = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1)
        close = np.triu(gaps <= reach[:, None] + reach[None, :] + (speeds * dt)[:, None] + 1e-6, k=1)
        for i, vehicle in enumerate(self.vehicles):
            for j in np.flatnonzero(close[i]):
                vehicle.handle_collisions(self.vehicles[j], dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def _search_lanes(self, lane_index: LaneIndex) -> list[tuple[LaneIndex, float]]:
        """Lanes searched by ``Road.neighbour_vehicles`` for ``lane_index``, with offsets (cached: the network is fixed)."""
        if lane_index not in self._search_cache:
            lane = self.network.get_lane(lane_index)
            searched = [(lane_index, 0.0)]
            if self.neighbour_vehicles_connected_lanes:  # as highway-env: next and previous lane segments
                _from, _to, _id = lane_index
                for next_to, next_lanes in self.network.graph.get(_to, {}).items():
                    if next_lanes:
                        searched.append(((_to, next_to, _id if _id < len(next_lanes) else 0), lane.length))
                for prev_from, to_dict in self.network.graph.items():
                    if to_dict.get(_from):
                        prev_id = _id if _id < len(to_dict[_from]) else 0
                        searched.append(((prev_from, _from, prev_id), -to_dict[_from][prev_id].length))
            self._search_cache[lane_index] = searched
        return self._search_cache[lane_index]

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex = None) -> tuple:
        """
        Stock ``Road.neighbour_vehicles`` (connected lanes included) on the vehicles that a vectorised on-lane test
        of the searched lanes does not rule out, in the stock order.
        """
        if not isinstance(self.network, FastRoadNetwork):
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        objects = self.vehicles + self.objects
        positions = self._act_positions
        if positions is None or len(positions) != len(objects):
            positions = np.array([o.position for o in objects]).reshape(-1, 2)
        searched = [(self.network.get_lane(index), index, offset) for index, offset in self._search_lanes(lane_index)]
        candidates = np.unique(
            np.concatenate([self.network.on_lane_candidates(index, positions, margin=1) for _, index, offset in searched])
        )
        for k in candidates:
            v = objects[k]
            if v is vehicle or isinstance(v, Landmark):
                continue
            for search_lane, _, offset in searched:
                s_v, lat_v = search_lane.local_coordinates(v.position)
                if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front = s_v
                    v_front = v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear = s_v
                    v_rear = v
                break
        return v_front, v_rear

    def enforce_road_rules(self) -> None:
        """Find conflicts and resolve them by assigning yielding vehicles and stopping them (as the stock method)."""
        if self.traffic is not None:
            return
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1

        if len(self.vehicles) < 2:
            return
        times = np.arange(self.PREDICTION_STEP, self.yield_horizon + self.PREDICTION_STEP, self.PREDICTION_STEP)
        positions, headings = zip(*(self._predict(v, times) for v in self.vehicles), strict=True)
        positions = np.array([np.array(p) for p in positions])  # (n, T, 2)
        lengths = np.array([v.LENGTH for v in self.vehicles])
        gaps = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1)  # (n, n, T)
        close = gaps <= lengths[:, None, None] + 1e-9
        for i, j in zip(*np.nonzero(np.triu(close.any(axis=-1), k=1)), strict=True):
            v1, v2 = self.vehicles[i], self.vehicles[j]
            if self._conflict(v1, v2, positions[i], headings[i], positions[j], headings[j], np.flatnonzero(close[i, j])):
                yielding_vehicle = self.respect_priorities(v1, v2)
                if (
                    yielding_vehicle is not None
                    and isinstance(yielding_vehicle, ControlledVehicle)
                    and not isinstance(yielding_vehicle, MDPVehicle)
                ):
                    yielding_vehicle.color = self.YIELDING_COLOR
                    yielding_vehicle.target_speed = 0
                    yielding_vehicle.is_yielding = True
                    yielding_vehicle.yield_timer = 0

    @staticmethod
    def _predict(vehicle, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        predict = getattr(vehicle, "predict_constant_steering", None) or vehicle.predict_trajectory_constant_speed
        return predict(times)

    @staticmethod
    def _conflict(v1, v2, positions_1, headings_1, positions_2, headings_2, steps: np.ndarray) -> bool:
        """The stock per-time-step test of ``is_conflict_possible``, on the pre-screened time steps only."""
        for k in steps:
            if np.linalg.norm(positions_2[k] - positions_1[k]) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect(
                (positions_1[k], 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, headings_1[k]),
                (positions_2[k], 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, headings_2[k]),
            ):
                return True
        return False
