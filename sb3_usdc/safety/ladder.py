"""The infeasibility ladder of the HOCBF safety filter: from the hard QP (E28) down to full braking.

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
   slack ``s >= 0`` on every normalised row that braking does not make worse (``A_i0 <= 0``; margin ``W(0)``), the
   lane-corridor rows only for braking down to :data:`CORRIDOR_BRAKING_SPEED` at the end of the step
   (:func:`braking_floor_rhs`; below it their drift is the steering's to correct: braking for it crawled the ego
   through the box), the acceleration between ``a_min`` and that of ``u_RL`` and the steering fixed: that of
   ``u_RL`` if the clipped ``u_RL`` meets the road rows, else the solution of the hard QP of the road rows alone
   (the nearest steering, within the lateral-acceleration limits, that keeps the ego on the road; u_RL's if that QP
   fails). Solved exactly
   in one variable for ``"fast"`` and ``"daqp"`` (:class:`~sb3_usdc.safety.qp.ExactSoftQP`), by the cvxpy problem
   (Clarabel) for ``"cvxpy"``. The solution is accepted only if its soft objective is no worse than that of the two ends of its
   acceleration range (a certificate against solvers that report success with a wrong point), and replaced by an
   end of that range where the end is no worse. Where that end is ``u_RL`` itself (the violated rows are ones braking
   makes worse or cannot change, or ``u_RL`` already brakes fully), the action of the box that breaks no exact row
   more than ``u_RL`` and their total less (:func:`~sb3_usdc.safety.pareto.pareto_improvement`, a
   :data:`~sb3_usdc.safety.pareto.PARETO_GRID` lattice; status ``soft:pareto``: steering back towards the lane,
   keeping speed for a vehicle closing in from behind), among the actions that brake no harder than ``u_RL`` as the
   car carries it out (an acceleration below ``-v / dt`` would reverse the ego in the rows' model; it stops the car:
   :func:`~sb3_usdc.safety.pareto.admissible_actions`), and ``u_RL`` as it is where no such action exists:
   ``intervened=False``, ``meets_rows=False``.
5. ``"emergency"``: full braking ``a_lon = a_min`` with the soft stage's steering. Pure numpy, it cannot fail.

**Clearing the conflict zone** (issue 17, item 4; path rows only): where clearing rows are violated (a crossing
vehicle will sweep the ego's path where the ego can no longer stop before it, :meth:`~sb3_usdc.safety.path_rows.
PathRows.clearing`), braking, the answer of stages 4 and 5, stops the ego in that vehicle's way. The ladder then also
tries keeping moving: the least acceleration in ``[a_RL, a_max]`` that meets every clearing row (``a_max`` where none
does), with the same steering, and executes it (stage ``"soft"``, status ``soft:clear``) where, held along the path,
it meets the predicted traffic later than the braking answer held (or never within the prediction horizon:
:meth:`~sb3_usdc.safety.path_rows.PathRows.first_contact`): continuing is then the safer of the two. A vehicle ahead
that the ego would run into counts like the one that would sweep it, so the ladder never trades one for the other
blindly; on a tie it brakes.

A solution is accepted when its status is ``"optimal"`` or ``"inaccurate"``, it is finite, inside the box (to
``tol``) and, for the hard stages, violates no linear row by more than ``tol`` and no exact row by more than ``tol``
(normalised by the row's gradient norm). Non-finite rows count as violated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sb3_usdc.safety.constraints import TTCBFRows, normalize_rows, row_violation
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.daqp_backend import DaqpQP
from sb3_usdc.safety.pareto import PARETO_GRID, admissible_actions, pareto_improvement
from sb3_usdc.safety.qp import FEASIBILITY_TOL, ExactQP, ExactSoftQP, QPSolution

BACKENDS = ("fast", "cvxpy", "daqp")
"""The hard-QP back-ends: the exact dual active set (plain Python), cvxpy with Clarabel, and DAQP (a dual active set in
C)."""
SOFT_STEERINGS = ("road", "rl")
STAGES = ("none", "hard", "relaxed", "soft", "emergency")
LEAST_VIOLATION_SPEED = 1.0
"""Speed (m/s) from which the soft stage steers to break the road rows least where no steering meets them."""
CORRIDOR_BRAKING_SPEED = 5.0
"""Speed (m/s) down to which the soft stage brakes for a lane-corridor row (:func:`braking_floor_rhs`): twice the
2.5 m/s at which braking for the corridor crawled the ego through the box (census seed 777014)."""


def braking_floor_rhs(matrix: np.ndarray, rhs: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """
    The right-hand sides with which rows ``A u >= b`` that braking helps (``A_i0 <= 0``) count, in the soft problem
    (fixed steering), only the violation that braking down to the acceleration of ``floor`` removes: the violation
    ``max(0, b'_i - A_i u)`` with ``b'_i = b_i - max(0, b_i - A_i floor)`` is, up to the constant ``max(0, b_i - A_i
    floor)``, that of ``u`` with its acceleration read as ``max(a, a_floor)``. Braking harder than ``a_floor`` buys
    nothing on these rows; a row met at ``floor`` keeps its ``b_i``.

    :param matrix: rows, shape (n, 2), ``A_i0 <= 0``
    :param rhs: right-hand sides, shape (n,)
    :param floor: ``(a_floor, tan(delta_f))`` with the soft problem's steering
    """
    return rhs - np.maximum(rhs - matrix @ floor, 0.0)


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


def make_backend(name: str, n_rows: int, soft_penalty: float = 100.0) -> ExactQP | CvxpyQP | DaqpQP:
    """
    The hard-QP back-end called ``name`` (one of :data:`BACKENDS`).

    :param name: ``"fast"``, ``"cvxpy"`` or ``"daqp"``
    :param n_rows: most rows of a problem (the cvxpy problems are built for this size)
    :param soft_penalty: ``rho`` of the soft problem (cvxpy's soft stage)
    :raises ValueError: for an unknown name
    """
    if name == "fast":
        return ExactQP()
    if name == "cvxpy":
        return CvxpyQP(n_rows, soft_penalty)
    if name == "daqp":
        return DaqpQP()
    raise ValueError(f"Unknown QP back-end {name!r}, expected one of {BACKENDS}")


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
    :param clearing: True for the clearing rows (``constraints="path"``: a conflict the ego can no longer stop
        before, cleared only by keeping moving; :meth:`~sb3_usdc.safety.path_rows.PathRows.clearing`), shape (k,)
    :param contact_time: ``accelerations -> times``: the first predicted contact with the traffic (s, ``inf``: none
        within the prediction horizon) of the ego holding each longitudinal acceleration along its path
        (:meth:`~sb3_usdc.safety.path_rows.PathRows.first_contact`); None: no clearing (the paper's rows)
    :param low: the QP box with the filter's steering limits (:meth:`SafetyFilter.steering_limits`)
    :param high: upper end of that box
    :param target: the clipped ``u_RL``
    :param w_full: ``W(sigma_JU)``
    :param w_plain: ``W(0)``
    :param speed: the ego's speed (m/s)
    :param dt: the step (s)
    """

    rows: TTCBFRows
    linear: LinearRows
    road: np.ndarray
    lane: np.ndarray
    clearing: np.ndarray
    low: np.ndarray
    high: np.ndarray
    target: np.ndarray
    w_full: float
    w_plain: float
    speed: float
    dt: float
    contact_time: Callable[[np.ndarray], np.ndarray] | None = None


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


class InfeasibilityLadder:
    """
    The ladder of stages below ``"none"`` (module docstring) over one back-end.

    :param backend: the hard-QP back-end (:func:`make_backend`)
    :param n_linearizations: most linearisations of the rows per hard stage
    :param soft_penalty: ``rho`` of the soft stage
    :param soft_steering: steering of the ``soft`` and ``emergency`` stages (:data:`SOFT_STEERINGS`)
    :param tol: acceptance tolerance on normalised rows and on the box
    """

    def __init__(
        self, backend: ExactQP | CvxpyQP | DaqpQP, n_linearizations: int, soft_penalty: float, soft_steering: str, tol: float
    ):
        self.backend = backend
        # the soft stage: the cvxpy problem for the reference back-end, the exact one-variable solver otherwise
        self.soft_backend = backend if isinstance(backend, CvxpyQP) else ExactSoftQP(soft_penalty)
        self.n_linearizations = n_linearizations
        self.soft_penalty = soft_penalty
        self.soft_steering = soft_steering
        self.tol = tol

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

    def run(self, problem: LadderProblem, log: SolveLog) -> StageOutcome:
        """Down the ladder from ``"hard"`` (module docstring); every solve is recorded in ``log``."""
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
        # the lane-corridor rows count only for braking down to CORRIDOR_BRAKING_SPEED (at the end of the step), and
        # not at all below it: braking for a drift within the road at low speed only slows the ego where it stands,
        # inside the box in the foes' lanes (census seed 777014), while at speed in a turn it is the drift's remedy
        floor = np.array([(CORRIDOR_BRAKING_SPEED - problem.speed) / problem.dt, steering])
        lane = problem.lane if floor[0] < target[0] else np.zeros_like(problem.lane)
        soft_rhs = plain.copy()
        soft_rhs[lane] = braking_floor_rhs(linear.matrix[lane], plain[lane], floor)
        ahead = (linear.matrix[:, 0] <= 0.0) & (~problem.lane | lane)
        soft_matrix, soft_rhs = linear.matrix[ahead], soft_rhs[ahead]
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
                u = self._clear_or(problem, u, plain, log)
                if np.array_equal(u, target):
                    u = self._better_than_rl(problem, log)
                return self._outcome(problem, u, "soft", problem.w_plain, linear, 1)
            log.statuses.append("soft:rejected")
        u = self._clear_or(problem, emergency, plain, log)
        return self._outcome(problem, u, "emergency" if u is emergency else "soft", problem.w_plain, linear, 1)

    def _better_than_rl(self, problem: LadderProblem, log: SolveLog) -> np.ndarray:
        """
        Where braking cannot improve on ``u_RL``: the action of the box that breaks no exact row more than ``u_RL``
        and their total less (:func:`~sb3_usdc.safety.pareto.pareto_improvement`, margin ``W(0)``), e.g. steering
        back towards the lane or keeping speed for a vehicle closing in from behind; ``u_RL`` itself where none does.
        ``u_RL`` is judged as the ego carries it out and only actions that brake no harder are searched
        (:func:`~sb3_usdc.safety.pareto.admissible_actions`): at rest the rows' model moves the ego backwards under a
        negative acceleration, and a search of the whole box braked with full lock at the stop line and held the ego
        for good (census: 4 more frozen left turns in 200); a search of the actions that do not reverse it held it
        standing, for a lane-corridor row, which braking is not to answer.
        """
        target = problem.target
        if self._outcome(problem, target, "soft", problem.w_plain, problem.linear, 1).meets_rows:
            return target
        low, carried_out = admissible_actions(problem.low, problem.high, target, problem.speed, problem.dt)
        better = pareto_improvement(
            problem.rows, carried_out, low, problem.high, problem.w_plain, problem.linear.norms, PARETO_GRID
        )
        if better is None:
            return target
        log.statuses.append("soft:pareto")
        return better

    def _clear_or(self, problem: LadderProblem, braking: np.ndarray, plain: np.ndarray, log: SolveLog) -> np.ndarray:
        """
        ``braking`` (the soft or emergency answer) or, where it breaks a clearing row and keeping moving meets the
        predicted traffic later (or never), the clearing action (module docstring, "Clearing the conflict zone").

        :param plain: the normalised right-hand sides of every row with the margin ``W(0)``
        """
        linear = problem.linear
        clearing = problem.clearing & (linear.matrix[:, 0] > 0.0)
        if problem.contact_time is not None and row_violation(linear.matrix[clearing], plain[clearing], braking) > self.tol:
            # each clearing row is a lower bound on the acceleration for the fixed steering: the least that meets all
            needed = (plain[clearing] - linear.matrix[clearing, 1] * braking[1]) / linear.matrix[clearing, 0]
            go = np.array([np.clip(np.max(needed), problem.target[0], problem.high[0]), braking[1]])
            t_braking, t_go = problem.contact_time(np.array([braking[0], go[0]]))
            if t_go > t_braking:
                log.statuses.append(f"soft:clear (contact in {t_go:.2f} s, braking {t_braking:.2f} s)")
                return go
        return braking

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
