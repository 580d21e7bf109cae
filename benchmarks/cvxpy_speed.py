"""
Per-solve latency of the cvxpy + Clarabel back-end of the safety QP (E28): before and after bypassing ``Problem.solve``.

* ``before``: :class:`ProblemSolveCvxpyQP`, the back-end as it was (a copy kept here only): the parameter values
  are assigned and ``Problem.solve(solver=CLARABEL, warm_start=False)`` is called on every solve.
* ``after``: :class:`~sb3_usdc.safety.qp.CvxpyQP`, the same problems compiled once, the compiled parameter ->
  Clarabel-data map applied directly and ``clarabel.DefaultSolver`` called (see ``_ParametricClarabel``).

Both solve the same problems, interleaved (which one goes first alternates), on the rows of synthetic scenes and of
scenes met along filtered random rollouts of the intersection environment (the scenes and the row building of
``benchmarks/filter_speed.py``): the hard QP on every scene whose rows bind, and the soft QP of the ladder (steering of
``u_RL``, ``a_min <= a <= a_RL``) where the hard one is infeasible. Prints a Markdown table (wall-clock p50 / p99 and
the largest difference between the two solutions, which should be 0). Wall-clock p99 on a loaded machine mostly
measures preemption; the p99 of the process CPU time per solve is given beside it.

Usage::

    python benchmarks/cvxpy_speed.py --steps 300 --repeats 3
    python benchmarks/cvxpy_speed.py --steps 300 --no-env   # synthetic scenes only
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from functools import partial
from typing import Any

import numpy as np
from filter_speed import (  # benchmarks/ is on sys.path when run as a script
    binding_problem,
    env_scenes,
    synthetic_scenes,
    timed,
)

from sb3_usdc.safety import SafetyFilter
from sb3_usdc.safety.qp import _CVXPY_STATUS, CvxpyQP, QPSolution
from sb3_usdc.safety.scene import Scene


class ProblemSolveCvxpyQP:
    """
    The cvxpy back-end before this change, for comparison only: ``Problem.solve`` on every call.

    :param n_rows: number of constraint rows the problems are built for
    :param soft_penalty: weight ``rho`` of the L1 slack in the soft problem
    :param solver_options: extra Clarabel settings passed to ``Problem.solve``
    """

    def __init__(self, n_rows: int, soft_penalty: float = 100.0, solver_options: dict[str, Any] | None = None):
        self.n_rows = n_rows
        self.soft_penalty = soft_penalty
        self.solver_options = dict(solver_options or {})
        self._problems: dict[str, Any] | None = None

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
        """Solve the hard QP."""
        return self._run("hard", matrix, rhs, low, high, u_ref)

    def solve_soft(
        self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray
    ) -> QPSolution:
        """Solve the soft QP."""
        return self._run("soft", matrix, rhs, low, high, u_ref)


def compare(
    scenes: list[Scene], u_rl: np.ndarray, backends: dict[str, Any], repeats: int
) -> dict[str, tuple[dict[str, list[tuple[float, float]]], float]]:
    """
    Wall-clock and CPU seconds per solve of every back-end, by problem kind, and the largest ``|u_before - u_after|``.

    :param repeats: interleaved solves of each problem per back-end
    """
    results: dict[str, tuple[dict[str, list[tuple[float, float]]], float]] = {}
    order = list(backends)
    reference = SafetyFilter()
    problems = (binding_problem(scene, u_rl, reference) for scene in scenes)
    for matrix, rhs, low, high, target in (problem for problem in problems if problem is not None):
        problems = [("hard QP", "solve", (matrix, rhs, low, high, target))]
        if backends["after"].solve(matrix, rhs, low, high, target).status == "infeasible":
            problems.append(("soft QP", "solve_soft", (matrix, rhs, np.array([low[0], target[1]]), target, target)))
        for kind, method, args in problems:
            times, worst = results.setdefault(kind, ({name: [] for name in backends}, 0.0))
            solutions = {name: getattr(backend, method)(*args) for name, backend in backends.items()}
            before, after = solutions["before"], solutions["after"]
            assert before.status == after.status, (before, after)
            if after.u is not None:
                worst = max(worst, float(np.max(np.abs(before.u - after.u))))
            results[kind] = (times, worst)
            for _ in range(repeats):
                order.reverse()
                for name in order:
                    times[name].append(timed(partial(getattr(backends[name], method), *args)))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="scenes per source")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timed solves of each problem per back-end")
    parser.add_argument("--no-env", action="store_true", help="synthetic scenes only")
    args = parser.parse_args()
    import clarabel
    import cvxpy as cp
    import scipy

    u_rl = np.array([3.0, 0.0])  # full throttle, straight: the filter has work to do
    sources = {"synthetic": synthetic_scenes(args.steps)}
    if not args.no_env:
        sources["intersection"] = env_scenes(args.steps)[0]
    after = SafetyFilter(backend="cvxpy").backend
    assert isinstance(after, CvxpyQP)
    backends = {"before": ProblemSolveCvxpyQP(after.n_rows, after.soft_penalty), "after": after}

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{datetime.datetime.now():%Y-%m-%d %H:%M}, {os.cpu_count()} cores, load average {load}")
    print(f"cvxpy {cp.__version__}, clarabel {clarabel.__version__}, scipy {scipy.__version__}, {after.n_rows} rows\n")
    header = "before: p50 (us) | p99 | p99 CPU | after: p50 (us) | p99 | p99 CPU | p50 speed-up | max abs du"
    print(f"| scenes | problem | n | {header} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for source, scenes in sources.items():
        for kind, (times, worst) in compare(scenes, u_rl, backends, args.repeats).items():
            cells, p50 = [], {}
            for name in ("before", "after"):
                samples = np.asarray(times[name]) * 1e6
                p50[name], p99 = np.percentile(samples[:, 0], [50, 99])
                cells += [f"{p50[name]:.0f}", f"{p99:.0f}", f"{np.percentile(samples[:, 1], 99):.0f}"]
            speed_up = p50["before"] / p50["after"]
            print(f"| {source} | {kind} | {len(times['after'])} | {' | '.join(cells)} | {speed_up:.1f}x | {worst:.1g} |")
    print(f"\nload average after the run: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
