"""The hierarchies and their backends (control/hierarchy.py): strict mode's one-QP shortcut,
strict against eq. (18), the lexicographic secondary, the backends' agreement, the fallback
kinds, and a plain-numpy twin of eq. (18) with an imposed velocity."""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq


def offset(T: pin.SE3, dp, rot=None) -> pin.SE3:
    R = T.rotation if rot is None else T.rotation @ rot
    return pin.SE3(R, T.translation + np.asarray(dp, float))


@pytest.mark.parametrize("solver", ["proxsuite", "daqp"])
def test_strict_in_one_qp_equals_level_by_level(systems, solver, monkeypatch):
    """The one-QP shortcut of the projected hierarchy gives the level-by-level answer, with
    limits active or not; where level 1 cannot be met, it is not taken."""
    system = systems["dual_ur5_omni", "omni"]
    rng = np.random.default_rng(5)
    q = system.neutral()
    taken = 0
    for k in range(12):
        # Small offsets (no limit active) up to large ones (velocity limits active, or not met).
        scale = 0.002 * 4 ** (k % 6)
        T = offset(system.relative_pose(q), rng.uniform(-scale, scale, 3))
        R = offset(system.reference_pose(q), rng.uniform(-scale, scale, 3))
        vs = []
        for shortcut in (True, False):
            ctrl = dq.Controller(
                system, hierarchy="strict", solver=solver, collision=False, tick_budget=None
            )
            ctrl.relative_task.target.max_speed = None  # the QP of the offset itself
            ctrl.reference_task.target.max_speed = None
            hits = []
            one = ctrl.qp_solver._strict_projected_in_one

            def spy(*args, one=one, hits=hits, shortcut=shortcut):
                hits.append(one(*args) if shortcut else None)
                return hits[-1]

            monkeypatch.setattr(ctrl.qp_solver, "_strict_projected_in_one", spy)
            ctrl.set_relative_target(T)
            ctrl.set_reference_target(R)
            vs.append(ctrl.step(q))
            assert ctrl.last.solver_ok, ctrl.last.message
            if shortcut:
                taken += hits[-1] is not None
        assert np.abs(vs[0] - vs[1]).max() < 1e-6, k
    assert 0 < taken < 12  # both paths were exercised


def test_strict_mode_equals_eq18_when_no_limit_is_active(systems):
    for base in ("fixed", "omni", "diff_drive"):
        system = systems["dual_ur5_omni", base]
        rng = np.random.default_rng(3)
        q = system.neutral()
        for _ in range(5):
            ctrl = dq.Controller(system, hierarchy="strict")
            T = system.relative_pose(q)
            ctrl.set_relative_target(offset(T, rng.uniform(-0.01, 0.01, 3)))
            R = system.reference_pose(q)
            ctrl.set_reference_target(offset(R, rng.uniform(-0.01, 0.01, 3)))
            v = ctrl.step(q)
            assert ctrl.last.active_limits == []
            # eq. (18) from the task rows, written out here independently of the controller.
            p = ctrl.problem
            A1, b1 = p.M[p.levels[1]], p.r[p.levels[1]]
            A2, b2 = p.M[p.levels[2]], p.r[p.levels[2]]
            P1 = np.linalg.pinv(A1)
            v18 = P1 @ b1 + (np.eye(system.nv) - P1 @ A1) @ np.linalg.pinv(A2) @ b2
            assert np.abs(v - v18).max() < 1e-6
            # The rows are JR and [JA 0] (up to Jlog6, which is I at zero error direction).
            assert np.allclose(A1 @ v, b1, atol=1e-8)
            eq18 = dq.Controller(system, hierarchy="eq18")
            eq18.set_relative_target(ctrl.relative_task.target.goal)
            eq18.set_reference_target(ctrl.reference_task.target.goal)
            assert np.abs(eq18.step(q) - v).max() < 1e-6
            q = system.integrate(q, v, 1e-3)


