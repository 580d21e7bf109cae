"""Robustness of the safety filter: scene validation, non-finite rows and actions, and honest step reports."""

import numpy as np
import pytest

from sb3_usdc.safety import SafetyFilter
from sb3_usdc.safety.constraints import row_violation, select_pairs, ttcbf_rows
from sb3_usdc.safety.scene import Scene
from sb3_usdc.safety.synthetic import SyntheticSceneEnv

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


def test_safety_filter_rejects_non_finite_inputs():
    flt, scene = SafetyFilter(), SyntheticSceneEnv(vehicles=((15.0, 0.0, 0.0, 0.0),), dt=0.1).scene()
    with pytest.raises(ValueError, match="finite physical action"):
        flt.solve(scene, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="finite sigma_ju"):
        flt.solve(scene, np.array([1.0, 0.0]), sigma_ju=float("nan"))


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
    once = SafetyFilter(backend=backend, n_linearizations=1).solve(scene, u_rl)
    assert once.stage == "soft" and "hard:exact condition violated" in " ".join(once.statuses)
    # default: linearised again around that solution, the second solution meets the exact condition
    result = SafetyFilter(backend=backend).solve(scene, u_rl)
    assert result.stage == "hard" and result.linearizations == 2 and result.meets_rows
    flt = SafetyFilter()
    pairs = select_pairs(scene, flt.n_obstacles, flt.n_boundary)
    rows = ttcbf_rows(scene.ego_state, pairs, scene.wheelbase, scene.dt, flt.decay)
    u = np.array([result.action[0], np.tan(result.action[1])])
    gaps = rows.values(u) - result.margin  # g_i(u) - W of E25 at the executed action
    assert result.ttcbf_residual == pytest.approx(gaps.min()) and gaps.min() >= -1e-6
