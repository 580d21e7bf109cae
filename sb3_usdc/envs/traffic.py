"""Junction traffic model: IDM along the route, with right-of-way gap acceptance and vehicles that never drive into
the space another vehicle occupies (the paper's "improved IDM", made explicit; ``docs/environment.md``, "Traffic").

Per simulation frame, :class:`JunctionTraffic` (owned by the road) computes for every surrounding vehicle the
nearest thing ahead of it on its own route:

* **Path obstacles**: any vehicle (the ego included, stopped or moving, anywhere) one of whose three circles lies on
  the vehicle's path ahead (centre-line distance below :data:`PATH_HALF_WIDTH`; for the ego's circles, optionally
  plus ``turn_margin`` inside the box of a turning route, where the vehicle itself strays from the centre line), with
  its speed along the path; and,
  for vehicles already inside the box, the same test on their circles predicted at constant velocity for
  :data:`PREDICTION_TIMES` ("about to occupy"), as stopped obstacles. When two vehicles block each other, the one that
  would reach the other later yields.
* **Right of way**: a vehicle that has not entered the box and can still stop before it stops at its stop line while
  a foe with the right of way (higher priority of its box lane, equal priority and earlier, or a surrounding vehicle
  already committed) would occupy their conflict zone (``junction.JunctionMap``) within :data:`YIELD_MARGIN` of its
  own occupancy, estimated with :func:`~sb3_usdc.geometry.travel_time` (:func:`zone_conflict`). Once in the box (or unable to
  stop) it is committed and keeps going.
* **The ego** is an obstacle and a foe, never commanded: it is predicted in the box and treated as committed only
  while slow (:data:`UNEXPECTED_SPEED`), and drivers brake for it only :data:`REACTION_TIME` after it appears in
  their way, so an ego that forces its way without the right of way is not given way.

:class:`JunctionIDMVehicle` follows its route with highway-env's lane-keeping controller and the IDM with that
leader (gap from its front bumper), never reverses, and changes no lanes (its route fixes them).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from sb3_usdc.envs.junction import JunctionMap, RoutePath
from sb3_usdc.envs.road import SPEED_LIMIT
from sb3_usdc.envs.vehicles import IntersectionIDMVehicle
from sb3_usdc.geometry import travel_time

CIRCLE_OFFSETS = np.array([-1.0, 0.0, 1.0]) * Vehicle.LENGTH / 3
"""Three equal circles covering a 5 m x 2 m vehicle (the smallest such), offsets from its centre along the heading (m)."""
CIRCLE_RADIUS = float(np.hypot(Vehicle.LENGTH / 6, Vehicle.WIDTH / 2))
"""Their radius (m)."""
PATH_HALF_WIDTH = Vehicle.WIDTH / 2 + CIRCLE_RADIUS + 0.2
"""A circle centre closer than this to a vehicle's path is on its path (m): half its width, the radius, 0.2 m."""
PREDICTION_TIMES = (0.5, 1.0, 1.5)
"""Prediction times of vehicles in the box for the "about to occupy" test (s)."""
REACTION_TIME = 1.0
"""Time a surrounding vehicle needs to react to the ego appearing in its way (s): a driver's perception-reaction time."""
UNEXPECTED_SPEED = 3.0
"""The ego is predicted in the box ("about to occupy") only below this speed, and is a committed foe only for
vehicles slower than this at their stop line (m/s)."""
STOP_BRAKING = 5.0
"""Deceleration with which a vehicle must be able to stop before its stop line to still yield (m/s^2)."""
STOP_LINE_GAP = 0.5
"""Yielding vehicles stop this far before the stop line (m)."""
YIELD_MARGIN = 1.0
"""Time margin between the occupancies of a conflict zone by a yielding vehicle and a foe (s)."""
YIELD_LOOKAHEAD = 35.0
"""Vehicles further than this from their stop line make no right-of-way decision yet (m)."""
MERGE_HEADWAY = 1.5
"""Where two routes merge into one exit lane, the second must reach the box exit this long after the first has left
it (s): the time headway of the IDM."""
FOE_HORIZON = 8.0
"""Foes that would reach the conflict zone later than this are ignored (s)."""
SLOW_ACCELERATION = 2.0
"""Acceleration assumed for a yielding vehicle's own crossing and a foe's departure (m/s^2; slow: long occupancy)."""
FAST_ACCELERATION = 4.0
"""Acceleration assumed for the arrival of a slow foe (m/s^2; fast: early arrival)."""
FOE_CRUISE_SPEED = 6.0
"""A foe is assumed to speed up to this speed (the lowest IDM target speed) when slower, and to keep its speed when
faster (m/s)."""


