"""The cvxpy + Clarabel back-end of the safety QP (E28), ``backend="cvxpy"``: the reference for the fast one.

:class:`CvxpyQP` builds its problems once, lazily, with ``Parameter``s (one (rows, 2) matrix parameter), compiled
once by cvxpy for Clarabel, and solves them by applying the compiled parameter -> solver-data map itself
(:class:`_ParametricClarabel`: the data and solution of ``Problem.solve`` with ``warm_start=False``, without its
≈ 2.5 ms of per-call overhead). That map lives in cvxpy internals (``ParamConeProg``, the Clarabel interface's
``dims_to_solver_cones`` and ``parse_solver_opts``), which were written and tested (bit for bit against
``Problem.solve``) on the cvxpy series :data:`SUPPORTED_CVXPY`. With any other cvxpy version the problems are
solved by ``Problem.solve`` instead (:class:`_ProblemSolve`, the same problems and solver settings, ≈ 10x slower),
with a warning; ``bypass_problem_solve=False`` asks for that path explicitly.

Statuses are mapped as for every back-end (:class:`~sb3_usdc.safety.qp.QPSolution`); the built problems are never
pickled (a solved cvxpy ``Problem`` cannot be), so an instance can be sent to ``SubprocVecEnv`` workers.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from sb3_usdc.safety.qp import QPSolution

# the cvxpy release series (major.minor) whose internals _ParametricClarabel uses
SUPPORTED_CVXPY = "1.9"


def cvxpy_internals_supported(version: str) -> bool:
    """Whether the cvxpy ``version`` (e.g. ``"1.9.3"``) belongs to :data:`SUPPORTED_CVXPY`."""
    return version.split(".")[:2] == SUPPORTED_CVXPY.split(".")


# cvxpy status -> our status; anything not listed (unbounded, user limit, solver error) is a failure
_CVXPY_STATUS = {
    "optimal": "optimal",
    "optimal_inaccurate": "inaccurate",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
}


class _ParametricClarabel:
    """
    A DPP cvxpy problem compiled once for Clarabel, then solved without ``Problem.solve``'s per-call overhead.

    ``Problem.solve`` on a compiled DPP problem still costs ≈ 2.9 ms per call for the 26-row QP, whatever the
    formulation (box as rows or folded into the matrix parameter, expanded objective: 2.7-3.0 ms), of which Clarabel
    takes ≈ 0.15 ms. The rest is fixed per-call work of cvxpy: assigning each ``Parameter`` value validates it
    (≈ 0.1 ms each), ``get_problem_data`` applies the parameter -> solver-data map through about fifteen
    ``scipy.sparse`` constructions and slicings (≈ 1.6 ms), the Clarabel interface validates the data and rebuilds
    the upper triangle of ``P`` (≈ 0.45 ms), and unpacking the solution into the problem takes ≈ 0.2 ms. Here the
    map is taken once from the compiled program (``Problem.get_problem_data``): cvxpy's own reduced tensors, which
    give the structurally non-zero entries of Clarabel's ``P`` (upper triangle), ``q``, ``A`` and ``b`` from the
    parameter vector, stacked into one CSR matrix. A solve fills the parameter vector, does one sparse mat-vec into
    fixed CSC patterns, calls ``clarabel.DefaultSolver`` as the cvxpy interface does with ``warm_start=False`` and
    maps Clarabel's result back with the solving chain's ``invert`` (status and variable values). Clarabel gets the
    same data, sparsity pattern included, as from ``Problem.solve``, so the solution and status are the same (tested
    bit for bit).

    :param problem: the DPP problem
    :param parameters: its parameters by name (the keys of the values given to :meth:`solve`)
    :param variable: the variable whose value :meth:`solve` returns
    :param solver_options: Clarabel settings (as for ``Problem.solve``)
    """

    def __init__(self, problem: Any, parameters: dict[str, Any], variable: Any, solver_options: dict[str, Any]) -> None:
        import cvxpy as cp
        import scipy.sparse as sp
        from cvxpy.lin_ops.lin_op import CONSTANT_ID
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL, dims_to_solver_cones

        self.problem, self.parameters, self.variable = problem, parameters, variable
        for parameter in parameters.values():
            parameter.value = np.zeros(parameter.shape)  # compiling applies the map once
        data, self._chain, self._inverse_data = problem.get_problem_data(cp.CLARABEL, solver_opts=solver_options)
        program = data[cp.settings.PARAM_PROB]
        n = program.x.size
        program.reduced_A.cache()
        program.reduced_P.cache()
        # [A_cvx | b_cvx] (cone constraints A_cvx x + b_cvx in K): entries in CSC order, Clarabel's A is -A_cvx
        a_map = program.reduced_A.reduced_mat
        a_rows, a_ptr, (m, _) = program.reduced_A.problem_data_index
        n_a = a_ptr[n]
        b_rows = a_rows[n_a:]
        b_map = sp.csr_array((np.ones(len(b_rows)), (b_rows, np.arange(len(b_rows)))), shape=(m, len(b_rows))) @ a_map[n_a:]
        # P (both triangles) in CSC order; Clarabel takes the upper triangle
        p_map = program.reduced_P.reduced_mat
        p_rows, p_ptr, _ = program.reduced_P.problem_data_index
        p_cols = np.repeat(np.arange(n), np.diff(p_ptr))
        upper = p_rows <= p_cols
        p_ptr = np.concatenate(([0], np.cumsum(np.bincount(p_cols[upper], minlength=n))))
        self._map = sp.vstack([p_map[upper], program.q[:n], -a_map[:n_a], b_map], format="csr")
        self._split = np.cumsum([upper.sum(), n, n_a])
        self._P = sp.csc_array((np.zeros(upper.sum()), p_rows[upper], p_ptr), shape=(n, n))
        self._A = sp.csc_array((np.zeros(n_a), a_rows[:n_a], a_ptr[: n + 1]), shape=(m, n))
        self._cones = dims_to_solver_cones(data[CLARABEL.DIMS])
        self._settings = CLARABEL.parse_solver_opts(False, solver_options)
        self._theta = np.zeros(program.total_param_size + 1)
        self._theta[program.param_id_to_col[CONSTANT_ID]] = 1.0
        self._slots = {
            name: slice(program.param_id_to_col[p.id], program.param_id_to_col[p.id] + p.size)
            for name, p in parameters.items()
        }

    def solve(self, values: dict[str, np.ndarray]) -> tuple[str, np.ndarray | None]:
        """
        Solve the problem for the given parameter values.

        :param values: a value for every parameter, by name
        :return: cvxpy's status and the variable's value (None without one)
        """
        import clarabel

        for name, slot in self._slots.items():
            self._theta[slot] = values[name].ravel(order="F")  # cvxpy's column-major parameter vector
        data = self._map @ self._theta
        p_end, q_end, a_end = self._split
        self._P.data[:] = data[:p_end]
        self._A.data[:] = data[q_end:a_end]
        solver = clarabel.DefaultSolver(self._P, data[p_end:q_end], self._A, data[a_end:], self._cones, self._settings)
        solution = self._chain.invert(solver.solve(), self._inverse_data)
        return solution.status, solution.primal_vars.get(self.variable.id)


class _ProblemSolve:
    """
    The same interface as :class:`_ParametricClarabel` through the public ``Problem.solve`` (``warm_start=False``):
    the path for cvxpy versions other than :data:`SUPPORTED_CVXPY`.

    :param problem: the DPP problem
    :param parameters: its parameters by name
    :param variable: the variable whose value :meth:`solve` returns
    :param solver_options: Clarabel settings
    """

    def __init__(self, problem: Any, parameters: dict[str, Any], variable: Any, solver_options: dict[str, Any]) -> None:
        self.problem, self.parameters, self.variable = problem, parameters, variable
        self.solver_options = solver_options

    def solve(self, values: dict[str, np.ndarray]) -> tuple[str, np.ndarray | None]:
        """Same as :meth:`_ParametricClarabel.solve`."""
        import cvxpy as cp

        for name, parameter in self.parameters.items():
            parameter.value = values[name]
        self.problem.solve(solver=cp.CLARABEL, warm_start=False, **self.solver_options)
        return str(self.problem.status), self.variable.value


class CvxpyQP:
    """
    Reference back-end: cvxpy + Clarabel, problems built lazily once per process with ``Parameter``s.

    Rows beyond those given are padded with ``0 >= -1``. The problems are compiled once and solved through
    :class:`_ParametricClarabel` (the same Clarabel data and solution as ``Problem.solve``, ≈ 10x faster) when the
    installed cvxpy is of the series :data:`SUPPORTED_CVXPY`, else through ``Problem.solve`` (:class:`_ProblemSolve`)
    with a warning at the first solve. The built problems are dropped when pickled, so an instance can be sent to
    ``SubprocVecEnv`` workers and rebuilds itself there.

    :param n_rows: number of constraint rows the problems are built for (``3 N + M``)
    :param soft_penalty: weight ``rho`` of the L1 slack in the soft problem
    :param solver_options: extra Clarabel settings (as for ``Problem.solve``)
    :param bypass_problem_solve: apply cvxpy's compiled parameter map directly where the cvxpy version allows it;
        False: always ``Problem.solve`` (e.g. to compare with it)
    """

    name = "cvxpy"

    def __init__(
        self,
        n_rows: int,
        soft_penalty: float = 100.0,
        solver_options: dict[str, Any] | None = None,
        bypass_problem_solve: bool = True,
    ):
        if n_rows < 1:
            raise ValueError(f"CvxpyQP needs at least one row, got {n_rows}")
        self.n_rows = n_rows
        self.soft_penalty = soft_penalty
        self.solver_options = dict(solver_options or {})
        self.bypass_problem_solve = bypass_problem_solve
        self._problems: dict[str, _ParametricClarabel | _ProblemSolve] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_problems"] = None  # never ship a (solved) cvxpy Problem across processes
        return state

    def _build(self) -> dict[str, _ParametricClarabel | _ProblemSolve]:
        import cvxpy as cp

        solver: type[_ParametricClarabel | _ProblemSolve] = _ParametricClarabel
        if not self.bypass_problem_solve:
            solver = _ProblemSolve
        elif not cvxpy_internals_supported(cp.__version__):
            warnings.warn(
                f"CvxpyQP: cvxpy {cp.__version__} is not the supported {SUPPORTED_CVXPY}.x whose internals it applies "
                "directly; solving with Problem.solve instead (same problems, about 10x slower)",
                stacklevel=2,
            )
            solver = _ProblemSolve

        u = cp.Variable(2)
        slack = cp.Variable(self.n_rows)
        parameters = {
            "matrix": cp.Parameter((self.n_rows, 2)),
            "rhs": cp.Parameter(self.n_rows),
            "u_ref": cp.Parameter(2),
            "low": cp.Parameter(2),
            "high": cp.Parameter(2),
        }
        matrix, rhs, u_ref, low, high = parameters.values()
        distance = 0.5 * cp.sum_squares(u - u_ref)
        box = [u >= low, u <= high]
        hard = cp.Problem(cp.Minimize(distance), [matrix @ u >= rhs, *box])
        soft = cp.Problem(
            cp.Minimize(distance + self.soft_penalty * cp.sum(slack)), [matrix @ u + slack >= rhs, slack >= 0, *box]
        )
        return {
            kind: solver(problem, parameters, u, self.solver_options) for kind, problem in (("hard", hard), ("soft", soft))
        }

    def _run(
        self, kind: str, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray
    ) -> QPSolution:
        import cvxpy as cp

        if self._problems is None:
            self._problems = self._build()
        n = len(rhs)
        if n > self.n_rows:
            raise ValueError(f"CvxpyQP was built for {self.n_rows} rows, got {n}")
        start = time.perf_counter()
        padded_a = np.zeros((self.n_rows, 2))
        padded_a[:n] = matrix
        padded_b = np.full(self.n_rows, -1.0)
        padded_b[:n] = rhs
        values = {"matrix": padded_a, "rhs": padded_b, "u_ref": u_ref, "low": low, "high": high}
        try:
            raw, u = self._problems[kind].solve(values)
        except (cp.error.SolverError, ArithmeticError, ValueError) as error:
            return QPSolution(None, "failed", time.perf_counter() - start, f"{type(error).__name__}: {error}")
        elapsed = time.perf_counter() - start
        status = _CVXPY_STATUS.get(raw, "failed")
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
