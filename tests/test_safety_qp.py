"""QP back-ends (E28): the fast exact one vs cvxpy + Clarabel and exact arithmetic, statuses, and the infeasibility ladder."""

import pickle
from fractions import Fraction

import numpy as np
import pytest

from sb3_usdc.safety import qp
from sb3_usdc.safety.constraints import TTCBFRows, normalize_rows, row_violation
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.filter import SafetyFilter
from sb3_usdc.safety.ladder import InfeasibilityLadder, LadderProblem, LinearRows, SolveLog, StageOutcome, make_backend
from sb3_usdc.safety.qp import FEASIBILITY_TOL, ExactQP, ExactSoftQP, QPSolution
from sb3_usdc.safety.synthetic import random_scenes
from sb3_usdc.scene import Scene

LOW = np.array([-5.0, -1.0])
HIGH = np.array([3.0, 1.0])


def random_feasible_problem(rng: np.random.Generator, n_rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    feasible = rng.uniform(LOW, HIGH)
    matrix = rng.normal(size=(n_rows, 2))
    rhs = matrix @ feasible - rng.exponential(0.5, size=n_rows) * (rng.random(n_rows) < 0.8)
    matrix, rhs, _ = normalize_rows(matrix, rhs)
    u_ref = rng.uniform(LOW - 2.0, HIGH + 2.0)
    return matrix, rhs, u_ref


def test_fast_and_cvxpy_agree_on_random_feasible_problems():
    rng = np.random.default_rng(0)
    tight = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
    fast, reference = ExactQP(), CvxpyQP(n_rows=30, solver_options=tight)
    active = 0
    for _ in range(1000):
        n_rows = int(rng.integers(1, 31))
        matrix, rhs, u_ref = random_feasible_problem(rng, n_rows)
        a, b = fast.solve(matrix, rhs, LOW, HIGH, u_ref), reference.solve(matrix, rhs, LOW, HIGH, u_ref)
        assert a.status == "optimal" and b.status in ("optimal", "inaccurate"), (a, b)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        assert row_violation(matrix, rhs, a.u) <= 1e-9
        assert np.all(a.u >= LOW - 1e-9) and np.all(a.u <= HIGH + 1e-9)
        active += a.raw_status != "unconstrained"
    assert active > 700  # most problems have active rows


def test_infeasible_problem_is_reported_by_both_backends():
    matrix, rhs, _ = normalize_rows(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 0.0]))  # a >= 1 and a <= 0
    for backend in (ExactQP(), CvxpyQP(n_rows=4)):
        solution = backend.solve(matrix, rhs, LOW, HIGH, np.zeros(2))
        assert solution.status == "infeasible" and solution.u is None
    # outside the box only
    matrix, rhs, _ = normalize_rows(np.array([[1.0, 0.0]]), np.array([4.0]))
    assert ExactQP().solve(matrix, rhs, LOW, HIGH, np.zeros(2)).status == "infeasible"


# --- the fast back-end on degenerate problems --------------------------------------------------------------------