def idm_acceleration(
    speed: float,
    target_speed: float,
    gap: float,
    leader_speed: float,
    acceleration: float,
    deceleration: float,
    jam_distance: float,
    time_headway: float,
    delta: float = 4.0,
) -> float:
    """
    The Intelligent Driver Model with a gap measured from the front bumper (``gap = inf``: free road).

    ``a (1 - (v / v0)^delta) - a (s* / s)^2`` with ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b))``.

    :param speed: own speed ``v`` (m/s)
    :param target_speed: desired speed ``v0`` (m/s; zero or less means: stop)
    :param gap: gap ``s`` to the leader (m)
    :param leader_speed: the leader's speed along the path (m/s)
    :param acceleration: maximum acceleration ``a`` (m/s^2)
    :param deceleration: comfortable deceleration ``b`` (m/s^2, > 0)
    :param jam_distance: standstill gap ``s0`` (m)
    :param time_headway: time headway ``T`` (s)
    :param delta: acceleration exponent
    :return: the acceleration (m/s^2), not clipped
    """
    free = 1.0 - (speed / max(target_speed, 1e-3)) ** delta
    if not np.isfinite(gap):
        return acceleration * free
    desired = (
        jam_distance + speed * time_headway + speed * (speed - leader_speed) / (2.0 * np.sqrt(acceleration * deceleration))
    )
    return acceleration * free - acceleration * (max(desired, 0.0) / max(gap, 0.05)) ** 2


