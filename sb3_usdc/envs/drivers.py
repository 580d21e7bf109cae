"""Scripted drivers for the intersection: a rule-based expert (a baseline row, a test oracle, a source of
demonstrations) and a plain lane follower (the environment's yardstick drivers).

Both are bound to an environment and expose SB3's ``predict(obs, state=None, episode_start=None,
deterministic=True)``, so they run wherever a model does (``python -m sb3_usdc.evaluate --policy expert``). They read
what a real car's perception and map give: their own state and route, the road geometry and priorities, and the
other vehicles' positions, velocities, headings and the lanes they are on (which tell the manoeuvres they may make).
They never read another vehicle's route or internal IDM state.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from highway_env import utils

from sb3_usdc.envs.junction import RoutePath
from sb3_usdc.envs.road import BOX_HALF_SIZE
from sb3_usdc.envs.traffic import (
    CIRCLE_OFFSETS,
    has_right_of_way,
    idm_acceleration,
    is_committed,
    path_obstacles,
    predicted_circles,
    zone_conflict,
)
from sb3_usdc.geometry import to_normalized

ROUTE_MATCH_DISTANCE = 1.5
"""A vehicle inside the box drives a route whose centre line is within this distance of its centre (m)..."""
ROUTE_MATCH_HEADING = np.radians(30.0)
"""... and whose heading is within this angle of its own (rad)."""
HELD_SPEED = 1.0
"""A foe slower than this at its stop line that must give way to a third vehicle is expected to stay (m/s)."""


class ScriptedDriver:
    """
    Base of the scripted drivers: pure-pursuit steering along the ego's route and the mapping of a physical
    ``[a_lon (m/s^2), delta_f (rad)]`` command to the environment's normalised action.

    :param env: the intersection environment (wrappers such as the safety filter are fine)
    :param lookahead_time: pure-pursuit look-ahead per unit speed (s); the look-ahead distance is
        ``clip(lookahead_time * v, 4, 12)`` m from the rear axle
    """

    def __init__(self, env: gym.Env, lookahead_time: float = 0.8) -> None:
        self.env = env
        self.lookahead_time = lookahead_time

    @property
    def base(self):
        """The unwrapped intersection environment."""
        return self.env.unwrapped

    @property
    def path(self) -> RoutePath:
        """The ego's own route."""
        return self.base.junction.paths[self.base.vehicle.route_key]

    def ego_arc(self) -> float:
        """Arc length of the ego's rectangle centre along its route (m)."""
        return float(self.path.project(self.base.vehicle.position[None])[0][0])

    def steering(self) -> float:
        """Pure pursuit ``delta = atan(2 L sin(alpha) / l_d)`` on the route point ``l_d`` ahead of the rear axle (rad)."""
        ego = self.base.vehicle
        rear = ego.rear_axle
        lookahead = float(np.clip(self.lookahead_time * ego.speed, 4.0, 12.0))
        arc = self.path.project(rear[None])[0][0]
        target = self.path.point_at(np.array([arc + lookahead]))[0]
        alpha = np.arctan2(target[1] - rear[1], target[0] - rear[0]) - ego.heading
        return float(np.arctan2(2.0 * ego.WHEELBASE * np.sin(alpha), lookahead))

    def normalise(self, acceleration: float, steering: float) -> np.ndarray:
        """The normalised action in ``[-1, 1]^2`` of a physical command (clipped to the action ranges)."""
        low, high = self.base.action_low, self.base.action_high
        return to_normalized(np.clip([acceleration, steering], low, high), low, high).astype(np.float32)

    def command(self) -> tuple[float, float]:
        """Physical ``(a_lon, delta_f)`` for the current state."""
        raise NotImplementedError

    def predict(
        self,
        observation: np.ndarray,
        state: tuple | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """
        SB3's ``predict``: the action for the bound environment's current state (``observation`` only sets the shape).

        :return: the normalised action (shape (2,), or (1, 2) for a batched observation) and no recurrent state
        """
        action = self.normalise(*self.command())
        return (action[None] if np.ndim(observation) == 2 else action), None


class LaneFollower(ScriptedDriver):
    """
    Follows its lane at ``speed`` and never yields; optionally stops at an arc length of its route and stays there.

    :param env: the intersection environment
    :param speed: cruise speed (m/s)
    :param stop_at: where to stop and stay: None (never), ``"line"`` (at the stop line), ``"box"`` (halfway through
        the box), ``"exit"`` (8 m into the exit lane), or an arc length of the ego's centre along its route (m)
    :param gain: speed-tracking gain (1/s)
    """

    STOP_PLACES = ("line", "box", "exit")

    def __init__(self, env: gym.Env, speed: float = 8.0, stop_at: str | float | None = None, gain: float = 1.5) -> None:
        super().__init__(env)
        if isinstance(stop_at, str) and stop_at not in self.STOP_PLACES:
            raise ValueError(f"stop_at must be None, an arc length or one of {self.STOP_PLACES}, got {stop_at!r}")
        self.speed, self.stop_at, self.gain = speed, stop_at, gain

    def stop_arc(self) -> float | None:
        """Arc length of the ego's centre where it stops (m), or None."""
        path, half = self.path, self.base.vehicle.LENGTH / 2
        places = {
            "line": path.box_entry - 1.0 - half,
            "box": 0.5 * (path.box_entry + path.box_exit),
            "exit": path.box_exit + 8.0,
        }
        return places.get(self.stop_at, self.stop_at) if isinstance(self.stop_at, str) else self.stop_at

    def command(self) -> tuple[float, float]:
        """Speed tracking, braking to the stop arc at the deceleration that stops exactly there."""
        speed = self.base.vehicle.speed
        acceleration = self.gain * (self.speed - speed)
        stop = self.stop_arc()
        if stop is not None:
            remaining = stop - self.ego_arc()
            needed = speed**2 / (2.0 * max(remaining, 1e-3))
            if remaining <= 0.2:
                acceleration = -5.0
            elif needed > 2.0:
                acceleration = -needed
        return acceleration, self.steering()


class RuleBasedExpert(ScriptedDriver):
    """
    Rule-based expert: pure pursuit along the route, the IDM towards whatever is in its way, and gap acceptance at
    the stop line.

    * **In the way**: every vehicle with a circle on the ego's path ahead, and vehicles inside the box at their
      constant-velocity positions up to 1.5 s ahead (``traffic.path_obstacles``).
    * **Gap acceptance**: until it is committed (in the box, or unable to stop before it at 5 m/s^2) the ego stops at
      its stop line while any vehicle with the right of way could occupy a conflict zone with the ego's route within
      a second of the ego's own crossing (``traffic.zone_conflict``). A vehicle's possible routes come from the lane
      it is on (an incoming lane allows its turns; inside the box, the routes whose centre line and heading match);
      the right of way from road priorities (``traffic.has_right_of_way``), and anyone already committed has it.
    * **Committed**: it keeps going; it only brakes for a vehicle physically in its way.

    :param env: the intersection environment (wrappers such as the safety filter are fine)
    :param speed: cruise speed (m/s); None takes the environment's ``reference_speed``
    :param jam_distance: IDM standstill gap (m)
    :param time_headway: IDM time headway (s)
    :param comfort_acceleration: IDM acceleration ``a`` (m/s^2)
    :param comfort_deceleration: IDM comfortable deceleration ``b`` (m/s^2)
    :param perception_distance: vehicles beyond this distance are ignored (m)
    :param yield_margin: time margin between the ego's and a foe's occupancy of a conflict zone (s)
    :param crossing_acceleration: mean acceleration the gap acceptance assumes for the ego's own crossing (m/s^2; the
        IDM's acceleration fades as the speed nears the cruise speed)
    :param crossing_speed: cruise speed until the ego's rear has left the box (m/s)
    """

    def __init__(
        self,
        env: gym.Env,
        speed: float | None = None,
        jam_distance: float = 2.5,
        time_headway: float = 1.2,
        comfort_acceleration: float = 3.0,
        comfort_deceleration: float = 3.0,
        perception_distance: float = 80.0,
        yield_margin: float = 0.25,
        crossing_acceleration: float = 2.5,
        crossing_speed: float = 10.0,
    ) -> None:
        super().__init__(env)
        self.speed = speed
        self.jam_distance, self.time_headway = jam_distance, time_headway
        self.comfort_acceleration, self.comfort_deceleration = comfort_acceleration, comfort_deceleration
        self.perception_distance = perception_distance
        self.yield_margin = yield_margin
        self.crossing_acceleration = crossing_acceleration
        self.crossing_speed = crossing_speed
        self.yielding = False

    def _others(self) -> list:
        ego = self.base.vehicle
        return [
            v
            for v in self.base.road.vehicles
            if v is not ego and np.linalg.norm(v.position - ego.position) < self.perception_distance
        ]

    def possible_routes(self, others: list) -> list[list[tuple[RoutePath, float]]]:
        """
        The routes each vehicle may be driving, as its lane and (inside the box) its position and heading tell, with
        its arc length along each (one projection of all positions on all routes).

        :return: per vehicle, its candidate routes and the arc length of its centre on them
        """
        junction = self.base.junction
        positions = np.array([v.position for v in others]).reshape(-1, 2)
        arcs, distances = junction.project_all(positions)
        candidates = []
        for k, vehicle in enumerate(others):
            keys = list(junction.possible_routes(vehicle.lane_index))
            if np.all(np.abs(vehicle.position) <= BOX_HALF_SIZE):
                for row, key in enumerate(junction.keys):
                    path = junction.paths[key]
                    if distances[row, k] < ROUTE_MATCH_DISTANCE and path.box_entry <= arcs[row, k] <= path.box_exit:
                        tangent = path.tangent_at(arcs[row, k : k + 1])[0]
                        if abs(utils.wrap_to_pi(np.arctan2(tangent[1], tangent[0]) - vehicle.heading)) < ROUTE_MATCH_HEADING:
                            keys.append(key)
            candidates.append([(junction.paths[key], float(arcs[junction.index[key], k])) for key in dict.fromkeys(keys)])
        return candidates

    def must_yield(self, arc: float, speed: float, others: list, cruise: float) -> bool:
        """Whether a vehicle with the right of way could occupy a conflict zone while the ego crosses at ``cruise``."""
        path, junction = self.path, self.base.junction
        candidates = self.possible_routes(others)
        for k, vehicle in enumerate(others):
            foe_speed = max(float(vehicle.speed), 0.0)
            for foe_path, foe_arc in candidates[k]:
                committed = is_committed(foe_path, foe_arc, foe_speed)
                if not (committed or has_right_of_way(path, arc, speed, foe_path, foe_arc, foe_speed)):
                    continue
                if not zone_conflict(
                    junction,
                    path,
                    arc,
                    speed,
                    foe_path,
                    foe_arc,
                    foe_speed,
                    self.crossing_acceleration,
                    self.yield_margin,
                    cruise,
                ):
                    continue
                if not committed and foe_speed < HELD_SPEED and self._is_held(k, foe_path, foe_arc, others, candidates):
                    continue  # it waits at its stop line for someone else, and will not pull out in front of the ego
                return True
        return False

    def _is_held(
        self, foe: int, foe_path: RoutePath, foe_arc: float, others: list, candidates: list[list[tuple[RoutePath, float]]]
    ) -> bool:
        """Whether waiting foe ``others[foe]`` must itself give way to a third vehicle now (road rules, perception)."""
        junction = self.base.junction
        for k, third in enumerate(others):
            if k == foe:
                continue
            third_speed = max(float(third.speed), 0.0)
            for third_path, third_arc in candidates[k]:
                if (
                    is_committed(third_path, third_arc, third_speed)
                    or has_right_of_way(foe_path, foe_arc, 0.0, third_path, third_arc, third_speed)
                ) and zone_conflict(junction, foe_path, foe_arc, 0.0, third_path, third_arc, third_speed):
                    return True
        return False

    def command(self) -> tuple[float, float]:
        """IDM acceleration towards the nearest obstacle or, while yielding, the stop line; pure-pursuit steering."""
        ego, path = self.base.vehicle, self.path
        if self.base.time == 0:
            self.yielding = False  # a new episode
        speed = float(ego.speed)
        cruise = self.speed if self.speed is not None else float(self.base.config["reference_speed"])
        arc = self.ego_arc()
        others = self._others()
        to_line = path.box_entry - 0.5 - (arc + ego.LENGTH / 2)
        committed = is_committed(path, arc, speed) and not (self.yielding and to_line > -0.5)
        gap, leader_speed = np.inf, 0.0
        if others:
            centres = np.array([v.position for v in others])
            directions = np.array([v.direction for v in others])
            velocities = np.array([v.velocity for v in others])
            circles = centres[:, None, :] + CIRCLE_OFFSETS[None, :, None] * directions[:, None, :]
            # Before the box, vehicles crossing it are anticipated at constant velocity; once committed, only what is
            # physically in the way counts (braking inside the box for a predicted crossing would stop the ego there)
            in_box = np.all(np.abs(centres) <= BOX_HALF_SIZE, axis=1) & (not committed)
            future = predicted_circles(circles[in_box], velocities[in_box])
            arcs, offsets, _ = path.project(np.concatenate([circles.reshape(-1, 2), future.reshape(-1, 2)]))
            laterals = np.abs(offsets)
            n = len(others)
            gaps, speeds = path_obstacles(
                path,
                arc,
                arcs[: 3 * n].reshape(n, 3),
                laterals[: 3 * n].reshape(n, 3),
                velocities,
                in_box,
                arcs[3 * n :].reshape(future.shape[:-1]),
                laterals[3 * n :].reshape(future.shape[:-1]),
            )
            k = int(np.argmin(gaps))
            gap, leader_speed = float(gaps[k]), float(speeds[k])
        crossing = arc - ego.LENGTH / 2 < path.box_exit
        if crossing:
            cruise = max(cruise, self.crossing_speed)  # cross the box briskly, then settle to the cruise speed
        self.yielding = not committed and self.must_yield(arc, speed, others, cruise)
        if self.yielding and max(to_line, 0.0) + self.jam_distance < gap:
            gap, leader_speed = max(to_line, 0.0) + self.jam_distance, 0.0  # stop at the line, not a jam distance before
        acceleration = idm_acceleration(
            speed,
            cruise,
            gap,
            leader_speed,
            self.comfort_acceleration,
            self.comfort_deceleration,
            self.jam_distance,
            self.time_headway,
        )
        return acceleration, self.steering()


DRIVERS = {"expert": RuleBasedExpert, "never-yield": LaneFollower}
"""The scripted drivers by name (``python -m sb3_usdc.evaluate --policy NAME``, demonstrations): ``env -> driver``."""
