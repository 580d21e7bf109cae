"""Scripted drivers for the intersection: a rule-based expert (a baseline row, a test oracle, a source of
demonstrations) and a plain lane follower (the environment's yardstick drivers).

Both are bound to an environment and expose SB3's ``predict(obs, state=None, episode_start=None,
deterministic=True)``, so they run wherever a model does (``python -m sb3_usdc.evaluate --policy expert``). They read
what a real car's perception and map give: their own state and route, the road geometry and priorities, and the
other vehicles' positions, velocities, headings, the lanes they are on (which tell the manoeuvres they may make) and,
tracked from one control step to the next, their yaw rates (``perception.py``). They never read another vehicle's route
or internal IDM state.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.junction import RoutePath
from sb3_usdc.envs.perception import YawTracker, clears_path, route_candidates
from sb3_usdc.envs.road import BOX_HALF_SIZE
from sb3_usdc.envs.traffic import (
    CIRCLE_OFFSETS,
    MERGE_HEADWAY,
    STOP_BRAKING,
    STOP_LINE_GAP,
    foe_occupancy,
    has_right_of_way,
    idm_acceleration,
    is_committed,
    path_obstacles,
    predicted_circles,
    zone_conflict,
)
from sb3_usdc.geometry import to_normalized, travel_time

HELD_SPEED = 1.0
"""A foe slower than this at its stop line that must give way to a third vehicle is expected to stay (m/s)."""
CROSSING_GAIN = 4.0
"""While crossing, the ego tracks ``crossing_speed`` at full acceleration, or this gain times the speed error when
that is less (1/s)."""
TIMING_SPEED = 1.0
"""The ego times its arrival at the waiting point only when faster than this (m/s)."""
WAITING_SPEED = 2.5
"""A foe slower than this (m/s) ..."""
WAITING_DISTANCE = 7.0
"""... whose front is within this distance of its stop point, and that can still stop, waits at its stop line and gives
way to an ego already inside the box (m): the traffic's rule (``traffic.UNEXPECTED_SPEED``, 3 m/s) with a margin; so
close to the line the IDM cannot take it past 3 m/s before it stops."""


class ScriptedDriver:
    """
    Base of the scripted drivers: pure-pursuit steering along the ego's route and the mapping of a physical
    ``[a_lon (m/s^2), delta_f (rad)]`` command to the environment's normalised action.

    :param env: the intersection environment (wrappers such as the safety filter are fine)
    :param lookahead_time: pure-pursuit look-ahead per unit speed (s); the look-ahead distance is
        ``clip(lookahead_time * v, 4, 12)`` m from the rear axle
    :param lateral_offset: the line it follows, shifted this far sideways from the route's centre line (m, positive to
        the left)
    """

    def __init__(self, env: gym.Env, lookahead_time: float = 0.8, lateral_offset: float = 0.0) -> None:
        if not np.isfinite(lateral_offset):
            raise ValueError(f"lateral_offset must be a finite number of metres, got {lateral_offset!r}")
        self.env = env
        self.lookahead_time = lookahead_time
        self.lateral_offset = float(lateral_offset)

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
        """Pure pursuit ``delta = atan(2 L sin(alpha) / l_d)`` on the route point ``l_d`` ahead of the rear axle, shifted
        by ``lateral_offset`` (rad)."""
        ego = self.base.vehicle
        rear = ego.rear_axle
        lookahead = float(np.clip(self.lookahead_time * ego.speed, 4.0, 12.0))
        arc = self.path.project(rear[None])[0][0]
        target = self.path.point_at(np.array([arc + lookahead]))[0]
        if self.lateral_offset:
            tangent = self.path.tangent_at(np.array([arc + lookahead]))[0]
            target = target + self.lateral_offset * np.array([-tangent[1], tangent[0]])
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
    :param lateral_offset: the line it follows, shifted this far sideways from the lane's centre line (m, positive to
        the left)
    """

    STOP_PLACES = ("line", "box", "exit")

    def __init__(
        self,
        env: gym.Env,
        speed: float = 8.0,
        stop_at: str | float | None = None,
        gain: float = 1.5,
        lateral_offset: float = 0.0,
    ) -> None:
        super().__init__(env, lateral_offset=lateral_offset)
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
    Rule-based expert: pure pursuit along the route, the IDM towards whatever is in its way, and gap acceptance at a
    waiting point just before the first conflict zone of its route.

    * **In the way**: every vehicle with a circle on the ego's path ahead, and vehicles inside the box at their
      constant-velocity positions up to 1.5 s ahead (``traffic.path_obstacles``), except a car that crosses the path
      and will have left it before the ego gets there (``perception.clears_path``: nobody brakes for a car crossing in
      front that will be gone; braking for it inside the box delayed the crossing into the next stream).
    * **Creeping to the conflict point**: it waits with its front ``wait_clearance`` before the first conflict zone of
      its route (:meth:`wait_front`; left turn 2.5 m past the stop line, 1.7 m between its body and a car on the
      nearest route), inside the box: its own crossing is shorter, and cars waiting at their stop line give way to a
      car in the box.
    * **Gap choice** (:meth:`plan`): until it is past the waiting point it looks for the earliest crossing that keeps
      ``yield_margin`` clear of the occupancy of every conflict zone by every foe with the right of way
      (``traffic.foe_occupancy``: a foe arrives as early as the traffic assumes and leaves at no more than its own
      speed, or 6 m/s when slower; an IDM car keeps its speed, it does not speed up to the limit to leave the zone).
      Crossings: full throttle from now, or, while it is still rolling towards the waiting point, braking to it at a
      constant rate so that it arrives there within ``timing_horizon`` and crosses from there without stopping (it
      times its arrival so that a stream passes first). None keeps clear: it stops at the waiting point and waits;
      unable to stop before it any more, it goes.
    * **Who has the right of way and may come**: a vehicle's possible routes come from its lane (an incoming lane
      allows its turns) and, inside the box, from its position, heading and tracked yaw rate
      (``perception.route_candidates``); the right of way from road priorities (``traffic.has_right_of_way``), and
      anyone committed has it. Expected to stay are a foe waiting at its stop line that must give way to a third
      vehicle (road rules), and, once the ego is inside the box, a foe waiting at its stop line (slower than
      :data:`WAITING_SPEED`, within :data:`WAITING_DISTANCE` of it) and anyone queued behind it on its lane: nobody
      pulls out in front of a car that is crossing (the traffic's rule, ``traffic.UNEXPECTED_SPEED``).
    * **Committed** (past the waiting point): full throttle up to ``crossing_speed`` until its rear has left the
      box, then the cruise speed; it only brakes for a vehicle physically in its way.

    It reads nothing a car's perception would not give: positions, velocities, headings, lanes and (from one step to
    the next) yaw rates of the vehicles within ``perception_distance``; never their routes, target speeds or decisions.

    :param env: the intersection environment (wrappers such as the safety filter are fine)
    :param speed: cruise speed (m/s); None takes the environment's ``reference_speed``
    :param jam_distance: IDM standstill gap (m)
    :param time_headway: IDM time headway (s)
    :param comfort_acceleration: IDM acceleration ``a`` (m/s^2), also its full throttle while crossing
    :param comfort_deceleration: IDM comfortable deceleration ``b`` (m/s^2)
    :param perception_distance: vehicles beyond this distance are ignored (m)
    :param yield_margin: time margin between the ego's and a foe's occupancy of a conflict zone (s)
    :param crossing_acceleration: acceleration the gap choice assumes for the ego's own crossing (m/s^2; a little
        below ``comfort_acceleration``, whose speed tracking fades near ``crossing_speed``: :data:`CROSSING_GAIN`)
    :param crossing_speed: cruise speed until the ego's rear has left the box (m/s)
    :param wait_clearance: the ego waits with its front this far before the first conflict zone of its route (m);
        None: at its stop line
    :param timing_steps: number of braking rates (from none to stopping exactly at the waiting point) among which a
        rolling ego chooses its arrival
    :param timing_horizon: a timed arrival at the waiting point is at most this far ahead (s; later, foes not seen
        yet may come)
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
        crossing_acceleration: float = 2.95,
        crossing_speed: float = 10.0,
        wait_clearance: float | None = 0.5,
        timing_steps: int = 6,
        timing_horizon: float = 3.0,
    ) -> None:
        super().__init__(env)
        self.speed = speed
        self.jam_distance, self.time_headway = jam_distance, time_headway
        self.comfort_acceleration, self.comfort_deceleration = comfort_acceleration, comfort_deceleration
        self.perception_distance = perception_distance
        self.yield_margin = yield_margin
        self.crossing_acceleration = crossing_acceleration
        self.crossing_speed = crossing_speed
        self.wait_clearance = wait_clearance
        self.timing_steps, self.timing_horizon = timing_steps, timing_horizon
        self.yielding = False
        self.tracker = YawTracker()

    def _others(self) -> list:
        ego = self.base.vehicle
        return [
            v
            for v in self.base.road.vehicles
            if v is not ego and np.linalg.norm(v.position - ego.position) < self.perception_distance
        ]

    def wait_front(self) -> float:
        """
        Arc length where the ego's front waits for a gap (m): ``wait_clearance`` before the first conflict zone of its
        route (the map's zones), never before its stop point; the stop point with ``wait_clearance=None``.
        """
        path = self.path
        stop = path.box_entry - STOP_LINE_GAP
        if self.wait_clearance is None:
            return stop
        return max(self.base.junction.first_conflict(path.route) - self.wait_clearance, stop)

    def possible_routes(self, others: list) -> list[list[tuple[RoutePath, float]]]:
        """
        The routes each vehicle may be driving, as its lane and (inside the box) its position, heading and tracked yaw
        rate tell (``perception.route_candidates``), with its arc length along each.

        :return: per vehicle, its candidate routes and the arc length of its centre on them
        """
        return route_candidates(self.base.junction, others, self.tracker.rates, self.tracker.interval)

    def conflicts(self, arc: float, speed: float, others: list) -> list[tuple[float, float, float, float, bool]]:
        """
        The occupancies of the conflict zones with the ego's route by foes with the right of way that may use them
        (``traffic.foe_occupancy``), less those expected to stay at their stop line.

        :return: per foe and possible route, ``(enter, leave, first, last, merge)`` (zone arcs on the ego's route, the
            foe's times there, whether the routes merge)
        """
        path, junction = self.path, self.base.junction
        in_box = arc + self.base.vehicle.LENGTH / 2 >= path.box_entry
        candidates = self.possible_routes(others)
        queued = self._queued(others, candidates) if in_box else [False] * len(others)
        found = []
        for k, vehicle in enumerate(others):
            if queued[k]:
                continue  # behind a car that waits at its stop line for the ego in the box: it cannot pass it
            foe_speed = max(float(vehicle.speed), 0.0)
            for foe_path, foe_arc in candidates[k]:
                occupancy = foe_occupancy(junction, path, foe_path, foe_arc, foe_speed)
                if occupancy is None:
                    continue
                committed = is_committed(foe_path, foe_arc, foe_speed)
                if not (committed or has_right_of_way(path, arc, speed, foe_path, foe_arc, foe_speed)):
                    continue
                if not committed and in_box and self._is_waiting(foe_path, foe_arc, foe_speed):
                    continue  # it waits at its stop line and gives way to the ego in the box
                if not committed and foe_speed < HELD_SPEED and self._is_held(k, foe_path, foe_arc, others, candidates):
                    continue  # it waits at its stop line for someone else, and will not pull out in front of the ego
                found.append(occupancy)
        return found

    def plan(self, arc: float, speed: float, others: list, cruise: float) -> float | None:
        """
        The earliest crossing that keeps ``yield_margin`` clear of every foe's occupancy (:meth:`conflicts`): either
        at ``crossing_acceleration`` from now (returns +inf), or braking at a constant rate to the waiting point and
        crossing at ``crossing_acceleration`` from there, rolling (returns minus that rate: the ego times its arrival
        so that a foe passes first); None where no crossing of these keeps clear (the ego stops at the waiting point).

        :param cruise: the ego's top speed while it crosses (m/s)
        """
        half, length = self.base.vehicle.LENGTH / 2, self.base.vehicle.LENGTH
        front, wait = arc + half, self.wait_front()
        # Crossings: accelerate from now (rate -a), or brake at rate d to the waiting point, then accelerate
        rates, starts, times, speeds = [-np.inf], [front], [0.0], [speed]
        reach = wait - front
        if reach > 0.05 and speed > TIMING_SPEED:
            for d in np.linspace(0.0, min(speed**2 / (2.0 * reach), self.comfort_deceleration), self.timing_steps):
                arrival = np.sqrt(max(speed**2 - 2.0 * d * reach, 0.0))
                time = reach / speed if d == 0.0 else (speed - arrival) / d
                if time <= self.timing_horizon:  # later, foes not seen yet may come
                    rates.append(d)
                    starts.append(wait)
                    times.append(time)
                    speeds.append(arrival)
        starts, times, speeds = np.array(starts), np.array(times), np.array(speeds)
        clear = np.ones(len(rates), dtype=bool)
        accel, margin = self.crossing_acceleration, self.yield_margin
        for enter, leave, first, last, merge in self.conflicts(arc, speed, others):
            if arc - half > leave:
                continue  # the ego has left the zone
            own_first = times + travel_time(enter - starts, speeds, accel, cruise)
            own_last = times + travel_time(leave - starts + length, speeds, accel, cruise)
            if merge:
                clear &= (last + margin < own_first) | (first > own_last + MERGE_HEADWAY)
            else:
                clear &= (own_first >= last + margin) | (first >= own_last + margin)
            if not clear.any():
                return None
        best = int(np.argmax(clear))
        return np.inf if best == 0 else -float(rates[best])

    def _queued(self, others: list, candidates: list[list[tuple[RoutePath, float]]]) -> list[bool]:
        """Per vehicle, whether it is on an incoming lane behind a vehicle that waits at its stop line (``_is_waiting``)."""
        incoming = self.base.junction.incoming
        heads: dict = {}  # incoming lane -> arc of the waiting vehicle nearest to the box
        for vehicle, routes in zip(others, candidates, strict=True):
            if vehicle.lane_index in incoming and routes:
                foe_path, foe_arc = routes[0]
                foe_speed = max(float(vehicle.speed), 0.0)
                if not is_committed(foe_path, foe_arc, foe_speed) and self._is_waiting(foe_path, foe_arc, foe_speed):
                    heads[vehicle.lane_index] = max(heads.get(vehicle.lane_index, -np.inf), foe_arc)
        return [
            bool(routes) and vehicle.lane_index in heads and routes[0][1] < heads[vehicle.lane_index] - 0.1
            for vehicle, routes in zip(others, candidates, strict=True)
        ]

    @staticmethod
    def _is_waiting(foe_path: RoutePath, foe_arc: float, foe_speed: float) -> bool:
        """Whether a foe that is not committed waits at its stop line (:data:`WAITING_SPEED`, :data:`WAITING_DISTANCE`)."""
        to_line = foe_path.box_entry - STOP_LINE_GAP - (foe_arc + Vehicle.LENGTH / 2)
        return foe_speed < WAITING_SPEED and to_line <= WAITING_DISTANCE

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
        """
        IDM acceleration towards the nearest obstacle or, while yielding, the waiting point; while timing its arrival
        the planned braking; while crossing full throttle; pure-pursuit steering.
        """
        ego, path = self.base.vehicle, self.path
        if self.base.time == 0:
            self.yielding = False  # a new episode
        speed = float(ego.speed)
        cruise = self.speed if self.speed is not None else float(self.base.config["reference_speed"])
        arc = self.ego_arc()
        others = self._others()
        self.tracker.update(float(self.base.time), others)
        crossing = arc - ego.LENGTH / 2 < path.box_exit
        if crossing:
            cruise = max(cruise, self.crossing_speed)  # cross the box briskly, then settle to the cruise speed
        to_wait = self.wait_front() - (arc + ego.LENGTH / 2)
        past = to_wait <= 0.0 and not (self.yielding and to_wait > -0.5)  # committed: past the waiting point
        gap, leader_speed = np.inf, 0.0
        if others:
            centres = np.array([v.position for v in others])
            directions = np.array([v.direction for v in others])
            velocities = np.array([v.velocity for v in others])
            circles = centres[:, None, :] + CIRCLE_OFFSETS[None, :, None] * directions[:, None, :]
            # Before the box, vehicles crossing it are anticipated at constant velocity; once committed, only what is
            # physically in the way counts (braking inside the box for a predicted crossing would stop the ego there)
            in_box = np.all(np.abs(centres) <= BOX_HALF_SIZE, axis=1) & (not past)
            future = predicted_circles(circles[in_box], velocities[in_box])
            arcs, offsets, tangents = path.project(np.concatenate([circles.reshape(-1, 2), future.reshape(-1, 2)]))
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
            clearing = clears_path(
                gaps,
                arc,
                speed,
                self.comfort_acceleration,
                cruise,
                self.comfort_deceleration,
                arcs[: 3 * n],
                offsets[: 3 * n],
                tangents[: 3 * n],
                velocities,
            )
            gaps = np.where(clearing, np.inf, gaps)  # a car crossing in front that will be gone: no braking for it
            k = int(np.argmin(gaps))
            gap, leader_speed = float(gaps[k]), float(speeds[k])
        timing = np.inf
        if not past:
            planned = self.plan(arc, speed, others, cruise)
            can_stop = self.yielding or speed**2 / (2 * STOP_BRAKING) <= to_wait
            if planned is not None:
                timing = planned
            elif can_stop:
                timing = -np.inf  # no crossing keeps clear: stop at the waiting point
        # (no crossing keeps clear and it cannot stop before the waiting point any more: it goes, committed)
        self.yielding = timing == -np.inf
        if self.yielding and max(to_wait, 0.0) + self.jam_distance < gap:
            gap, leader_speed = max(to_wait, 0.0) + self.jam_distance, 0.0  # stop at the waiting point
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
        if np.isfinite(timing):
            acceleration = min(acceleration, timing)  # brake to the waiting point and arrive there as planned
        elif crossing and not self.yielding:
            # full acceleration up to the crossing speed (the IDM's free term fades long before it), its braking kept
            free = min(self.comfort_acceleration, CROSSING_GAIN * (cruise - speed))
            acceleration += free - self.comfort_acceleration * (1.0 - (speed / cruise) ** 4)
        return acceleration, self.steering()


DRIVERS = {"expert": RuleBasedExpert, "never-yield": LaneFollower}
"""The scripted drivers by name (``python -m sb3_usdc.evaluate --policy NAME``, demonstrations): ``env -> driver``."""
