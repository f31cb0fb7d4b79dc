"""Second-order tracking of the tick (dualarm_qp.control.tick_motion, issue #15).

Checked here: the extrapolated midpoint body Jacobian against finite differences of the pose
at the tick's true midpoint (both pose tasks, mobile bases), the order of accuracy in every
hierarchy (halving dt quarters the error of the paper's spin case; first-order rows halve it),
that the rows without Psi stay orders of magnitude worse, the limiter (chatter, configuration
jumps, twist steps, holds and resets fall back to first order), the viewer's drag, bad input.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.qp import Problem
from dualarm_qp.control.tasks import FramePoseTask, RelativePoseTask
from dualarm_qp.control.tasks.pose import _without_twist
from dualarm_qp.control.tick_motion import RHO_FULL, RHO_NONE, SCHEMES, limiter
from dualarm_qp.errors import DualArmError
from dualarm_qp.tools.scenario import Scenario

SPIN = 2 * math.pi * 3.0  # rad/s, the paper's fastest spin


@pytest.fixture(scope="module")
def omni():
    return dq.load_system("dual_ur5_omni")


@pytest.fixture(scope="module")
def fixed():
    return dq.load_system("dual_ur5_omni", base="fixed")


def _pose_fns(system):
    """The two pose tasks' poses as functions of q: 2T3 and 0T2."""
    return {"relative": system.relative_pose, "reference": system.reference_pose}


def body_jacobian_fd(system, pose, q, h=1e-6):
    """Central differences of the body twist: column i is
    ``d/de log6(T(q)^-1 T(q (+) e e_i))`` at e = 0, with ``(+)`` = ``system.integrate``, so the
    base columns are in the bases' own velocity coordinates, as v is."""
    T = pose(q)
    M = np.zeros((6, system.nv))
    for i in range(system.nv):
        dv = np.zeros(system.nv)
        dv[i] = h
        plus = pin.log6(T.actInv(pose(system.integrate(q, dv, 1.0)))).vector
        minus = pin.log6(T.actInv(pose(system.integrate(q, -dv, 1.0)))).vector
        M[:, i] = (plus - minus) / (2 * h)
    return M


def _twist_free_pose(pose, cur, k):
    def twist_free(q):
        return pin.SE3(_without_twist(pose(q).homogeneous, cur, k))

    return twist_free


def _moving_controller(system, dt, tick_motion="extrapolated"):
    """eq. (18) holding both targets while A's joint six spins at 3 rev/s and both omni bases
    drive and turn (imposed): a fast, smooth motion of every kind of column."""
    ctrl = dq.Controller(
        system,
        dt=dt,
        hierarchy="eq18",
        limits=[],
        collision=False,
        tick_motion=tick_motion,
        tasks=[RelativePoseTask(), FramePoseTask(axis_weights=(1, 1, 1, 1, 1, 0))],
    )
    q = system.neutral()
    ctrl.set_relative_target(system.relative_pose(q))
    ctrl.set_reference_target(system.reference_pose(q))
    ctrl.set_joint_velocity("A.joint6", SPIN)
    for name, val in (("A.vx", 0.2), ("A.w_yaw", 0.4), ("B.vy", -0.2), ("B.w_yaw", 0.4)):
        ctrl.set_joint_velocity(name, val)
    return ctrl, q


