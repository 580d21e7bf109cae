"""Path rows (ours, not in the paper): braking-feasibility barriers along the ego's route, in the TTCBF form of E25.

The paper's obstacle rows (E24) keep every obstacle circle outside a disc around every ego circle and let ``h``
decay by ``lambda h`` per step whatever the distance: a car that approaches faster than ``lambda d / (2 dt)``
violates its rows whatever the ego does, and the filter freezes (``docs/safety_filter.md``, "Why direct mode
freezes"). The path rows instead ask only what the ego controls: that it can still stop, braking at ``a_b``, before
whatever will occupy its own path when it gets there (an ACC / backup-set barrier, e.g. Ames et al. 2014).

For every obstacle circle ``j`` (centre ``c_j``, velocity ``w_j``, radius ``r_j``), its predicted positions (the
scene's ``obstacle_predictions``, else at constant velocity ``c_j + w_j tau`` at ``tau = 0, time_step, ..., horizon``;
a scene may predict several trajectories of one circle, one per manoeuvre, ``Scene.prediction_owners``: each gets
the tests below and the circle keeps the row of smallest ``h``) are projected on the ego's path (``Scene.path_points``;
the straight line along the heading without one). The circle *occupies* the path where its centre is within
``R_j = r_ego + r_j`` of the path shifted sideways by the ego's own offset from it (an ego that has drifted into the
next lane meets the traffic there), ahead of the ego's front circle. Circles that never occupy the path get no row
(traffic that does not cross the ego's path never constrains it, however fast it is). Otherwise, with arc lengths
``s`` along the path and ``s_f`` the ego's front circle:

* **on the path now** (a leader, a stopped or crossing car ahead): stop behind it, at its current arc ``s_j``, and
  count its speed along the path ``w_j = max(0, w_j . t)`` as braking at ``a_b`` as well:
  ``h = s_j - s_f - R_j - buffer - (v^2 - w_j^2) / (2 a_b)``.
* **on the path later** (crossing traffic): a conflict between ``tau_in`` and ``tau_out`` over ``[s_in, s_out]``.
  No row where the ego (accelerating at ``crossing_acceleration`` up to ``crossing_speed``, or at its current speed
  if faster) clears ``s_out + R_j`` ``pass_gap`` before ``tau_in`` (optionally the obstacle's earliest arrival: the
  distance it covers by ``tau_in`` at constant speed, covered accelerating at ``foe_acceleration`` up to
  ``foe_top_speed``), or where even its
  earliest arrival at ``s_in - R_j`` (full throttle up to 15 m/s) comes ``clear_gap`` after ``tau_out``: the
  timing does not depend on whether the ego is braking now, so the rows do not come and go as it slows down.
  Otherwise stop before the box (``Scene.path_box_entry``: ``s_box - s_f - r_ego - buffer``) where the conflict lies
  in the box and the ego can still stop before it at the box's full braking ``-a_min``, else before the conflict
  (``s_in`` instead of ``s_j``, ``w_j = 0``). Where it cannot stop before either even at ``-a_min`` without the
  buffer, it is committed and the row is dropped: keep moving.
* **merging ahead later** (it enters the path moving along it, ``w_j . t > merge_cosine |w_j|``, e.g. a car going
  straight into the exit lane the ego turns into; ``w_j`` is the trajectory's velocity where it enters the path):
  a virtual leader at ``s_in - w_j tau_in`` (where it would be now had it been on the path), speed ``w_j . t``, the
  leader row above; none where that is behind the ego's rear axle and the merger has the room to follow (a gap to the
  ego's rear of its closing speed times ``merge_headway`` plus its braking distance for it at ``a_b``): else it cuts
  in and is a conflict like crossing traffic (stop before the box or before ``s_in``, committed otherwise). No stop
  before the box for a merger ahead: the ego slots in behind it.
* One row per circle (its smallest ``h``); the rows of the ``n_rows`` smallest ``h`` are kept.
* **clearing rows** (:meth:`PathRows.clearing`; the "commit and keep moving" of a committed ego): a crossing
  trajectory that the ego cannot stop before even at full braking ``-a_min`` (the committed conflicts above, which
  get no braking row), or that will sweep the ego's own footprint (it occupies the path between the ego's rear
  circle and its front, ``s_in > s_r - R_j``), asks the ego to have its rear circle past the far end of the conflict,
  ``s_out + R_j``, ``clearing_gap`` before the obstacle arrives: with ``T = tau_in - clearing_gap`` (at least one
  step ``dt``) and ``D = s_out + R_j - s_r``, ``h = v T + a_c T^2 / 2 - D`` (``a_c`` = ``crossing_acceleration``):
  the ego can still clear accelerating at ``a_c``. Only where clearing is possible at all (full throttle covers
  ``D`` by ``tau_in``, the speed capped at :data:`TOP_SPEED`; the row itself may then be infeasible, and the ladder
  weighs keeping moving against braking, :mod:`sb3_usdc.safety.ladder`), where no conflict that cannot be cleared
  arrives earlier where this one lies (the front circle of the same car, say), and where the obstacle does not leave
  before the ego could get there: else nothing the ego does helps and braking stays the rule. The ``n_clearing``
  smallest ``h`` are kept, one per circle.

Along the path ``s_dot = v`` and ``s_j`` moves at ``w_j``, so ``h_dot = w_j - v - v a / a_b`` and ``h_ddot = -a -
a^2 / a_b``; the TTCBF condition (E25, r = 2) ``g = dt h_dot + dt^2 / 2 h_ddot + decay h >= W`` uses the bound
``a^2 <= max(a_min^2, a_max^2)`` (conservative by at most ``dt^2 max a^2 / (2 a_b)``, 2.5 cm at 10 Hz), so ``g`` is
affine in ``a_lon`` and does not depend on the steering: the rows never make the filter swerve. For a clearing row
``T`` falls at 1 and ``D`` at ``v``, so ``h_dot = T (a - a_c)`` and, ``a`` held over the step, ``h_ddot = -(a -
a_c)``: ``g = (a - a_c) (dt T - dt^2 / 2) + decay h``, affine in ``a_lon`` with a positive slope (accelerating
helps; the speed cap is ignored there, it matters only for large ``T``, where the row is slack). ``h`` is in metres
(the paper's rows in m^2); the margin ``W(sigma_JU)`` of E29-E30 and the vote of E31 apply unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_usdc.common.utils import check_integer
from sb3_usdc.geometry import Polyline, travel_time
from sb3_usdc.safety.constraints import BarrierPairs, TTCBFRows
from sb3_usdc.scene import Scene

STRAIGHT_PATH_LENGTH = 200.0
"""Length of the straight path along the heading used when the scene has no path (m)."""
TOP_SPEED = 15.0
"""Top speed of the ego in the earliest-arrival time (m/s; the environment clips its speed there)."""


WAIT_POINTS = ("box", "conflict")
"""Where :class:`PathRows` has the ego wait for a conflict inside the box (``PathRows.wait_point``)."""


@dataclass(frozen=True)
class PathRows:
    """
    Builder of the path rows (module docstring) of a scene.

    :param braking: deceleration ``a_b`` the barrier plans with (m/s^2, below the box's ``-a_min`` to keep a reserve)
    :param decay: ``lambda`` of ``alpha(h) = lambda h`` for these rows (per step, ``0 < lambda <= 1``)
    :param horizon: prediction horizon of the obstacles at constant velocity (s; a scene's own predictions have theirs)
    :param time_step: sampling of that prediction (s)
    :param buffer: distance kept to the obstacle's circle or the box entry when stopped (m)
    :param pass_gap: the ego passes first only this long before the obstacle arrives (s)
    :param clear_gap: the ego arrives only this long after the obstacle has left (s)
    :param merge_headway: a merger virtually behind the ego follows it only with a gap to the ego's rear of at least
        its closing speed times this (s) plus the distance to brake that speed off at ``braking``; a faster one that is
        closer cuts in: a conflict, like crossing traffic (the traffic reacts to the ego after 1 s)
    :param merge_cosine: an obstacle that enters the path later moving along it (``w_j . t > merge_cosine |w_j|``)
        merges ahead of the ego rather than crossing its path
    :param crossing_acceleration: acceleration of the ego's own crossing in the pass-first test (m/s^2)
    :param crossing_speed: top speed of that crossing (m/s)
    :param foe_acceleration: None: the pass-first test takes the predicted ``tau_in``; else the acceleration of an
        obstacle's earliest arrival there (m/s^2), a bet against a slow car speeding up. Measured on the left turn
        (shipped model, ``usdc`` mode, 200 episodes): 3.0 lowers no collision rate and freezes 5 points more
        episodes, behind cars waiting at their stop lines (``docs/safety_filter.md``, collision census)
    :param foe_top_speed: top speed of that arrival (m/s), or the obstacle's own speed if faster
    :param n_rows: most braking rows kept, those with the smallest ``h``
    :param n_clearing: most clearing rows kept (module docstring), those with the smallest ``h`` (0: none, the rows
        before the clearing rows existed)
    :param clearing_gap: a clearing row has the ego's rear clear the conflict this long before the obstacle arrives (s)
    :param corridor_half_width: largest offset of an ego circle centre from the route's centre line (m) kept by the
        lane-corridor rows (:meth:`corridor_pairs`); None: no corridor rows
    :param wait_point: where the ego waits for a conflict inside the box: ``"box"``, before the box entry (the stop
        line, ``Scene.path_box_entry``), or ``"conflict"``, before the first conflict zone of its route
        (``Scene.path_first_conflict``, where the rule-based expert waits: inside the box, clear of every other route,
        with a shorter crossing); ``"box"`` where the scene has no first conflict
    :param road_decay: ``lambda`` of the paper's road rows in the ``"path"`` constraint set (``SafetyFilter.decay`` is
        the paper rows'): with 0.1 the half-plane kerb row allows a lateral approach of only ``0.1 h / (2 dt s)``
        (1.8 m/s 4 m from the kerb at 10 Hz) and blocked the steering back into the lane after the box
    """

    braking: float = 4.0
    decay: float = 0.5
    horizon: float = 6.0
    time_step: float = 0.25
    buffer: float = 1.0
    pass_gap: float = 0.5
    clear_gap: float = 0.5
    merge_cosine: float = 0.5
    merge_headway: float = 1.0
    crossing_acceleration: float = 2.5
    crossing_speed: float = 10.0
    foe_acceleration: float | None = None
    foe_top_speed: float = 10.0
    n_rows: int = 6
    n_clearing: int = 3
    clearing_gap: float = 0.25
    corridor_half_width: float | None = 1.5
    road_decay: float = 0.5
    wait_point: str = "box"

    def __post_init__(self) -> None:
        if self.wait_point not in WAIT_POINTS:
            raise ValueError(f"PathRows.wait_point must be one of {WAIT_POINTS}, got {self.wait_point!r}")
        if not (0.0 < self.decay <= 1.0 and 0.0 < self.road_decay <= 1.0):
            raise ValueError(f"PathRows.decay and road_decay must be in (0, 1], got {self.decay}, {self.road_decay}")
        positive = ("braking", "horizon", "time_step", "crossing_acceleration", "crossing_speed", "merge_headway")
        positive += ("foe_top_speed",) + (() if self.foe_acceleration is None else ("foe_acceleration",))
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"PathRows.{name} must be > 0, got {getattr(self, name)}")
        if self.corridor_half_width is not None and not self.corridor_half_width > 0.0:
            raise ValueError(f"PathRows.corridor_half_width must be > 0 or None, got {self.corridor_half_width}")
        if min(self.buffer, self.pass_gap, self.clear_gap, self.clearing_gap) < 0.0:
            raise ValueError("PathRows.buffer, pass_gap, clear_gap and clearing_gap must be >= 0")
        check_integer("PathRows.n_rows", self.n_rows, 1)
        check_integer("PathRows.n_clearing", self.n_clearing, 0)

    def corridor_pairs(self, scene: Scene) -> BarrierPairs:
        """
        Lane-corridor rows: for every ego circle, the two half-plane road pairs (the paper's half-plane road rows,
        :func:`~sb3_usdc.safety.constraints.barrier_derivatives`) of the lines parallel to the route's centre line at
        ``corridor_half_width + r_ego`` on either side of the circle's closest path point. Their ``h >= 0`` keeps the
        circle centre within ``corridor_half_width`` of the centre line: the filter steers only to stay in the route's
        lane, never into the next lane or arm. None without a path in the scene (or with ``corridor_half_width=None``).
        """
        if self.corridor_half_width is None or len(scene.path_points) == 0:
            return BarrierPairs(
                np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool), np.zeros((0, 2))
            )
        centres = scene.ego_circle_centers()
        _, offsets, tangents = Polyline(scene.path_points).project(centres)
        left = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)  # unit normal to the left of the path
        feet = centres - offsets[:, None] * left
        reach = self.corridor_half_width + scene.ego_radius
        return BarrierPairs(
            offsets=np.tile(scene.ego_circle_offsets, 2),
            points=np.concatenate([feet + reach * left, feet - reach * left]),
            velocities=np.zeros((2 * len(centres), 2)),
            radii=np.full(2 * len(centres), scene.ego_radius),
            is_obstacle=np.zeros(2 * len(centres), dtype=bool),
            normals=np.concatenate([-left, left]),
        )

    def __call__(self, scene: Scene, projection: PathProjection | None = None) -> TTCBFRows:
        """
        The path rows of ``scene``, braking rows then clearing rows: ``h`` (m) and the coefficients of ``g`` in
        ``[1, a, t, a t, t^2]`` (braking rows have a negative ``a`` coefficient, clearing rows a positive one).

        :param projection: :meth:`project` of ``scene`` (computed if not given)
        """
        projection = self.project(scene) if projection is None else projection
        h, speeds, _ = self.barriers(scene, projection)
        h_clear, times, _ = self.clearing(scene, projection)
        v = scene.ego_state[2]
        dt, braking = scene.dt, self.braking
        a_bound = max(scene.action_low[0] ** 2, scene.action_high[0] ** 2)
        coefficients = np.zeros((len(h) + len(h_clear), 5))
        # braking: g = dt h_dot + dt^2/2 h_ddot + lambda h with h_dot = w - v - v a / a_b, h_ddot = -a - a^2 / a_b (E25)
        coefficients[: len(h), 0] = dt * (speeds - v) + self.decay * h - 0.5 * dt**2 * a_bound / braking
        coefficients[: len(h), 1] = -dt * v / braking - 0.5 * dt**2
        # clearing: g = (a - a_c) (dt T - dt^2 / 2) + lambda h (module docstring)
        slope = dt * times - 0.5 * dt**2
        coefficients[len(h) :, 0] = self.decay * h_clear - self.crossing_acceleration * slope
        coefficients[len(h) :, 1] = slope
        return TTCBFRows(np.concatenate([h, h_clear]), coefficients)

    def project(self, scene: Scene) -> PathProjection | None:
        """
        The obstacles' predicted trajectories (the scene's, else constant velocity over ``horizon``) projected on the
        ego's path (the straight line along the heading without one); None without obstacles.
        """
        x, y, _, phi = scene.ego_state
        heading = np.array([np.cos(phi), np.sin(phi)])
        path = scene.path_points
        if len(path) == 0:
            path = np.array([x, y]) + np.array([0.0, STRAIGHT_PATH_LENGTH])[:, None] * heading
        if len(scene.obstacle_centers) == 0:
            return None
        path = Polyline(path)
        ego_arc, ego_offset, _ = path.project(np.array([x, y]))
        if len(scene.prediction_times):
            taus = scene.prediction_times
            predicted, owners = scene.predicted_trajectories()
        else:
            taus = np.arange(0.0, self.horizon + 0.5 * self.time_step, self.time_step)
            predicted = scene.obstacle_centers[None] + taus[:, None, None] * scene.obstacle_velocities[None]
            owners = np.arange(len(scene.obstacle_centers))
        arcs, laterals, tangents = path.project(predicted)  # (T, M): one column per predicted trajectory
        reach = scene.ego_radius + scene.obstacle_radii[owners]  # R_j
        return PathProjection(
            ego_arc=float(ego_arc),
            front=float(ego_arc + scene.ego_circle_offsets.max()),
            back=float(ego_arc + scene.ego_circle_offsets.min()),
            taus=taus,
            predicted=predicted,
            owners=owners,
            arcs=arcs,
            near=np.abs(laterals - ego_offset) < reach,
            tangents=tangents,
            reach=reach,
        )

    def barriers(self, scene: Scene, projection: PathProjection | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        The barriers of the braking rows of ``scene`` (module docstring), smallest ``h`` first.

        :param projection: :meth:`project` of ``scene`` (computed if not given)
        :return: ``h`` (m), the obstacle speeds along the path ``w_j`` (m/s) and the index of each row's obstacle
            circle in ``scene.obstacle_centers``, shapes (n,) with ``n <= n_rows``
        """
        empty = (np.zeros(0), np.zeros(0), np.zeros(0, dtype=int))
        p = self.project(scene) if projection is None else projection
        if p is None:
            return empty
        v = scene.ego_state[2]
        ego_arc, front, back = p.ego_arc, p.front, p.back
        arcs, tangents, reach, owners = p.arcs, p.tangents, p.reach, p.owners
        occupied = p.near & (arcs > front)
        used = occupied.any(axis=0)
        if not used.any():
            return empty
        columns = np.flatnonzero(used)
        occupied, arcs, reach, owners = occupied[:, used], arcs[:, used], reach[used], owners[used]
        now = occupied[0]
        s_in, s_out, entry, tau_in, tau_out = p.window(occupied, arcs)
        velocities = scene.obstacle_velocities[owners]
        speeds_now = np.linalg.norm(velocities, axis=1)
        tau_in_early = tau_in
        if self.foe_acceleration is not None:  # the earliest arrival of an obstacle that speeds up where it would be
            tau_in_early = travel_time(speeds_now * tau_in, speeds_now, self.foe_acceleration, self.foe_top_speed)
        arrival = travel_time(s_in - reach - front, v, scene.action_high[0], TOP_SPEED)
        cleared = travel_time(s_out + reach - back, v, self.crossing_acceleration, self.crossing_speed)
        relevant = (cleared + self.pass_gap > tau_in_early) & (arrival < tau_out + self.clear_gap)
        along_now = np.einsum("ji,ji->j", velocities, tangents[0, columns])
        entering, along_in = p.entering(columns, entry, velocities)
        stopping, full_stop = v * v / (2.0 * self.braking), v * v / (2.0 * -scene.action_low[0])
        # on the path now: stop behind the circle where it is, crediting its own braking from w_j along the path
        along = np.where(now, np.maximum(along_now, 0.0), 0.0)
        target = arcs[0]
        # merging ahead (enters the path later, moving along it): a virtual leader at s_in - w tau_in
        merging = ~now & (along_in > self.merge_cosine * np.linalg.norm(entering, axis=1))
        virtual = s_in - along_in * tau_in
        # a merger virtually behind the ego follows it only where it has the room to: its gap to the ego's rear covers
        # its closing speed over merge_headway plus braking it off at a_b; else it is a conflict like crossing traffic
        closing = np.maximum(along_in - v, 0.0)
        room = virtual <= back - reach - closing * self.merge_headway - closing**2 / (2.0 * self.braking)
        cutting_in = merging & (virtual <= ego_arc) & ~room
        merging &= ~cutting_in
        along = np.where(merging, along_in, along)
        target = np.where(merging, virtual, target)
        h_leader = target - front - reach - self.buffer - stopping + along**2 / (2.0 * self.braking)
        # crossing later: stop at the waiting point (the box entry, or the first conflict zone with wait_point
        # "conflict") for a conflict beyond it, while that is still possible, else before the conflict itself;
        # committed (cannot stop before the conflict even at full braking): keep moving
        to_conflict = s_in - front - reach
        h_conflict = to_conflict - self.buffer - stopping
        wait_arc = scene.path_box_entry
        if self.wait_point == "conflict" and scene.path_first_conflict is not None:
            wait_arc = scene.path_first_conflict
        if wait_arc is not None:
            to_wait = wait_arc - front - scene.ego_radius
            waits = (s_in > wait_arc) & (to_wait >= full_stop)
            h_conflict = np.where(waits, to_wait - self.buffer - stopping, h_conflict)
        crossing = ~now & ~merging
        h = np.where(crossing, h_conflict, h_leader)
        speeds = np.where(crossing, 0.0, along)
        # a merger virtually behind the ego's rear axle with the room to follow it (not cutting in): no row
        keep = np.flatnonzero(np.where(crossing, relevant & (to_conflict >= full_stop), now | (virtual > ego_arc)))
        order = smallest_per_circle(keep, h, owners, self.n_rows)
        return h[order], speeds[order], owners[order]

    def clearing(self, scene: Scene, projection: PathProjection | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        The barriers of the clearing rows of ``scene`` (module docstring), smallest ``h`` first.

        :param projection: :meth:`project` of ``scene`` (computed if not given)
        :return: ``h`` (m), the time ``T`` by which the ego's rear must have cleared the conflict (s) and the index of
            each row's obstacle circle in ``scene.obstacle_centers``, shapes (n,) with ``n <= n_clearing``
        """
        empty = (np.zeros(0), np.zeros(0), np.zeros(0, dtype=int))
        p = self.project(scene) if projection is None else projection
        if p is None or self.n_clearing == 0:
            return empty
        v = scene.ego_state[2]
        # occupied from the ego's rear circle on, not now (a leader, or a contact), later: crossing or sweeping traffic
        occupied = p.near & (p.arcs > p.back - p.reach)
        used = occupied.any(axis=0) & ~occupied[0]
        if not used.any():
            return empty
        columns = np.flatnonzero(used)
        occupied, arcs, reach, owners = occupied[:, used], p.arcs[:, used], p.reach[used], p.owners[used]
        s_in, s_out, entry, tau_in, tau_out = p.window(occupied, arcs)
        entering, along_in = p.entering(columns, entry, scene.obstacle_velocities[owners])
        crossing = along_in <= self.merge_cosine * np.linalg.norm(entering, axis=1)  # mergers are leaders (barriers)
        full_stop = v * v / (2.0 * -scene.action_low[0])
        committed = s_in - p.front - reach < full_stop  # no stop before the conflict, even at full braking
        times = np.maximum(tau_in - self.clearing_gap, scene.dt)
        distance = s_out + reach - p.back  # the rear circle past the far end of the conflict
        arrival = travel_time(s_in - reach - p.front, v, scene.action_high[0], TOP_SPEED)
        conflicts = crossing & committed & (distance > 0.0) & (arrival < tau_out + self.clear_gap)
        # possible: full throttle clears it by the obstacle's first predicted sample on the path (the row asks
        # for clearing_gap more, and may be infeasible: the ladder then weighs keeping moving against braking)
        possible = travel_time(distance, v, scene.action_high[0], TOP_SPEED) <= tau_in
        # a conflict that cannot be cleared (e.g. the front circle of the car whose rear circle this is) blocks those
        # that arrive later where it will be: clearing them would not get the ego out of its way
        low, high = s_in - reach, s_out + reach
        overlapping = (low[:, None] < high[None]) & (low[None] < high[:, None]) & (tau_in[:, None] <= tau_in[None])
        blocked = np.any(overlapping & (conflicts & ~possible)[:, None], axis=0)
        h = v * times + 0.5 * self.crossing_acceleration * times**2 - distance
        order = smallest_per_circle(np.flatnonzero(conflicts & possible & ~blocked), h, owners, self.n_clearing)
        return h[order], times[order], owners[order]

    def first_contact(self, scene: Scene, projection: PathProjection | None, accelerations: np.ndarray) -> np.ndarray:
        """
        The first predicted contact of the ego with the traffic, for each longitudinal acceleration held along its
        path: braking to a standstill, or accelerating up to ``crossing_speed`` (or the ego's speed if faster). A
        contact is a predicted circle within ``R_j`` of the path (at the ego's offset) between the ego's rear and
        front circles widened by ``R_j``, at one of the prediction times.

        :param projection: :meth:`project` of ``scene`` (None: no obstacles)
        :param accelerations: shape (k,) (m/s^2)
        :return: the times (s), ``inf`` where no contact is predicted within the horizon, shape (k,)
        """
        accelerations = np.asarray(accelerations, dtype=np.float64)
        if projection is None:
            return np.full(len(accelerations), np.inf)
        p, v = projection, scene.ego_state[2]
        taus = p.taus[None]
        a = accelerations[:, None]
        top = max(v, self.crossing_speed)
        # time the profile holds a: to a standstill (braking) or to the top speed (accelerating), then constant speed
        hold = np.where(a < 0.0, v / np.maximum(-a, 1e-9), np.where(a > 0.0, (top - v) / np.maximum(a, 1e-9), np.inf))
        t = np.minimum(taus, hold)
        travelled = v * t + 0.5 * a * t**2 + np.where(a > 0.0, top, 0.0) * np.maximum(taus - hold, 0.0)  # (k, T)
        rear, front = p.back + travelled, p.front + travelled
        arcs, reach = p.arcs[None], p.reach[None, None]
        contact = p.near[None] & (arcs > rear[..., None] - reach) & (arcs < front[..., None] + reach)  # (k, T, M)
        hit = contact.any(axis=2)
        return np.where(hit.any(axis=1), p.taus[np.argmax(hit, axis=1)], np.inf)


def smallest_per_circle(keep: np.ndarray, h: np.ndarray, owners: np.ndarray, n: int) -> np.ndarray:
    """
    The rows among ``keep`` (indices) to build: one per obstacle circle (its smallest ``h``), the ``n`` smallest ``h``,
    smallest first.

    :param keep: indices of the candidate rows
    :param h: ``h`` of every row
    :param owners: obstacle circle of every row
    :param n: most rows
    """
    keep = keep[np.argsort(h[keep], kind="stable")]  # smallest h first
    return keep[np.sort(np.unique(owners[keep], return_index=True)[1])][:n]


@dataclass(frozen=True)
class PathProjection:
    """
    The obstacles' predicted trajectories projected on the ego's path (:meth:`PathRows.project`): one column per
    trajectory, one row per prediction time.

    :param ego_arc: arc length of the ego's reference point (m)
    :param front: arc length of its front circle (m)
    :param back: arc length of its rear circle (m)
    :param taus: prediction times (s), shape (T,)
    :param predicted: predicted circle centres (m), shape (T, M, 2)
    :param owners: the obstacle circle of each trajectory, shape (M,)
    :param arcs: their arc lengths along the path (m), shape (T, M)
    :param near: within ``R_j`` of the path shifted by the ego's own offset from it, shape (T, M)
    :param tangents: the path's unit tangent at their projections, shape (T, M, 2)
    :param reach: ``R_j = r_ego + r_j`` (m), shape (M,)
    """

    ego_arc: float
    front: float
    back: float
    taus: np.ndarray
    predicted: np.ndarray
    owners: np.ndarray
    arcs: np.ndarray
    near: np.ndarray
    tangents: np.ndarray
    reach: np.ndarray

    def window(self, occupied: np.ndarray, arcs: np.ndarray) -> tuple[np.ndarray, ...]:
        """
        Where and when trajectories occupy the path: ``occupied`` (T, m) and their ``arcs`` (T, m), each column
        occupied at some time.

        :return: ``s_in``, ``s_out`` (the nearest and farthest occupied arc), the time index of the first occupied
            sample, ``tau_in`` and ``tau_out`` (``inf`` where still occupied at the horizon), each shape (m,)
        """
        s_in = np.where(occupied, arcs, np.inf).min(axis=0)
        s_out = np.where(occupied, arcs, -np.inf).max(axis=0)
        entry = np.argmax(occupied, axis=0)
        last = self.taus[len(self.taus) - 1 - np.argmax(occupied[::-1], axis=0)]
        return s_in, s_out, entry, self.taus[entry], np.where(occupied[-1], np.inf, last)

    def entering(self, columns: np.ndarray, entry: np.ndarray, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        The velocity of trajectories ``columns`` where they enter the path at time index ``entry`` (a turning car's
        differs from its velocity now; ``velocities`` with a single prediction time), and its component along the path.
        """
        entering = velocities
        if len(self.taus) > 1:
            entering = np.gradient(self.predicted[:, columns], self.taus, axis=0)[entry, np.arange(len(columns))]
        return entering, np.einsum("ji,ji->j", entering, self.tangents[entry, columns])
