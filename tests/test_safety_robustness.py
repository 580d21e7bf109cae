"""Robustness of the safety filter: scene validation, non-finite rows and actions, and honest step reports."""

from dataclasses import fields

import numpy as np
import pytest

from sb3_usdc.safety import HOCBFSafetyFilter, SafetyFilter
from sb3_usdc.safety.constraints import row_violation, select_pairs, ttcbf_rows
from sb3_usdc.safety.synthetic import SyntheticSceneEnv
from sb3_usdc.safety.wrapper import EXECUTED, SafetyReport
from sb3_usdc.scene import Scene

VALID = dict(
    ego_state=np.array([0.0, 0.0, 8.0, 0.0]),
    wheelbase=2.5,
    ego_circle_offsets=np.array([-0.3, 1.25, 2.8]),
    ego_radius=1.1,
    obstacle_centers=np.array([[10.0, 0.0]]),
    obstacle_radii=np.array([1.1]),
    obstacle_velocities=np.zeros((1, 2)),
    boundary_points=np.array([[0.0, 4.0], [0.5, 4.0]]),
)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(ego_state=np.array([0.0, np.nan, 8.0, 0.0])), "ego_state must be finite"),
        (dict(ego_state=np.array([0.0, 0.0, np.inf, 0.0])), "ego_state must be finite"),
        (dict(ego_circle_offsets=np.array([-0.3, np.nan, 2.8])), "ego_circle_offsets must be finite"),
        (dict(obstacle_centers=np.array([[np.nan, 0.0]])), "obstacle_centers must be finite"),
        (dict(obstacle_velocities=np.array([[0.0, -np.inf]])), "obstacle_velocities must be finite"),
        (dict(obstacle_radii=np.array([np.nan])), "obstacle_radii must be finite"),
        (dict(boundary_points=np.array([[0.0, np.nan]])), "boundary_points must be finite"),
        (dict(action_high=np.array([3.0, np.nan])), "action_high must be finite"),
        (dict(ego_state=np.zeros(3)), "ego_state must have shape"),
        (dict(boundary_points=np.zeros(4)), "boundary_points must have shape"),
        (dict(obstacle_radii=np.array([1.1, 1.1])), "same length"),
        (dict(obstacle_radii=np.array([0.0])), "obstacle_radii must be positive"),
        (dict(dt=0.0), "dt must be finite and positive"),
        (dict(dt=float("nan")), "dt must be finite and positive"),
        (dict(ego_radius=-1.0), "ego_radius and dt must be finite and positive"),
        (dict(wheelbase=float("inf")), "wheelbase, ego_radius and dt must be finite and positive"),
        (dict(action_low=np.array([3.0, -0.5]), action_high=np.array([-5.0, 0.5])), "below action_high"),
        (dict(action_low=np.array([-5.0, -2.0])), r"inside \(-pi/2, pi/2\)"),
    ],
)
def test_scene_is_validated_at_construction(change, match):
    Scene(**VALID)
    with pytest.raises(ValueError, match=match):
        Scene(**{**VALID, **change})


def test_non_finite_rows_count_as_violated():
    matrix, u = np.array([[1.0, 0.0], [0.0, 1.0]]), np.zeros(2)
    assert row_violation(matrix, np.array([-1.0, -1.0]), u) == 0.0
    assert row_violation(matrix, np.array([-1.0, 0.5]), u) == 0.5
    for rhs in ([np.nan, -1.0], [-1.0, np.inf], [-1.0, -np.inf]):
        assert row_violation(matrix, np.array(rhs), u) == np.inf
    assert row_violation(np.array([[np.nan, 0.0], [0.0, 1.0]]), np.array([-1.0, -1.0]), u) == np.inf
    assert row_violation(np.zeros((0, 2)), np.zeros(0), u) == 0.0


# --- non-finite actions --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["usdc", "direct", "off"])
@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.5, np.nan], [np.inf, 0.0], [0.0, -np.inf]])
def test_non_finite_actions_are_rejected_in_every_mode(mode, backend, bad):
    # no estimator in mode usdc: the action is checked first
    env = HOCBFSafetyFilter(SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1), mode=mode, backend=backend)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite action"):
        env.step(np.array(bad, dtype=np.float32))


def test_safety_filter_rejects_non_finite_inputs():
    flt, scene = SafetyFilter(), SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1).scene()
    with pytest.raises(ValueError, match="finite physical action"):
        flt.solve(scene, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="finite sigma_ju"):
        flt.solve(scene, np.array([1.0, 0.0]), sigma_ju=float("nan"))


# --- what info["safety"]["executed"] says ------------------------------------------------------------------------