def unit_rows(rows: list[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """``A`` and ``b`` of the rows ``a0 u0 + a1 u1 >= b`` given as ``(a0, a1, b)``, normalised; zero rows are kept
    as they are (``normalize_rows`` would make ``0 >= b`` into ``0 >= +-1``)."""
    table = np.array(rows, dtype=float).reshape(-1, 3)
    norms = np.linalg.norm(table[:, :2], axis=1, keepdims=True)
    table /= np.where(norms > 0.0, norms, 1.0)
    return table[:, :2], table[:, 2]


@pytest.mark.parametrize(
    "rows, u_ref, expected",
    [
        # duplicate and parallel rows
        ([(1, 0, 1), (1, 0, 1)], (0, 0), (1, 0)),
        ([(1, 0, 1), (2, 0, 4)], (0, 0), (2, 0)),
        ([(1, 0, 1), (1, 0, 1), (0, 1, 0.5), (0, 2, 1)], (0, 0), (1, 0.5)),
        # zero rows: 0 >= b holds for b <= 0 (or within the tolerance), else nowhere
        ([(0, 0, -1), (1, 0, 1)], (0, 0), (1, 0)),
        ([(0, 0, 1e-10), (1, 0, 1)], (0, 0), (1, 0)),
        ([(0, 0, 1)], (0, 0), None),
        ([(0, 0, 0.5), (1, 0, 2.5)], (0, 0), None),
        # u0 + u1 >= 4 meets the box [-5, 3] x [-1, 1] only at its corner (3, 1); so do the other rows (all active)
        ([(1, 1, 4)], (0, 0), (3, 1)),
        ([(1, 1, 4), (1, -1, 2), (1, 0, 3), (2, 1, 7)], (0, 0), (3, 1)),
        ([(1, 0, 3)], (0, 0.5), (3, 0.5)),
        # u_ref outside the box: its clipped value, or the segment of u0 + u1 = -1 in the box, from (0, -1) to (-2, 1)
        ([(0, 1, -0.5)], (10, 5), (3, 1)),
        ([(0, 1, 0.5)], (10, 0), (3, 0.5)),
        ([(1, 1, -1)], (-10, -3), (-2, 1)),
        # infeasible, every row reachable in the box: u0, u1 >= 0 with u0 + u1 <= -1; an empty strip 1 <= u0 <= 1 - 1e-6
        ([(1, 0, 0), (0, 1, 0), (-1, -1, 1)], (0.5, 0.5), None),
        ([(1, 0, 1), (-1, 0, -1 + 1e-6)], (0, 0), None),
        # a strip empty by less than the tolerance counts as feasible
        ([(1, 0, 1), (-1, 0, -1 + 1e-10)], (0, 0), (1, 0)),
    ],
)
def test_fast_backend_on_degenerate_problems(rows, u_ref, expected):
    matrix, rhs = unit_rows(rows)
    solution = ExactQP().solve(matrix, rhs, LOW, HIGH, np.array(u_ref, dtype=float))
    if expected is None:
        assert solution.status == "infeasible" and solution.u is None, solution
    else:
        assert solution.status == "optimal", solution
        np.testing.assert_allclose(solution.u, expected, atol=1e-9)


@pytest.mark.parametrize("angle", [1e-2, 1e-4, 1e-7, 1e-13])
def test_fast_backend_on_nearly_parallel_rows(angle):
    """
    ``(cos e, +-sin e) u >= 1``: the optimum from the origin is their vertex ``(1 / cos e, 0)``. Below
    ``sin^2 e = tol / 2`` the projection onto either row, ``(cos e, +-sin e)``, meets the other within the tolerance.
    """
    matrix = np.array([[np.cos(angle), np.sin(angle)], [np.cos(angle), -np.sin(angle)]])
    solution = ExactQP().solve(matrix, np.ones(2), LOW, HIGH, np.zeros(2))
    assert solution.status == "optimal"
    assert row_violation(matrix, np.ones(2), solution.u) <= FEASIBILITY_TOL
    atol = 1e-9 if 2 * np.sin(angle) ** 2 > FEASIBILITY_TOL else 1e-9 + angle
    np.testing.assert_allclose(solution.u, [1 / np.cos(angle), 0.0], atol=atol)


def exact_distance(matrix: np.ndarray, rhs: np.ndarray, u_ref: np.ndarray, relax: float) -> Fraction | None:
    """
    ``|u* - u_ref|^2`` of the QP with the rows (box included) relaxed by ``relax``, in rational arithmetic (None if
    infeasible): the nearest feasible one of ``u_ref``, its projections onto the rows and the vertices of two rows.
    """
    g = [(Fraction(a), Fraction(b)) for a, b in np.concatenate([matrix, np.eye(2), -np.eye(2)]).tolist()]
    c = [Fraction(v) - Fraction(relax) for v in np.concatenate([rhs, LOW, -HIGH]).tolist()]
    ref = [Fraction(v) for v in u_ref.tolist()]
    candidates = [tuple(ref)]
    for (a, b), ci in zip(g, c, strict=True):
        if a or b:
            k = (ci - a * ref[0] - b * ref[1]) / (a * a + b * b)
            candidates.append((ref[0] + k * a, ref[1] + k * b))
    for i, ((ai, bi), ci) in enumerate(zip(g, c, strict=True)):
        for (aj, bj), cj in zip(g[:i], c[:i], strict=True):
            if det := ai * bj - bi * aj:
                candidates.append(((ci * bj - cj * bi) / det, (ai * cj - aj * ci) / det))
    feasible = [u for u in candidates if all(a * u[0] + b * u[1] >= ci for (a, b), ci in zip(g, c, strict=True))]
    return min(((u[0] - ref[0]) ** 2 + (u[1] - ref[1]) ** 2 for u in feasible), default=None)


def degenerate_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows through one point (a box corner or inside), some in nearly antiparallel pairs (1e-9 to 1e-6 rad off),
    some zero, half of them with b moved by +-1e-10 to 1e-8."""
    point = [LOW, HIGH, np.array([LOW[0], HIGH[1]]), rng.uniform(LOW, HIGH)][rng.integers(4)]
    n_pairs, n_single = int(rng.integers(0, 3)), int(rng.integers(1, 3))
    theta = rng.uniform(0, 2 * np.pi, n_pairs + n_single)
    turn = np.concatenate([theta[:n_pairs] + np.pi + 10.0 ** rng.uniform(-9, -6, n_pairs), theta])
    matrix = np.column_stack([np.cos(turn), np.sin(turn)])
    matrix[rng.random(len(matrix)) < 0.1] = 0.0
    shift = rng.choice([-1.0, 1.0], len(matrix)) * 10.0 ** rng.uniform(-10, -8, len(matrix)) * (rng.random(len(matrix)) < 0.5)
    matrix, rhs, _ = normalize_rows(matrix, matrix @ point + shift)
    return matrix, rhs, rng.uniform(LOW - 2.0, HIGH + 2.0)


def test_fast_backend_matches_exact_arithmetic_on_degenerate_problems():
    """
    Feasible (exactly): optimal within the tolerance and no farther than the exact optimum; infeasible even with
    the rows relaxed by the tolerance: infeasible; in between, either. Covers the line search.
    """
    rng = np.random.default_rng(3)
    backend, seen = ExactQP(), set()
    for _ in range(300):
        matrix, rhs, u_ref = degenerate_problem(rng)
        solution = backend.solve(matrix, rhs, LOW, HIGH, u_ref)
        exact, relaxed = exact_distance(matrix, rhs, u_ref, 0.0), exact_distance(matrix, rhs, u_ref, FEASIBILITY_TOL)
        seen.add(solution.raw_status)
        if relaxed is None:
            assert solution.status == "infeasible", solution
        if exact is not None:
            assert solution.status == "optimal", solution
        if solution.status == "optimal":
            assert row_violation(matrix, rhs, solution.u) <= FEASIBILITY_TOL
            assert np.all(solution.u >= LOW - FEASIBILITY_TOL) and np.all(solution.u <= HIGH + FEASIBILITY_TOL)
            distance = float(np.sum((solution.u - u_ref) ** 2))
            assert float(relaxed) * (1 - 1e-9) - 1e-12 <= distance
            if exact is not None:
                assert distance <= float(exact) * (1 + 1e-6) + 1e-9
    assert {"line search", "line search: no feasible point", "rows inconsistent", "two active rows"} <= seen, seen


def test_line_search_alone_agrees_with_the_active_set_method(monkeypatch):
    """With no steps for the dual active-set method, the line search decides every problem: the same answers."""
    rng = np.random.default_rng(4)
    problems = [random_feasible_problem(rng, int(rng.integers(1, 31))) for _ in range(150)]
    problems += [
        (*normalize_rows(rng.normal(size=(n, 2)), rng.normal(0.0, 1.5, n))[:2], rng.uniform(LOW - 2, HIGH + 2))
        for n in range(1, 50)
    ]
    expected = [ExactQP().solve(matrix, rhs, LOW, HIGH, u_ref) for matrix, rhs, u_ref in problems]
    monkeypatch.setattr(qp, "_MAX_STEPS_PER_ROW", 0)
    for (matrix, rhs, u_ref), reference in zip(problems, expected, strict=True):
        solution = ExactQP().solve(matrix, rhs, LOW, HIGH, u_ref)
        assert solution.status == reference.status, (solution, reference)
        assert solution.raw_status.startswith("line search") or reference.raw_status == "unconstrained"
        if solution.status == "optimal":
            np.testing.assert_allclose(solution.u, reference.u, atol=1e-9)


def test_soft_problem_is_always_solved_within_the_box():
    matrix, rhs, _ = normalize_rows(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 0.0, 5.0]))
    solution = CvxpyQP(n_rows=3).solve_soft(matrix, rhs, LOW, HIGH, np.array([2.0, 0.0]))
    assert solution.status == "optimal"
    assert np.all(solution.u >= LOW - 1e-7) and np.all(solution.u <= HIGH + 1e-7)
    assert solution.u[1] == pytest.approx(1.0, abs=1e-6)  # pushed to the box edge towards the violated row


def test_cvxpy_statuses_are_mapped(monkeypatch):
    import clarabel
    import cvxpy as cp

    backend = CvxpyQP(n_rows=2)
    matrix, rhs, _ = normalize_rows(np.array([[1.0, 1.0]]), np.array([0.5]))
    backend.solve(matrix, rhs, LOW, HIGH, np.zeros(2))  # builds the problems
    real_solver = clarabel.DefaultSolver

    class RelabelledSolver:
        """Clarabel, whose solution is reported under the class's ``status``."""

        status = "Solved"

        def __init__(self, *args):
            self.solution = real_solver(*args).solve()

        def solve(self):
            return self

        def __getattr__(self, name):
            return getattr(self.solution, name)

    monkeypatch.setattr(clarabel, "DefaultSolver", RelabelledSolver)
    # Clarabel status -> cvxpy's (the raw status) -> ours
    for clarabel_status, raw, expected in [
        ("AlmostSolved", "optimal_inaccurate", "inaccurate"),
        ("AlmostPrimalInfeasible", "infeasible_inaccurate", "infeasible"),
        ("MaxIterations", "user_limit", "failed"),
        ("NumericalError", "solver_error", "failed"),
        ("DualInfeasible", "unbounded", "failed"),
    ]:
        RelabelledSolver.status = clarabel_status
        solution = backend.solve(matrix, rhs, LOW, HIGH, np.zeros(2))
        assert solution.status == expected and solution.raw_status == raw
        assert (solution.u is None) == (expected not in ("optimal", "inaccurate"))

    def raise_error(*args, **kwargs):
        raise cp.error.SolverError("boom")

    monkeypatch.setattr(clarabel, "DefaultSolver", raise_error)
    solution = backend.solve(matrix, rhs, LOW, HIGH, np.zeros(2))
    assert solution.status == "failed" and "boom" in solution.raw_status
    monkeypatch.undo()
    nan_rhs = np.array([np.nan])
    assert backend.solve(matrix, nan_rhs, LOW, HIGH, np.zeros(2)).status == "failed"  # Clarabel: NumericalError


@pytest.mark.parametrize("options", [{}, dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)])
def test_cvxpy_backend_gives_what_problem_solve_gives(options):
    """The back-end bypasses ``Problem.solve`` with cvxpy's own Clarabel data: same status, bit-identical solution."""
    import cvxpy as cp

    rng = np.random.default_rng(2)
    backend = CvxpyQP(n_rows=30, solver_options=options)
    seen = set()
    for i in range(200):
        n_rows = int(rng.integers(1, 31))
        if i % 4 < 2:
            matrix, rhs, u_ref = random_feasible_problem(rng, n_rows)
        else:
            matrix, rhs, _ = normalize_rows(rng.normal(size=(n_rows, 2)), rng.normal(0.0, 1.5, size=n_rows))
            u_ref = rng.uniform(LOW - 2.0, HIGH + 2.0)
        kind = ("hard", "soft")[i % 2]
        solution = (backend.solve, backend.solve_soft)[i % 2](matrix, rhs, LOW, HIGH, u_ref)
        compiled = backend._problems[kind]
        padded_a, padded_b = np.zeros((30, 2)), np.full(30, -1.0)
        padded_a[:n_rows], padded_b[:n_rows] = matrix, rhs
        for name, value in zip(("matrix", "rhs", "u_ref", "low", "high"), (padded_a, padded_b, u_ref, LOW, HIGH), strict=True):
            compiled.parameters[name].value = value
        compiled.problem.solve(solver=cp.CLARABEL, warm_start=False, **options)
        assert solution.raw_status == compiled.problem.status
        if solution.u is None:
            assert solution.status == "infeasible"
        else:
            np.testing.assert_array_equal(solution.u, compiled.variable.value)
        seen.add((kind, solution.status))
    assert seen == {("hard", "optimal"), ("hard", "infeasible"), ("soft", "optimal")}


def test_cvxpy_backend_falls_back_to_problem_solve_on_other_cvxpy_versions(monkeypatch):
    """Another cvxpy version than the supported one: Problem.solve with a warning, the same solutions."""
    import cvxpy as cp

    from sb3_usdc.safety import cvxpy_backend

    assert cvxpy_backend.cvxpy_internals_supported(cp.__version__), "the installed cvxpy is the supported one"
    assert cvxpy_backend.cvxpy_internals_supported("1.9.0") and not cvxpy_backend.cvxpy_internals_supported("1.10.0")
    rng = np.random.default_rng(5)
    problems = [random_feasible_problem(rng, int(rng.integers(1, 11))) for _ in range(10)]
    direct = CvxpyQP(n_rows=10)
    direct.solve(*problems[0][:2], LOW, HIGH, problems[0][2])  # builds its problems (lazily) before the patch
    monkeypatch.setattr(cp, "__version__", "1.10.0")
    fallback = CvxpyQP(n_rows=10)
    with pytest.warns(UserWarning, match="Problem.solve"):
        fallback.solve(*problems[0][:2], LOW, HIGH, problems[0][2])
    assert all(isinstance(p, cvxpy_backend._ProblemSolve) for p in fallback._problems.values())
    for matrix, rhs, u_ref in problems:
        for method in ("solve", "solve_soft"):
            a = getattr(direct, method)(matrix, rhs, LOW, HIGH, u_ref)
            b = getattr(fallback, method)(matrix, rhs, LOW, HIGH, u_ref)
            assert a.status == b.status and a.raw_status == b.raw_status
            np.testing.assert_array_equal(a.u, b.u)
    assert all(isinstance(p, cvxpy_backend._ParametricClarabel) for p in direct._problems.values())
    # asked for explicitly: no warning
    monkeypatch.undo()
    explicit = CvxpyQP(n_rows=10, bypass_problem_solve=False)
    explicit.solve(*problems[0][:2], LOW, HIGH, problems[0][2])
    assert all(isinstance(p, cvxpy_backend._ProblemSolve) for p in explicit._problems.values())


def test_cvxpy_backend_pickles_without_its_problem():
    backend = CvxpyQP(n_rows=3)
    matrix, rhs, _ = normalize_rows(np.array([[1.0, 0.0]]), np.array([1.0]))
    backend.solve(matrix, rhs, LOW, HIGH, np.zeros(2))
    clone = pickle.loads(pickle.dumps(backend))
    assert clone._problems is None
    np.testing.assert_allclose(clone.solve(matrix, rhs, LOW, HIGH, np.zeros(2)).u, [1.0, 0.0], atol=1e-7)


def test_unknown_backend_is_rejected():
    with pytest.raises(ValueError, match="back-end"):
        make_backend("osqp", 3)


# --- the ladder on scenes -------------------------------------------------------------------------------------


def scene_ahead(distance: float, speed: float = 8.0, dt: float = 0.1) -> Scene:
    """Ego (rear axle at the origin, heading +x) behind a stopped car whose rear circle is ``distance`` ahead."""
    centers = np.array([[distance, 0.0], [distance + 1.55, 0.0], [distance + 3.1, 0.0]])
    return Scene(
        ego_state=np.array([0.0, 0.0, speed, 0.0]),
        wheelbase=2.5,
        ego_circle_offsets=np.array([-0.3, 1.25, 2.8]),
        ego_radius=1.1,
        obstacle_centers=centers,
        obstacle_radii=np.full(3, 1.1),
        obstacle_velocities=np.zeros((3, 2)),
        dt=dt,
    )


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_ladder_stages(backend):
    flt = SafetyFilter(constraints="paper", backend=backend, margin_gain=1.0)  # E24-E27 in front of a car
    full_throttle = np.array([3.0, 0.0])
    far = flt.solve(scene_ahead(60.0), full_throttle)
    assert far.stage == "none" and np.allclose(far.action, full_throttle) and far.statuses == []
    # with alpha(h) = lambda h the rows bind only in a narrow band of gaps (the acceleration enters with dt^2)
    results = [flt.solve(scene_ahead(gap), full_throttle) for gap in np.arange(17.0, 20.0, 0.05)]
    near = next(r for r in results if r.stage == "hard")
    assert near.action[0] < 3.0 and near.max_violation <= 1e-6 and near.ttcbf_residual >= -1e-6
    # a large uncertainty margin is infeasible where the plain TTCBF is not: "relaxed"
    relaxed = flt.solve(scene_ahead(20.0), full_throttle, sigma_ju=1e5)
    assert relaxed.stage == "relaxed" and relaxed.margin > far.margin and relaxed.max_violation <= 1e-6
    # too close to stop: soft rows, box kept
    soft = flt.solve(scene_ahead(6.0), full_throttle)
    assert soft.stage == "soft" and soft.max_violation > 0
    assert soft.action[0] == pytest.approx(-5.0, abs=1e-5) and -np.pi / 4 - 1e-9 <= soft.action[1] <= np.pi / 4 + 1e-9


class FailingBackend:
    """A back-end whose every solve fails (or returns garbage)."""

    def __init__(self, outcome: str):
        self.outcome = outcome

    def solve(self, matrix, rhs, low, high, u_ref) -> QPSolution:
        if self.outcome == "garbage":  # claims optimal, returns the (infeasible) reference
            return QPSolution(u_ref.copy(), "optimal", 0.0, "lying")
        if self.outcome == "nan":
            return QPSolution(np.full(2, np.nan), "inaccurate", 0.0, "nan")
        return QPSolution(None, "failed", 0.0, "solver_error")

    solve_soft = solve


@pytest.mark.parametrize("outcome", ["failed", "garbage", "nan"])
def test_solver_failures_never_return_u_rl(outcome):
    flt = SafetyFilter()
    flt.ladder.backend = flt.ladder.soft_backend = FailingBackend(outcome)
    u_rl = np.array([3.0, 0.3])
    result = flt.solve(scene_ahead(10.0), u_rl)
    assert result.stage == "emergency"
    assert not np.allclose(result.action, u_rl)
    assert result.action[0] == -5.0
    # hard, soft (no uncertainty: no relaxed stage); a lying soft solve is caught by the objective certificate
    assert [s.split(":")[0] for s in result.statuses][:2] == ["hard", "soft"]


def test_hard_failure_falls_to_soft_when_only_the_hard_backend_fails():
    flt = SafetyFilter()
    flt.ladder.backend = FailingBackend("failed")
    result = flt.solve(scene_ahead(10.0), np.array([3.0, 0.0]), sigma_ju=1.0)
    assert result.stage == "soft" and [s.split(":")[0] for s in result.statuses] == ["hard", "relaxed", "soft"]


def test_filter_steering_is_limited_by_lateral_acceleration_unless_u_rl_steers_more():
    flt = SafetyFilter(max_lateral_acceleration=4.0)
    low, high = flt.steering_limits(LOW, HIGH, np.array([0.0, 0.5]), speed=10.0, wheelbase=2.5)
    np.testing.assert_allclose([low[1], high[1]], [-0.1, 0.5])  # 4 * 2.5 / 10^2 = 0.1, and u_RL's own 0.5
    low, high = flt.steering_limits(LOW, HIGH, np.array([0.0, 0.0]), speed=1.0, wheelbase=2.5)
    np.testing.assert_allclose([low[1], high[1]], [-1.0, 1.0])  # slow: the whole box
    unlimited = SafetyFilter(max_lateral_acceleration=None).steering_limits(LOW, HIGH, np.zeros(2), 10.0, 2.5)
    np.testing.assert_allclose(unlimited, (LOW, HIGH))


def linear_ladder(
    flt: SafetyFilter,
    matrix: np.ndarray,
    rhs: np.ndarray,
    road: np.ndarray,
    target: np.ndarray,
    statuses: list | None = None,
    speed: float = 8.0,
    dt: float = 0.1,
    lane: np.ndarray | None = None,
    clearing: np.ndarray | None = None,
    contact_time=None,
) -> StageOutcome:
    """
    The ladder on rows that are linear in u, ``g_i(u) = A_i u - b_i`` (no margin), over the box LOW, HIGH; ``lane``
    marks lane-corridor rows among the road rows (default none).
    """
    rows = TTCBFRows(h=np.ones(len(rhs)), coefficients=np.column_stack([-rhs, matrix, np.zeros((len(rhs), 2))]))
    lane = np.zeros(len(rhs), dtype=bool) if lane is None else lane
    clearing = np.zeros(len(rhs), dtype=bool) if clearing is None else clearing
    problem = LadderProblem(
        rows=rows, linear=LinearRows.around(rows, target), road=road, lane=lane, clearing=clearing, low=LOW, high=HIGH,
        target=target, w_full=0.0, w_plain=0.0, speed=speed, dt=dt, contact_time=contact_time,
    )  # fmt: skip
    log = SolveLog()
    outcome = flt.ladder.run(problem, log)
    if statuses is not None:
        statuses.extend(log.statuses)
    return outcome


def test_soft_stage_brakes_for_the_car_ahead_whatever_the_car_behind_wants():
    """Infeasible both ways (a car ahead wants a <= -10, one closing from behind a >= 5): brake, do not trade."""
    flt = SafetyFilter()
    matrix, rhs = np.array([[-1.0, 0.0], [1.0, 0.0]]), np.array([10.0, 5.0])
    outcome = linear_ladder(flt, matrix, rhs, np.zeros(2, dtype=bool), np.array([2.0, 0.3]))
    assert outcome.stage == "soft" and not outcome.meets_rows
    np.testing.assert_allclose(outcome.u, [-5.0, 0.3], atol=1e-6)
    assert outcome.max_violation == pytest.approx(10.0)  # the rear row is still reported


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
@pytest.mark.parametrize("speed, braking", [(2.0, 2.0), (4.8, 2.0), (5.0, 0.0), (5.2, -2.0)])
def test_soft_stage_does_not_brake_for_a_lane_corridor_row_at_low_speed(backend, speed, braking):
    """
    A drift the steering cannot correct within a step (a road row that no input meets, braking helps a little): as a
    kerb row the soft stage brakes for it; as a lane-corridor row, where the ego would not keep CORRIDOR_BRAKING_SPEED
    (5 m/s) even at u_RL's acceleration (2 m/s^2 for 0.1 s: up to 4.8 m/s), it leaves it to the steering and keeps
    u_RL's acceleration (census, seed 777014: braking for the corridor crawled the ego through the box at 2.5 m/s for
    7 s); faster, it brakes only down to 5 m/s at the end of the step: ``a = (5 - v) / 0.1``.
    """
    flt = SafetyFilter(backend=backend)
    matrix, rhs, road, target = np.array([[-0.1, 1.0]]), np.array([2.0]), np.array([True]), np.array([2.0, 0.3])
    kerb = linear_ladder(flt, matrix, rhs, road, target, speed=speed)
    corridor = linear_ladder(flt, matrix, rhs, road, target, speed=speed, lane=np.array([True]))
    assert kerb.stage == corridor.stage == "soft"
    assert kerb.u[0] == pytest.approx(-5.0, abs=1e-6)  # braking buys 0.1 per m/s^2 at a weight of rho = 100
    # least-violation steering tan = 1; the corridor row counts down to its floor, the kink of the soft objective
    assert corridor.u[0] == pytest.approx(braking, abs=1e-6)
    assert kerb.u[1] == pytest.approx(corridor.u[1])  # the same least-violation steering


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_soft_stage_brakes_for_a_lane_corridor_row_at_speed(backend):
    """
    At speed (8 m/s, the right turn's raw soft u_RL of session 10) the same corridor row counts like a kerb row down
    to CORRIDOR_BRAKING_SPEED: here a_floor = (5 - 8) / 0.1 = -30 is below a_min, so the soft stage brakes fully, and
    with a floor inside the range it brakes only down to the floor (u_RL executed no longer: intervened).
    """
    flt = SafetyFilter(backend=backend)
    matrix, rhs, road, target = np.array([[-0.1, 1.0]]), np.array([2.0]), np.array([True]), np.array([2.0, 0.3])
    corridor = linear_ladder(flt, matrix, rhs, road, target, speed=8.0, lane=np.array([True]))
    assert corridor.stage == "soft" and not corridor.meets_rows
    np.testing.assert_allclose(corridor.u, [-5.0, 1.0], atol=1e-6)  # full braking, least-violation steering
    # an obstacle row ahead that braking fully meets decides alone where the corridor row's floor is reached first
    matrix, rhs = np.array([[-0.1, 1.0], [-1.0, 0.0]]), np.array([2.0, 1.0])
    road, lane = np.array([True, False]), np.array([True, False])
    corridor = linear_ladder(flt, matrix, rhs, road, target, speed=5.3, lane=lane)
    assert corridor.stage == "soft"
    assert corridor.u[0] == pytest.approx(-3.0, abs=1e-6)  # floor (5 - 5.3) / 0.1; the obstacle row holds there


def test_braking_floor_rhs_counts_the_violation_down_to_the_floor_only():
    """``max(0, b' - A u)`` is ``max(0, b - A (max(a, a_floor), t))`` less a constant, on random rows braking helps."""
    from sb3_usdc.safety.ladder import braking_floor_rhs

    rng = np.random.default_rng(3)
    for _ in range(100):
        matrix = np.column_stack([-rng.exponential(1.0, 6), rng.normal(size=6)])
        rhs, floor = rng.normal(0.0, 3.0, 6), np.array([rng.uniform(-6.0, 3.0), rng.uniform(-1.0, 1.0)])
        shifted = braking_floor_rhs(matrix, rhs, floor)
        constant = np.maximum(rhs - matrix @ floor, 0.0)
        for a in np.linspace(-8.0, 5.0, 27):
            u, read = np.array([a, floor[1]]), np.array([max(a, floor[0]), floor[1]])
            np.testing.assert_allclose(np.maximum(shifted - matrix @ u, 0.0) + constant, np.maximum(rhs - matrix @ read, 0.0))
    np.testing.assert_array_equal(braking_floor_rhs(np.array([[-1.0, 0.0]]), np.array([-2.0]), np.zeros(2)), [-2.0])


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_soft_stage_steers_to_meet_the_road_rows(backend):
    """
    Infeasible (a car ahead wants a <= -10) while u_RL steers towards a kerb (road row tan(delta) <= 0.1): the soft
    stage brakes with the nearest steering that meets the road row, not with u_RL's; without a road row it keeps
    u_RL's steering.
    """
    flt = SafetyFilter(backend=backend)
    matrix, rhs = np.array([[-1.0, 0.0], [0.0, -1.0]]), np.array([10.0, -0.1])
    road, target = np.array([False, True]), np.array([2.0, 0.3])
    statuses: list[str] = []
    outcome = linear_ladder(flt, matrix, rhs, road, target, statuses)
    assert outcome.stage == "soft", statuses
    np.testing.assert_allclose(outcome.u, [-5.0, 0.1], atol=1e-6)
    assert outcome.max_violation == pytest.approx(5.0)  # the car's row, a_min = -5 against -10
    outcome = linear_ladder(flt, matrix, rhs, np.zeros(2, dtype=bool), target)
    assert outcome.stage == "soft"
    np.testing.assert_allclose(outcome.u, [-5.0, 0.3], atol=1e-6)
    # soft_steering="rl": u_RL's steering whatever the road rows say
    outcome = linear_ladder(SafetyFilter(backend=backend, soft_steering="rl"), matrix, rhs, road, target)
    assert outcome.stage == "soft"
    np.testing.assert_allclose(outcome.u, [-5.0, 0.3], atol=1e-6)


def test_emergency_action_brakes_fully_with_the_rl_steering():
    u = InfeasibilityLadder.emergency_action(LOW, np.array([2.0, 0.4]))
    np.testing.assert_array_equal(u, [-5.0, 0.4])


def test_exact_soft_stage_agrees_with_cvxpy_on_random_problems():
    """The fast back-end's one-variable soft solver is exact: same optimum as cvxpy + Clarabel (tight tolerances)."""
    rng = np.random.default_rng(1)
    tight = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
    fast, reference = ExactSoftQP(soft_penalty=100.0), CvxpyQP(n_rows=30, soft_penalty=100.0, solver_options=tight)
    for _ in range(300):
        n_rows = int(rng.integers(1, 31))
        matrix, rhs, _ = normalize_rows(rng.normal(size=(n_rows, 2)), rng.normal(0.0, 2.0, size=n_rows))
        steering = rng.uniform(LOW[1], HIGH[1])
        low, high = np.array([LOW[0], steering]), np.array([HIGH[0], steering])
        u_ref = np.array([rng.uniform(LOW[0] - 2.0, HIGH[0] + 2.0), steering])
        a, b = fast.solve_soft(matrix, rhs, low, high, u_ref), reference.solve_soft(matrix, rhs, low, high, u_ref)
        assert a.status == "optimal" and b.status in ("optimal", "inaccurate"), (a, b)
        objective = [0.5 * np.sum((u - u_ref) ** 2) + 100.0 * np.sum(np.maximum(rhs - matrix @ u, 0.0)) for u in (a.u, b.u)]
        assert objective[0] <= objective[1] + 1e-7 * (1.0 + abs(objective[1]))
        np.testing.assert_allclose(a.u, b.u, atol=1e-5)
    with pytest.raises(ValueError, match="fixed steering"):
        fast.solve_soft(matrix, rhs, LOW, HIGH, u_ref)


def test_backends_agree_on_fuzzed_filter_steps():
    """
    Whole filter steps on random scenes and actions: both back-ends take the same stage, flags and action (to 1e-5).

    They used to disagree on ~20 % of the soft steps by 1e-5 in the steering and up to 2e-3 in the acceleration:
    where u_RL met the road rows, the road QP's optimum was u_RL itself, a corner of its box with no active
    multiplier, which Clarabel returns only to about the square root of its tolerance, from inside; the soft stage
    then moved the kinks ``c_i / A_i0`` of rows with a small acceleration weight by that error over ``|A_i0|``. The
    road QP is now skipped there, and a soft optimum at an end of its range is that end exactly.
    """
    rng = np.random.default_rng(0)
    fast, reference = SafetyFilter(constraints="paper"), SafetyFilter(constraints="paper", backend="cvxpy")
    stages: dict[str, int] = {}
    for scene in random_scenes(300, seed=1):
        u_rl = np.array([rng.uniform(-5.0, 3.0), rng.uniform(-0.7, 0.7)])
        a, b = fast.solve(scene, u_rl), reference.solve(scene, u_rl)
        assert (a.stage, a.intervened, a.meets_rows) == (b.stage, b.intervened, b.meets_rows), (a, b)
        np.testing.assert_allclose(a.action, b.action, atol=1e-5)
        stages[a.stage] = stages.get(a.stage, 0) + 1
    assert stages["soft"] > 100 and stages["hard"] > 30 and stages["none"] > 30, stages


def test_filter_rejects_bad_configuration():
    for kwargs, match in [
        (dict(backend="nope"), "back-end"),
        (dict(margin_form="exp"), "margin form"),
        (dict(decay=0.0), "decay"),
        (dict(decay=1.5), "decay"),
        (dict(gamma=-1.0), "gamma"),
        (dict(margin_gain=-0.1), "margin_gain"),
        (dict(n_obstacles=-1), "n_obstacles"),
        (dict(n_obstacles=0, n_boundary=0), "n_obstacles"),
        (dict(n_linearizations=0), "n_linearizations"),
        (dict(max_lateral_acceleration=0.0), "max_lateral_acceleration"),
        (dict(soft_steering="free"), "soft_steering"),
    ]:
        with pytest.raises(ValueError, match=match):
            SafetyFilter(**kwargs)


def test_soft_stage_stays_well_scaled_with_unreachable_rows():
    """A row no action in the box can meet (e.g. a stopped ego already overlapping) must not break the soft solve."""
    flt = SafetyFilter()
    matrix, rhs = np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1e6, 0.5])
    target = np.array([2.0, 0.0])
    outcome = linear_ladder(flt, matrix, rhs, np.zeros(2, dtype=bool), target, statuses := [])
    assert outcome.stage == "soft", statuses
    # braking cannot improve on u_RL; the action of the box that breaks no row more (full throttle, the steering row
    # met): both rows' violations lower, finite
    assert "soft:pareto" in statuses
    np.testing.assert_allclose(outcome.u, [HIGH[0], 0.5])  # the nearest steering to u_RL's that meets its row
    assert outcome.max_violation == pytest.approx(1e6 - HIGH[0]) and not outcome.meets_rows
    # at rest the same: the better action accelerates (an acceleration below -v / dt would only reverse the ego)
    outcome = linear_ladder(flt, matrix, rhs, np.zeros(2, dtype=bool), target, statuses := [], speed=0.0)
    assert "soft:pareto" in statuses
    np.testing.assert_allclose(outcome.u, [HIGH[0], 0.5])