@pytest.mark.parametrize("dt", [1e-3, 5e-4])
def test_midpoint_body_jacobian_matches_finite_differences(omni, dt):
    system = omni
    ctrl, q = _moving_controller(system, dt)
    for _ in range(40):
        v = ctrl.step(q)
        q = system.integrate(q, v, dt)
    v = ctrl.step(q)
    q_mid = system.integrate(q, v, dt / 2)  # the tick's true midpoint, under its own command
    for task, pose in zip(
        (ctrl.relative_task, ctrl.reference_task), _pose_fns(system).values(), strict=True
    ):
        assert task.extrapolation[0] == 0.5
        # The rows are A = Jlog6(E) M_mid (tasks/pose.py): the Jacobian they use.
        M_mid = np.linalg.solve(task._Jl, task.A)
        # The body Jacobian at the tick's start, M = Omega(R^T) J, from the task's own J.
        T = task._pose(ctrl.kin)
        Rt = T[:3, :3].T
        J = task._jacobian(ctrl.kin)
        M_k = np.vstack([Rt @ J[:3], Rt @ J[3:]])
        np.testing.assert_allclose(M_k, body_jacobian_fd(system, pose, q), atol=1e-8)
        if task._free_axis >= 0:
            # The reference task leaves its yaw free: its rows are those of the pose turned
            # back by its twist from the target (tasks/pose.py), so that pose is the one
            # differentiated here.
            pose = _twist_free_pose(pose, task.target.cur_H, task._free_axis)
            M_k = body_jacobian_fd(system, pose, q)
        fd_mid = body_jacobian_fd(system, pose, q_mid)
        first = np.abs(M_k - fd_mid).max()  # what first-order rows use instead
        second = np.abs(M_mid - fd_mid).max()
        # The motion moves the Jacobian by O(dt) per tick (the spin: ~7e-3 at 1 ms; the
        # twist-free reference pose, which the spin barely turns: ~1e-4) ...
        assert first > 5e-5 * (dt / 1e-3)
        # ... the extrapolation finds the midpoint to O(dt^2): the error is (3/8) M'' dt^2
        # against first order's M' dt / 2, a ratio of about (3/4) w dt (0.014 at 1 ms).
        assert second < 0.05 * first


def test_midpoint_jacobian_error_is_second_order(omni):
    """|M_mid - M(q_mid)| quarters when dt halves (the order the rows' accuracy rests on)."""
    errs = []
    for dt in (1e-3, 5e-4):
        ctrl, q = _moving_controller(omni, dt)
        for _ in range(round(0.04 / dt)):  # the same time, 40 ms, at both dt
            v = ctrl.step(q)
            q = omni.integrate(q, v, dt)
        v = ctrl.step(q)
        task = ctrl.relative_task
        M_mid = np.linalg.solve(task._Jl, task.A)
        fd = body_jacobian_fd(omni, omni.relative_pose, omni.integrate(q, v, dt / 2))
        errs.append(np.abs(M_mid - fd).max())
    assert errs[0] / errs[1] > 3.0, errs


# -- order of accuracy, every hierarchy -----------------------------------------------------------
def _spin_run(hierarchy: str, tick_motion: str, dt: float, form: str = "exact") -> float:
    """RMS relative position error (mm) of the paper's 3 rev/s run over 1-2 s (the drawing's
    first second), under ``hierarchy``, without limits (as eq. 18 has none) and without the
    posture pull, whose weighted trade-off would add an error of its own that dt does not
    change."""
    sc = Scenario.load("paper_spin3")
    var = sc.variants[0]
    opts = dataclasses.replace(
        var.controller,
        hierarchy=hierarchy,
        tick_motion=tick_motion,
        form=form,
        limits=(),
        posture_weight=0.0,
        damping=1e-8,
    )
    var = dataclasses.replace(var, controller=opts)
    sc = dataclasses.replace(sc, dt=dt, duration=2.0, metrics_window=(1.0, 2.0), variants=[var])
    m = sc.run()[var.name].metrics
    assert m["solver_failures"] == 0
    return m["relative_position_rms_mm"]


@pytest.mark.parametrize("hierarchy", dq.control.controller.HIERARCHIES)
def test_second_order_in_every_hierarchy(hierarchy):
    coarse = _spin_run(hierarchy, "extrapolated", 1e-3)
    fine = _spin_run(hierarchy, "extrapolated", 5e-4)
    assert coarse / fine >= 3.5  # measured 4.0 in each
    # Without Psi the error stays orders of magnitude larger: the rows describe the tick
    # better, they do not make up for a wrong Jacobian (measured 6000-12000x).
    assert _spin_run(hierarchy, "extrapolated", 1e-3, form="no_wrench") > 1000 * coarse