def filtered_step(env: SyntheticSceneEnv, action: list[float], backend: str = "fast") -> dict:
    wrapper = HOCBFSafetyFilter(env, mode="direct", backend=backend, constraints="paper")
    wrapper.reset(seed=0)
    return wrapper.step(np.array(action, dtype=np.float32))[4]["safety"]


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
@pytest.mark.parametrize(
    "env, action",
    [
        # at rest 2 m from a kerb: h = 2^2 - 1.1^2 = 2.79 < W(0) / lambda = 4 m^2 at 5 Hz, and at rest neither input
        # changes the rows (rows braking cannot change)
        (dict(ego_state=(0.0, 0.0, 0.0, 0.0), vehicles=np.zeros((0, 4)), kerb_y=2.0, dt=0.2), [1.0, 0.0]),
        # a car stopped 9 m ahead at 8 m/s, u_RL already brakes fully
        (dict(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((9.0, 0.0, 0.0, 0.0),), dt=0.1), [-1.0, 0.0]),
    ],
)
def test_soft_stage_that_cannot_improve_on_u_rl_reports_it_as_unsafe(backend, env, action):
    """The braking-only soft stage has nothing better than u_RL: u_RL goes through as it is, labelled rl-unsafe."""
    report = filtered_step(SyntheticSceneEnv(**env), action, backend)
    assert report["stage"] == "soft" and report["executed"] == "rl-unsafe" and not report["intervened"]
    np.testing.assert_array_equal(report["executed_action"], np.array(action, dtype=np.float32))
    np.testing.assert_array_equal(report["cbf_action"], report["rl_action"])
    assert report["max_violation"] > 0.0 and report["ttcbf_residual"] < 0.0


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_soft_stage_keeps_speed_for_a_car_closing_in_from_behind(backend):
    """
    A car closing in from behind at 15 m/s on an ego at 2 m/s (paper rows): only rows that braking makes worse are
    violated, so braking cannot improve on u_RL (a = 0). Before issue 23 (item 3) u_RL went through as it is; now the
    soft stage takes the action of the box that breaks no row more and their total less: full throttle, straight on.
    """
    env = dict(ego_state=(0.0, 0.0, 2.0, 0.0), vehicles=((-8.0, 0.0, 0.0, 15.0),), dt=0.1)
    report = filtered_step(SyntheticSceneEnv(**env), [0.0, 0.0], backend)
    assert report["stage"] == "soft" and report["executed"] == "cbf-unsafe" and report["intervened"]
    np.testing.assert_allclose(report["executed_action"], [1.0, 0.0])
    scene = SyntheticSceneEnv(**env).scene()
    flt = SafetyFilter(constraints="paper")
    rows, _ = flt.rows(scene)
    margin = flt.margin(scene.dt, 0.0)
    before, after = (np.minimum(rows.values(np.array([a, 0.0])) - margin, 0.0) for a in (-1.0, 3.0))  # u_RL, full
    assert np.all(after >= before) and after.sum() > before.sum()  # no row worse, the total better


def test_soft_stage_that_brakes_is_labelled_cbf_unsafe_and_hard_stage_cbf():
    soft = filtered_step(
        SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((9.0, 0.0, 0.0, 0.0),), dt=0.1), [1.0, 0.0]
    )
    assert soft["stage"] == "soft" and soft["executed"] == "cbf-unsafe" and soft["intervened"]
    assert soft["executed_action"][0] == -1.0 and soft["max_violation"] > 0.0
    hard = filtered_step(
        SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((20.0, 0.0, 0.0, 0.0),), dt=0.1), [1.0, 0.0]
    )
    assert hard["stage"] == "hard" and hard["executed"] == "cbf" and hard["intervened"]
    assert hard["max_violation"] <= 1e-6 and hard["ttcbf_residual"] >= -1e-6
    free = filtered_step(SyntheticSceneEnv(ego_state=(0.0, 0.0, 8.0, 0.0), vehicles=((200.0, 50.0, 0.0, 0.0),)), [1.0, 0.0])
    assert free["stage"] == "none" and free["executed"] == "rl" and not free["intervened"]


def test_report_is_a_typed_record():
    env = HOCBFSafetyFilter(SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1), mode="direct")
    env.reset(seed=0)
    info = env.step(np.array([1.0, 0.0], dtype=np.float32))[4]
    assert isinstance(env.last_report, SafetyReport)
    assert info["safety"].keys() == {f.name for f in fields(SafetyReport)}
    assert info["safety"]["executed"] == env.last_report.executed and info["safety"]["executed"] in EXECUTED


# --- the exact TTCBF condition of offset circles -------------------------------------------------------------------


def linearisation_scene() -> Scene:
    """6.4 m/s among two cars with a kerb 2.4 m to the left: the hard QP's solution for u_RL (steering 0.32 rad) is
    not on the exact TTCBF condition of the offset circles' rows when they are linearised around u_RL."""
    vehicles = np.array([[26.912, -3.933, -0.312, 2.076], [6.464, -8.393, 1.862, 0.468]])
    return SyntheticSceneEnv(ego_state=(0.0, 0.0, 6.427, 0.0), vehicles=vehicles, kerb_y=2.397).scene()


@pytest.mark.parametrize("backend", ["fast", "cvxpy"])
def test_hard_solution_is_rechecked_on_the_exact_condition_and_relinearised(backend):
    scene, u_rl = linearisation_scene(), np.array([-0.14691379, 0.32129519])
    # one linearisation: its solution breaks the exact condition by 0.012 m^2, so the stage is passed over
    once = SafetyFilter(constraints="paper", backend=backend, n_linearizations=1).solve(scene, u_rl)
    assert once.stage == "soft" and "hard:exact condition violated" in " ".join(once.statuses)
    # default: linearised again around that solution, the second solution meets the exact condition
    result = SafetyFilter(constraints="paper", backend=backend).solve(scene, u_rl)
    assert result.stage == "hard" and result.linearizations == 2 and result.meets_rows
    flt = SafetyFilter(constraints="paper")
    pairs = select_pairs(scene, flt.n_obstacles, flt.n_boundary)
    rows = ttcbf_rows(scene.ego_state, pairs, scene.wheelbase, scene.dt, flt.decay)
    u = np.array([result.action[0], np.tan(result.action[1])])
    gaps = rows.values(u) - result.margin  # g_i(u) - W of E25 at the executed action
    assert result.ttcbf_residual == pytest.approx(gaps.min()) and gaps.min() >= -1e-6