def test_least_violation_steering_on_hand_made_rows():
    from sb3_usdc.safety.ladder import least_violation_steering

    # t >= 0.5 cannot be met in [-0.3, 0.3]: the nearest end
    assert least_violation_steering(np.array([[0.0, 1.0]]), np.array([0.5]), np.array([0.0]), -0.3, 0.3, -0.2) == 0.3
    # t >= 0.5 (weight 1) against -2 t >= 0 (t <= 0, weight 2): total max(0, 0.5 - t) + max(0, 2 t), least at t = 0
    rows, rhs = np.array([[0.0, 1.0], [0.0, -2.0]]), np.array([0.5, 0.0])
    assert least_violation_steering(rows, rhs, np.array([0.0]), -0.3, 0.3, -0.25) == 0.0
    # a flat stretch (both rows met nowhere better): the preferred steering where it is as good
    flat, flat_rhs = np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([0.5, 0.5])  # violation 1 everywhere in [-0.5, 0.5]
    assert least_violation_steering(flat, flat_rhs, np.array([0.0]), -0.3, 0.3, 0.1) == pytest.approx(0.1)
    # the acceleration that helps: a row a + t >= 1 is met at a = 1 with t = 0 (nearest the preferred 0)
    assert least_violation_steering(np.array([[1.0, 1.0]]), np.array([1.0]), np.array([-1.0, 1.0]), -0.3, 0.3, 0.0) == 0.0


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_soft_stage_steers_to_break_the_road_rows_least_where_none_can_be_met(backend):
    # two road rows no steering meets in the box (t >= 1.5, and t >= 1.2 - a at a <= a_RL): the steering that
    # breaks them least is the box's end; an obstacle row ahead (a <= -6: infeasible) forces the soft stage
    matrix, rhs = np.array([[0.0, 1.0], [1.0, 1.0], [-1.0, 0.0]]), np.array([1.5, 1.2, 6.0])
    road, target = np.array([True, True, False]), np.array([0.0, -0.5])
    flt = SafetyFilter(backend=backend)
    moving = linear_ladder(flt, matrix, rhs, road, target)
    assert moving.stage == "soft" and moving.u[1] == pytest.approx(HIGH[1])
    creeping = linear_ladder(flt, matrix, rhs, road, target, speed=0.5)  # below LEAST_VIOLATION_SPEED: u_RL's
    assert creeping.stage == "soft" and creeping.u[1] == pytest.approx(-0.5)


