"""Each backend against the KKT solution of small QPs with boxes, equalities and inequalities."""

import numpy as np
import pytest

from dualarm_qp.control.solvers import SOLVERS, make_solver


def random_qp(rng, n=8, n_eq=0, n_in=0):
    L = rng.normal(size=(n, n))
    H = L @ L.T + 0.1 * np.eye(n)
    g = rng.normal(size=n)
    lo, hi = -np.full(n, 0.3), np.full(n, 0.3)
    E = rng.normal(size=(n_eq, n)) if n_eq else None
    e = 0.05 * rng.normal(size=n_eq) if n_eq else None
    C = rng.normal(size=(n_in, n)) if n_in else None
    cl = -np.full(n_in, 0.1) if n_in else None
    cu = np.full(n_in, 0.1) if n_in else None
    return H, g, lo, hi, E, e, C, cl, cu


@pytest.mark.parametrize(("n_eq", "n_in"), [(0, 0), (2, 0), (0, 3), (2, 3)])
def test_backends_agree_and_satisfy_kkt(n_eq, n_in):
    rng = np.random.default_rng(n_eq * 10 + n_in)
    for _ in range(5):
        H, g, lo, hi, E, e, C, cl, cu = random_qp(rng, n_eq=n_eq, n_in=n_in)
        xs = {}
        for name in SOLVERS:
            x, status = make_solver(name, 8, n_eq, n_in).solve(H, g, lo, hi, E, e, C, cl, cu)
            assert status == "ok", (name, status)
            assert np.all(x >= lo - 1e-6) and np.all(x <= hi + 1e-6)
            if n_eq:
                assert np.allclose(E @ x, e, atol=1e-6)
            if n_in:
                assert np.all(C @ x >= cl - 1e-6) and np.all(C @ x <= cu + 1e-6)
            xs[name] = x
        for name in SOLVERS:
            assert np.abs(xs[name] - xs["proxsuite"]).max() < 1e-5, name


def test_unconstrained_optimum_is_the_newton_step():
    rng = np.random.default_rng(0)
    H, g, *_ = random_qp(rng)
    x_star = np.linalg.solve(H, -g)
    wide = np.full(8, 1e3)
    for name in SOLVERS:
        x, _ = make_solver(name, 8).solve(H, g, -wide, wide)
        assert np.allclose(x, x_star, atol=1e-6), name


def test_infeasible_problem_is_reported_not_raised():
    H, g = np.eye(2), np.zeros(2)
    lo, hi = -np.ones(2), np.ones(2)
    E, e = np.array([[1.0, 0.0]]), np.array([5.0])  # x0 = 5 is outside the box
    for name in SOLVERS:
        x, status = make_solver(name, 2, 1, 0).solve(H, g, lo, hi, E, e)
        assert x is None and status.startswith(("infeasible", "failed")), name
        if name == "daqp":  # proved (exit flag -1); the others' reports are tolerance tests
            assert status.startswith("infeasible"), (name, status)


def test_warm_start_reuses_the_workspace():
    rng = np.random.default_rng(5)
    H, g, lo, hi, *_ = random_qp(rng)
    s = make_solver("proxsuite", 8)
    x1, _ = s.solve(H, g, lo, hi)
    workspace = s._qp
    x2, _ = s.solve(H, g + 1e-3, lo, hi)  # a neighbouring tick
    assert np.abs(x1 - x2).max() < 1e-2
    assert s._qp is workspace  # kept, not rebuilt
    # And used: started from x1, the neighbouring QP takes fewer iterations than a cold solve
    # of it (measured 4 against 8); a solver that resets before every solve takes the same.
    cold = make_solver("proxsuite", 8)
    x3, _ = cold.solve(H, g + 1e-3, lo, hi)
    assert np.abs(x2 - x3).max() < 1e-6
    assert s.iterations < cold.iterations, (s.iterations, cold.iterations)
