"""Distance barriers (E24), their derivatives along the kinematic bicycle (E23) and TTCBF rows (E25-E27).

Everything here is a pure numpy function of a :class:`~sb3_usdc.scene.Scene` (or of plain arrays) and is
vectorised over *pairs*: one pair is one ego circle (signed offset ``d`` along the heading from the E23 reference
point) and one point ``p`` (an obstacle circle centre moving at velocity ``w``, or a static road-boundary point)
with the combined radius ``R``, so ``h = |c - p|^2 - R^2`` with ``c = (x, y) + d * e(phi)`` (E24).

Derivatives (continuous-time E23 with constant ``a`` and ``delta_f`` over the step, ``kappa = tan(delta_f) / L``,
``e = (cos phi, sin phi)``, ``n = (-sin phi, cos phi)``, ``r = c - p``, ``q = v e - w``)::

    r_dot  = q + d v kappa n
    h_dot  = 2 r . r_dot = 2 r.q + 2 d v kappa (r.n)
    r_ddot = a e + v^2 kappa n + d a kappa n - d v^2 kappa^2 e          (obstacle at constant velocity)
    h_ddot = 2 |r_dot|^2 + 2 r . r_ddot

For a centred circle (``d = 0``) and a fixed point this is the corrected E26 (see DESIGN.md section 2):
``h_ddot = 2 v^2 + 2 a Delta_lon + 2 v^2 tan(delta_f) Delta_lat / L`` with ``Delta_lon = r.e`` and
``Delta_lat = r.n``. For offset circles ``h_dot`` depends on ``tan(delta_f)`` and ``h_ddot`` has ``tan^2`` and
``a * tan`` terms, so the TTCBF condition (E25 with r = 2)::

    g(u) = dt h_dot(u) + dt^2 / 2 h_ddot(u) + lambda h  >=  W

is a quadratic polynomial in ``u = [a_lon, tan(delta_f)]``. :func:`linearize_rows` replaces it by its first-order
Taylor expansion around a nominal action (the filter uses the clipped ``u_RL`` and may re-linearise around the
solution); for ``d = 0`` and static points the expansion is exact and gives E27.

Road rows may instead use a *half-plane* barrier ``h = s |s| - R^2``, ``s = nu . r`` (signed squared distance to
the line through ``p`` with normal ``nu``): ``h_dot = 2 |s| nu . r_dot``, ``h_ddot = 2 |s| nu . r_ddot +
2 sign(s) (nu . r_dot)^2`` (see :func:`barrier_derivatives`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sb3_usdc.scene import Scene


@dataclass(frozen=True)
class BarrierPairs:
    """
    The (ego circle, point) pairs that the filter turns into constraint rows, as flat arrays of length ``k``.

    :param offsets: signed offset ``d`` of the ego circle along the heading (m)
    :param points: point position ``p`` (m), shape (k, 2)
    :param velocities: point velocity ``w`` used in the derivatives (m/s), shape (k, 2)
    :param radii: combined radius ``R`` (m): ``r_ego + r_obs`` for obstacles, ``r_ego`` for road points
    :param is_obstacle: True for obstacle rows (``h_veh``), False for road rows (``h_road``)
    :param normals: unit normal ``nu`` of a half-plane pair, zero for a point pair (all zero when None), shape (k, 2)
    """

    offsets: np.ndarray
    points: np.ndarray
    velocities: np.ndarray
    radii: np.ndarray
    is_obstacle: np.ndarray
    normals: np.ndarray | None = None

    half_plane: np.ndarray = field(init=False, repr=False)  # True for half-plane pairs (non-zero normal)

    def __post_init__(self) -> None:
        mask = np.zeros(len(self.offsets), dtype=bool) if self.normals is None else np.any(self.normals != 0.0, axis=1)
        object.__setattr__(self, "half_plane", mask)

    def __len__(self) -> int:
        return len(self.offsets)


ROAD_MODELS = ("half_plane", "point")


def select_pairs(
    scene: Scene, n_obstacles: int, n_boundary: int, constant_velocity: bool = True, road_model: str = "half_plane"
) -> BarrierPairs:
    """
    Pick the constraint pairs of E28 (the paper's Fig. 2): ``3 * N + M`` rows at most.

    * The ``N`` obstacle circles with the smallest clearance ``min_i |c_i - p_j| - (r_ego + r_j)`` to any ego
      circle, each paired with all three ego circles (``h_veh``, ``3 N`` rows).
    * The ``M`` (ego circle, boundary point) pairs with the smallest clearance ``|c_i - p_b| - r_ego``
      (``h_road``, ``M`` rows). With ``road_model="half_plane"`` each boundary point gets the boundary normal of
      :func:`boundary_normals`, so the row keeps the circle off the kerb *line* through the point.

    Fewer rows come back when the scene has fewer obstacles or boundary points.

    :param scene: the current scene
    :param n_obstacles: ``N``
    :param n_boundary: ``M``
    :param constant_velocity: keep the obstacle velocities for the derivatives; False treats obstacles as
        static within the step (the paper's assumption)
    :param road_model: ``"half_plane"`` (road rows are half-plane barriers, see :func:`barrier_derivatives`) or
        ``"point"`` (E24 literally: the distance to a fixed point)
    :return: the selected pairs
    """
    if road_model not in ROAD_MODELS:
        raise ValueError(f"Unknown road model {road_model!r}, expected one of {ROAD_MODELS}")
    centers = scene.ego_circle_centers()  # (3, 2)
    offsets = scene.ego_circle_offsets
    n_circles = len(offsets)

    obs = scene.obstacle_centers
    obs_gap = np.linalg.norm(centers[:, None, :] - obs[None, :, :], axis=-1) - (scene.ego_radius + scene.obstacle_radii)
    chosen_obs = np.argsort(obs_gap.min(axis=0), kind="stable")[:n_obstacles] if len(obs) else np.zeros(0, dtype=int)
    obs_idx = np.repeat(chosen_obs, n_circles)
    obs_circle = np.arange(len(obs_idx)) % n_circles

    bnd = scene.boundary_points
    bnd_vec = centers[:, None, :] - bnd[None, :, :]  # (3, B, 2)
    bnd_dist = np.linalg.norm(bnd_vec, axis=-1)
    chosen_bnd = np.argsort(bnd_dist.ravel(), kind="stable")[:n_boundary]  # circle-major
    bnd_circle, bnd_idx = np.divmod(chosen_bnd, max(len(bnd), 1))
    normals = np.zeros((len(obs_idx) + len(bnd_idx), 2))
    if road_model == "half_plane" and len(bnd_idx):
        normals[len(obs_idx) :] = boundary_normals(bnd, bnd_vec, bnd_dist)[bnd_idx]

    velocities = scene.obstacle_velocities[obs_idx] if constant_velocity else np.zeros((len(obs_idx), 2))
    return BarrierPairs(
        offsets=np.concatenate([offsets[obs_circle], offsets[bnd_circle]]),
        points=np.concatenate([obs[obs_idx], bnd[bnd_idx]]).reshape(-1, 2),
        velocities=np.concatenate([velocities, np.zeros((len(bnd_idx), 2))]).reshape(-1, 2),
        radii=np.concatenate([scene.ego_radius + scene.obstacle_radii[obs_idx], np.full(len(bnd_idx), scene.ego_radius)]),
        is_obstacle=np.concatenate([np.ones(len(obs_idx), dtype=bool), np.zeros(len(bnd_idx), dtype=bool)]),
        normals=normals,
    )


def boundary_normals(
    points: np.ndarray,
    to_circles: np.ndarray,
    distances: np.ndarray,
    neighbour_radius: float = 5.0,
    duplicate_radius: float = 1e-3,
) -> np.ndarray:
    """
    Unit normal of the road boundary at each boundary point, pointing to the ego.

    The boundary direction at a point is taken from its nearest other boundary point within ``neighbour_radius``
    (the closest kerb points of the three ego circles lie on the same kerb; sampled edges are dense); a point
    without a neighbour gets the direction to its nearest ego circle. Points closer than ``duplicate_radius`` are
    the same point (e.g. a kerb end that is the closest point of several circles, reported twice with rounding
    differences that ``np.unique`` keeps apart): as a "neighbour" its zero-length chord gave a normal of length
    ~1e-3, so ``h = -R^2`` (an overlap that is not there), an infeasible QP and a soft stage at full lock.

    :param points: boundary points, shape (B, 2)
    :param to_circles: ``c_i - p_b``, shape (3, B, 2)
    :param distances: ``|c_i - p_b|``, shape (3, B)
    :param neighbour_radius: largest distance to the neighbour that defines the direction (m)
    :param duplicate_radius: points closer than this are one point, never a neighbour (m)
    :return: shape (B, 2)
    """
    n_points = len(points)
    towards_ego = to_circles[np.argmin(distances, axis=0), np.arange(n_points)]  # (B, 2), of length distances.min(0)
    normals = towards_ego / np.maximum(distances.min(axis=0), 1e-12)[:, None]
    if n_points < 2:
        return normals
    gaps = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    gaps[gaps < duplicate_radius] = np.inf  # the point itself and its duplicates
    neighbour = np.argmin(gaps, axis=1)
    has_neighbour = gaps.min(axis=1) <= neighbour_radius
    tangent = points[neighbour] - points
    perpendicular = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    perpendicular /= np.maximum(np.linalg.norm(perpendicular, axis=1, keepdims=True), 1e-12)
    perpendicular *= np.where(np.einsum("ki,ki->k", perpendicular, towards_ego) < 0.0, -1.0, 1.0)[:, None]
    return np.where(has_neighbour[:, None], perpendicular, normals)


def _relative(state: np.ndarray, pairs: BarrierPairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``r = c - p``, the heading ``e`` and its normal ``n``."""
    e = np.array([np.cos(state[3]), np.sin(state[3])])
    n = np.array([-e[1], e[0]])
    return state[:2] + pairs.offsets[:, None] * e - pairs.points, e, n


def barrier_values(state: np.ndarray, pairs: BarrierPairs) -> np.ndarray:
    """
    ``h`` for every pair at the current time: E24 ``|r|^2 - R^2``, or ``s |s| - R^2`` with ``s = nu . r`` for a
    half-plane pair.

    :param state: ``[x, y, v, phi]``
    :param pairs: the pairs
    :return: shape (k,)
    """
    r = _relative(state, pairs)[0]
    h = np.einsum("ki,ki->k", r, r)
    if pairs.normals is not None and pairs.half_plane.any():
        s = np.einsum("ki,ki->k", pairs.normals, r)
        h = np.where(pairs.half_plane, s * np.abs(s), h)
    return h - pairs.radii**2


def _monomials(a: float, kappa: float) -> np.ndarray:
    """``[1, a, kappa, a kappa, kappa^2]``: the terms of the polynomials of :func:`_derivative_polynomials`."""
    return np.array([1.0, a, kappa, a * kappa, kappa * kappa])


def _derivative_polynomials(state: np.ndarray, pairs: BarrierPairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    ``h``, and ``h_dot`` and ``h_ddot`` as polynomials in ``a`` and ``kappa`` (module docstring): their coefficients
    of :func:`_monomials`, one row per pair.

    ``h_dot = 2 w . r_dot`` and ``h_ddot = 2 Q + 2 w . r_ddot`` with, for point pairs, ``w = r`` and
    ``Q = |r_dot|^2``; for half-plane pairs (``s = nu . r``, ``nu`` fixed over the step, ``h = s |s| - R^2``),
    ``w = |s| nu`` and ``Q = sign(s) (nu . r_dot)^2``. ``Q = Q_0 + Q_1 kappa + Q_2 kappa^2``.

    :return: ``h`` shape (k,), the coefficients of ``h_dot`` and of ``h_ddot``, shape (k, 5) each
    """
    v = state[2]
    r, e, n = _relative(state, pairs)
    d = pairs.offsets
    dv = d * v
    q = v * e - pairs.velocities
    h = np.einsum("ki,ki->k", r, r)
    w = r
    q_n = q @ n
    quad = [np.einsum("ki,ki->k", q, q), 2.0 * dv * q_n, dv * dv]
    if pairs.normals is not None and pairs.half_plane.any():
        hp = pairs.half_plane
        s = np.einsum("ki,ki->k", pairs.normals, r)
        h = np.where(hp, s * np.abs(s), h)
        w = np.where(hp[:, None], np.abs(s)[:, None] * pairs.normals, r)
        # Q = sign(s) (nu . r_dot)^2 with nu . r_dot = nu.q + d v kappa nu.n
        sign, nu_q, dv_nu_n = np.sign(s), np.einsum("ki,ki->k", pairs.normals, q), dv * (pairs.normals @ n)
        half_plane_quad = (nu_q * nu_q, 2.0 * nu_q * dv_nu_n, dv_nu_n * dv_nu_n)
        quad = [np.where(hp, sign * term, point) for term, point in zip(half_plane_quad, quad, strict=True)]
    w_q, w_n, w_e = np.einsum("ki,ki->k", w, q), w @ n, w @ e
    zero = np.zeros_like(h)
    h_dot = np.stack([2.0 * w_q, zero, 2.0 * dv * w_n, zero, zero], axis=1)
    h_ddot = 2.0 * np.stack([quad[0], w_e, quad[1] + v * v * w_n, d * w_n, quad[2] - dv * v * w_e], axis=1)
    return h - pairs.radii**2, h_dot, h_ddot


def barrier_derivatives(
    state: np.ndarray, pairs: BarrierPairs, action: np.ndarray, wheelbase: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    ``h``, ``h_dot`` and ``h_ddot`` of every pair along E23 (module docstring), with ``u = [a_lon, tan(delta_f)]``.

    Half-plane pairs use ``h = s |s| - R^2`` with ``s = nu . r`` and ``nu`` frozen at the current time: the signed
    squared distance to the line through ``p`` with normal ``nu`` (the kerb line when ``p`` is the closest kerb
    point). E24's fixed point instead reads driving along a kerb as moving away from it (``h_ddot`` gets
    ``+2 |tangential speed|^2``), and a closest kerb point reported afresh every step slides along with the ego.

    :param state: ``[x, y, v, phi]``
    :param pairs: the pairs
    :param action: ``[a_lon, tan(delta_f)]``
    :param wheelbase: ``L``
    :return: three arrays of shape (k,)
    """
    h, h_dot, h_ddot = _derivative_polynomials(state, pairs)
    monomials = _monomials(action[0], action[1] / wheelbase)
    return h, h_dot @ monomials, h_ddot @ monomials


@dataclass(frozen=True)
class TTCBFRows:
    """
    The TTCBF condition (E25, r = 2, ``alpha(h) = decay * h``) of every pair in one state, without margin:
    ``g(u) = dt h_dot(u) + dt^2 / 2 h_ddot(u) + decay h``, a quadratic polynomial in ``u = [a_lon, t]`` with
    ``t = tan(delta_f)``, kept as its coefficients of ``[1, a, t, a t, t^2]``. Build it with :func:`ttcbf_rows`: all
    the geometry is done there, once per state; evaluating ``g``, its gradient or its linearisation is a few
    operations.

    :param h: barrier values ``h`` now, shape (k,)
    :param coefficients: coefficients of ``g``, shape (k, 5)
    """

    h: np.ndarray
    coefficients: np.ndarray

    def values(self, action: np.ndarray) -> np.ndarray:
        """``g(u)`` at ``action = [a_lon, tan(delta_f)]``, shape (k,)."""
        return self.coefficients @ _monomials(action[0], action[1])

    def values_at(self, actions: np.ndarray) -> np.ndarray:
        """``g(u)`` at every row of ``actions`` (shape (m, 2), ``[a_lon, tan(delta_f)]``), shape (k, m)."""
        a, t = actions[:, 0], actions[:, 1]
        return self.coefficients @ np.stack([np.ones_like(a), a, t, a * t, t * t])

    def gradients(self, action: np.ndarray) -> np.ndarray:
        """Gradient of ``g`` w.r.t. ``u = [a_lon, tan(delta_f)]`` at ``action``, shape (k, 2)."""
        a, t = action[0], action[1]
        return self.coefficients @ np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [t, a], [0.0, 2.0 * t]])

    def linearize(self, nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Linear rows ``A u >= b`` of ``g(u) >= 0`` (E27): the first-order expansion of ``g`` around ``nominal``.

        The margin ``W`` is added by the caller as ``b + W / |A_i|`` after :func:`normalize_rows`.

        :return: ``A`` shape (k, 2), ``b`` shape (k,)
        """
        grad = self.gradients(nominal)
        return grad, grad @ nominal - self.values(nominal)


def ttcbf_rows(state: np.ndarray, pairs: BarrierPairs, wheelbase: float, dt: float, decay: float) -> TTCBFRows:
    """
    The TTCBF rows of ``pairs`` in ``state`` (:class:`TTCBFRows`).

    :param state: ``[x, y, v, phi]``
    :param pairs: the pairs
    :param wheelbase: ``L`` (``kappa = t / L``)
    :param dt: step ``dt``
    :param decay: ``lambda`` of ``alpha(h) = lambda * h``
    """
    h, h_dot, h_ddot = _derivative_polynomials(state, pairs)
    coefficients = dt * h_dot + (0.5 * dt**2) * h_ddot
    coefficients[:, 0] += decay * h
    # from the terms in kappa = t / L to those in t
    coefficients *= np.array([1.0, 1.0, 1.0 / wheelbase, 1.0 / wheelbase, 1.0 / wheelbase**2])
    return TTCBFRows(h, coefficients)


def ttcbf_values(
    state: np.ndarray, pairs: BarrierPairs, action: np.ndarray, wheelbase: float, dt: float, decay: float
) -> np.ndarray:
    """
    Left-hand side of the TTCBF condition (E25, r = 2, ``alpha(h) = decay * h``) at ``action``, without margin.

    :return: ``g(u) = dt h_dot + dt^2 / 2 h_ddot + decay h``, shape (k,)
    """
    return ttcbf_rows(state, pairs, wheelbase, dt, decay).values(action)


def ttcbf_gradients(state: np.ndarray, pairs: BarrierPairs, action: np.ndarray, wheelbase: float, dt: float) -> np.ndarray:
    """
    Gradient of :func:`ttcbf_values` with respect to ``u = [a_lon, tan(delta_f)]`` (analytic).

    :return: shape (k, 2)
    """
    return ttcbf_rows(state, pairs, wheelbase, dt, 0.0).gradients(action)


def linearize_rows(
    state: np.ndarray, pairs: BarrierPairs, nominal: np.ndarray, wheelbase: float, dt: float, decay: float
) -> tuple[np.ndarray, np.ndarray]:
    """
    Linear rows ``A u >= b`` of the TTCBF condition ``g(u) >= 0`` (E27) expanded around ``nominal``
    (:meth:`TTCBFRows.linearize`).

    :return: ``A`` shape (k, 2), ``b`` shape (k,)
    """
    return ttcbf_rows(state, pairs, wheelbase, dt, decay).linearize(nominal)


def normalize_rows(matrix: np.ndarray, rhs: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Scale every row ``A_i u >= b_i`` to a unit-norm ``A_i`` so that violations are distances in ``u`` space.

    A row with ``|A_i| < eps`` does not depend on ``u``: it becomes ``0 >= -1`` when it holds and ``0 >= 1``
    (infeasible) when it does not.

    :return: normalised ``A``, normalised ``b`` and the norms ``|A_i|`` (1 for the degenerate rows)
    """
    norms = np.linalg.norm(matrix, axis=1)
    degenerate = norms < eps
    safe = np.where(degenerate, 1.0, norms)
    a_n = np.where(degenerate[:, None], 0.0, matrix / safe[:, None])
    b_n = np.where(degenerate, np.where(rhs > 0.0, 1.0, -1.0), rhs / safe)
    return a_n, b_n, safe


def row_violation(matrix: np.ndarray, rhs: np.ndarray, u: np.ndarray) -> float:
    """
    Largest violation ``max_i (b_i - A_i u)`` clipped at 0 (0 when every row holds, or there are none).

    A row that is not finite at ``u`` (NaN or infinite ``A_i`` or ``b_i``) counts as violated: ``inf``. (``np.max``
    would return NaN and ``max(0, NaN)`` 0, i.e. "satisfied".)
    """
    if len(rhs) == 0:
        return 0.0
    gaps = rhs - matrix @ u
    if not np.all(np.isfinite(gaps)):
        return float("inf")
    return float(max(0.0, np.max(gaps)))
