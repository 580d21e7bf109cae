"""The soft stage's search for an action better than a raw u_RL, among the actions that do not reverse the ego."""

import numpy as np
import pytest

from sb3_usdc.safety.constraints import TTCBFRows
from sb3_usdc.safety.filter import SafetyFilter
from sb3_usdc.safety.ladder import LadderProblem, LinearRows, SolveLog
from sb3_usdc.safety.pareto import PARETO_GRID, admissible_actions, pareto_improvement
from sb3_usdc.safety.synthetic import SyntheticSceneEnv

LOW, HIGH = np.array([-5.0, -1.0]), np.array([3.0, 1.0])


def test_admissible_actions_brake_no_harder_than_u_rl_and_never_reverse():
    # at 2 m/s and dt = 0.1 s, a = -20 stops the ego at the end of the step, the box's -5 does not: u_RL's -5 as it is,
    # and the search brakes no harder
    low, target = admissible_actions(LOW, HIGH, np.array([-5.0, 0.3]), 2.0, 0.1)
    np.testing.assert_array_equal(low, [-5.0, -1.0])
    np.testing.assert_array_equal(target, [-5.0, 0.3])
    # at 0.2 m/s the ego stops at a = -2: harder braking stops it as well (its speed is clipped at 0), while the rows'
    # double integrator would reverse it; u_RL's -5 is carried out as -2
    low, target = admissible_actions(LOW, HIGH, np.array([-5.0, 0.3]), 0.2, 0.1)
    np.testing.assert_allclose(low, [-2.0, -1.0])
    np.testing.assert_allclose(target, [-2.0, 0.3])
    # at rest a throttle is kept, and the search takes no less
    low, target = admissible_actions(LOW, HIGH, np.array([1.5, 0.3]), 0.0, 0.2)
    np.testing.assert_array_equal(low, [1.5, -1.0])
    np.testing.assert_array_equal(target, [1.5, 0.3])


def linear_problem(matrix: np.ndarray, rhs: np.ndarray, target: np.ndarray, speed: float, dt: float = 0.1) -> LadderProblem:
    """Lane-corridor rows ``g_i(u) = A_i u - b_i`` (below CORRIDOR_BRAKING_SPEED the soft stage leaves them to the search)."""
    rows = TTCBFRows(h=np.ones(len(rhs)), coefficients=np.column_stack([-rhs, matrix, np.zeros((len(rhs), 2))]))
    lane = np.ones(len(rhs), dtype=bool)
    return LadderProblem(
        rows=rows, linear=LinearRows.around(rows, target), road=lane, lane=lane, clearing=np.zeros(len(rhs), dtype=bool),
        low=LOW, high=HIGH, target=target, w_full=0.0, w_plain=0.0, speed=speed, dt=dt,
    )  # fmt: skip


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_the_search_neither_reverses_nor_holds_a_car_at_rest(backend):
    """
    A car at the line with u_RL's throttle a = 2 and three corridor rows it breaks: -a >= 1 (in the rows' double
    integrator a negative acceleration moves the ego back into its lane), t >= 0.5 (steer back) and 0 >= 1 (a row no
    input changes, so no action meets every row). Searched over the whole box, the first two are met at a <= -1,
    t >= 0.5: braking with the steering 0.5, violations (0, 0, 1) (the session 8 search, which held such a car at
    the line for good). The car does not reverse: standing (a = 0, t = 0.5; violations (1, 0, 1)) is what braking
    does at rest, and it holds the car as well. The search brakes no harder than u_RL: a in [2, 3], where -a >= 1
    only gets worse, so a = 2 with t = 0.5: violations (3, 0, 1) against u_RL's (3, 0.5, 1), the steering alone.
    At 8 m/s, above CORRIDOR_BRAKING_SPEED, the soft stage brakes for the first row itself (a = -1, u_RL's steering:
    ``soft_steering="rl"``) and no search is needed.
    """
    flt = SafetyFilter(backend=backend, soft_steering="rl")
    matrix, rhs = np.array([[-1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), np.array([1.0, 0.5, 1.0])
    target = np.array([2.0, 0.0])
    problem = linear_problem(matrix, rhs, target, speed=0.0)
    whole_box = pareto_improvement(problem.rows, target, LOW, HIGH, 0.0, problem.linear.norms, PARETO_GRID)
    np.testing.assert_allclose(whole_box, [-1.0, 0.5])  # the nearest of the actions that meet the first two rows
    standing = pareto_improvement(problem.rows, target, np.array([0.0, -1.0]), HIGH, 0.0, problem.linear.norms, PARETO_GRID)
    np.testing.assert_allclose(standing, [0.0, 0.5])  # a >= -v / dt alone
    for speed in (0.0, 0.5, 4.0):
        log = SolveLog()
        outcome = flt.ladder.run(linear_problem(matrix, rhs, target, speed=speed), log)
        assert outcome.stage == "soft" and "soft:pareto" in log.statuses and not outcome.meets_rows
        np.testing.assert_allclose(outcome.u, [2.0, 0.5], atol=1e-12)
    log = SolveLog()
    outcome = flt.ladder.run(linear_problem(matrix, rhs, target, speed=8.0), log)
    assert outcome.stage == "soft" and "soft:pareto" not in log.statuses and not outcome.meets_rows
    np.testing.assert_allclose(outcome.u, [-1.0, 0.0], atol=1e-6)


def test_no_better_action_for_a_follower_at_rest_behind_a_car_waiting_at_the_line():
    """
    The ego stands (u_RL brakes fully) behind a car waiting at the stop line, 6 m ahead and 0.8 m to the side, its
    circles already within R of the car's (h < 0; paper rows at 10 Hz). In the rows' model full braking with full
    lock swings the ego's front circle away from the car (the terms a t of the offset circles) while the whole ego
    rolls back: the whole-box search returns that. The car stands still under any braking, and at rest every input
    term of the rows has a factor a: with a = 0 (u_RL as carried out) no steering changes a row, and the search over
    a >= 0 finds nothing better (moving on only closes in on the car), so u_RL goes through, labelled rl-unsafe.
    """
    env = SyntheticSceneEnv(ego_state=(0.0, 0.0, 0.0, 0.0), vehicles=((6.0, 0.8, 0.0, 0.0),), dt=0.1)
    env.reset(seed=0)
    scene = env.scene()
    flt = SafetyFilter(constraints="paper")
    target = np.array([-5.0, 0.0])
    low, high = flt.steering_limits(*flt.qp_box(scene), target, 0.0, scene.wheelbase)
    rows, _ = flt.rows(scene)
    margin, norms = flt.margin(scene.dt, 0.0), LinearRows.around(rows, target).norms
    assert rows.h.min() < 0.0
    np.testing.assert_allclose(pareto_improvement(rows, target, low, high, margin, norms, PARETO_GRID), [-5.0, 1.0])
    admissible_low, carried_out = admissible_actions(low, high, target, 0.0, scene.dt)
    np.testing.assert_array_equal(carried_out, [0.0, 0.0])
    # at rest with a = 0 the steering changes no row
    np.testing.assert_allclose(rows.values_at(np.array([[0.0, -1.0], [0.0, 1.0]])), rows.values(carried_out)[:, None] * [1, 1])
    assert pareto_improvement(rows, carried_out, admissible_low, high, margin, norms, PARETO_GRID) is None
    result = flt.solve(scene, np.array([-5.0, 0.0]), 0.0)
    assert result.stage == "soft" and not result.intervened and not result.meets_rows
    np.testing.assert_array_equal(result.action, [-5.0, 0.0])
