"""The numpy-only geometry module: polylines, travel time and the action map, against hand-derived values."""

import numpy as np
import pytest

from sb3_usdc.geometry import Polyline, PolylineSet, to_normalized, to_physical, travel_time

# an L: 10 m along +x, then 10 m along +y
ELL = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])


def test_projection_on_a_polyline():
    arcs, offsets, tangents = Polyline(ELL).project(np.array([[1.0, 2.0], [12.0, 3.0], [-2.0, -1.0]]))
    np.testing.assert_allclose(arcs, [1.0, 13.0, -2.0])  # the first segment extends before the start
    np.testing.assert_allclose(offsets, [2.0, -2.0, -1.0])  # signed: positive to the left of the tangent
    np.testing.assert_allclose(tangents, [[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])


def test_projection_keeps_the_shape_and_extends_the_last_segment():
    line = Polyline(ELL)
    arcs, offsets, tangents = line.project(np.array([[[10.0, 15.0]], [[9.0, 5.0]]]))  # shape (2, 1, 2)
    assert arcs.shape == offsets.shape == (2, 1) and tangents.shape == (2, 1, 2)
    np.testing.assert_allclose(arcs[:, 0], [25.0, 15.0])
    np.testing.assert_allclose(offsets[:, 0], [0.0, 1.0])
    arc, offset, _ = line.project(np.array([3.0, 0.5]))  # a single point gives scalars
    assert arc.shape == () and float(arc) == pytest.approx(3.0) and float(offset) == pytest.approx(0.5)


def test_point_and_tangent_at():
    line = Polyline(ELL)
    assert line.length == pytest.approx(20.0)
    np.testing.assert_allclose(line.point_at(np.array([-1.0, 5.0, 15.0, 30.0])), [[0, 0], [5, 0], [10, 5], [10, 10]])
    np.testing.assert_allclose(line.tangent_at(np.array([-1.0, 5.0, 15.0, 30.0])), [[1, 0], [1, 0], [0, 1], [0, 1]])
    on_line = line.point_at(np.array([2.0, 12.5]))
    np.testing.assert_allclose(line.project(on_line)[0], [2.0, 12.5])


def test_polyline_rejects_bad_vertices():
    with pytest.raises(ValueError, match="two finite"):
        Polyline(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="two finite"):
        Polyline(np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(ValueError, match="at least one"):
        PolylineSet([])


def test_polyline_set_matches_each_polyline():
    lines = [Polyline(ELL), Polyline(np.array([[0.0, 5.0], [-20.0, 5.0]])), Polyline(ELL[::-1] + 3.0)]
    points = np.random.default_rng(0).uniform(-25.0, 25.0, (50, 2))
    arcs, distances = PolylineSet(lines).project(points)
    assert arcs.shape == distances.shape == (3, 50)
    for row, line in enumerate(lines):
        arc, offset, _ = line.project(points)
        np.testing.assert_array_equal(arcs[row], arc)
        np.testing.assert_array_equal(distances[row], np.abs(offset))


def test_travel_time_by_hand():
    # from rest at 2 m/s^2 up to 10 m/s: 25 m of ramp in 5 s, then cruising
    np.testing.assert_allclose(travel_time(np.array([0.0, 4.0, 25.0, 45.0]), 0.0, 2.0, 10.0), [0.0, 2.0, 5.0, 7.0])
    assert travel_time(10.0, 10.0, 2.0, 10.0) == pytest.approx(1.0)  # already at the top speed
    assert travel_time(-3.0, 5.0, 2.0, 10.0) == 0.0
    assert travel_time(12.0, 12.0, 2.0, 10.0) == pytest.approx(1.0)  # faster than top_speed: keeps its speed
    # one speed per distance
    np.testing.assert_allclose(travel_time(np.array([25.0, 10.0]), np.array([0.0, 10.0]), 2.0, 10.0), [5.0, 1.0])


def test_action_map_round_trip():
    low, high = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
    np.testing.assert_allclose(to_physical(np.array([-1.0, 1.0]), low, high), [-6.0, 0.5])
    np.testing.assert_allclose(to_physical(np.array([0.0, 0.0]), low, high), [-1.5, 0.0])
    np.testing.assert_allclose(to_physical(np.array([5.0, -5.0]), low, high), [3.0, -0.5])  # clipped to [-1, 1]
    actions = np.random.default_rng(1).uniform(-1.0, 1.0, (20, 2))
    np.testing.assert_allclose(to_normalized(to_physical(actions, low, high), low, high), actions)
