"""Road of the four-lane unsignalized intersection and its drivable area (fast paths: ``fast_paths.py``).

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
  and right, 2 for its left turns, 1 for the vertical road straight and right, 0 for its left turns; the config key
  ``major_road`` (:data:`MAJOR_ROADS`) may make the ego's vertical road the major one, or neither.
* The drivable area is the union of the two road strips (``|x| <= 2w`` or ``|y| <= 2w``) and the box, minus the
  four kerb discs of radius ``D - 2w`` centred on the box corners.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle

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
MAJOR_ROADS = {"crossing": (1, 3), "ego": (0, 2), "none": ()}
"""Arms of the major road (priority 3, its left turns 2; the other arms 1 and 0) for each value of the config key
``major_road``: the road that crosses the ego's (highway-env's horizontal road, the default), the ego's own (arm 0 and
the oncoming arm 2), or neither (every arm 1 / 0: equal priorities, the earlier arrival first)."""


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


def make_network(network_class: type[RoadNetwork] = RoadNetwork, major_road: str = "crossing") -> RoadNetwork:
    """
    Build the road network of the bidirectional four-lane intersection (see the module docstring).

    :param network_class: :class:`RoadNetwork` or a subclass such as ``fast_paths.FastRoadNetwork``
    :param major_road: a key of :data:`MAJOR_ROADS`, which arms have the right of way
    """
    if major_road not in MAJOR_ROADS:
        raise ValueError(f"unknown major_road {major_road!r}, valid ones are {', '.join(map(repr, MAJOR_ROADS))}")
    w, d, a = LANE_WIDTH, BOX_HALF_SIZE, ARM_LENGTH
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    net = network_class()
    for arm in range(4):
        rot = rotation(arm)
        angle = np.radians(90 * arm)
        priority = 3 if arm in MAJOR_ROADS[major_road] else 1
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
