"""Barriers (E24), their derivatives along E23, TTCBF rows (E25-E27) and the row selection."""

import numpy as np
import pytest

from sb3_usdc.safety.constraints import (
    BarrierPairs,
    barrier_derivatives,
    barrier_values,
    boundary_normals,
    linearize_rows,
    normalize_rows,
    select_pairs,
    ttcbf_gradients,
    ttcbf_rows,
    ttcbf_values,
)
from sb3_usdc.scene import Scene

WHEELBASE = 2.5


def bicycle_rk4(state: np.ndarray, action: np.ndarray, duration: float, n_steps: int = 100) -> np.ndarray:
    """Continuous kinematic bicycle (E23 as an ODE) with constant ``a`` and ``tan(delta)``; negative time allowed."""

    def rate(s: np.ndarray) -> np.ndarray:
        return np.array([s[2] * np.cos(s[3]), s[2] * np.sin(s[3]), action[0], s[2] * action[1] / WHEELBASE])

    step = duration / n_steps
    for _ in range(n_steps):
        k1 = rate(state)
        k2 = rate(state + 0.5 * step * k1)
        k3 = rate(state + 0.5 * step * k2)
        k4 = rate(state + step * k3)
        state = state + step / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return state


def moved(pairs: BarrierPairs, t: float) -> BarrierPairs:
    return BarrierPairs(pairs.offsets, pairs.points + t * pairs.velocities, pairs.velocities, pairs.radii, pairs.is_obstacle)


def random_case(rng: np.random.Generator, moving: bool) -> tuple[np.ndarray, BarrierPairs, np.ndarray]:
    state = np.array([rng.normal(), rng.normal(), rng.uniform(0.5, 12.0), rng.uniform(-np.pi, np.pi)])
    offsets = np.array([-0.3, 0.0, 1.25, 2.8])  # every ego circle of the synthetic car, plus a centred one
    points = state[:2] + rng.normal(scale=6.0, size=(4, 2))
    velocities = rng.normal(scale=5.0, size=(4, 2)) if moving else np.zeros((4, 2))
    pairs = BarrierPairs(offsets, points, velocities, np.full(4, 2.2), np.ones(4, dtype=bool))
    action = np.array([rng.uniform(-5, 3), rng.uniform(-1, 1)])
    return state, pairs, action