def predicted_circles(circles: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """
    Circle centres at constant velocity after each of :data:`PREDICTION_TIMES`.

    :param circles: circle centres, shape (n, 3, 2)
    :param velocities: velocities over ground, shape (n, 2)
    :return: predicted centres, shape (len(PREDICTION_TIMES), n, 3, 2)
    """
    times = np.array(PREDICTION_TIMES)[:, None, None, None]
    return circles[None] + times * velocities[None, :, None, :]


def path_obstacles(
    path: RoutePath,
    arc: float,
    circle_arcs: np.ndarray,
    circle_laterals: np.ndarray,
    velocities: np.ndarray,
    predicted: np.ndarray,
    predicted_arcs: np.ndarray,
    predicted_laterals: np.ndarray,
    widened: np.ndarray | None = None,
    turn_margin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """
    What of each vehicle lies ahead on a path: the gap to it and its speed along the path.

    A vehicle is in the way when one of its circles has its centre within :data:`PATH_HALF_WIDTH` of the path ahead
    of ``arc`` (plus ``turn_margin`` inside the box of a turning path for the vehicles flagged in ``widened``);
    vehicles flagged in ``predicted`` that are not in the way now are also tested at their constant-velocity
    positions (:func:`predicted_circles`) and count as stopped obstacles there ("about to occupy").

    :param path: the path
    :param arc: arc length of the centre of the vehicle that drives along ``path`` (m)
    :param circle_arcs: arc lengths of the other vehicles' circle centres projected on ``path``, shape (n, 3)
    :param circle_laterals: their distances from the path, shape (n, 3)
    :param velocities: the vehicles' velocities over ground, shape (n, 2)
    :param predicted: which vehicles were predicted, shape (n,)
    :param predicted_arcs: projections of the predicted circles of those vehicles, shape (T, predicted.sum(), 3)
    :param predicted_laterals: their distances from the path, same shape
    :param widened: which vehicles are tested against the path widened by ``turn_margin`` inside the box of a turning
        path (the ego: the driver of ``path`` strays from it in a turn), shape (n,); None: none
    :param turn_margin: that widening (m; :data:`~sb3_usdc.envs.junction.TURN_TRACKING_MARGIN` covers the measured
        straying; 0: none)
    :return: gaps from the front bumper (m; inf where not in the way) and speeds along the path (m/s, >= 0), shapes (n,)
    """
    front = arc + Vehicle.LENGTH / 2
    gaps, speeds = np.full(len(circle_arcs), np.inf), np.zeros(len(circle_arcs))
    widen = turn_margin > 0.0 and widened is not None and widened.any() and path.turning
    half_width = np.full(circle_arcs.shape, PATH_HALF_WIDTH) if widen else PATH_HALF_WIDTH
    if widen:
        half_width[widened] += turn_margin * path.in_turn(circle_arcs[widened])
    on_path = (circle_laterals < half_width) & (circle_arcs > arc)
    hit = on_path.any(axis=1)
    if hit.any():
        first = np.where(on_path, circle_arcs, np.inf).min(axis=1)[hit]
        gaps[hit] = first - CIRCLE_RADIUS - front
        speeds[hit] = np.maximum(np.einsum("kj,kj->k", velocities[hit], path.tangent_at(first)), 0.0)
    if predicted_arcs.size:
        future_width = np.full(predicted_arcs.shape, PATH_HALF_WIDTH) if widen else PATH_HALF_WIDTH
        if widen:
            flagged = widened[predicted]
            future_width[:, flagged] += turn_margin * path.in_turn(predicted_arcs[:, flagged])
        on_future = (predicted_laterals < future_width) & (predicted_arcs > arc)
        future_gaps = np.where(on_future, predicted_arcs - CIRCLE_RADIUS - front, np.inf).min(axis=(0, 2))
        rows = np.flatnonzero(predicted)
        free = ~hit[rows]
        gaps[rows[free]] = future_gaps[free]
    return gaps, speeds


def is_committed(path: RoutePath, arc: float, speed: float) -> bool:
    """Whether a vehicle at ``arc`` (its centre) is in the box or too fast to stop before it (:data:`STOP_BRAKING`)."""
    front = arc + Vehicle.LENGTH / 2
    return front >= path.box_entry or speed**2 / (2 * STOP_BRAKING) > path.box_entry - front


def has_right_of_way(path: RoutePath, arc: float, speed: float, foe_path: RoutePath, foe_arc: float, foe_speed: float) -> bool:
    """
    Whether a foe that is not committed has the right of way: a higher priority of its box lane, or an equal priority
    and an earlier arrival at its stop line (at the current speeds, at least 1 m/s). Exact ties go to the foe.
    """
    if foe_path.priority != path.priority:
        return foe_path.priority > path.priority
    own_eta = (path.box_entry - arc) / max(speed, 1.0)
    foe_eta = (foe_path.box_entry - foe_arc) / max(foe_speed, 1.0)
    return foe_eta <= own_eta


def zone_conflict(
    junction: JunctionMap,
    path: RoutePath,
    arc: float,
    speed: float,
    foe_path: RoutePath,
    foe_arc: float,
    foe_speed: float,
    acceleration: float = SLOW_ACCELERATION,
    margin: float = YIELD_MARGIN,
    max_speed: float = SPEED_LIMIT,
) -> bool:
    """
    Whether a vehicle entering now and a foe would occupy their conflict zone within ``margin`` of each other, or,
    where the two routes merge into one exit lane, reach the box exit less than :data:`MERGE_HEADWAY` apart (the
    one behind then follows).

    The vehicle's own crossing assumes ``acceleration`` up to ``max_speed``, the foe's arrival
    :data:`FAST_ACCELERATION` up to :data:`FOE_CRUISE_SPEED` and its departure :data:`SLOW_ACCELERATION` (the widest
    foe window); foes more than :data:`FOE_HORIZON` away are ignored.

    :param acceleration: the vehicle's own acceleration while it crosses (m/s^2)
    :param margin: time margin between the two occupancies (s)
    :param max_speed: the vehicle's own top speed while it crosses (m/s)
    """
    zone = junction.zone(path.route, foe_path.route)
    if zone is None:
        return False
    foe_zone = junction.zone(foe_path.route, path.route)
    half = Vehicle.LENGTH / 2
    if path.route[-1] == foe_path.route[-1]:  # a merge: order at the box exit, the follower a headway behind
        if arc - half > path.box_exit or foe_arc - half > foe_path.box_exit:
            return False
        own_at = travel_time(path.box_exit - arc - half, speed, acceleration, max_speed)
        own_clear = travel_time(path.box_exit - arc + half, speed, acceleration, max_speed)
        foe_at = travel_time(foe_path.box_exit - foe_arc - half, foe_speed, FAST_ACCELERATION, FOE_CRUISE_SPEED)
        foe_clear = travel_time(foe_path.box_exit - foe_arc + half, foe_speed, SLOW_ACCELERATION, SPEED_LIMIT)
        return bool(not (foe_clear + margin < own_at or foe_at > own_clear + MERGE_HEADWAY) and foe_at <= FOE_HORIZON)
    if foe_arc - half > foe_zone[1] or arc - half > zone[1]:
        return False  # one of them has left the zone
    foe_in = travel_time(foe_zone[0] - foe_arc - half, foe_speed, FAST_ACCELERATION, FOE_CRUISE_SPEED)
    if foe_in > FOE_HORIZON:
        return False
    foe_out = travel_time(foe_zone[1] - foe_arc + half, foe_speed, SLOW_ACCELERATION, SPEED_LIMIT)
    own_in = travel_time(zone[0] - arc - half, speed, acceleration, max_speed)
    own_out = travel_time(zone[1] - arc + half, speed, acceleration, max_speed)
    return bool(own_in < foe_out + margin and foe_in < own_out + margin)


def foe_occupancy(
    junction: JunctionMap,
    path: RoutePath,
    foe_path: RoutePath,
    foe_arc: float,
    foe_speed: float,
) -> tuple[float, float, float, float, bool] | None:
    """
    When a foe occupies its conflict zone with ``path``, for a driver that plans its own crossing of ``path``
    (``drivers.RuleBasedExpert``): the foe's arrival as in :func:`zone_conflict` (:data:`FAST_ACCELERATION` up to
    :data:`FOE_CRUISE_SPEED`), its departure at :data:`SLOW_ACCELERATION` up to :data:`FOE_CRUISE_SPEED` when slower
    and at its own speed when faster (its latest plausible departure: an IDM vehicle keeps its target speed; the
    traffic's own estimate lets it speed up to the limit).

    :return: ``(enter, leave, first, last, merge)``: the zone's arcs on ``path`` (for a merge both the box exit, where
        the one behind follows :data:`MERGE_HEADWAY` later), the foe's first and last times there (s), whether the
        routes merge; None where they do not conflict, the foe has left the zone or arrives after :data:`FOE_HORIZON`
    """
    zone = junction.zone(path.route, foe_path.route)
    if zone is None:
        return None
    half = Vehicle.LENGTH / 2
    top = max(foe_speed, FOE_CRUISE_SPEED)
    if path.route[-1] == foe_path.route[-1]:
        enter = leave = foe_path.box_exit
        merge, (start, end) = True, (path.box_exit, path.box_exit)
    else:
        (enter, leave), merge, (start, end) = junction.zone(foe_path.route, path.route), False, zone
    if foe_arc - half > leave:
        return None
    first = float(travel_time(enter - foe_arc - half, foe_speed, FAST_ACCELERATION, FOE_CRUISE_SPEED))
    if first > FOE_HORIZON:
        return None
    return start, end, first, float(travel_time(leave - foe_arc + half, foe_speed, SLOW_ACCELERATION, top)), merge


class JunctionTraffic:
    """
    Leaders and right-of-way decisions of the surrounding vehicles, recomputed once per simulation frame.

    Every vehicle that takes part carries ``route_key`` (its full route, a key of ``junction.paths``); vehicles whose
    class sets ``follows_junction_traffic`` are commanded, the others (the ego) are obstacles and foes only.

    :param junction: the junction map of the road network
    :param frame_duration: duration of one simulation frame, between two :meth:`update` calls (s)
    :param reaction_time: how long the ego must have been in a vehicle's way before that vehicle reacts (s)
    :param turn_margin: widening of a turning route's path test for the ego's circles inside the box (m, >= 0; config
        ``turn_tracking_margin``)
    """

    def __init__(
        self, junction: JunctionMap, frame_duration: float, reaction_time: float = REACTION_TIME, turn_margin: float = 0.0
    ) -> None:
        self.junction = junction
        self.turn_margin = turn_margin
        self.frame_duration = frame_duration
        self.reaction_time = reaction_time
        self._leaders: dict[int, tuple[float, float]] = {}
        self._yielding: set[int] = set()
        self._ego_seen: dict[int, float] = {}  # vehicle -> how long the ego has been in its way (s)

    def leader(self, vehicle: Vehicle) -> tuple[float, float] | None:
        """
        The nearest obstacle on ``vehicle``'s path found by the last :meth:`update`.

        :return: (gap from the front bumper (m), obstacle speed along the path (m/s)), or None when the way is free
        """
        return self._leaders.get(id(vehicle))

    def is_yielding(self, vehicle: Vehicle) -> bool:
        """Whether ``vehicle`` was stopping for a foe at its stop line at the last :meth:`update`."""
        return id(vehicle) in self._yielding

    def update(self, vehicles: list[Vehicle]) -> None:
        """
        Recompute the leader of every commanded vehicle (positions are frozen while vehicles act).

        :param vehicles: all vehicles on the road
        """
        members = [v for v in vehicles if getattr(v, "route_key", None) in self.junction.paths]
        paths = [self.junction.paths[v.route_key] for v in members]
        rows = [self.junction.index[v.route_key] for v in members]
        n = len(members)
        centres = np.array([v.position for v in members]).reshape(n, 2)
        directions = np.array([v.direction for v in members]).reshape(n, 2)
        velocities = np.array([v.velocity for v in members]).reshape(n, 2)
        speeds = np.array([max(v.speed, 0.0) for v in members])
        circles = centres[:, None, :] + CIRCLE_OFFSETS[None, :, None] * directions[:, None, :]
        circle_arcs, circle_laterals = self.junction.project_all(circles.reshape(-1, 2))  # (routes, 3 n)
        arcs = circle_arcs[rows, 3 * np.arange(n) + 1]  # the middle circle is the centre
        in_box = np.array(
            [arc + Vehicle.LENGTH / 2 >= p.box_entry and arc <= p.box_exit for arc, p in zip(arcs, paths, strict=True)]
        )
        commanded = [i for i, v in enumerate(members) if getattr(v, "follows_junction_traffic", False)]
        # Committed foes: surrounding vehicles in the box or unable to stop before it; the ego once it is in the box,
        # but only for vehicles that are slow at their stop line (nobody pulls out in front of a car that is crossing,
        # while moving traffic with the right of way does not give way to an ego that enters without it; it still
        # never drives into the ego, through the path obstacles above)
        is_commanded = np.isin(np.arange(n), commanded)
        committed = np.array(
            [
                is_committed(p, arc, speed) if is_commanded[i] else arc + Vehicle.LENGTH / 2 >= p.box_entry
                for i, (p, arc, speed) in enumerate(zip(paths, arcs, speeds, strict=True))
            ],
            dtype=bool,
        )
        # "About to occupy": surrounding vehicles in the box, and the ego there while it is slow (a crawling or stopping
        # car visibly takes the space; one that enters fast without the right of way is not anticipated)
        predicted = in_box & (is_commanded | (speeds < UNEXPECTED_SPEED))
        future = predicted_circles(circles[predicted], velocities[predicted])
        future_arcs, future_laterals = self.junction.project_all(future.reshape(-1, 2))
        shape = future.shape[:-1]
        gaps = np.full((n, n), np.inf)
        lead_speeds = np.zeros((n, n))
        for i in commanded:
            row = rows[i]
            gaps[i], lead_speeds[i] = path_obstacles(
                paths[i],
                arcs[i],
                circle_arcs[row].reshape(n, 3),
                circle_laterals[row].reshape(n, 3),
                velocities,
                predicted,
                future_arcs[row].reshape(shape),
                future_laterals[row].reshape(shape),
                widened=~is_commanded,
                turn_margin=self.turn_margin,
            )
            gaps[i, i] = np.inf
        # Reaction time to the ego: drivers respond to one another at once (the junction model coordinates them), to an
        # ego that appears in their way only after reaction_time (a stopped or waiting ego is seen long before)
        ego_seen = {}
        for i in commanded:
            for j in np.flatnonzero(~is_commanded & np.isfinite(gaps[i])):
                key = id(members[i])
                ego_seen[key] = self._ego_seen.get(key, -self.frame_duration) + self.frame_duration
                if ego_seen[key] < self.reaction_time - 1e-9:
                    gaps[i, j] = np.inf
        self._ego_seen = ego_seen
        # Mutual blocking: the vehicle that would reach the other later yields
        times = np.maximum(gaps, 0.0) / np.maximum(speeds, 1.0)[:, None]
        mutual = np.isfinite(gaps) & np.isfinite(gaps.T)
        index = np.arange(n)
        later = (times > times.T) | ((times == times.T) & (index[:, None] > index[None, :]))
        gaps = np.where(mutual & ~later, np.inf, gaps)

        leaders, yielding = {}, set()
        for i in commanded:
            vehicle, path = members[i], paths[i]
            j = int(np.argmin(gaps[i])) if n else 0
            best = (float(gaps[i, j]), float(lead_speeds[i, j])) if n and np.isfinite(gaps[i, j]) else None
            to_line = path.box_entry - STOP_LINE_GAP - (arcs[i] + Vehicle.LENGTH / 2)
            decides = vehicle.yields and to_line <= YIELD_LOOKAHEAD and (id(vehicle) in self._yielding or not committed[i])
            foe_committed = committed & (is_commanded | (speeds[i] < UNEXPECTED_SPEED))
            if decides and any(
                (foe_committed[j] or has_right_of_way(path, arcs[i], speeds[i], paths[j], arcs[j], speeds[j]))
                and zone_conflict(self.junction, path, arcs[i], speeds[i], paths[j], arcs[j], speeds[j])
                for j in range(n)
                if j != i
            ):
                yielding.add(id(vehicle))
                if best is None or to_line < best[0]:
                    best = (max(to_line, 0.0), 0.0)
            if best is not None:
                leaders[id(vehicle)] = best
        self._leaders, self._yielding = leaders, yielding


class JunctionIDMVehicle(IntersectionIDMVehicle):
    """
    Surrounding vehicle of the junction traffic model: lane keeping along its route, IDM on the leader that the road's
    :class:`JunctionTraffic` found (path obstacles, or its stop line while it yields), no lane changes, no reversing.

    The IDM gap is measured from the front bumper, so the jam distance is :attr:`JAM_DISTANCE` (highway-env's
    centre-to-centre ``DISTANCE_WANTED`` of 7 m less one vehicle length).
    """

    JAM_DISTANCE = IntersectionIDMVehicle.DISTANCE_WANTED - Vehicle.LENGTH
    MIN_SPEED = 0.0
    follows_junction_traffic = True
    yields = True
    """Whether it gives way at its stop line (config ``yielding_share``); one that does not still never drives into
    what is on its path (path obstacles), the ego included."""

    def act(self, action: dict | str | None = None) -> None:
        """Lane keeping on the route and the IDM acceleration towards the junction leader."""
        if self.crashed:
            return
        self.follow_road()
        steering = self.steering_control(self.target_lane_index)
        leader = self.road.traffic.leader(self)
        gap, leader_speed = leader if leader is not None else (np.inf, 0.0)
        acceleration = idm_acceleration(
            self.speed,
            self.target_speed,
            gap,
            leader_speed,
            self.COMFORT_ACC_MAX,
            -self.COMFORT_ACC_MIN,
            self.JAM_DISTANCE,
            self.TIME_WANTED,
            self.DELTA,
        )
        acceleration = min(max(acceleration, -self.ACC_MAX), self.ACC_MAX)
        Vehicle.act(self, {"steering": steering, "acceleration": acceleration})

    def step(self, dt: float) -> None:
        """highway-env's step, then the speed clamped at zero (the IDM's braking never reverses the vehicle)."""
        super().step(dt)
        self.speed = max(self.speed, 0.0)
