"""The HOCBF safety filter without gym: rows (E24-E27), uncertainty margin (E29-E30), QP (E28) and its ladder.

The QP works in ``u = [a_lon, tan(delta_f)]`` (physical units); :class:`SafetyFilter` takes and returns physical
``[a_lon, delta_f]`` like :class:`~sb3_usdc.scene.Scene`'s bounds.

Infeasibility ladder (every returned ``u`` is re-checked against the rows of its stage; ``u_RL`` is never
returned because a solve failed):

1. ``"none"``: the clipped ``u_RL`` already meets the exact TTCBF condition ``g_i(u_RL) >= W(sigma_JU)`` of every
   row: no solve.
2. ``"hard"``: the QP with the full margin ``W(sigma_JU)``, its solution re-checked on the exact condition (the rows
   of offset circles are linearised around ``u_RL``): where it breaks it, the rows are linearised again around the
   solution and the QP solved again (``n_linearizations`` in all); a stage whose last solution still breaks the
   exact condition is passed over.
3. ``"relaxed"``: the same with the plain TTCBF margin ``W(0) = Gamma * dt^3`` (skipped when ``W(sigma_JU) = W(0)``).
4. ``"soft"``: no input meets every row, so only slow down: ``min 1/2 |u - u_RL|^2 + rho * sum(s)`` with an L1
   slack ``s >= 0`` on every normalised row that braking does not make worse (``A_i0 <= 0``; margin ``W(0)``) except
   the lane-corridor rows (their drift is the steering's to correct: braking for it crawls the ego through the box),
   the acceleration between ``a_min`` and that of ``u_RL`` and the steering fixed: that of ``u_RL`` if the clipped
   ``u_RL`` meets the road rows, else the solution of the hard QP of the road rows alone (the nearest steering,
   within the lateral-acceleration limits, that keeps the ego on the road; u_RL's if that QP fails). Solved exactly
   in one variable for ``"fast"`` (:class:`~sb3_usdc.safety.qp.ExactSoftQP`), by the cvxpy problem (Clarabel) for
   ``"cvxpy"``. The solution is accepted only if its soft objective is no worse than that of the two ends of its
   acceleration range (a certificate against solvers that report success with a wrong point), and replaced by an
   end of that range where the end is no worse. Where that end is ``u_RL`` itself (the violated rows are ones braking
   makes worse or cannot change, or ``u_RL`` already brakes fully), ``u_RL`` is returned as it is:
   ``intervened=False``, ``meets_rows=False``.
5. ``"emergency"``: full braking ``a_lon = a_min`` with the soft stage's steering. Pure numpy, it cannot fail.

A solution is accepted when its status is ``"optimal"`` or ``"inaccurate"``, it is finite, inside the box (to
``tol``) and, for the hard stages, violates no linear row by more than ``tol`` and no exact row by more than ``tol``
(normalised by the row's gradient norm). Non-finite rows count as violated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sb3_usdc.common.utils import check_integer, is_integer
from sb3_usdc.safety.constraints import (
    ROAD_MODELS,
    BarrierPairs,
    TTCBFRows,
    normalize_rows,
    row_violation,
    select_pairs,
    ttcbf_rows,
)
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.path_rows import PathRows
from sb3_usdc.safety.qp import BACKENDS, FEASIBILITY_TOL, ExactSoftQP, QPSolution, make_backend
from sb3_usdc.scene import Scene

CONSTRAINT_SETS = ("paper", "path")
MARGIN_FORMS = ("multiplicative", "additive")
SOFT_STEERINGS = ("road", "rl")
STAGES = ("none", "hard", "relaxed", "soft", "emergency")
BARRIER_FIELDS = ("offsets", "points", "velocities", "radii", "is_obstacle")


LEAST_VIOLATION_SPEED = 1.0
"""Speed (m/s) from which the soft stage steers to break the road rows least where no steering meets them."""


def uncertainty_margin(gamma: float, dt: float, sigma_ju: float, form: str = "multiplicative", gain: float = 1.0) -> float:
    """
    ``W(sigma_JU)`` replacing ``Gamma * dt^3`` on the right-hand side of the TTCBF rows (E29-E30).

    * ``"multiplicative"``: ``W = Gamma * dt^3 * (1 + gain * sigma_JU)``
    * ``"additive"``: ``W = Gamma * dt^3 + gain * sigma_JU`` (``gain`` in m^2 per unit of sigma_JU)

    Both are increasing in ``sigma_JU`` (negative values count as 0) and give the plain TTCBF at ``sigma_JU = 0``.
    """
    base = gamma * dt**3
    sigma = max(float(sigma_ju), 0.0)
    if form == "multiplicative":
        return base * (1.0 + gain * sigma)
    if form == "additive":
        return base + gain * sigma
    raise ValueError(f"Unknown margin form {form!r}, expected one of {MARGIN_FORMS}")


def least_violation_steering(
    matrix: np.ndarray, rhs: np.ndarray, accelerations: np.ndarray, low: float, high: float, preferred: float
) -> float:
    """
    The ``tan(delta_f)`` in ``[low, high]`` that minimises the total violation ``sum_i max(0, b_i - A_i u)`` of the
    rows ``A u >= b`` over ``u = (a, tan(delta_f))`` with ``a`` one of ``accelerations``; among equal ones the
    nearest to ``preferred``. For a fixed ``a`` the violation is convex and piecewise linear in ``tan(delta_f)``, so
    its minimum lies at a kink ``(b_i - A_i0 a) / A_i1`` or an end of the range: exact over those candidates.

    :param matrix: rows, shape (n, 2)
    :param rhs: right-hand sides, shape (n,)
    :param accelerations: the accelerations to try, shape (k,)
    :param low: lower end of the steering range (``tan(delta_f)``)
    :param high: upper end
    :param preferred: the steering to keep among equal violations (``u_RL``'s)
    """
    slopes = matrix[:, 1]
    candidates, violations = [], []
    for a in np.atleast_1d(accelerations):
        needed = rhs - matrix[:, 0] * a  # A_i1 t >= needed_i
        kinks = needed[slopes != 0.0] / slopes[slopes != 0.0]
        points = np.clip(np.concatenate([kinks, [low, high, preferred]]), low, high)
        candidates.append(points)
        violations.append(np.maximum(needed[:, None] - slopes[:, None] * points[None], 0.0).sum(axis=0))
    points, violation = np.concatenate(candidates), np.concatenate(violations)
    # equal up to rounding (rows nearly independent of the steering, e.g. at rest): the nearest to the preferred
    least = violation <= violation.min() + 1e-9 * (1.0 + violation.min())
    return float(points[least][np.argmin(np.abs(points[least] - preferred))])


def critic_vote(cvar_rl: np.ndarray, cvar_cbf: np.ndarray, percentile: float) -> tuple[float, bool]:
    """
    The switching rule of E31.

    :param cvar_rl: per-member CVaR of ``u_RL``, shape (n_critics,)
    :param cvar_cbf: per-member CVaR of ``u_CBF``, shape (n_critics,)
    :param percentile: ``p``, the percentile of the current sigma_JU in its running buffer, in [0, 1]
    :return: the share of members with ``CVaR(s, u_RL) >= CVaR(s, u_CBF)`` and whether ``u_RL`` is executed
        (share strictly above ``p``)
    """
    share = float(np.mean(np.asarray(cvar_rl) >= np.asarray(cvar_cbf)))
    return share, share > percentile


@dataclass(frozen=True)
class FilterResult:
    """
    Output of :meth:`SafetyFilter.solve`.

    :param action: ``u_CBF`` in physical units ``[a_lon, delta_f]``
    :param stage: ladder stage used (:data:`STAGES`)
    :param intervened: the returned action differs from the clipped ``u_RL`` (False at ``"none"``, and where the
        soft or emergency stage could not do better than ``u_RL`` itself)
    :param meets_rows: the returned action meets every exact row of its stage (``g_i(u) >= W`` within ``tol``,
        normalised by the row's gradient norm): always at ``"none"``/``"hard"``/``"relaxed"``, rarely below
    :param max_violation: largest violation of the returned ``u`` on the normalised linear rows of its stage
        (margin ``W(sigma_JU)`` for ``"none"``/``"hard"``, ``W(0)`` below), in ``u`` units
    :param ttcbf_residual: ``min_i g_i(u) - W`` of the exact (nonlinear) TTCBF condition at the returned ``u``
        with that stage's margin (negative: violated), m^2; ``inf`` without rows
    :param linearizations: linearisations of the rows the stage used (0 at ``"none"``: the exact condition held)
    :param solve_time: seconds spent in QP back-ends (all stages and linearisations)
    :param margin: ``W(sigma_JU)`` of the hard stage (m^2)
    :param n_rows: number of constraint rows
    :param min_h: smallest ``h`` over the rows now (negative: already overlapping); ``inf`` without rows
    :param statuses: raw back-end statuses of every solve, in order, labelled ``stage:status`` (``stage@k`` for the
        k-th linearisation)
    """

    action: np.ndarray
    stage: str
    intervened: bool
    meets_rows: bool
    max_violation: float
    ttcbf_residual: float
    linearizations: int
    solve_time: float
    margin: float
    n_rows: int
    min_h: float
    statuses: list[str]


@dataclass(frozen=True)
class LinearRows:
    """
    Linear TTCBF rows (E27) of one linearisation, normalised to unit ``|A_i|``, margin not included:
    ``g_i(u) >= W`` becomes ``A_i u >= b_i + W / |A_i|``.

    :param matrix: ``A``, shape (k, 2)
    :param rhs: ``b``, shape (k,)
    :param norms: ``|A_i|`` before normalisation (1 for rows that do not depend on ``u``), shape (k,)
    """

    matrix: np.ndarray
    rhs: np.ndarray
    norms: np.ndarray

    @classmethod
    def around(cls, rows: TTCBFRows, nominal: np.ndarray) -> LinearRows:
        """``rows`` linearised around ``nominal`` (exact there) and normalised."""
        return cls(*normalize_rows(*rows.linearize(nominal)))

    def bound(self, margin: float) -> np.ndarray:
        """The normalised right-hand sides for the margin ``W`` (E29-E30): ``b_i + W / |A_i|``."""
        return self.rhs + margin / self.norms


@dataclass(frozen=True)
class LadderProblem:
    """
    One step's data for the infeasibility ladder, in QP units ``u = [a_lon, tan(delta_f)]``.

    :param rows: the exact TTCBF rows (E25, quadratic in ``u`` for offset circles)
    :param linear: ``rows`` linearised around ``target``
    :param road: True for road rows, shape (k,)
    :param lane: True for the lane-corridor rows among them (``constraints="path"``), shape (k,)
    :param low: the QP box with the filter's steering limits (:meth:`SafetyFilter.steering_limits`)
    :param high: upper end of that box
    :param target: the clipped ``u_RL``
    :param w_full: ``W(sigma_JU)``
    :param w_plain: ``W(0)``
    :param speed: the ego's speed (m/s)
    """

    rows: TTCBFRows
    linear: LinearRows
    road: np.ndarray
    lane: np.ndarray
    low: np.ndarray
    high: np.ndarray
    target: np.ndarray
    w_full: float
    w_plain: float
    speed: float


@dataclass(frozen=True)
class StageOutcome:
    """
    The action a ladder stage settled on, with its checks (see :class:`FilterResult` for the fields).

    :param u: the action in QP units
    :param stage: the stage
    :param margin: the stage's margin (``W(sigma_JU)`` for ``"none"``/``"hard"``, ``W(0)`` below)
    :param max_violation: on the stage's last linear rows
    :param ttcbf_residual: on the exact condition
    :param meets_rows: every exact row holds within ``tol``
    :param linearizations: linearisations used
    """

    u: np.ndarray
    stage: str
    margin: float
    max_violation: float
    ttcbf_residual: float
    meets_rows: bool
    linearizations: int


@dataclass
class SolveLog:
    """
    The back-end solves of one filter step.

    :param statuses: ``label:raw status`` of every solve, in order
    :param solve_time: their total wall-clock time (s)
    """

    statuses: list[str] = field(default_factory=list)
    solve_time: float = 0.0

    def record(self, label: str, solution: QPSolution) -> None:
        """Log one solve."""
        self.statuses.append(f"{label}:{solution.raw_status}")
        self.solve_time += solution.solve_time


class SafetyFilter:
    """
    Uncertainty-embedded HOCBF safety filter (paper section III-B) on a :class:`~sb3_usdc.scene.Scene`.

    :param constraints: the obstacle rows: ``"path"`` (the default; ours, not in the paper: braking-feasibility
        barriers along the ego's path for the obstacles that will occupy it, :class:`~sb3_usdc.safety.path_rows.PathRows`)
        or ``"paper"`` (E24-E27 as printed: the ``N`` nearest obstacle circles against the three ego circles, decay
        ``decay``; the Dir-CBF / USDC rows of the paper, literally). The road rows are the paper's in both (with
        ``PathRows.road_decay`` in ``"path"``). Closed-loop comparison: ``docs/safety_filter.md``, "Paper rows vs path rows".
    :param n_obstacles: ``N``, obstacle circles constrained (each against the 3 ego circles; ``"paper"`` only)
    :param n_boundary: ``M``, (ego circle, boundary point) pairs constrained
    :param decay: ``lambda`` of the class-K function ``alpha(h) = lambda * h`` (E11: ``0 < lambda <= 1``)
    :param gamma: ``Gamma`` of E25 (m^2 / s^3): the plain margin is ``Gamma * dt^3``
    :param margin_form: ``"multiplicative"`` or ``"additive"`` (:func:`uncertainty_margin`)
    :param margin_gain: gain of sigma_JU in the margin (>= 0)
    :param constant_velocity: predict obstacles at constant velocity in ``h_dot``, ``h_ddot`` (False: static)
    :param road_model: road rows as ``"half_plane"`` barriers (default) or E24's fixed ``"point"``
        (:func:`~sb3_usdc.safety.constraints.barrier_derivatives`)
    :param backend: hard-QP back-end, ``"fast"`` (exact dual active set, plain Python) or ``"cvxpy"`` (Clarabel)
    :param n_linearizations: most linearisations of the rows per hard stage: the first around the clipped ``u_RL``,
        each further one around the previous solution where that breaks the exact TTCBF condition (offset circles);
        a stage whose last solution still breaks it is passed over (1: no re-linearisation)
    :param soft_penalty: ``rho`` of the soft stage
    :param max_lateral_acceleration: largest lateral acceleration ``v^2 tan(delta) / L`` (m/s^2) of the filter's own
        steering (:meth:`steering_limits`); the steering of ``u_RL`` is always allowed; None: the whole box
    :param soft_steering: steering of the ``soft`` and ``emergency`` stages: ``"road"`` (u_RL's where it meets the
        road rows, else the nearest that does) or ``"rl"`` (always u_RL's, as before the road option existed)
    :param tol: acceptance tolerance on normalised rows and on the box
    :param path_rows: settings of the path rows (``constraints="path"``; None: the defaults of ``PathRows``)
    """

    def __init__(
        self,
        constraints: str = "path",
        n_obstacles: int = 6,
        n_boundary: int = 8,
        decay: float = 0.1,
        gamma: float = 50.0,
        margin_form: str = "multiplicative",
        margin_gain: float = 1.0,
        constant_velocity: bool = True,
        road_model: str = "half_plane",
        backend: str = "fast",
        n_linearizations: int = 3,
        soft_penalty: float = 100.0,
        max_lateral_acceleration: float | None = 4.0,
        soft_steering: str = "road",
        tol: float = 1e-6,
        path_rows: PathRows | None = None,
    ):
        if constraints not in CONSTRAINT_SETS:
            raise ValueError(f"Unknown constraint set {constraints!r}, expected one of {CONSTRAINT_SETS}")
        if backend not in BACKENDS:
            raise ValueError(f"Unknown QP back-end {backend!r}, expected one of {BACKENDS}")
        if road_model not in ROAD_MODELS:
            raise ValueError(f"Unknown road model {road_model!r}, expected one of {ROAD_MODELS}")
        if soft_steering not in SOFT_STEERINGS:
            raise ValueError(f"Unknown soft_steering {soft_steering!r}, expected one of {SOFT_STEERINGS}")
        if margin_form not in MARGIN_FORMS:
            raise ValueError(f"Unknown margin form {margin_form!r}, expected one of {MARGIN_FORMS}")
        counts = (n_obstacles, n_boundary)
        if not all(is_integer(n) and n >= 0 for n in counts) or n_obstacles + n_boundary == 0:
            raise ValueError(f"n_obstacles and n_boundary must be integers >= 0, not both 0, got {counts}")
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"decay (lambda) must be in (0, 1], got {decay}")
        if max_lateral_acceleration is not None and not max_lateral_acceleration > 0.0:
            raise ValueError(f"max_lateral_acceleration must be > 0 or None, got {max_lateral_acceleration}")
        for name, value in (("gamma", gamma), ("margin_gain", margin_gain), ("soft_penalty", soft_penalty), ("tol", tol)):
            if value < 0 or not np.isfinite(value):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        check_integer("n_linearizations", n_linearizations, 1)
        if path_rows is not None and not isinstance(path_rows, PathRows):
            raise TypeError(f"path_rows must be a PathRows or None, got {type(path_rows).__name__}")
        self.constraints = constraints
        self.path_rows = PathRows() if path_rows is None else path_rows
        self.n_obstacles = n_obstacles
        self.n_boundary = n_boundary
        self.decay = decay
        self.gamma = gamma
        self.margin_form = margin_form
        self.margin_gain = margin_gain
        self.constant_velocity = constant_velocity
        self.road_model = road_model
        self.backend_name = backend
        self.n_linearizations = n_linearizations
        self.n_rows = 3 * n_obstacles + n_boundary if constraints == "paper" else self.path_rows.n_rows + n_boundary + 6
        self.soft_penalty = soft_penalty
        self.max_lateral_acceleration = max_lateral_acceleration
        self.soft_steering = soft_steering
        self.tol = tol
        self.backend = make_backend(backend, self.n_rows, soft_penalty)
        # the soft stage: the cvxpy problem for the reference back-end, the exact one-variable solver otherwise
        self.soft_backend = self.backend if isinstance(self.backend, CvxpyQP) else ExactSoftQP(soft_penalty)

    def margin(self, dt: float, sigma_ju: float) -> float:
        """``W(sigma_JU)`` for this filter's settings."""
        return uncertainty_margin(self.gamma, dt, sigma_ju, self.margin_form, self.margin_gain)

    @staticmethod
    def qp_box(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """The input box in QP units ``[a_lon, tan(delta_f)]`` (the scene's steering bounds lie inside (-pi/2, pi/2))."""
        return (
            np.array([scene.action_low[0], np.tan(scene.action_low[1])]),
            np.array([scene.action_high[0], np.tan(scene.action_high[1])]),
        )

    def steering_limits(
        self, low: np.ndarray, high: np.ndarray, target: np.ndarray, speed: float, wheelbase: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        The QP box with the filter's own steering bounded by ``max_lateral_acceleration``.

        The filter may steer up to ``|tan(delta)| <= a_lat L / v^2`` (E23's yaw rate ``v tan(delta) / L`` times
        ``v``), or up to the steering of ``u_RL`` where that is larger: it never steers harder than the policy
        asked unless the lateral acceleration stays within the limit. The kinematic bicycle (and its TTCBF rows)
        would otherwise offer full lock at 14 m/s (70 m/s^2), which a one-step condition happily uses.

        :param low: box ``[a_min, tan(delta_min)]``
        :param high: box ``[a_max, tan(delta_max)]``
        :param target: the clipped ``u_RL`` in QP units
        :param speed: ``v`` (m/s)
        :param wheelbase: ``L`` (m)
        """
        if self.max_lateral_acceleration is None:
            return low, high
        limit = self.max_lateral_acceleration * wheelbase / max(speed**2, 1e-9)
        return (
            np.array([low[0], max(low[1], min(target[1], -limit))]),
            np.array([high[0], min(high[1], max(target[1], limit))]),
        )

    def solve(self, scene: Scene, u_rl: np.ndarray, sigma_ju: float = 0.0) -> FilterResult:
        """
        ``u_CBF`` for the physical action ``u_rl = [a_lon, delta_f]`` (E28 with the margin ``W(sigma_JU)``).

        :param scene: the current scene
        :param u_rl: physical RL action
        :param sigma_ju: joint uncertainty of ``u_RL`` (0 gives the plain TTCBF)
        :raises ValueError: for a non-finite ``u_rl`` or ``sigma_ju``
        """
        u_rl = np.asarray(u_rl, dtype=np.float64)
        if u_rl.shape != (2,) or not np.all(np.isfinite(u_rl)):
            raise ValueError(f"SafetyFilter.solve needs a finite physical action [a_lon, delta_f], got {u_rl}")
        if not np.isfinite(sigma_ju):
            raise ValueError(f"SafetyFilter.solve needs a finite sigma_ju, got {sigma_ju}")
        low, high = self.qp_box(scene)
        target = np.clip(np.array([u_rl[0], np.tan(u_rl[1])]), low, high)
        w_full, w_plain = self.margin(scene.dt, sigma_ju), self.margin(scene.dt, 0.0)
        rows, road, lane = self._rows(scene)
        if len(road) == 0:
            outcome = StageOutcome(target, "none", w_full, 0.0, float("inf"), True, 0)
            return self._result(outcome, target, SolveLog(), w_full, 0, float("inf"))
        min_h = float(np.min(rows.h))
        values = rows.values(target)
        if np.all(np.isfinite(values)) and np.min(values) >= w_full:
            # the exact condition g_i(u_RL) >= W(sigma_JU) holds for every row: no intervention
            outcome = StageOutcome(target, "none", w_full, 0.0, float(np.min(values)) - w_full, True, 0)
            return self._result(outcome, target, SolveLog(), w_full, len(road), min_h)
        low, high = self.steering_limits(low, high, target, scene.ego_state[2], scene.wheelbase)
        problem = LadderProblem(
            rows=rows,
            linear=LinearRows.around(rows, target),
            road=road,
            lane=lane,
            low=low,
            high=high,
            target=target,
            w_full=w_full,
            w_plain=w_plain,
            speed=float(scene.ego_state[2]),
        )
        log = SolveLog()
        return self._result(self._ladder(problem, log), target, log, w_full, len(road), min_h)

    def rows(self, scene: Scene) -> tuple[TTCBFRows, np.ndarray]:
        """
        The exact TTCBF rows of ``scene`` for this filter's constraint set, and which of them are road rows.

        ``"paper"``: E24-E27 for the pairs of :func:`~sb3_usdc.safety.constraints.select_pairs`. ``"path"``: the
        path rows (:class:`~sb3_usdc.safety.path_rows.PathRows`, ``h`` in m) followed by the paper's road rows and the
        lane-corridor rows (:meth:`~sb3_usdc.safety.path_rows.PathRows.corridor_pairs`), both with the decay
        ``PathRows.road_decay``.

        :return: the rows and the road mask, shape (k,)
        """
        rows, road, _ = self._rows(scene)
        return rows, road

    def _rows(self, scene: Scene) -> tuple[TTCBFRows, np.ndarray, np.ndarray]:
        """:meth:`rows` and the mask of the lane-corridor rows (the last road rows; none for the paper's rows)."""
        if self.constraints == "paper":
            pairs = select_pairs(scene, self.n_obstacles, self.n_boundary, self.constant_velocity, self.road_model)
            rows = ttcbf_rows(scene.ego_state, pairs, scene.wheelbase, scene.dt, self.decay)
            return rows, ~pairs.is_obstacle, np.zeros(len(rows.h), dtype=bool)
        kerbs = select_pairs(scene, 0, self.n_boundary, self.constant_velocity, self.road_model)
        corridor = self.path_rows.corridor_pairs(scene)
        road = BarrierPairs(
            *(np.concatenate([getattr(kerbs, name), getattr(corridor, name)]) for name in BARRIER_FIELDS),
            normals=np.concatenate([kerbs.normals, corridor.normals]),
        )
        road_rows = ttcbf_rows(scene.ego_state, road, scene.wheelbase, scene.dt, self.path_rows.road_decay)
        path = self.path_rows(scene)
        is_road = np.concatenate([np.zeros(len(path.h), dtype=bool), np.ones(len(road), dtype=bool)])
        is_lane = np.concatenate([np.zeros(len(path.h) + len(kerbs), dtype=bool), np.ones(len(corridor), dtype=bool)])
        h = np.concatenate([path.h, road_rows.h])
        return TTCBFRows(h, np.concatenate([path.coefficients, road_rows.coefficients])), is_road, is_lane

    def _result(
        self, outcome: StageOutcome, target: np.ndarray, log: SolveLog, margin: float, n_rows: int, min_h: float
    ) -> FilterResult:
        return FilterResult(
            action=self._physical(outcome.u),
            stage=outcome.stage,
            intervened=not np.array_equal(outcome.u, target),
            meets_rows=outcome.meets_rows,
            max_violation=outcome.max_violation,
            ttcbf_residual=outcome.ttcbf_residual,
            linearizations=outcome.linearizations,
            solve_time=log.solve_time,
            margin=margin,
            n_rows=n_rows,
            min_h=min_h,
            statuses=log.statuses,
        )

    @staticmethod
    def _physical(u: np.ndarray) -> np.ndarray:
        return np.array([u[0], np.arctan(u[1])])

    def _accept(self, solution: QPSolution, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
        if solution.status not in ("optimal", "inaccurate") or solution.u is None or not np.all(np.isfinite(solution.u)):
            return False
        in_box = bool(np.all(solution.u >= low - self.tol) and np.all(solution.u <= high + self.tol))
        return in_box and row_violation(matrix, rhs, solution.u) <= self.tol

    def _outcome(
        self, problem: LadderProblem, u: np.ndarray, stage: str, margin: float, linear: LinearRows, linearizations: int
    ) -> StageOutcome:
        """A stage's action ``u`` with its checks on the linear rows ``linear`` and on the exact condition."""
        gaps = problem.rows.values(u) - margin  # g_i(u) - W (E25 with the margin of E29-E30)
        normalised = gaps / linear.norms
        return StageOutcome(
            u=u,
            stage=stage,
            margin=margin,
            max_violation=row_violation(linear.matrix, linear.bound(margin), u),
            ttcbf_residual=float(np.min(gaps)),
            meets_rows=bool(np.all(np.isfinite(normalised)) and np.min(normalised) >= -self.tol),
            linearizations=linearizations,
        )

    def _ladder(self, problem: LadderProblem, log: SolveLog) -> StageOutcome:
        """Down the ladder from ``"hard"`` (module docstring)."""
        stages = [("hard", problem.w_full)]
        if problem.w_full > problem.w_plain:
            stages.append(("relaxed", problem.w_plain))
        for stage, margin in stages:
            outcome = self._qp_stage(problem, stage, margin, log)
            if outcome is not None:
                return outcome
        return self._soft_stage(problem, log)

    def _qp_stage(self, problem: LadderProblem, stage: str, margin: float, log: SolveLog) -> StageOutcome | None:
        """
        The QP (E28) of a hard stage, re-checked on the exact TTCBF condition ``g_i(u) >= W`` (None: next stage).

        The rows of offset circles are exact only at their nominal action (the clipped ``u_RL`` first): a solution
        away from it may break the exact, quadratic condition. The rows are then linearised again around that solution
        (exact there) and the QP solved again, ``n_linearizations`` times in all; the first solution that meets the
        exact condition is the stage's.
        """
        linear = problem.linear
        for k in range(1, self.n_linearizations + 1):
            label = stage if k == 1 else f"{stage}@{k}"
            rhs = linear.bound(margin)
            if row_violation(linear.matrix, rhs, problem.target) <= FEASIBILITY_TOL:
                # u_RL meets the rows: it is the QP's optimum, decided here for both back-ends (an interior-point
                # solver returns such an unconstrained optimum only to its tolerance, and the filter would count an
                # intervention, hold a vote and label a safe u_RL "rl-unsafe")
                u = problem.target
                log.statuses.append(f"{label}:u_RL feasible")
            else:
                solution = self.backend.solve(linear.matrix, rhs, problem.low, problem.high, problem.target)
                log.record(label, solution)
                if not self._accept(solution, linear.matrix, rhs, problem.low, problem.high):
                    return None
                u = np.clip(solution.u, problem.low, problem.high)
            outcome = self._outcome(problem, u, stage, margin, linear, k)
            if outcome.meets_rows:
                return outcome
            log.statuses.append(f"{label}:exact condition violated ({outcome.ttcbf_residual:.3g})")
            linear = LinearRows.around(problem.rows, outcome.u)
        return None

    def _soft_stage(self, problem: LadderProblem, log: SolveLog) -> StageOutcome:
        """The ``"soft"`` stage, or ``"emergency"`` where its solution is not accepted (module docstring)."""
        linear, target, low = problem.linear, problem.target, problem.low
        plain = linear.bound(problem.w_plain)
        # no input meets every row: only slow down. The soft problem fixes the steering and trades braking
        # (a_min <= a <= a_RL) against the L1 violation of the rows that braking does not make worse (A_i0 <= 0:
        # obstacles ahead, kerbs). Free steering would buy the obstacle rows' violation back with full lock (their
        # weight grows with v^2) and throw the ego off its path at speed; the rows of a vehicle closing in from behind
        # (up to 9, more than those of the one ahead) would veto the braking or push the ego on into the box: that
        # vehicle has to keep its distance (its rows are still reported in max_violation). The steering is that of
        # u_RL, or, where u_RL breaks a road row, the nearest steering (within the lateral-acceleration limits) that
        # meets every road row with some a in [a_min, a_RL]: braking with the wheels turned towards the kerb would
        # leave the road.
        steering = self._road_steering(problem, plain, log)
        soft_low, soft_high = np.array([low[0], steering]), np.array([target[0], steering])
        # the lane-corridor rows are left to the steering: braking for a drift within the road only slows the ego
        # where it stands, inside the box in the foes' lanes (census, docs/safety_filter.md "Collision census")
        ahead = (linear.matrix[:, 0] <= 0.0) & ~problem.lane
        soft_matrix, soft_rhs = linear.matrix[ahead], plain[ahead]
        # rows violated (or satisfied) everywhere in that box only add a constant to the soft objective beyond these
        # bounds: clipping b there leaves the optimum unchanged and keeps the solver's data well scaled
        reach_low = np.sum(np.minimum(soft_matrix * soft_low, soft_matrix * soft_high), axis=1)
        reach_high = np.sum(np.maximum(soft_matrix * soft_low, soft_matrix * soft_high), axis=1)
        clipped = np.clip(soft_rhs, reach_low - 1.0, reach_high + 1.0)
        solution = self.soft_backend.solve_soft(soft_matrix, clipped, soft_low, soft_high, target)
        log.record("soft", solution)
        emergency = self.emergency_action(low, soft_high)
        if self._accept(solution, np.zeros((0, 2)), np.zeros(0), soft_low, soft_high):
            u = np.clip(solution.u, soft_low, soft_high)
            # certificate: the soft optimum cannot be worse than the two points of its box we know (a_RL, braking)
            at_rl, at_emergency, at_u = self._soft_objective(
                soft_matrix, soft_rhs, target, np.stack([soft_high, emergency, u])
            )
            best_known = min(at_rl, at_emergency)
            if at_u <= best_known + 1e-6 * (1.0 + abs(best_known)):
                # an optimum at an end of the range comes from an interior-point solver only to its tolerance, from
                # inside: the end itself where it is no worse. At a_RL with u_RL's steering that is u_RL as it is:
                # nothing braking-only does better (the violated rows are ones braking makes worse or cannot change)
                if at_rl <= at_u:
                    u = soft_high
                elif at_emergency <= at_u:
                    u = emergency
                return self._outcome(problem, u, "soft", problem.w_plain, linear, 1)
            log.statuses.append("soft:rejected")
        return self._outcome(problem, emergency, "emergency", problem.w_plain, linear, 1)

    def _road_steering(self, problem: LadderProblem, plain: np.ndarray, log: SolveLog) -> float:
        """
        ``tan(delta_f)`` of the soft and emergency stages: ``u_RL``'s where the clipped ``u_RL`` meets the road rows
        (margin ``W(0)``), else that of the hard QP (E28) of the road rows alone over ``[a_min, a_RL] x`` the
        steering box, else (no steering meets them all) :func:`least_violation_steering` at ``a_min`` or ``a_RL``
        when the ego moves at :data:`LEAST_VIOLATION_SPEED` or more (below, u_RL's: the steering cannot take a car
        that creeps off the road within a step, and the rows' steering terms are then their linearisation's only).

        The first case needs no solve: the QP's optimum is ``u_RL`` itself, a corner of its box with no active
        multiplier, which an interior-point solver (Clarabel, back-end ``"cvxpy"``) returns only to about the square
        root of its tolerance (1e-5 at its defaults), from inside the box.

        :param plain: the normalised right-hand sides of every row with the margin ``W(0)``
        """
        target = problem.target
        if self.soft_steering == "rl" or not np.any(problem.road):
            return float(target[1])
        matrix, rhs = problem.linear.matrix[problem.road], plain[problem.road]
        if row_violation(matrix, rhs, target) <= FEASIBILITY_TOL:
            return float(target[1])
        road_high = np.array([target[0], problem.high[1]])
        solution = self.backend.solve(matrix, rhs, problem.low, road_high, target)
        log.record("road", solution)
        if not self._accept(solution, matrix, rhs, problem.low, road_high):
            if problem.speed < LEAST_VIOLATION_SPEED:
                return float(target[1])
            # no steering meets every road row: the one that breaks them least (in the rows' own units, braking or
            # at a_RL), not u_RL's, which may be what is taking the ego off the road
            norms = problem.linear.norms[problem.road]
            accelerations = np.array([problem.low[0], target[0]])
            return least_violation_steering(
                matrix * norms[:, None], rhs * norms, accelerations, problem.low[1], problem.high[1], target[1]
            )
        return float(solution.u[1])

    def _soft_objective(self, matrix: np.ndarray, rhs: np.ndarray, target: np.ndarray, points: np.ndarray) -> np.ndarray:
        """
        ``1/2 |u - u_RL|^2 + rho * sum_i max(0, b_i - A_i u)``, the objective of the soft stage, at every ``u`` of
        ``points``.

        :param points: shape (m, 2)
        :return: shape (m,)
        """
        slack = np.maximum(rhs[:, None] - matrix @ points.T, 0.0)
        return 0.5 * np.sum((points - target) ** 2, axis=1) + self.soft_penalty * np.sum(slack, axis=0)

    @staticmethod
    def emergency_action(low: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Full braking with the steering of ``target`` (the soft stage's: u_RL's or the road-keeping one)."""
        return np.array([low[0], target[1]])

    def __repr__(self) -> str:
        return (
            f"SafetyFilter(constraints={self.constraints}, N={self.n_obstacles}, M={self.n_boundary}, decay={self.decay}, "
            f"gamma={self.gamma}, "
            f"margin={self.margin_form}:{self.margin_gain}, backend={self.backend_name})"
        )