def test_strict_lexicographic_is_optimal_for_the_secondary(systems):
    system = systems["dual_ur5_omni", "omni"]
    q = system.neutral()
    T, R = system.relative_pose(q), system.reference_pose(q)
    res = {}
    for sec in ("projected", "lexicographic"):
        ctrl = dq.Controller(system, hierarchy="strict", secondary=sec)
        ctrl.set_relative_target(offset(T, [0.01, 0, 0]))
        ctrl.set_reference_target(offset(R, [0, 0.01, 0.005]))
        v = ctrl.step(q)
        p = ctrl.problem
        A1, b1 = p.M[p.levels[1]], p.r[p.levels[1]]
        A2, b2 = p.M[p.levels[2]], p.r[p.levels[2]]
        assert np.allclose(A1 @ v, b1, atol=1e-7)  # level 1 kept exactly in both
        res[sec] = np.linalg.norm(A2 @ v - b2)
    # 18 DoF, 12 task rows: the lexicographic secondary is met exactly, eq. (18)'s is not.
    assert res["lexicographic"] < 1e-6 < res["projected"]


@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
def test_solvers_agree(systems, hierarchy):
    system = systems["dual_ur5_omni", "omni"]
    rng = np.random.default_rng(11)
    checked = 0
    while checked < 5:
        q = system.random_configuration(rng)
        if system.min_distance(q)[0] <= 0.0:
            continue  # starts in collision are a different test (test_collision.py)
        checked += 1
        T = system.relative_pose(system.neutral())
        vs = {}
        for solver in ("proxsuite", "daqp", "osqp"):
            # No deadline: this compares answers, and OSQP's first strict tick sets up three
            # workspaces (a few ms).
            ctrl = dq.Controller(system, hierarchy=hierarchy, solver=solver, tick_budget=None)
            ctrl.set_relative_target(T)
            vs[solver] = ctrl.step(q)
            assert ctrl.last.solver_ok, ctrl.last.message
        for solver in ("daqp", "osqp"):
            assert np.abs(vs[solver] - vs["proxsuite"]).max() < 1e-5, solver


def test_any_qpsolvers_backend_works(systems):
    """A name we do not call directly goes through qpsolvers' generic interface."""
    system = systems["dual_ur5_omni", "fixed"]
    q = system.neutral()
    target = offset(system.relative_pose(q), [0.01, 0, 0])
    ref = dq.Controller(system)
    ref.set_relative_target(target)
    other = dq.Controller(system, solver="proxqp")  # qpsolvers' name, not our direct "proxsuite"
    other.set_relative_target(target)
    assert type(other.qp_solver._solver(system.nv, 0, 0, "", False)).__name__ == "QpsolversSolver"
    assert np.abs(other.step(q) - ref.step(q)).max() < 1e-5


def test_eq18_with_an_imposed_velocity_matches_its_numpy_twin(systems):
    """eq. (18) over the free components, the imposed one fixed: v_f = A1f^+ b1' + (I -
    A1f^+ A1f) A2f^+ b2', with b' the rows' right-hand side less the imposed part."""
    system = systems["dual_ur5_omni", "omni"]
    q = system.neutral()
    ctrl = dq.Controller(system, hierarchy="eq18", tick_budget=None)
    ctrl.set_relative_target(offset(system.relative_pose(q), [0.02, -0.01, 0.03]))
    ctrl.set_reference_target(offset(system.reference_pose(q), [0.0, 0.02, 0.0]))
    spin = system.v_arm_a.start + 5  # A's joint six
    ctrl.set_joint_velocity(spin, 2.0)
    v = ctrl.step(q)
    assert ctrl.last.solver_ok, ctrl.last.message
    p = ctrl.problem
    A1, b1 = p.sM[p.levels[1]], p.sr[p.levels[1]]
    A2, b2 = p.sM[p.levels[2]], p.sr[p.levels[2]]
    free = np.ones(system.nv, dtype=bool)
    free[spin] = False
    fixed = np.zeros(system.nv)
    fixed[spin] = 2.0
    c1, c2 = b1 - A1 @ fixed, b2 - A2 @ fixed
    P1 = np.linalg.pinv(A1[:, free])
    x = P1 @ c1 + (np.eye(free.sum()) - P1 @ A1[:, free]) @ np.linalg.pinv(A2[:, free]) @ c2
    assert v[spin] == 2.0
    assert np.abs(v[free] - x).max() < 1e-9