def test_soft_stage_keeps_moving_out_of_a_conflict_only_where_that_meets_the_traffic_later():
    """A clearing row (a >= 2) against a car ahead (a <= -1): brake, unless keeping moving meets the traffic later."""
    flt = SafetyFilter()
    matrix, rhs = np.array([[-1.0, 0.0], [1.0, 0.0]]), np.array([1.0, 2.0])
    road, clearing = np.zeros(2, dtype=bool), np.array([False, True])
    target = np.array([0.5, 0.1])
    later = lambda accelerations: np.where(np.asarray(accelerations) > 0.5, np.inf, 1.0)  # noqa: E731
    sooner = lambda accelerations: np.where(np.asarray(accelerations) > 0.5, 0.5, 1.0)  # noqa: E731
    statuses = []
    outcome = linear_ladder(flt, matrix, rhs, road, target, statuses, clearing=clearing, contact_time=later)
    assert outcome.stage == "soft"
    np.testing.assert_allclose(outcome.u, [2.0, 0.1])  # the least acceleration that meets the clearing row
    assert any(status.startswith("soft:clear") for status in statuses)
    for contact_time in (sooner, None):  # the car ahead is met sooner, or no contact model (the paper's rows)
        outcome = linear_ladder(flt, matrix, rhs, road, target, clearing=clearing, contact_time=contact_time)
        assert outcome.stage == "soft"
        np.testing.assert_allclose(outcome.u, [-1.0, 0.1], atol=1e-6)  # braking for the car ahead, as before