def test_first_order_rows_are_first_order():
    coarse = _spin_run("eq18", "first_order", 1e-3)
    fine = _spin_run("eq18", "first_order", 5e-4)
    assert 1.6 < coarse / fine < 2.5
    assert coarse > 30 * _spin_run("eq18", "extrapolated", 1e-3)


# -- the limiter and the history ------------------------------------------------------------------
def test_limiter():
    assert limiter(0.0) == limiter(RHO_FULL) == 1.0
    assert limiter(0.5 * (RHO_FULL + RHO_NONE)) == pytest.approx(0.5)
    assert limiter(RHO_NONE) == limiter(2.0) == 0.0
    assert limiter(math.nan) == 0.0 and limiter(math.inf) == 0.0


def test_limiter_is_entry_by_entry(fixed):
    """A joint that chatters while another moves smoothly: the entries the smooth motion rules
    keep their midpoint, those of the chattering joint do not."""
    system = fixed
    q0 = system.neutral()
    names = system.velocity_names
    smooth_j, chatter_j = names.index("A.joint1"), names.index("B.joint5")
    qs = []
    for k in range(6):
        q = q0.copy()
        q[smooth_j] += 2e-3 * k
        q[chatter_j] += 1e-5 * (k % 2)  # small: the smooth motion rules the largest entries
        qs.append(q)
    ctrl = dq.Controller(system, dt=1e-3, hierarchy="eq18", limits=[], collision=False)
    ctrl.set_relative_target(system.relative_pose(q0))
    ctrl.set_reference_target(system.reference_pose(q0))
    for q in qs:
        ctrl.step(q)
    task = ctrl.relative_task
    assert task.extrapolation[0] == 0.5  # the largest entry is the smooth motion's
    n = 6 * system.nv
    M_k = task._history[0, :n].reshape(6, -1)  # this tick's body Jacobian, unextrapolated
    D_k = task._history[1, :n].reshape(6, -1)  # and its last difference
    M_mid = np.linalg.solve(task._Jl, task.A)
    big = np.abs(D_k) > 1e-6 * np.abs(D_k).max()  # entries above the solve's rounding
    share = (M_mid - M_k)[big] / (0.5 * D_k[big])  # 1: the midpoint, 0: first order
    assert np.all((share > -1e-9) & (share < 1 + 1e-9))
    assert np.sum(share > 1 - 1e-9) > 0.5 * share.size  # most entries: the midpoint
    assert np.sum(share < 1e-9) >= 1  # the chatter's own: first order


def _weights(ctrl):
    return ctrl.relative_task.extrapolation[0], ctrl.reference_task.extrapolation[0]


def test_history_needs_two_consecutive_ticks(omni):
    ctrl, q = _moving_controller(omni, 1e-3)
    seen = []
    for _ in range(4):
        v = ctrl.step(q)
        seen.append(_weights(ctrl))
        q = omni.integrate(q, v, 1e-3)
    assert seen == [(0.0, 0.0), (0.0, 0.0), (0.5, 0.5), (0.5, 0.5)]
    # A hold tick has no rows: the history starts again after it.
    ctrl.hold(True)
    ctrl.step(q)
    ctrl.hold(False)
    seen = []
    for _ in range(3):
        v = ctrl.step(q)
        seen.append(_weights(ctrl))
        q = omni.integrate(q, v, 1e-3)
    assert seen == [(0.0, 0.0), (0.0, 0.0), (0.5, 0.5)]
    # So does any tick without rows that updates the kinematics (a stop commanded from
    # outside the controller): the chain is the kinematics' consecutive updates.
    omni.update(q, ctrl.kin)
    ctrl.step(q)
    assert _weights(ctrl) == (0.0, 0.0)
    # So does a reset.
    ctrl.reset()
    ctrl.set_relative_target(omni.relative_pose(q))
    ctrl.set_reference_target(omni.reference_pose(q))
    ctrl.step(q)
    assert _weights(ctrl) == (0.0, 0.0)


