"""Limits as boxes on v, and how the QP intersects them."""

import numpy as np
import pinocchio as pin

import dualarm_qp as dq
from dualarm_qp.control.limits import (
    AccelerationLimit,
    BaseVelocityLimit,
    JointPositionLimit,
    JointVelocityLimit,
)
from dualarm_qp.control.qp import Problem
from dualarm_qp.control.tasks import DampingTask


def test_velocity_limits_cover_arms_and_bases(systems):
    system = systems["dual_ur5_omni", "diff_drive"]
    joint, base = JointVelocityLimit(), BaseVelocityLimit()
    joint.bind(system)
    base.bind(system)
    _, hi = joint.bounds(None, 1e-3, None)
    assert np.allclose(hi[system.v_arm_a], 3.15) and np.isinf(hi[system.v_base_a]).all()
    _, hi = base.bounds(None, 1e-3, None)
    assert np.allclose(hi[system.v_base_a], [0.5, 1.0])  # v_forward, w_yaw
    assert np.isinf(hi[system.v_arm_b]).all()


def test_position_limit_gain_inside_and_full_correction_outside(systems):
    system = systems["dual_ur5_omni", "fixed"]
    lim = JointPositionLimit(gain=0.5)
    lim.bind(system)
    kin = system.new_kinematics()
    q = system.neutral()
    _, hi_q = system.position_limits()
    q[0] = hi_q[0] - 0.01  # 1 cm-rad inside the upper limit
    q[1] = hi_q[1] + 0.2  # 0.2 rad outside it
    system.update(q, kin)
    lo, hi = lim.bounds(kin, 0.01, None)
    assert np.isclose(hi[0], 0.5 * 0.01 / 0.01)  # half the remaining margin per tick
    assert np.isclose(hi[1], -0.2 / 0.01)  # the whole violation in one tick
    assert lo[1] < hi[1]


def test_boxes_intersect_in_priority_order_and_never_empty(systems):
    system = systems["dual_ur5_omni", "fixed"]
    prob = Problem(
        system,
        [DampingTask()],
        [JointPositionLimit(), AccelerationLimit(arm=1.0), JointVelocityLimit()],
    )
    q = system.neutral()
    _, hi_q = system.position_limits()
    q[0] = hi_q[0] + 1.0  # far outside: the position bound asks for -100 rad/s
    kin = system.update(q, system.new_kinematics())
    v_prev = np.full(system.nv, 3.0)  # the acceleration limit wants ~3 rad/s
    prob.compute_bounds(kin, 0.01, v_prev)
    assert np.all(prob.lo <= prob.hi)
    # Velocity limits win (priority 0), then position (1), then acceleration (2).
    assert np.isclose(prob.hi[0], -3.15) and np.isclose(prob.lo[0], -3.15)
    assert np.all(prob.hi <= 3.15) and np.all(prob.lo >= -3.15)
    # Where nothing conflicts, the acceleration box is what is left.
    assert np.isclose(prob.lo[3], 3.0 - 0.01) and np.isclose(
        prob.hi[3], 3.0 + 0.01 if 3.01 <= 3.15 else 3.15
    )


def test_controller_reports_active_limits_by_name(systems):
    system = systems["dual_ur5_omni", "omni"]
    # Undamped (no Levenberg-Marquardt) and not rate-limited: a 2 m jump asks for it all at once.
    task = dq.tasks.RelativePoseTask(lm_damping=0.0, max_target_speed=None)
    ctrl = dq.Controller(system, dt=1e-2, tasks=[task])
    q = system.neutral()
    T = system.relative_pose(q)
    ctrl.set_relative_target(pin.SE3(T.rotation, T.translation + np.array([0.0, 0.0, 2.0])))
    ctrl.step(q)
    active = ctrl.last.active_limits
    assert active  # a 2 m jump saturates something
    assert all(n in system.velocity_names for n in active)
