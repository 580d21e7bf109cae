"""The HOCBF safety filter without gym: rows (E24-E27), uncertainty margin (E29-E30), QP (E28) and its ladder.

The QP works in ``u = [a_lon, tan(delta_f)]`` (physical units); :class:`SafetyFilter` takes and returns physical
``[a_lon, delta_f]`` like :class:`~sb3_usdc.scene.Scene`'s bounds.

The infeasibility ladder that settles on ``u_CBF`` when ``u_RL`` breaks a row is :mod:`sb3_usdc.safety.ladder`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from sb3_usdc.common.utils import check_integer, is_integer
from sb3_usdc.safety.constraints import (
    ROAD_MODELS,
    BarrierPairs,
    TTCBFRows,
    select_pairs,
    ttcbf_rows,
)
from sb3_usdc.safety.ladder import (
    BACKENDS,
    SOFT_STEERINGS,
    InfeasibilityLadder,
    LadderProblem,
    LinearRows,
    SolveLog,
    StageOutcome,
    make_backend,
)
from sb3_usdc.safety.path_rows import PathRows
from sb3_usdc.scene import Scene

CONSTRAINT_SETS = ("paper", "path")
MARGIN_FORMS = ("multiplicative", "additive")
BARRIER_FIELDS = ("offsets", "points", "velocities", "radii", "is_obstacle")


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
    :param backend: hard-QP back-end, ``"fast"`` (exact dual active set, plain Python), ``"cvxpy"`` (Clarabel) or
        ``"daqp"`` (DAQP, a dual active set in C: feasible problems in about half the time of ``"fast"``,
        ``benchmarks/RESULTS.md``)
    :param n_linearizations: most linearisations of the rows per hard stage: the first around the clipped ``u_RL``,
        each further one around the previous solution where that breaks the exact TTCBF condition (offset circles);
        a stage whose last solution still breaks it is passed over (1: no re-linearisation)
    :param soft_penalty: ``rho`` of the soft stage
    :param max_lateral_acceleration: largest lateral acceleration ``v^2 tan(delta) / L`` (m/s^2) of the filter's own
        steering (:meth:`steering_limits`); the steering of ``u_RL`` is always allowed; None: the whole box
    :param soft_steering: steering of the ``soft`` and ``emergency`` stages: ``"road"`` (u_RL's where it meets the
        road rows, else the nearest that does) or ``"rl"`` (always u_RL's)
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
        path_rows = self.path_rows.n_rows + self.path_rows.n_clearing
        self.n_rows = 3 * n_obstacles + n_boundary if constraints == "paper" else path_rows + n_boundary + 6
        self.soft_penalty = soft_penalty
        self.max_lateral_acceleration = max_lateral_acceleration
        self.soft_steering = soft_steering
        self.tol = tol
        self.ladder = InfeasibilityLadder(
            make_backend(backend, self.n_rows, soft_penalty), n_linearizations, soft_penalty, soft_steering, tol
        )
        """The stages below ``"none"`` (:class:`~sb3_usdc.safety.ladder.InfeasibilityLadder`), over the back-end."""

    @property
    def backend(self):
        """The hard-QP back-end (the ladder's)."""
        return self.ladder.backend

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
        rows, road, lane, clearing, contact_time = self._rows(scene)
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
            clearing=clearing,
            contact_time=contact_time,
            low=low,
            high=high,
            target=target,
            w_full=w_full,
            w_plain=w_plain,
            speed=float(scene.ego_state[2]),
            dt=float(scene.dt),
        )
        log = SolveLog()
        return self._result(self.ladder.run(problem, log), target, log, w_full, len(road), min_h)

    def rows(self, scene: Scene) -> tuple[TTCBFRows, np.ndarray]:
        """
        The exact TTCBF rows of ``scene`` for this filter's constraint set, and which of them are road rows.

        ``"paper"``: E24-E27 for the pairs of :func:`~sb3_usdc.safety.constraints.select_pairs`. ``"path"``: the
        path rows (:class:`~sb3_usdc.safety.path_rows.PathRows`, ``h`` in m) followed by the paper's road rows and the
        lane-corridor rows (:meth:`~sb3_usdc.safety.path_rows.PathRows.corridor_pairs`), both with the decay
        ``PathRows.road_decay``.

        :return: the rows and the road mask, shape (k,)
        """
        rows, road, *_ = self._rows(scene)
        return rows, road

    def _rows(self, scene: Scene) -> tuple[TTCBFRows, np.ndarray, np.ndarray, np.ndarray, Callable | None]:
        """
        :meth:`rows`, the masks of the lane-corridor rows (the last road rows) and of the clearing rows
        (:meth:`~sb3_usdc.safety.path_rows.PathRows.clearing`: the path rows with a positive acceleration
        coefficient), and the ladder's ``contact_time`` (:class:`~sb3_usdc.safety.ladder.LadderProblem`); none of the
        three for the paper's rows.
        """
        if self.constraints == "paper":
            pairs = select_pairs(scene, self.n_obstacles, self.n_boundary, self.constant_velocity, self.road_model)
            rows = ttcbf_rows(scene.ego_state, pairs, scene.wheelbase, scene.dt, self.decay)
            none = np.zeros(len(rows.h), dtype=bool)
            return rows, ~pairs.is_obstacle, none, none, None
        kerbs = select_pairs(scene, 0, self.n_boundary, self.constant_velocity, self.road_model)
        corridor = self.path_rows.corridor_pairs(scene)
        road = BarrierPairs(
            *(np.concatenate([getattr(kerbs, name), getattr(corridor, name)]) for name in BARRIER_FIELDS),
            normals=np.concatenate([kerbs.normals, corridor.normals]),
        )
        road_rows = ttcbf_rows(scene.ego_state, road, scene.wheelbase, scene.dt, self.path_rows.road_decay)
        projection = self.path_rows.project(scene)
        path = self.path_rows(scene, projection)
        is_road = np.concatenate([np.zeros(len(path.h), dtype=bool), np.ones(len(road), dtype=bool)])
        is_lane = np.concatenate([np.zeros(len(path.h) + len(kerbs), dtype=bool), np.ones(len(corridor), dtype=bool)])
        is_clearing = np.concatenate([path.coefficients[:, 1] > 0.0, np.zeros(len(road), dtype=bool)])
        h = np.concatenate([path.h, road_rows.h])
        rows = TTCBFRows(h, np.concatenate([path.coefficients, road_rows.coefficients]))
        return rows, is_road, is_lane, is_clearing, partial(self.path_rows.first_contact, scene, projection)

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

    def __repr__(self) -> str:
        return (
            f"SafetyFilter(constraints={self.constraints}, N={self.n_obstacles}, M={self.n_boundary}, decay={self.decay}, "
            f"gamma={self.gamma}, "
            f"margin={self.margin_form}:{self.margin_gain}, backend={self.backend_name})"
        )