def test_first_order_scheme_never_extrapolates(omni):
    ctrl, q = _moving_controller(omni, 1e-3, tick_motion="first_order")
    for _ in range(5):
        v = ctrl.step(q)
        assert _weights(ctrl) == (0.0, 0.0)
        q = omni.integrate(q, v, 1e-3)


def _rows_for(system, qs, tick_motion):
    """The relative task's rows at each configuration of ``qs`` in turn (targets held)."""
    ctrl = dq.Controller(
        system, dt=1e-3, hierarchy="eq18", limits=[], collision=False, tick_motion=tick_motion
    )
    ctrl.set_relative_target(system.relative_pose(qs[0]))
    ctrl.set_reference_target(system.reference_pose(qs[0]))
    out = []
    for q in qs:
        ctrl.step(q)
        t = ctrl.relative_task
        out.append((t.A.copy(), t.b.copy(), t.extrapolation[0]))
    return out


def test_chatter_and_jumps_get_first_order_rows(fixed):
    system = fixed
    q0 = system.neutral()
    i = system.velocity_names.index("A.joint3")
    # A smooth motion: full extrapolation from the third tick on.
    smooth = [q0 + k * 1e-3 * np.linspace(0.5, 1.5, system.nq) for k in range(6)]
    assert [c for *_, c in _rows_for(system, smooth, "extrapolated")][2:] == [0.5] * 4
    # A joint that bang-bangs between two configurations (a command flipping sign every tick,
    # as at a singularity): the last two differences disagree (rho = 2), first order.
    chatter = [q0.copy() for _ in range(6)]
    for k, q in enumerate(chatter):
        q[i] += 3e-3 * (k % 2)
    rows = _rows_for(system, chatter, "extrapolated")
    first = _rows_for(system, chatter, "first_order")
    assert [c for *_, c in rows] == [0.0] * 6
    for (A, b, _), (A1, b1, _) in zip(rows, first, strict=True):
        np.testing.assert_array_equal(A, A1)
        np.testing.assert_array_equal(b, b1)
    # A configuration that jumps after a smooth motion: that tick is first order.
    jump = [*smooth[:5], smooth[4] + 0.3]
    rows = _rows_for(system, jump, "extrapolated")
    # (An entry the jump hardly moves may keep its share: a weight of ~1e-16 at most here.)
    assert rows[4][2] == 0.5 and rows[5][2] < 1e-12
    A1 = _rows_for(system, jump, "first_order")[5][0]
    np.testing.assert_allclose(rows[5][0], A1, rtol=0, atol=1e-12 * np.abs(A1).max())


def test_twist_extrapolation_and_steps(fixed):
    """The goal's twist goes to the midpoint while it changes smoothly; a step (the viewer's
    piecewise-constant drag ramps) is not extrapolated."""
    system = fixed
    ctrl = dq.Controller(system, dt=1e-3, hierarchy="eq18", limits=[], collision=False)
    q = system.neutral()
    T0 = system.relative_pose(q)
    ctrl.set_reference_target(system.reference_pose(q))
    seen = []
    for k in range(10):
        t = k * 1e-3
        speed = 0.1 + 2.0 * t if k < 6 else 0.3  # accelerating, then a step to 0.3 m/s
        ctrl.set_relative_target(T0, np.array([speed, 0, 0, 0, 0, 0]))
        v = ctrl.step(q)
        seen.append(ctrl.relative_task.extrapolation[1])
        q = system.integrate(q, v, 1e-3)
    assert seen[:2] == [0.0, 0.0] and seen[2:6] == [0.5] * 4
    assert seen[6] == 0.0  # the step
    assert seen[7] == 0.0  # constant after the step: no difference to extrapolate
    # No twist: nothing fed forward, and the history starts over.
    ctrl.set_relative_target(T0)
    ctrl.step(q)
    assert ctrl.relative_task.extrapolation[1] == 0.0


