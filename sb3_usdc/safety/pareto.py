"""
The soft stage's search for an action better than a raw ``u_RL`` on every row (issue 23, item 3).

Where the braking-only soft stage cannot improve on ``u_RL`` (the violated rows are ones braking makes worse or cannot
change), :func:`pareto_improvement` searches the box for an action that breaks no exact row more and their total
less, among the actions that brake no harder than ``u_RL`` as the car carries it out (:func:`admissible_actions`): the
rows' inputs enter through ``dt h_dot + dt^2 / 2 h_ddot`` (E25), the expansion of a double integrator in which an
acceleration below ``-v / dt`` reverses the ego within the step, while the ego of E23 stops at 0 and stays
(:class:`~sb3_usdc.envs.vehicles.KinematicBicycleVehicle` clips its speed to ``[0, MAX_SPEED]``).
"""

from __future__ import annotations

import numpy as np

from sb3_usdc.safety.constraints import TTCBFRows

PARETO_GRID = 41
"""Lattice points per input of the search for an action better than a raw ``u_RL`` (:func:`pareto_improvement`)."""


def admissible_actions(
    low: np.ndarray, high: np.ndarray, target: np.ndarray, speed: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """
    ``target`` as the ego carries it out, and the box of the actions the search may take instead: those that brake
    no harder than it.

    In the rows' model (E25, ``dt h_dot + dt^2 / 2 h_ddot`` with ``h_ddot`` linear in ``a``) the ego moves
    ``v dt + a dt^2 / 2`` along its heading within the step, backwards for ``a < -2 v / dt``, and it has stopped at the
    end of the step at ``a = -v / dt`` (``v + a dt = 0``). The car does not reverse: its speed is clipped at 0, so
    any stronger braking stops it within the step as well, and at rest a negative acceleration holds it. An
    acceleration of ``target`` below ``-v / dt`` is therefore read as ``-v / dt`` (at rest: 0, standing still), where
    the rows' model and the car agree on a stop at the end of the step. The search starts from that acceleration:
    braking is the soft problem's (which found that it cannot improve on ``target``), and braking for a row it does
    not count, a lane-corridor row, holds the ego where it stands (census: at the stop line, for good).

    :param low: lower end of the box (QP units ``[a_lon, tan(delta_f)]``)
    :param high: upper end
    :param target: the action to improve on (the clipped ``u_RL``)
    :param speed: the ego's speed ``v`` (m/s, >= 0)
    :param dt: the step (s, > 0)
    :return: the lower end of the box of the search, and ``target`` with its acceleration raised to ``-v / dt`` where
        it is below
    """
    floor = float(np.clip(-speed / dt, low[0], high[0]))
    carried_out = np.array([max(float(target[0]), floor), float(target[1])])
    return np.array([carried_out[0], low[1]]), carried_out


def lattice_violations(
    rows: TTCBFRows, target: np.ndarray, low: np.ndarray, high: np.ndarray, margin: float, norms: np.ndarray, grid: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The normalised violations ``max(0, -(g_i(u) - margin) / norms_i)`` of the exact rows at the points of a ``grid x
    grid`` lattice of the box ``[low, high]`` and at ``target`` (:func:`pareto_improvement`).

    :return: the lattice points, shape (grid^2, 2), their violations, shape (k, grid^2), and those of ``target``,
        shape (k,)
    """
    a, t = np.meshgrid(np.linspace(low[0], high[0], grid), np.linspace(low[1], high[1], grid))
    points = np.column_stack([a.ravel(), t.ravel()])
    violation = np.maximum(0.0, -(rows.values_at(np.vstack([points, target])) - margin) / norms[:, None])
    return points, violation[:, :-1], violation[:, -1]


def pareto_improvement(
    rows: TTCBFRows, target: np.ndarray, low: np.ndarray, high: np.ndarray, margin: float, norms: np.ndarray, grid: int
) -> np.ndarray | None:
    """
    An action that breaks the exact rows ``g_i(u) >= margin`` less than ``target`` does, in every row's sense: of the
    points of two ``grid x grid`` lattices, one of the box ``[low, high]`` and one of the box a twentieth of its size
    around ``target`` (where the actions that make no row worse are often a thin sliver next to ``target``), those
    that make no row's violation worse than at ``target``, the one of the smallest total violation (normalised by
    ``norms``, the rows' gradient norms at ``target``), the nearest to ``target`` among equal ones. A search, exact to
    the lattices: the rows are quadratic in ``u`` and the problem is small (2 inputs), so no solver is trusted with it.
    The ladder calls it on the admissible box and target (:func:`admissible_actions`).

    :param rows: the exact TTCBF rows
    :param target: the action to improve on (the clipped ``u_RL``), QP units
    :param low: lower end of the box (QP units)
    :param high: upper end
    :param margin: the stages' margin (``W(0)`` at the soft stage)
    :param norms: the rows' gradient norms (the filter's normalisation), shape (k,)
    :param grid: lattice points per input
    :return: the action, or None where no lattice point lowers the total violation by more than 1e-9 of it
    """
    near = (high - low) / 40.0
    points, violation, own = lattice_violations(rows, target, low, high, margin, norms, grid)
    local_points, local, _ = lattice_violations(
        rows, target, np.maximum(low, target - near), np.minimum(high, target + near), margin, norms, grid
    )
    points, violation = np.vstack([points, local_points]), np.hstack([violation, local])
    total, own_total = violation.sum(axis=0), own.sum()
    no_worse = np.all(violation <= own[:, None] + 1e-12, axis=0) & np.all(np.isfinite(violation), axis=0)
    if not np.isfinite(own_total) or not np.any(no_worse) or total[no_worse].min() >= own_total * (1.0 - 1e-9):
        return None
    best = no_worse & (total <= total[no_worse].min() + 1e-9 * own_total)
    candidates = points[best]
    return candidates[np.argmin(np.sum((candidates - target) ** 2, axis=1))]
