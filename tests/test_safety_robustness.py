"""Robustness of the safety filter: scene validation, non-finite rows and actions, and honest step reports."""

import numpy as np
import pytest

from sb3_usdc.safety.constraints import row_violation
from sb3_usdc.safety.scene import Scene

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