def test_twist_midpoint_matches_the_trajectory(fixed):
    """With a smoothly changing twist the feed-forward is the twist at the tick's midpoint:
    b's feed-forward part equals Jlog6 Ad(E^-1) nu*(t + dt/2) to O(dt^2)."""
    system = fixed
    dt = 1e-3
    ctrl = dq.Controller(
        system,
        dt=dt,
        hierarchy="eq18",
        limits=[],
        collision=False,
        tasks=[RelativePoseTask(gain=1e-9)],  # b = feed-forward alone (e = 0 at the start)
    )
    q = system.neutral()
    T0 = system.relative_pose(q)
    acc = np.array([0.5, -0.3, 0.2])  # m/s^2, in {2}
    for k in range(5):
        t = k * dt
        tw = np.r_[0.1 + acc * t, 0, 0, 0]
        ctrl.set_relative_target(pin.SE3(T0.rotation, T0.translation), tw)
        ctrl.step(q)  # q held: E = I, Jlog6 = I, Ad = I, so b = nu*_mid
    nu_mid = T0.rotation.T @ (0.1 + acc * (4 + 0.5) * dt)  # the goal's body axes
    np.testing.assert_allclose(ctrl.relative_task.b[:3], nu_mid, atol=1e-12)


# -- the viewer's drag ----------------------------------------------------------------------------
def _drag_rms(system, tick_motion: str) -> float:
    """A 20 Hz drag of the relative gizmo along a 0.12 m circle at 1 Hz (0.75 m/s) rocking
    0.3 rad, through the viewer's own GoalInterpolator into the viewer's default controller,
    as web/control_process.py feeds it; RMS relative position error (mm) after 0.5 s."""
    from dualarm_qp.web.teleop import GoalInterpolator

    dt = 1e-3
    ctrl = dq.Controller(system, dt=dt, tick_motion=tick_motion)
    q = system.neutral()
    T0 = system.relative_pose(q)
    ctrl.set_reference_target(system.reference_pose(q))
    interp = GoalInterpolator()
    w = 2 * math.pi
    errs = []
    for k in range(1500):
        t = k * dt
        if k % 50 == 0:
            R = T0.rotation @ pin.exp3(np.array([0, 0, 0.3 * math.sin(w * t)]))
            p = T0.translation + 0.12 * np.array([math.cos(w * t) - 1, math.sin(w * t), 0])
            interp.push(pin.SE3(R, p), t)
        if interp.pending:
            T, tw = interp.sample(t)
            ctrl.set_relative_target(T, tw)
            if tw is None:
                interp.finish()
        v = ctrl.step(q)
        if t >= 0.5:
            errs.append(ctrl.last.relative_position_error)
        q = system.integrate(q, v, dt)
    assert ctrl.last.failures == 0
    return float(np.sqrt(np.mean(np.square(errs))) * 1e3)


def test_viewer_drag_gets_the_benefit(omni):
    first = _drag_rms(omni, "first_order")
    second = _drag_rms(omni, "extrapolated")
    assert second < first / 5  # measured 0.0296 -> 0.0011 mm over 4 s


# -- bad input ------------------------------------------------------------------------------------
def test_bad_scheme_is_a_clear_error(fixed):
    with pytest.raises(DualArmError, match="'tick_motion'.*extrapolated"):
        dq.Controller(fixed, tick_motion="midpoint")
    assert "extrapolated" in SCHEMES and "first_order" in SCHEMES


def test_default_is_second_order(fixed):
    assert dq.Controller(fixed).motion.scheme == "extrapolated"


def test_rows_without_tasks_motion(fixed):
    """A pose task used outside a controller (no motion) computes first-order rows."""
    task = RelativePoseTask()
    prob = Problem(fixed, [task], [])
    kin = fixed.update(fixed.neutral(), fixed.new_kinematics())
    task.set_target(fixed.relative_pose(fixed.neutral()))
    prob.compute_rows(kin, 1e-3)
    prob.compute_rows(fixed.update(fixed.neutral() + 1e-3, kin), 1e-3)
    assert task.extrapolation == (0.0, 0.0) and task.motion is None
