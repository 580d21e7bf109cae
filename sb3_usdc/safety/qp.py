"""Back-ends for the safety QP (E28): ``min 1/2 |u - u_ref|^2  s.t.  A u >= b,  lo <= u <= hi`` with ``u`` in R^2.

* :class:`ExactQP` (``"fast"``): exact, in plain Python floats: the dual active-set method of Goldfarb and Idnani
  (identity Hessian; in R^2 at most two rows are active and every step is closed form, one pass over the rows),
  with an exact search over the lines of the violated rows where nearly parallel rows leave that method
  inconclusive. Tens of microseconds for 20-30 rows.
* :class:`~sb3_usdc.safety.cvxpy_backend.CvxpyQP` (``"cvxpy"``, the reference, in its own module): cvxpy +
  Clarabel, with the soft problem of the infeasibility ladder (an L1 slack on every row, the box kept hard).
* :class:`ExactSoftQP`: the soft problem with the steering fixed, solved exactly in one variable (the fast
  back-end's soft stage).

Every solve returns a :class:`QPSolution` whose ``status`` is one of ``"optimal"``, ``"inaccurate"`` (the solver
reported a solution of reduced accuracy), ``"infeasible"`` or ``"failed"``; callers re-check ``u`` themselves.
The rows given to a back-end are expected to be normalised (unit-norm ``A_i``, see
:func:`~sb3_usdc.safety.constraints.normalize_rows`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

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


_PARALLEL = 1e-12  # |det(g_i, g_j)| of two unit rows at or below which they count as parallel
_MAX_STEPS_PER_ROW = 2  # step budget of the dual active-set method per row, then the line search decides


class ExactQP:
    """
    Exact solver of the two-variable QP (E28) in plain Python floats: the dual active-set method of Goldfarb and
    Idnani with the identity Hessian, and an exact search over the rows' lines where that method cannot conclude.

    The box is four more rows ``u >= lo``, ``-u >= -hi``. The method starts from the optimum of the box alone
    (``u_ref`` clipped, the bounds it violates active) and repeatedly adds the most violated row ``p``: it moves
    ``u`` along ``z = (I - N N^+) g_p`` (``N``: the active rows, at most two independent ones in R^2) and the
    multipliers along ``r = N^+ g_p``, dropping an active row whose multiplier reaches zero first, until ``p``
    holds. Every iterate solves the QP restricted to its active rows, so ``1/2 |u - u_ref|^2`` only grows and the
    first iterate that meets every row (within ``tol``) is the optimum; a row that can be added neither by a primal
    step (``z = 0``) nor by a dual one (no ``r_j > 0``) proves the problem infeasible. In R^2 each step is closed
    form and costs one pass over the rows (0-6 steps on the scenes of ``benchmarks/qp_speed.py``).

    Nearly parallel rows make the vertex of two of them ill-conditioned (its error grows as ``1 / det``); where the
    infeasibility proof does not hold with the tolerance, or the steps run out, :meth:`_line_search` decides.

    :param tol: feasibility tolerance on the normalised rows and the box
    """

    name = "fast"

    def __init__(self, tol: float = FEASIBILITY_TOL):
        self.tol = tol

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
        tol = self.tol
        lo0, lo1 = low.tolist()
        hi0, hi1 = high.tolist()
        x0, x1 = ref0, ref1 = u_ref.tolist()
        n = len(rhs)
        # rows g_i u >= c_i: A u >= b, then the box u_0 >= lo_0, u_1 >= lo_1, -u_0 >= -hi_0, -u_1 >= -hi_1
        ax, ay = matrix.T.tolist()
        gx = [*ax, 1.0, 0.0, -1.0, 0.0]
        gy = [*ay, 0.0, 1.0, 0.0, -1.0]
        c = [*rhs.tolist(), lo0, lo1, -hi0, -hi1]
        # the optimum of the box alone, with multipliers u - u_ref = sum_j mult_j g_j (KKT of E28)
        active: list[int] = []
        mult: list[float] = []
        if ref0 < lo0 - tol:
            x0, active, mult = lo0, [n], [lo0 - ref0]
        elif ref0 > hi0 + tol:
            x0, active, mult = hi0, [n + 2], [ref0 - hi0]
        if ref1 < lo1 - tol:
            x1 = lo1
            active.append(n + 1)
            mult.append(lo1 - ref1)
        elif ref1 > hi1 + tol:
            x1 = hi1
            active.append(n + 3)
            mult.append(ref1 - hi1)
        slack = [a * x0 + b * x1 - d for a, b, d in zip(gx, gy, c, strict=True)]
        worst = min(slack)
        if worst >= -tol and not active:
            return QPSolution(u_ref.copy(), "optimal", time.perf_counter() - start, "unconstrained")
        p, up = -1, 0.0  # the row being added and its multiplier
        for _ in range(_MAX_STEPS_PER_ROW * (n + 4)):
            if p < 0:
                worst = min(slack)
                if worst >= -tol:
                    raw = "one active row" if len(active) == 1 else "two active rows"
                    return QPSolution(np.array([x0, x1]), "optimal", time.perf_counter() - start, raw)
                p, up = slack.index(worst), 0.0
                # a row that no point of the box meets: infeasible at once (the common infeasible case)
                if p < n and gx[p] * (hi0 if gx[p] > 0.0 else lo0) + gy[p] * (hi1 if gy[p] > 0.0 else lo1) < c[p] - tol:
                    return QPSolution(None, "infeasible", time.perf_counter() - start, "row unreachable in the box")
            px, py = gx[p], gy[p]
            # primal direction z = (I - N N^+) g_p and dual direction r = N^+ g_p (unit rows: N^+ = N^T for one row)
            if not active:
                zx, zy, r = px, py, ()
            elif len(active) == 1:  # g_p = d g_i + det g_i^perp with g_i^perp = (-g_i1, g_i0)
                i = active[0]
                r = (gx[i] * px + gy[i] * py,)
                det = gx[i] * py - gy[i] * px
                zx, zy = (-det * gy[i], det * gx[i]) if abs(det) > _PARALLEL else (0.0, 0.0)
            else:
                i, j = active
                det = gx[i] * gy[j] - gy[i] * gx[j]
                zx = zy = 0.0
                r = ((px * gy[j] - py * gx[j]) / det, (gx[i] * py - gy[i] * px) / det)
            # dual step: until the first active multiplier with r_j > 0 reaches zero; primal step: until row p holds
            t1, drop = math.inf, -1
            for k, (rk, mk) in enumerate(zip(r, mult, strict=True)):
                if rk > _PARALLEL and mk / rk < t1:
                    t1, drop = mk / rk, k
            zz = zx * zx + zy * zy  # = z.g_p, without its cancellation for nearly parallel rows
            t2 = (c[p] - px * x0 - py * x1) / zz if zz > 0.0 else math.inf
            if t2 == math.inf and drop < 0:
                # g_p = sum_j r_j g_j with r_j <= 0: s_p(u) = kappa + sum_j r_j s_j(u) <= kappa + tol sum_j |r_j| at
                # every u that meets the active rows within tol, so no such u meets row p if this is < -tol
                on_active = sum(rk * (gx[k] * x0 + gy[k] * x1 - c[k]) for rk, k in zip(r, active, strict=True))
                kappa = px * x0 + py * x1 - c[p] - on_active
                if kappa < -tol * (1.0 + sum(abs(rk) for rk in r)):
                    return QPSolution(None, "infeasible", time.perf_counter() - start, "rows inconsistent")
                break
            if t1 < t2:  # partial step: drop the blocking row, then try p again
                x0 += t1 * zx
                x1 += t1 * zy
                mult = [max(0.0, mk - t1 * rk) for rk, mk in zip(r, mult, strict=True)]
                up += t1
                del active[drop], mult[drop]
                continue
            # full step: p joins the active set. The iterate is then the projection of u_ref onto the active rows,
            # computed from them, not accumulated: a next row nearly parallel to an active one would amplify the
            # rounding error of accumulated steps by 1 / det
            active.append(p)
            p = -1
            if len(active) == 1:
                i = active[0]
                mi = c[i] - gx[i] * ref0 - gy[i] * ref1
                x0, x1, mult = ref0 + mi * gx[i], ref1 + mi * gy[i], [max(0.0, mi)]
            else:
                i, j = active
                det = gx[i] * gy[j] - gy[i] * gx[j]
                x0, x1 = (c[i] * gy[j] - gy[i] * c[j]) / det, (gx[i] * c[j] - c[i] * gx[j]) / det
                d0, d1 = x0 - ref0, x1 - ref1
                mult = [max(0.0, (d0 * gy[j] - d1 * gx[j]) / det), max(0.0, (gx[i] * d1 - gy[i] * d0) / det)]
            slack = [a * x0 + b * x1 - d for a, b, d in zip(gx, gy, c, strict=True)]
        u = self._line_search(gx, gy, c, ref0, ref1)
        if u is None:
            return QPSolution(None, "infeasible", time.perf_counter() - start, "line search: no feasible point")
        return QPSolution(np.array(u), "optimal", time.perf_counter() - start, "line search")

    def _line_search(
        self, gx: list[float], gy: list[float], c: list[float], ref0: float, ref1: float
    ) -> tuple[float, float] | None:
        """
        The optimum of the rows ``g_i u >= c_i`` (box included) by a search over lines, O(rows) per violated row.

        If ``u_ref`` is infeasible, the optimum lies on the line ``g_i u = c_i`` of a row it violates (the KKT
        multipliers of E28 give ``|u* - u_ref|^2 = sum_j mult_j (c_j - g_j u_ref)``). On that line, ``u(t) = u_ref
        + (c_i - g_i u_ref) g_i + t g_i^perp``, the other rows bound ``t`` to an interval and the line's optimum is
        ``t = 0`` clipped to it; the nearest of these is the optimum. Where rounding alone empties the interval
        (rows crossing at one point), the middle of the gap is taken if every row holds there within ``tol / 2``
        (a margin against rounding for the caller's check with ``tol``). A nearly parallel row needs no threshold:
        its tiny rate sends its bound far away.

        :return: the optimum, or None if no line holds a point that meets every row within ``tol / 2``
        """
        slop = 0.5 * self.tol
        slack = [a * ref0 + b * ref1 - d for a, b, d in zip(gx, gy, c, strict=True)]
        best, u = math.inf, None
        for ix, iy, si in zip(gx, gy, slack, strict=True):
            if si >= 0.0 or (ix == 0.0 and iy == 0.0):
                continue
            # s_j(u(t)) = level + rate t >= 0 on [lo, hi], and >= -slop on [lo_slop, hi_slop]
            lo = lo_slop = -math.inf
            hi = hi_slop = math.inf
            for a, b, s in zip(gx, gy, slack, strict=True):
                rate = ix * b - iy * a
                level = s - si * (ix * a + iy * b)
                if rate > 0.0:
                    lo, lo_slop = max(lo, -level / rate), max(lo_slop, -(level + slop) / rate)
                elif rate < 0.0:
                    hi, hi_slop = min(hi, -level / rate), min(hi_slop, -(level + slop) / rate)
                elif level < -slop:
                    break
                if lo_slop > hi_slop:
                    break
            else:
                t = min(max(0.0, lo), hi) if lo <= hi else min(max(0.5 * (lo + hi), lo_slop), hi_slop)
                if si * si + t * t < best:
                    best, u = si * si + t * t, (ref0 - si * ix - t * iy, ref1 - si * iy + t * ix)
        return u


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
