"""``"daqp"`` back-end of the safety QP (E28): DAQP (Arnström et al.), a dual active-set solver in C, behind the
interface of :class:`~sb3_usdc.safety.qp.ExactQP`.

The same problem ``min 1/2 |u - u_ref|^2  s.t.  A u >= b,  lo <= u <= hi`` (the box as DAQP's simple bounds, the rows
as ``b <= A u <= +inf``). One DAQP workspace per back-end, set up again only when the number of rows changes (the
filter's problems keep theirs), its data updated in place between solves. The soft stage stays the exact one-variable
solver (:class:`~sb3_usdc.safety.qp.ExactSoftQP`), as for ``"fast"``.
"""

from __future__ import annotations

import time
from ctypes import c_int

import numpy as np

from sb3_usdc.safety.qp import FEASIBILITY_TOL, QPSolution

# DAQP's exit flags (daqp/include/constants.h)
_OPTIMAL = {1: "optimal", 2: "soft optimal"}
_FLAGS = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "nonconvex", -6: "overdetermined"}
_UNBOUNDED = 1e30  # DAQP's infinity


class DaqpQP:
    """
    The hard QP solved by DAQP (``pip install daqp``; a dependency of this package), for the ladder's hard stages.

    :param tol: DAQP's primal feasibility tolerance on the normalised rows and the box
    :raises ImportError: where DAQP is not installed (the ``"fast"`` back-end needs nothing)
    """

    name = "daqp"

    def __init__(self, tol: float = FEASIBILITY_TOL):
        try:
            import daqp
        except ImportError as error:  # pragma: no cover - daqp is a dependency; a broken install says so here
            raise ImportError("the 'daqp' QP back-end needs DAQP: pip install daqp (or use backend='fast')") from error
        self._daqp = daqp
        self.tol = tol
        self._model = None
        self._model_rows = -1
        self._hessian = np.eye(2)
        # the bounds of the rows set up last: [box, rows], upper bounds of the rows infinite
        self._upper = self._lower = np.zeros(2)

    def solve(self, matrix: np.ndarray, rhs: np.ndarray, low: np.ndarray, high: np.ndarray, u_ref: np.ndarray) -> QPSolution:
        """
        Solve the hard QP (the parameters of :meth:`~sb3_usdc.safety.qp.ExactQP.solve`).

        :param matrix: ``A`` (rows, 2), normalised
        :param rhs: ``b`` (rows,)
        :param low: box lower bound (2,)
        :param high: box upper bound (2,)
        :param u_ref: ``u_RL`` (2,)
        """
        start = time.perf_counter()
        n = len(rhs)
        linear = np.ascontiguousarray(matrix, dtype=np.float64)
        cost = -np.asarray(u_ref, dtype=np.float64)
        if self._model is None or len(self._lower) != n + 2:
            self._upper, self._lower = np.full(n + 2, _UNBOUNDED), np.empty(n + 2)
        upper, lower = self._upper, self._lower
        upper[:2], lower[:2], lower[2:] = high, low, rhs
        if self._model is None or self._model_rows != n:
            self._model = self._daqp.Model()
            self._model.setup(self._hessian, cost, linear, upper, lower, np.zeros(n + 2, dtype=c_int))
            self._model.settings = {"primal_tol": self.tol}
            self._model_rows = n
        else:
            self._model.update(f=cost, A=linear, bupper=upper, blower=lower)
        u, _, flag, _ = self._model.solve()
        elapsed = time.perf_counter() - start
        if flag in _OPTIMAL:
            return QPSolution(np.array(u, dtype=np.float64), "optimal", elapsed, _OPTIMAL[flag])
        status = "infeasible" if flag == -1 else "failed"
        return QPSolution(None, status, elapsed, _FLAGS.get(flag, f"exit flag {flag}"))
