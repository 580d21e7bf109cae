"""
Per-solve latency of the cvxpy + Clarabel back-end of the safety QP (E28): before and after bypassing ``Problem.solve``.

* ``before``: :class:`~sb3_usdc.safety.cvxpy_backend.CvxpyQP` with ``bypass_problem_solve=False`` (the back-end as
  it was, and its fallback for unsupported cvxpy versions): the parameter values are assigned and
  ``Problem.solve(solver=CLARABEL, warm_start=False)`` is called on every solve.
* ``after``: :class:`~sb3_usdc.safety.cvxpy_backend.CvxpyQP`, the same problems compiled once, the compiled
  parameter -> Clarabel-data map applied directly and ``clarabel.DefaultSolver`` called (see
  ``_ParametricClarabel``).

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
from functools import partial
from typing import Any

import numpy as np
from filter_speed import (  # benchmarks/ is on sys.path when run as a script
    binding_problem,
    env_scenes,
    timed,
)

from sb3_usdc.safety import SafetyFilter
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.synthetic import random_scenes
from sb3_usdc.scene import Scene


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
    sources = {"synthetic": random_scenes(args.steps)}
    if not args.no_env:
        sources["intersection"] = env_scenes(args.steps)[0]
    after = SafetyFilter(backend="cvxpy").backend
    assert isinstance(after, CvxpyQP)
    before = CvxpyQP(after.n_rows, after.soft_penalty, bypass_problem_solve=False)
    backends = {"before": before, "after": after}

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
