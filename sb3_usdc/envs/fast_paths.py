"""
Fast paths: drop-in replacements for highway-env's hot paths, with bit-identical results.

Each class below re-implements upstream functions of **highway-env 1.12.1** (the functions are unchanged in 1.12.2,
checked by diffing the two releases), removing wasted work while calling the same lane, vehicle and geometry
primitives in the same order (upstream names relative to ``highway_env``):

* ``FastRoadNetwork.get_closest_lane_index``: ``road.road.RoadNetwork.get_closest_lane_index``;
* ``FastRoadNetwork.on_lane_candidates``: ``road.lane.AbstractLane.on_lane`` with ``StraightLane.local_coordinates``
  and ``CircularLane.local_coordinates`` (a vectorised superset, the stock test runs on the candidates);
* ``FastIntersectionRoad.act``: ``road.road.Road.act``;
* ``FastIntersectionRoad.step``: ``road.regulation.RegulatedRoad.step``, ``road.road.Road.step`` and the spherical
  pre-check of ``vehicle.objects.RoadObject._is_colliding``;
* ``FastIntersectionRoad.neighbour_vehicles`` and ``_search_lanes``: ``road.road.Road.neighbour_vehicles`` (with
  ``neighbour_vehicles_connected_lanes``);
* ``FastIntersectionRoad.enforce_road_rules``, ``_predict`` and ``_conflict``:
  ``road.regulation.RegulatedRoad.enforce_road_rules`` and ``RegulatedRoad.is_conflict_possible``, with the
  trajectories of ``vehicle.controller.ControlledVehicle.predict_trajectory_constant_speed`` and, for the ego,
  ``KinematicBicycleVehicle.predict_constant_steering`` (``vehicles.py``, itself a copy-free
  ``vehicle.kinematics.Vehicle.predict_trajectory_constant_speed``);
* ``FastIntersectionIDMVehicle.act``: ``vehicle.behavior.IDMVehicle.act``;
* ``FastIntersectionIDMVehicle.steering_control``: ``vehicle.controller.ControlledVehicle.steering_control``;
* ``FastIntersectionIDMVehicle.acceleration``: ``vehicle.behavior.IDMVehicle.acceleration``;
* ``FastJunctionIDMVehicle.steering_control``: the same ``ControlledVehicle.steering_control`` (the junction traffic
  model of ``traffic.py``, whose own IDM is not a highway-env copy).

A re-implementation is only exact against the code it mirrors, so :func:`fast_paths_available` checks the installed
highway-env version at run time: for any version outside :data:`MIRRORED_VERSIONS` the environment warns once and runs
the stock paths (config ``fast_paths: True`` then behaves as ``False``). After a highway-env upgrade, diff the functions
above against the new release, re-run the fast-versus-plain tests (``tests/test_env.py``) and add the version.
"""

from __future__ import annotations

import functools
import importlib.metadata
import warnings

import numpy as np
from highway_env import utils
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from sb3_usdc.envs.road import IntersectionRoad
from sb3_usdc.envs.traffic import JunctionIDMVehicle
from sb3_usdc.envs.vehicles import IntersectionIDMVehicle, _clip

MIRRORED_VERSIONS = ("1.12.1", "1.12.2")
"""highway-env releases whose mirrored functions are those re-implemented here."""


@functools.cache
def fast_paths_available() -> bool:
    """
    Whether the installed highway-env is one the fast paths mirror (:data:`MIRRORED_VERSIONS`).

    Checked once per process; when it is not, warns (once) that the stock paths run instead.
    """
    try:
        version = importlib.metadata.version("highway-env")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    if version in MIRRORED_VERSIONS:
        return True
    warnings.warn(
        f"sb3_usdc fast paths mirror highway-env {', '.join(MIRRORED_VERSIONS)}, but highway-env {version} is installed: "
        "running the stock highway-env code paths instead (config fast_paths=True behaves as False; slower, same "
        "environment). See sb3_usdc/envs/fast_paths.py.",
        stacklevel=2,
    )
    return False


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
        if self.traffic is not None:  # the junction traffic model (traffic.py) decides yielding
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


class FastIntersectionIDMVehicle(IntersectionIDMVehicle):
    """
    :class:`IntersectionIDMVehicle` with highway-env's ``act``, ``steering_control`` and ``acceleration`` unchanged
    except that scalar ``np.clip`` calls (about a sixth of the simulation time) are plain ``min``/``max``: the same
    values, so trajectories are bit-identical (checked by the fast-versus-plain test). Used by the fast paths.
    """

    def act(self, action: dict | str | None = None) -> None:
        """IDM longitudinal and MOBIL lateral decisions (``IDMVehicle.act``)."""
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = _clip(
            self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE
        )
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
            )
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = _clip(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def steering_control(self, target_lane_index: tuple[str, str, int]) -> float:
        """Lateral position and heading cascade of ``ControlledVehicle.steering_control``."""
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return float(_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def acceleration(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, rear_vehicle: Vehicle = None) -> float:
        """Intelligent Driver Model (``IDMVehicle.acceleration``)."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            gap_ratio = self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d)
            acceleration -= self.COMFORT_ACC_MAX * np.power(gap_ratio, 2)
        return acceleration


class FastJunctionIDMVehicle(JunctionIDMVehicle):
    """
    :class:`~sb3_usdc.envs.traffic.JunctionIDMVehicle` with the lane-keeping controller of
    :class:`FastIntersectionIDMVehicle` (highway-env's ``ControlledVehicle.steering_control`` without scalar
    ``np.clip`` calls: the same values). Used by the fast paths.
    """

    steering_control = FastIntersectionIDMVehicle.steering_control
