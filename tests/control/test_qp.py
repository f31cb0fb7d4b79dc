"""The QP assembly: the compiled weighted cost and box intersection against plain numpy."""

import numpy as np

import dualarm_qp as dq
from dualarm_qp.control.qp import intersect, weighted_cost


def test_weighted_cost_equals_the_dense_formula(rng):
    for m, n in ((1, 1), (7, 3), (48, 18)):
        M = rng.normal(size=(m, n))
        M[rng.random(size=(m, n)) < 0.5] = 0.0  # sparse rows, as posture and damping are
        r = rng.normal(size=m)
        s = np.abs(rng.normal(size=m))
        s[: m // 3] = 0.0  # rows of zero weight drop out
        lm = 0.37
        H, g = np.full((n, n), np.nan), np.full(n, np.nan)  # every entry must be written
        weighted_cost(M, r, s, lm, H, g)
        sM = s[:, None] * M
        assert np.allclose(H, sM.T @ sM + lm * np.eye(n), rtol=0, atol=1e-12)
        assert np.allclose(g, -(sM.T @ (s * r)), rtol=0, atol=1e-12)
        assert np.array_equal(H, H.T)


def test_problem_cost_of_a_level_uses_its_rows_only(systems):
    system = systems["dual_ur5_omni", "omni"]
    ctrl = dq.Controller(system, hierarchy="strict", collision=False)
    q = system.neutral()
    ctrl.set_relative_target(system.relative_pose(q))
    ctrl.step(q)
    p = ctrl.problem
    for rows in (None, p.levels[1], p.levels[3]):
        sl = rows or slice(None)
        H, g = p.cost(rows)
        sM = p.s[sl, None] * p.M[sl]
        expected = sM.T @ sM + p.lm(rows) * np.eye(system.nv)
        assert np.allclose(H, expected, rtol=0, atol=1e-9)
        assert np.allclose(g, -(sM.T @ (p.s[sl] * p.r[sl])), rtol=0, atol=1e-9)


def test_intersect_clips_the_new_box_into_the_running_one(rng):
    cur = np.sort(rng.normal(size=(2, 9)), axis=0)
    new = np.sort(rng.normal(size=(2, 9)), axis=0)
    new[:, 0] = (-np.inf, np.inf)  # an unbounded entry keeps the running box
    new[:, 1] = cur[1, 1] + 1.0, cur[1, 1] + 2.0  # disjoint: the earlier box wins
    out = np.empty((2, 9))
    intersect(cur, new, out)
    assert np.array_equal(out, np.minimum(np.maximum(new, cur[0]), cur[1]))
    assert np.all(out[0] <= out[1])
    assert np.array_equal(out[:, 0], cur[:, 0])
    assert np.array_equal(out[:, 1], [cur[1, 1], cur[1, 1]])
    intersect(cur, new, cur)  # in place, as the controller runs it
    assert np.array_equal(cur, out)
