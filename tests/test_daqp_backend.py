"""The ``"daqp"`` back-end (DAQP in C) against the exact one and against cvxpy + Clarabel."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_usdc.safety.constraints import normalize_rows, row_violation
from sb3_usdc.safety.cvxpy_backend import CvxpyQP
from sb3_usdc.safety.filter import SafetyFilter
from sb3_usdc.safety.ladder import make_backend
from sb3_usdc.safety.qp import ExactQP
from sb3_usdc.safety.synthetic import random_scenes

pytest.importorskip("daqp")

from sb3_usdc.safety.daqp_backend import DaqpQP

LOW = np.array([-5.0, -1.0])
HIGH = np.array([3.0, 1.0])


def random_problem(rng: np.random.Generator, n_rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows through a point of the box, loosened at random (feasible), or with one row moved out of reach."""
    feasible = rng.uniform(LOW, HIGH)
    matrix = rng.normal(size=(n_rows, 2))
    rhs = matrix @ feasible - rng.exponential(0.5, size=n_rows) * (rng.random(n_rows) < 0.8)
    if rng.random() < 0.2:
        rhs[0] += 10.0 * np.linalg.norm(matrix[0])  # no point of the box meets it
    matrix, rhs, _ = normalize_rows(matrix, rhs)
    return matrix, rhs, rng.uniform(LOW - 2.0, HIGH + 2.0)


def test_daqp_agrees_with_the_exact_back_end_and_clarabel():
    rng = np.random.default_rng(1)
    tight = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
    exact, daqp, reference = ExactQP(), DaqpQP(), CvxpyQP(n_rows=30, solver_options=tight)
    counts = {"optimal": 0, "infeasible": 0}
    for _ in range(600):
        matrix, rhs, u_ref = random_problem(rng, int(rng.integers(1, 31)))  # the workspace is set up again each time
        a, d, c = (backend.solve(matrix, rhs, LOW, HIGH, u_ref) for backend in (exact, daqp, reference))
        assert d.status == a.status, (a, d)
        counts[d.status] += 1
        if d.status == "optimal":
            assert c.status in ("optimal", "inaccurate")
            np.testing.assert_allclose(d.u, a.u, atol=1e-9)
            np.testing.assert_allclose(d.u, c.u, atol=1e-6)
            assert row_violation(matrix, rhs, d.u) <= 1e-9
            assert np.all(d.u >= LOW - 1e-9) and np.all(d.u <= HIGH + 1e-9)
        else:
            assert d.u is None and c.status == "infeasible"
    assert counts["optimal"] > 300 and counts["infeasible"] > 60


def test_daqp_reuses_its_workspace_for_problems_of_one_size():
    rng = np.random.default_rng(2)
    exact, daqp = ExactQP(), DaqpQP()
    models = set()
    for _ in range(50):
        matrix, rhs, u_ref = random_problem(rng, 12)
        a, d = exact.solve(matrix, rhs, LOW, HIGH, u_ref), daqp.solve(matrix, rhs, LOW, HIGH, u_ref)
        models.add(id(daqp._model))
        assert a.status == d.status
        if a.status == "optimal":
            np.testing.assert_allclose(d.u, a.u, atol=1e-9)
    assert len(models) == 1


def test_filter_with_daqp_takes_the_stages_of_the_fast_filter():
    fast, daqp = SafetyFilter(), SafetyFilter(backend="daqp")
    assert isinstance(make_backend("daqp", 10), DaqpQP) and isinstance(daqp.backend, DaqpQP)
    rng = np.random.default_rng(3)
    stages = set()
    for scene in random_scenes(150, seed=4):
        u_rl = rng.uniform(scene.action_low, scene.action_high)
        a, d = fast.solve(scene, u_rl, 0.5), daqp.solve(scene, u_rl, 0.5)
        assert (d.stage, d.intervened, d.meets_rows) == (a.stage, a.intervened, a.meets_rows)
        np.testing.assert_allclose(d.action, a.action, atol=1e-7)
        stages.add(d.stage)
    assert {"none", "hard"} <= stages
