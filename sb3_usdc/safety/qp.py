"""Back-ends for the safety QP (E28): ``min 1/2 |u - u_ref|^2  s.t.  A u >= b,  lo <= u <= hi`` with ``u`` in R^2.

* :class:`ExactQP` (``"fast"``): exact active-set enumeration for two variables. The optimum of a strictly convex
  QP is the projection of ``u_ref`` onto the affine hull of its active set, and in R^2 that set has at most two
  linearly independent rows: ``u_ref`` itself, the projection onto one violated row, or a vertex of two rows. The
  nearest feasible candidate is the optimum.
* :class:`CvxpyQP` (``"cvxpy"``, the reference): a cvxpy problem built once, lazily, with ``Parameter``s (one
  (rows, 2) matrix parameter) and solved by Clarabel with ``warm_start=False``. It also holds the soft problem of
  the infeasibility ladder (an L1 slack on every row, the box kept hard).
* :class:`ExactSoftQP`: the soft problem with the steering fixed, solved exactly in one variable (the fast
  back-end's soft stage).

Every solve returns a :class:`QPSolution` whose ``status`` is one of ``"optimal"``, ``"inaccurate"`` (the solver
reported a solution of reduced accuracy), ``"infeasible"`` or ``"failed"``; callers re-check ``u`` themselves.
The rows given to a back-end are expected to be normalised (unit-norm ``A_i``, see
:func:`~sb3_usdc.safety.constraints.normalize_rows`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

FEASIBILITY_TOL = 1e-9


@dataclass
class QPSolution:
    """
    Outcome of one QP solve.

    :param u: the solution (None without one)
    :param status: ``"optimal"``, ``"inaccurate"``, ``"infeasible"`` or ``"failed"``
    :param solve_time: wall-clock seconds
    :param raw_status: the back-end's own status string
    """

    u: np.ndarray | None
    status: str
    solve_time: float
    raw_status: str


_BOX_ROWS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


class ExactQP:
    """
    Exact solver of the two-variable QP by active-set enumeration (see the module docstring).

    :param tol: feasibility tolerance on the normalised rows
    """

    name = "fast"

    def __init__(self, tol: float = FEASIBILITY_TOL):
        self.tol = tol

    def _nearest_feasible(
        self, g: np.ndarray, c_tol: np.ndarray, candidates: np.ndarray, u_ref: np.ndarray
    ) -> np.ndarray | None:
        feasible = (candidates @ g.T >= c_tol).all(axis=1)
        if not feasible.any():
            return None
        candidates = candidates[feasible]
        return candidates[np.argmin(((candidates - u_ref) ** 2).sum(axis=1))]

    def solve(self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray) -> QPSolution:
        """
        Solve the hard QP.

        :param matrix: ``A`` (rows, 2), normalised (unit or zero rows)
        :param rhs: ``b`` (rows,)
        :param low: box lower bound (2,)
        :param high: box upper bound (2,)
        :param u_ref: ``u_RL`` (2,)
        """
        start = time.perf_counter()
        g = np.concatenate((matrix, _BOX_ROWS))
        c = np.concatenate((rhs, low, -high))
        slack = g @ u_ref - c
        violated = np.flatnonzero(slack < -self.tol)
        if len(violated) == 0:
            return QPSolution(u_ref.copy(), "optimal", time.perf_counter() - start, "unconstrained")
        # a row that no point of the box meets: infeasible without enumerating (the common infeasible case)
        if np.any(rhs > np.maximum(matrix * low, matrix * high).sum(axis=1) + self.tol):
            return QPSolution(None, "infeasible", time.perf_counter() - start, "row unreachable in the box")
        c_tol = c - self.tol
        # one active row: it must be violated by u_ref (KKT multiplier > 0); any feasible projection is optimal
        # (a zero row projects to u_ref itself, which is infeasible)
        projections = u_ref - slack[violated, None] * g[violated]
        u = self._nearest_feasible(g, c_tol, projections, u_ref)
        if u is not None:
            return QPSolution(u, "optimal", time.perf_counter() - start, "one active row")
        # two active rows: the optimum is a vertex, and one of its rows is violated by u_ref (if both held at u_ref,
        # u* - u_ref = mu_i g_i + mu_j g_j with mu >= 0 would have a non-positive product with itself)
        i = np.repeat(violated, len(c))
        j = np.tile(np.arange(len(c)), len(violated))
        gi, gj = g[i], g[j]
        det = gi[:, 0] * gj[:, 1] - gi[:, 1] * gj[:, 0]
        ok = np.abs(det) > 1e-12
        gi, gj, ci, cj, det = gi[ok], gj[ok], c[i[ok]], c[j[ok]], det[ok]
        vertices = np.stack([(ci * gj[:, 1] - cj * gi[:, 1]) / det, (gi[:, 0] * cj - gj[:, 0] * ci) / det], axis=1)
        u = self._nearest_feasible(g, c_tol, vertices, u_ref)
        if u is not None:
            return QPSolution(u, "optimal", time.perf_counter() - start, "two active rows")
        return QPSolution(None, "infeasible", time.perf_counter() - start, "no feasible vertex")


# cvxpy status -> our status; anything not listed (unbounded, user limit, solver error) is a failure
_CVXPY_STATUS = {
    "optimal": "optimal",
    "optimal_inaccurate": "inaccurate",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
}


class CvxpyQP:
    """
    Reference back-end: cvxpy + Clarabel, problems built lazily once per process with ``Parameter``s.

    Rows beyond those given are padded with ``0 >= -1``. The built problems are dropped when pickled, so an
    instance can be sent to ``SubprocVecEnv`` workers and rebuilds itself there.

    :param n_rows: number of constraint rows the problems are built for (``3 N + M``)
    :param soft_penalty: weight ``rho`` of the L1 slack in the soft problem
    :param solver_options: extra Clarabel settings passed to ``Problem.solve``
    """

    name = "cvxpy"

    def __init__(self, n_rows: int, soft_penalty: float = 100.0, solver_options: dict[str, Any] | None = None):
        if n_rows < 1:
            raise ValueError(f"CvxpyQP needs at least one row, got {n_rows}")
        self.n_rows = n_rows
        self.soft_penalty = soft_penalty
        self.solver_options = dict(solver_options or {})
        self._problems: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_problems"] = None  # never ship a (solved) cvxpy Problem across processes
        return state

    def _build(self) -> dict[str, Any]:
        import cvxpy as cp

        u = cp.Variable(2)
        slack = cp.Variable(self.n_rows)
        matrix = cp.Parameter((self.n_rows, 2))
        rhs = cp.Parameter(self.n_rows)
        u_ref = cp.Parameter(2)
        low = cp.Parameter(2)
        high = cp.Parameter(2)
        distance = 0.5 * cp.sum_squares(u - u_ref)
        box = [u >= low, u <= high]
        hard = cp.Problem(cp.Minimize(distance), [matrix @ u >= rhs, *box])
        soft = cp.Problem(
            cp.Minimize(distance + self.soft_penalty * cp.sum(slack)), [matrix @ u + slack >= rhs, slack >= 0, *box]
        )
        return {"u": u, "matrix": matrix, "rhs": rhs, "u_ref": u_ref, "low": low, "high": high, "hard": hard, "soft": soft}

    def _run(
        self, kind: str, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray
    ) -> QPSolution:
        import cvxpy as cp

        if self._problems is None:
            self._problems = self._build()
        p = self._problems
        n = len(rhs)
        if n > self.n_rows:
            raise ValueError(f"CvxpyQP was built for {self.n_rows} rows, got {n}")
        padded_a = np.zeros((self.n_rows, 2))
        padded_a[:n] = matrix
        padded_b = np.full(self.n_rows, -1.0)
        padded_b[:n] = rhs
        p["matrix"].value, p["rhs"].value = padded_a, padded_b
        p["u_ref"].value, p["low"].value, p["high"].value = u_ref, low, high
        start = time.perf_counter()
        try:
            p[kind].solve(solver=cp.CLARABEL, warm_start=False, **self.solver_options)
        except (cp.error.SolverError, ArithmeticError, ValueError) as error:
            return QPSolution(None, "failed", time.perf_counter() - start, f"{type(error).__name__}: {error}")
        elapsed = time.perf_counter() - start
        raw = str(p[kind].status)
        status = _CVXPY_STATUS.get(raw, "failed")
        u = p["u"].value
        if status in ("optimal", "inaccurate") and (u is None or not np.all(np.isfinite(u))):
            status = "failed"
        return QPSolution(None if u is None or status not in ("optimal", "inaccurate") else np.array(u), status, elapsed, raw)

    def solve(self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray) -> QPSolution:
        """Solve the hard QP (same arguments as :meth:`ExactQP.solve`)."""
        return self._run("hard", matrix, rhs, low, high, u_ref)

    def solve_soft(
        self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray
    ) -> QPSolution:
        """Solve ``min 1/2 |u - u_ref|^2 + rho * sum(s)  s.t.  A u + s >= b, s >= 0, lo <= u <= hi`` (always feasible)."""
        return self._run("soft", matrix, rhs, low, high, u_ref)


class ExactSoftQP:
    """
    The soft problem of the ladder with the steering fixed (``lo[1] == hi[1]``), solved exactly: one variable.

    ``min_a 1/2 (a - a_ref)^2 + rho * sum_i max(0, c_i - k_i a)`` over ``lo[0] <= a <= hi[0]``, with
    ``k_i = A_i0`` and ``c_i = b_i - A_i1 tan(delta)``, is convex and piecewise quadratic between the kinks
    ``a = c_i / k_i``. On each piece the set of violated rows is fixed and the minimiser is the stationary point
    ``a_ref + rho * sum_violated k_i`` clipped to the piece; the best of these (and of the kinks and box ends) is
    the optimum. Numpy only, ~0.1 ms for 26 rows (Clarabel on the two-variable problem: ~0.8 ms); used by the
    fast back-end.

    :param soft_penalty: weight ``rho`` of the L1 slack
    """

    def __init__(self, soft_penalty: float = 100.0):
        self.soft_penalty = soft_penalty

    def solve_soft(
        self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray
    ) -> QPSolution:
        """Solve the soft problem (same arguments as :meth:`ExactQP.solve`; the steering box must be one point)."""
        start = time.perf_counter()
        if low[1] != high[1]:
            raise ValueError(f"ExactSoftQP needs a fixed steering (low[1] == high[1]), got {low[1]} and {high[1]}")
        k = matrix[:, 0]
        c = rhs - matrix[:, 1] * low[1]
        sloped = np.abs(k) > FEASIBILITY_TOL
        kinks = np.sort(np.clip(c[sloped] / k[sloped], low[0], high[0]))
        edges = np.concatenate([[low[0]], kinks, [high[0]]])
        middles = 0.5 * (edges[:-1] + edges[1:])
        violated = (c[None, :] - middles[:, None] * k[None, :]) > 0.0  # (pieces, rows), fixed on each piece
        stationary = np.clip(u_ref[0] + self.soft_penalty * (violated * k[None, :]).sum(axis=1), edges[:-1], edges[1:])
        candidates = np.concatenate([edges, stationary])
        objective = 0.5 * (candidates - u_ref[0]) ** 2 + self.soft_penalty * np.maximum(
            c[None, :] - candidates[:, None] * k[None, :], 0.0
        ).sum(axis=1)
        u = np.array([candidates[int(np.argmin(objective))], low[1]])
        return QPSolution(u, "optimal", time.perf_counter() - start, "exact soft")


BACKENDS = ("fast", "cvxpy")


def make_backend(name: str, n_rows: int, soft_penalty: float = 100.0) -> ExactQP | CvxpyQP:
    """
    The hard-QP back-end called ``name`` (``"fast"`` or ``"cvxpy"``).

    :raises ValueError: for an unknown name
    """
    if name == "fast":
        return ExactQP()
    if name == "cvxpy":
        return CvxpyQP(n_rows, soft_penalty)
    raise ValueError(f"Unknown QP back-end {name!r}, expected one of {BACKENDS}")