@pytest.mark.parametrize("moving", [False, True])
def test_derivatives_match_finite_differences_of_the_bicycle(moving):
    rng = np.random.default_rng(0 if moving else 1)
    eps = 2e-4
    for _ in range(20):
        state, pairs, action = random_case(rng, moving)

        def h_at(t: float, state=state, action=action, pairs=pairs) -> np.ndarray:
            return barrier_values(bicycle_rk4(state, action, t), moved(pairs, t))

        h, h_dot, h_ddot = barrier_derivatives(state, pairs, action, WHEELBASE)
        h_minus, h_0, h_plus = h_at(-eps), h_at(0.0), h_at(eps)
        np.testing.assert_allclose(h, h_0)
        np.testing.assert_allclose(h_dot, (h_plus - h_minus) / (2 * eps), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(h_ddot, (h_plus - 2 * h_0 + h_minus) / eps**2, rtol=1e-4, atol=1e-3)


def test_centred_circle_gives_corrected_e26():
    """d = 0 and a fixed point: h_ddot = 2v^2 + 2a Delta_lon + 2v^2 tan(delta) Delta_lat / L (DESIGN.md section 2)."""
    rng = np.random.default_rng(2)
    for _ in range(10):
        state, pairs, action = random_case(rng, moving=False)
        pairs = BarrierPairs(np.zeros(4), pairs.points, pairs.velocities, pairs.radii, pairs.is_obstacle)
        x, y, v, phi = state
        dx, dy = x - pairs.points[:, 0], y - pairs.points[:, 1]
        delta_lon = dx * np.cos(phi) + dy * np.sin(phi)
        delta_lat = -dx * np.sin(phi) + dy * np.cos(phi)
        _, h_dot, h_ddot = barrier_derivatives(state, pairs, action, WHEELBASE)
        np.testing.assert_allclose(h_dot, 2 * dx * v * np.cos(phi) + 2 * dy * v * np.sin(phi))
        expected = 2 * v**2 + 2 * action[0] * delta_lon + 2 * v**2 * action[1] * delta_lat / WHEELBASE
        np.testing.assert_allclose(h_ddot, expected)
        # E27: rows A = dt^2 [Delta_lon, v^2 Delta_lat / L], h_cst = dt h_dot + lambda h + dt^2 v^2, exact in u
        dt, decay = 0.1, 0.3
        matrix, rhs = linearize_rows(state, pairs, np.array([0.7, -0.2]), WHEELBASE, dt, decay)
        np.testing.assert_allclose(matrix, dt**2 * np.stack([delta_lon, v**2 * delta_lat / WHEELBASE], axis=1))
        h = barrier_values(state, pairs)
        np.testing.assert_allclose(-rhs, dt * h_dot + decay * h + dt**2 * v**2)


def assert_gradients_match_finite_differences(state, pairs, action) -> None:
    """The TTCBF rows' gradient w.r.t. u = [a, tan(delta)] against central differences of the row values."""
    grad = ttcbf_gradients(state, pairs, action, WHEELBASE, 0.2)
    for k in range(2):
        step = np.zeros(2)
        step[k] = 1e-6
        values = [ttcbf_values(state, pairs, action + s, WHEELBASE, 0.2, 0.1) for s in (step, -step)]
        np.testing.assert_allclose(grad[:, k], (values[0] - values[1]) / 2e-6, rtol=1e-5, atol=1e-6)


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(3)
    for moving in (False, True):
        for _ in range(10):
            state, pairs, action = random_case(rng, moving)
            assert_gradients_match_finite_differences(state, pairs, action)


def test_linearisation_is_exact_at_the_nominal_action_and_close_nearby():
    rng = np.random.default_rng(4)
    state, pairs, nominal = random_case(rng, moving=True)
    matrix, rhs = linearize_rows(state, pairs, nominal, WHEELBASE, 0.1, 0.1)
    exact = ttcbf_values(state, pairs, nominal, WHEELBASE, 0.1, 0.1)
    np.testing.assert_allclose(matrix @ nominal - rhs, exact)
    nearby = nominal + np.array([0.01, 0.001])
    np.testing.assert_allclose(matrix @ nearby - rhs, ttcbf_values(state, pairs, nearby, WHEELBASE, 0.1, 0.1), atol=1e-3)


def test_ttcbf_remainder_is_third_order():
    """
    The truncated Taylor sum of E25 against the true one-step change of h along the continuous bicycle: the
    remainder that Gamma * dt^3 stands for shrinks like dt^3 (moving obstacles and offset circles included).
    """
    worst = {}
    for dt in (0.1, 0.05):
        rng = np.random.default_rng(5)
        errors = []
        for _ in range(100):
            state, pairs, action = random_case(rng, moving=True)
            true_change = barrier_values(bicycle_rk4(state, action, dt, 20), moved(pairs, dt)) - barrier_values(state, pairs)
            _, h_dot, h_ddot = barrier_derivatives(state, pairs, action, WHEELBASE)
            errors.append(np.max(np.abs(true_change - (dt * h_dot + 0.5 * dt**2 * h_ddot))))
        worst[dt] = max(errors)
    assert worst[0.1] / 0.1**3 < 1000.0  # |h'''| / 6 stays below ~1000 m^2/s^3 in these scenes
    assert 6.0 < worst[0.1] / worst[0.05] < 10.0  # third order


def test_normalize_rows_handles_constant_rows():
    matrix = np.array([[3.0, 4.0], [0.0, 0.0], [0.0, 0.0]])
    rhs = np.array([5.0, -2.0, 2.0])
    a, b, norms = normalize_rows(matrix, rhs)
    np.testing.assert_allclose(a, [[0.6, 0.8], [0, 0], [0, 0]])
    np.testing.assert_allclose(b, [1.0, -1.0, 1.0])
    np.testing.assert_allclose(norms, [5.0, 1.0, 1.0])


def make_scene(**kwargs) -> Scene:
    defaults = dict(
        ego_state=np.array([0.0, 0.0, 8.0, 0.0]),
        wheelbase=WHEELBASE,
        ego_circle_offsets=np.array([-0.3, 1.25, 2.8]),
        ego_radius=1.1,
    )
    defaults.update(kwargs)
    return Scene(**defaults)


def test_selection_picks_nearest_obstacles_for_every_circle_and_nearest_boundary_pairs():
    centers = np.array([[30.0, 0.0], [8.0, 0.0], [12.0, 3.0], [-20.0, 0.0], [5.0, -2.0]])
    velocities = np.arange(10.0).reshape(5, 2)
    boundary = np.stack([np.linspace(-10, 10, 21), np.full(21, 3.5)], axis=1)
    scene = make_scene(
        obstacle_centers=centers, obstacle_radii=np.full(5, 1.0), obstacle_velocities=velocities, boundary_points=boundary
    )
    pairs = select_pairs(scene, n_obstacles=2, n_boundary=3)
    assert len(pairs) == 2 * 3 + 3
    assert pairs.is_obstacle.tolist() == [True] * 6 + [False] * 3
    # the nearest obstacles are [5, -2] then [8, 0], each against the three ego circles
    np.testing.assert_allclose(pairs.points[:6], [[5, -2]] * 3 + [[8, 0]] * 3)
    np.testing.assert_allclose(pairs.offsets[:6], [-0.3, 1.25, 2.8] * 2)
    np.testing.assert_allclose(pairs.velocities[:6], [velocities[4]] * 3 + [velocities[1]] * 3)
    np.testing.assert_allclose(pairs.radii, [2.1] * 6 + [1.1] * 3)
    # boundary pairs: the three smallest (circle, point) distances overall
    centres = scene.ego_circle_centers()
    all_gaps = np.sort(np.linalg.norm(centres[:, None] - boundary[None], axis=-1).ravel())[:3]
    chosen = np.linalg.norm(np.array([0.0, 0.0]) + pairs.offsets[6:, None] * np.array([1.0, 0.0]) - pairs.points[6:], axis=1)
    np.testing.assert_allclose(np.sort(chosen), all_gaps)
    static = select_pairs(scene, n_obstacles=2, n_boundary=3, constant_velocity=False)
    assert np.all(static.velocities == 0)


def test_selection_with_few_or_no_points():
    scene = make_scene(
        obstacle_centers=np.array([[6.0, 0.0]]), obstacle_radii=np.ones(1), obstacle_velocities=np.zeros((1, 2))
    )
    assert len(select_pairs(scene, n_obstacles=4, n_boundary=5)) == 3
    assert len(select_pairs(make_scene(), n_obstacles=4, n_boundary=5)) == 0


def test_half_plane_derivatives_match_finite_differences():
    """Half-plane pairs: h(t) = s |s| - R^2, s = nu . r(t) with nu fixed; values, rates and gradients."""
    rng = np.random.default_rng(6)
    eps = 2e-4
    for _ in range(20):
        state, pairs, action = random_case(rng, moving=False)
        angles = rng.uniform(-np.pi, np.pi, size=4)
        nu = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # any normals, either side of the line
        nu[0] = 0.0  # one point pair among them
        pairs = BarrierPairs(pairs.offsets, pairs.points, pairs.velocities, pairs.radii, np.zeros(4, bool), nu)

        def h_at(t: float, state=state, action=action, pairs=pairs, nu=nu) -> np.ndarray:
            s = bicycle_rk4(state, action, t, 20)
            r = s[:2] + pairs.offsets[:, None] * np.array([np.cos(s[3]), np.sin(s[3])]) - pairs.points
            dist = np.einsum("ki,ki->k", nu, r)
            return np.where(pairs.half_plane, dist * np.abs(dist), np.einsum("ki,ki->k", r, r)) - pairs.radii**2

        h, h_dot, h_ddot = barrier_derivatives(state, pairs, action, WHEELBASE)
        h_minus, h_0, h_plus = h_at(-eps), h_at(0.0), h_at(eps)
        np.testing.assert_allclose(h, h_0)
        np.testing.assert_allclose(h_dot, (h_plus - h_minus) / (2 * eps), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(h_ddot, (h_plus - 2 * h_0 + h_minus) / eps**2, rtol=1e-4, atol=1e-3)
        assert_gradients_match_finite_differences(state, pairs, action)


def test_ttcbf_rows_are_the_taylor_sum_at_every_action():
    """TTCBFRows, built once per state, against E25 from the derivatives at each action (point and half-plane pairs)."""
    rng = np.random.default_rng(7)
    dt, decay = 0.2, 0.3
    for moving in (False, True):
        state, pairs, _ = random_case(rng, moving)
        nu = np.zeros((4, 2))
        nu[2:] = [[0.6, 0.8], [-1.0, 0.0]]
        pairs = BarrierPairs(pairs.offsets, pairs.points, pairs.velocities, pairs.radii, pairs.is_obstacle, nu)
        rows = ttcbf_rows(state, pairs, WHEELBASE, dt, decay)
        np.testing.assert_allclose(rows.h, barrier_values(state, pairs))
        for _ in range(5):
            action = np.array([rng.uniform(-5, 3), rng.uniform(-1, 1)])
            h, h_dot, h_ddot = barrier_derivatives(state, pairs, action, WHEELBASE)
            np.testing.assert_allclose(rows.values(action), dt * h_dot + 0.5 * dt**2 * h_ddot + decay * h, rtol=1e-12)
            np.testing.assert_allclose(rows.gradients(action), ttcbf_gradients(state, pairs, action, WHEELBASE, dt))
            matrix, rhs = rows.linearize(action)
            np.testing.assert_allclose(matrix @ action - rhs, rows.values(action), rtol=1e-12, atol=1e-12)


def test_road_model_flags_only_boundary_pairs():
    scene = make_scene(
        obstacle_centers=np.array([[8.0, 0.0]]), obstacle_radii=np.ones(1), obstacle_velocities=np.zeros((1, 2)),
        boundary_points=np.array([[-0.3, 3.0], [2.8, 3.0]]),
    )  # fmt: skip
    pairs = select_pairs(scene, 1, 2)
    assert pairs.half_plane.tolist() == [False] * 3 + [True] * 2
    # each boundary point's normal points to its nearest ego circle: here straight down (the kerb normal)
    np.testing.assert_allclose(pairs.normals[3:], [[0.0, -1.0], [0.0, -1.0]])
    assert not select_pairs(scene, 1, 2, road_model="point").half_plane.any()
    with pytest.raises(ValueError, match="road model"):
        select_pairs(scene, 1, 2, road_model="line")


def test_boundary_normals_are_unit_with_duplicated_points():
    """A kerb end reported twice with rounding noise (as the intersection does) must not become its own neighbour."""
    points = np.array([[8.0, -14.0], [8.0, -14.0 + 1e-15], [8.0, -12.3], [14.0, -8.0]])
    centers = np.array([[5.9, -11.0], [5.57, -12.63], [5.24, -14.27]])
    to_circles = centers[:, None, :] - points[None, :, :]
    normals = boundary_normals(points, to_circles, np.linalg.norm(to_circles, axis=-1))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    np.testing.assert_allclose(normals[:3], [[-1.0, 0.0]] * 3, atol=1e-12)  # the kerb x = 8 through its two points
    scene = make_scene(ego_state=np.array([5.0, -8.0, 14.0, -1.77]), boundary_points=points)
    assert np.min(barrier_values(scene.ego_state, select_pairs(scene, 0, 8))) > 0.0  # no phantom overlap
