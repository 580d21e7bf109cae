"""
Latency of the fast exact back-end of the safety QP (E28), before and after its rewrite, side by side in one run.

"before" is :class:`EnumerationQP`, the numpy active-set enumeration that ``ExactQP`` was until the rewrite (kept
here only for this comparison); "after" is :class:`sb3_usdc.safety.qp.ExactQP`, the dual active-set method in plain
Python floats. Problems are built as ``qp_latency`` of ``benchmarks/filter_speed.py`` builds them, from its
synthetic and intersection scenes, for two RL actions per scene (full throttle straight, as there, and a random
one), keeping those where the rows bind. Every problem is solved ``--repeats`` times by each back-end, the two
interleaved (alternating which goes first). Prints Markdown tables: wall-clock p50/p99 per solve by kind of problem
(the new back-end's outcome), and the agreement of the two. ``--pair daqp`` times ``ExactQP`` ("before") against
:class:`~sb3_usdc.safety.daqp_backend.DaqpQP` ("after", DAQP in C) instead.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/qp_speed.py --scenes 300 --repeats 20 [--pair daqp]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import numpy as np
import torch as th
from filter_speed import binding_problem, env_scenes

from sb3_usdc.safety import SafetyFilter
from sb3_usdc.safety.constraints import select_pairs
from sb3_usdc.safety.daqp_backend import DaqpQP
from sb3_usdc.safety.qp import FEASIBILITY_TOL, ExactQP, QPSolution
from sb3_usdc.safety.synthetic import random_scenes
from sb3_usdc.scene import Scene

Problem = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

_BOX_ROWS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


class EnumerationQP:
    """
    ``ExactQP`` before the rewrite (the "before" of this benchmark): exact active-set enumeration in numpy. The
    optimum is ``u_ref``, the projection onto one violated row, or a vertex of two rows: the nearest feasible one.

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
        """Solve the hard QP (same arguments as :meth:`ExactQP.solve`)."""
        start = time.perf_counter()
        g = np.concatenate((matrix, _BOX_ROWS))
        c = np.concatenate((rhs, low, -high))
        slack = g @ u_ref - c
        violated = np.flatnonzero(slack < -self.tol)
        if len(violated) == 0:
            return QPSolution(u_ref.copy(), "optimal", time.perf_counter() - start, "unconstrained")
        if np.any(rhs > np.maximum(matrix * low, matrix * high).sum(axis=1) + self.tol):
            return QPSolution(None, "infeasible", time.perf_counter() - start, "row unreachable in the box")
        c_tol = c - self.tol
        projections = u_ref - slack[violated, None] * g[violated]
        u = self._nearest_feasible(g, c_tol, projections, u_ref)
        if u is not None:
            return QPSolution(u, "optimal", time.perf_counter() - start, "one active row")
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


def scene_problems(scenes: list[Scene], rng: np.random.Generator) -> list[Problem]:
    """The hard QP of each scene (:func:`filter_speed.binding_problem`) for two RL actions, where the rows bind."""
    reference = SafetyFilter()
    problems = []
    for scene in scenes:
        if len(select_pairs(scene, reference.n_obstacles, reference.n_boundary)) == 0:
            continue
        for u_rl in (np.array([3.0, 0.0]), rng.uniform(scene.action_low, scene.action_high)):
            problem = binding_problem(scene, u_rl, reference)
            if problem is not None:
                problems.append(problem)
    return problems


def kind(solution: QPSolution) -> str:
    """The kind of problem, from the new back-end's outcome."""
    if solution.status == "optimal":
        return f"feasible, {solution.raw_status}"
    return f"infeasible, {solution.raw_status}"


#: ``--pair``: the back-ends timed as "before" and "after"
PAIRS = {"enumeration": (EnumerationQP, ExactQP), "daqp": (ExactQP, DaqpQP)}


def compare(
    problems: list[Problem], repeats: int, pair: str = "enumeration"
) -> tuple[dict[str, tuple[list[float], list[float], int]], float, int]:
    """
    Wall-clock seconds per solve of both back-ends of ``PAIRS[pair]`` by kind of problem (and all feasible / all
    infeasible ones), interleaved; the largest ``|u_new - u_old|`` where both are optimal, and the number of status
    disagreements.
    """
    before, after = (backend() for backend in PAIRS[pair])
    times: dict[str, tuple[list[float], list[float], int]] = {}
    max_difference, disagreements = 0.0, 0
    for problem in problems:
        new, old = after.solve(*problem), before.solve(*problem)
        if new.status != old.status:
            disagreements += 1
        elif new.status == "optimal":
            max_difference = max(max_difference, float(np.max(np.abs(new.u - old.u))))
        keys = (kind(new), "feasible, all" if new.status == "optimal" else "infeasible, all")
        samples = [times.setdefault(key, ([], [], 0)) for key in keys]
        old_times, new_times = [], []
        for repeat in range(repeats):
            order = (before, after) if repeat % 2 == 0 else (after, before)
            for backend in order:
                start = time.perf_counter()
                backend.solve(*problem)
                (old_times if backend is before else new_times).append(time.perf_counter() - start)
        for key, (old_list, new_list, count) in zip(keys, samples, strict=True):
            old_list.extend(old_times)
            new_list.extend(new_times)
            times[key] = (old_list, new_list, count + 1)
    return times, max_difference, disagreements


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=300, help="scenes of each kind")
    parser.add_argument("--repeats", type=int, default=20, help="timed solves per problem and back-end")
    parser.add_argument("--no-env", action="store_true", help="synthetic scenes only")
    parser.add_argument("--pair", choices=list(PAIRS), default="enumeration", help="before / after back-ends")
    args = parser.parse_args()
    th.set_num_threads(1)
    rng = np.random.default_rng(0)
    sources = {"synthetic": random_scenes(args.scenes)}
    if not args.no_env:
        sources["intersection"] = env_scenes(args.scenes)[0]
    problems = {source: scene_problems(scenes, rng) for source, scenes in sources.items()}

    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"`python {' '.join(sys.argv)}`: {now}, {os.cpu_count()} cores, load average {load} (before the timings),")
    print(f"Python {platform.python_version()}, numpy {np.__version__}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}\n")
    print("Wall-clock microseconds per solve; n: problems (each solved --repeats times by each back-end).\n")
    print("| scenes | problems | n | before p50 | before p99 | after p50 | after p99 | p50 before / after |")
    print("|---|---|---|---|---|---|---|---|")
    agreement = []
    for source, source_problems in problems.items():
        times, max_difference, disagreements = compare(source_problems, args.repeats, args.pair)
        for key in sorted(times, key=lambda k: (not k.endswith(", all"), k)):
            old, new, count = times[key]
            old_p50, old_p99 = np.percentile(old, [50, 99]) * 1e6
            new_p50, new_p99 = np.percentile(new, [50, 99]) * 1e6
            print(
                f"| {source} | {key} | {count} | {old_p50:.1f} | {old_p99:.1f} | {new_p50:.1f} | {new_p99:.1f} |"
                f" {old_p50 / new_p50:.1f}x |"
            )
        rows = [len(problem[1]) for problem in source_problems]
        agreement.append(
            f"{source}: {len(rows)} problems of {min(rows)}-{max(rows)} rows, max |u_after - u_before| = {max_difference:.1e},"
            f" status disagreements {disagreements}"
        )
    print(f"\nload average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("\n".join(agreement))


if __name__ == "__main__":
    main()
