"""Task rows against finite differences of the task errors they claim to drive."""

import math

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.tasks import (
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
)
from dualarm_qp.robot import BASE_TYPES


def bound_task(system, task):
    n = task.bind(system)
    task.attach(np.zeros((n, system.nv)), np.zeros(n))
    return task


@pytest.mark.parametrize("base", BASE_TYPES)
@pytest.mark.parametrize("cls", [RelativePoseTask, FramePoseTask])
def test_pose_task_rows_are_the_error_rate(systems, rng, base, cls):
    """With a static target, ``A v`` is d/dt log6(T*^-1 T), even for large errors (Jlog6)."""
    system = systems["dual_ur5_omni", base]
    kin = system.new_kinematics()
    for _ in range(5):
        q = system.random_configuration(rng)
        task = bound_task(system, cls(max_target_speed=None))
        pose = system.relative_pose if cls is RelativePoseTask else system.reference_pose
        target = pose(system.random_configuration(rng))  # far away: a large error
        task.set_target(target)
        task.compute(system.update(q, kin), 1e-3)
        v = rng.normal(size=system.nv)
        h = 1e-6

        def err(qq, target=target, pose=pose):
            return pin.log6(target.actInv(pose(qq))).vector

        rate = (err(system.integrate(q, v, h)) - err(system.integrate(q, v, -h))) / (2 * h)
        assert np.allclose(task.A @ v, rate, atol=1e-5)
        assert np.allclose(task.b, -task.gain * err(q))  # no feed-forward: b = -K e


def test_feed_forward_cancels_a_moving_target(systems):
    """For a target moving with twist xi, ``b - A v = 0`` exactly when the robot follows it."""
    system = systems["dual_ur5_omni", "fixed"]
    kin = system.new_kinematics()
    q = system.neutral()
    task = bound_task(system, RelativePoseTask(max_target_speed=None))
    T = system.relative_pose(q)
    twist = np.array([0.03, -0.02, 0.01, 0.2, 0.0, -0.1])  # [d/dt 2p3*; 2w3*] in {2}
    task.set_target(T, twist)
    task.compute(system.update(q, kin), 1e-3)
    # The joint velocity that produces exactly that relative twist:
    v = np.linalg.lstsq(system.relative_jacobian(q), twist, rcond=None)[0]
    assert np.allclose(task.A @ v, task.b, atol=1e-9)


def test_lm_damping_counts_only_weighted_axes(systems):
    """An error on an axis the task leaves free (the roll of a spinning joint six, the paper's
    reference task) is no error to damp: it must not add Levenberg-Marquardt damping."""
    system = systems["dual_ur5_omni", "fixed"]
    kin = system.update(system.neutral(), system.new_kinematics())
    T = system.reference_pose(system.neutral())
    rolled = T * pin.SE3(pin.exp3(np.array([0.0, 0.0, 2.0])), np.zeros(3))  # about the tool axis
    free_roll = bound_task(
        system, FramePoseTask(axis_weights=(1, 1, 1, 1, 1, 0), max_target_speed=None)
    )
    full = bound_task(system, FramePoseTask(max_target_speed=None))
    for task in (free_roll, full):
        task.set_target(rolled)
        task.compute(kin, 1e-3)
    assert abs(free_roll.error[5]) < 1e-12  # the free roll is no error at all (the swing)
    assert abs(full.error[5]) == pytest.approx(2.0)
    assert free_roll.lm == 0.0
    assert full.lm > 1.0  # 2 rad past the 0.02 threshold
    # Weights set later count the same way.
    full.set_axis_weights((1, 1, 1, 1, 1, 0))
    full.compute(kin, 1e-3)
    assert full.lm == 0.0


def test_lm_damping_thresholds_are_per_unit(systems):
    """Metres against 2 cm and radians against 0.1 rad, each on its own: a 50 mrad rotation
    error (a teleoperated tool's rotation lag) is no far target, a 3 cm one or 0.2 rad is;
    past both thresholds the two parts add. Bad thresholds are a clear error."""
    system = systems["dual_ur5_omni", "fixed"]
    kin = system.update(system.neutral(), system.new_kinematics())
    T = system.reference_pose(system.neutral())

    def lm(offset: pin.SE3, **kw) -> float:
        task = bound_task(system, FramePoseTask(max_target_speed=None, **kw))
        task.set_target(T * offset)
        task.compute(kin, 1e-3)
        return task.lm

    turn = lambda a: pin.SE3(pin.exp3(np.array([a, 0.0, 0.0])), np.zeros(3))  # noqa: E731
    shift = lambda d: pin.SE3(np.eye(3), np.array([d, 0.0, 0.0]))  # noqa: E731
    assert lm(turn(0.05)) == 0.0  # under the old mixed 2 cm threshold this damped
    assert lm(shift(0.019)) == 0.0
    gain = 1.0  # lm_damping * mean(w) with the defaults
    assert lm(shift(0.03)) == pytest.approx(gain * (0.03**2 - 0.02**2), rel=1e-6)
    assert lm(turn(0.2)) == pytest.approx(gain * (0.2**2 - 0.1**2), rel=1e-6)
    both = turn(0.2) * shift(0.03)
    assert lm(both) == pytest.approx(lm(turn(0.2)) + lm(shift(0.03)), rel=1e-3)
    assert lm(turn(0.05), lm_angular_threshold=0.03) > 0.0
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(dq.DualArmError, match="lm_angular_threshold"):
            FramePoseTask(lm_angular_threshold=bad)
        with pytest.raises(dq.DualArmError, match="'lm_threshold'"):
            RelativePoseTask(lm_threshold=bad)


def test_a_free_rotation_axis_takes_the_swing_alone(systems):
    """With the roll about the tool axis left free (the paper's reference task), the error is
    the swing of the tool axis only: any roll of the target, even past half a turn where log6
    flips, changes nothing, and a spin about the tool axis (joint six: the axis in place)
    does not enter the rows. The swing itself is the angle between the two tool axes."""
    system = systems["dual_ur5_omni", "fixed"]
    q = system.neutral()
    kin = system.update(q, system.new_kinematics())
    T = system.reference_pose(q)
    tilt = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.0])), np.array([0.01, 0.0, -0.02]))
    rows = []
    for roll in (0.0, 1.0, 3.0, -3.1, 6.0):
        task = bound_task(
            system, FramePoseTask(axis_weights=(1, 1, 1, 1, 1, 0), max_target_speed=None)
        )
        target = T * tilt * pin.SE3(pin.exp3(np.array([0.0, 0.0, roll])), np.zeros(3))
        task.set_target(target)
        task.compute(kin, 1e-3)
        rows.append((task.A.copy(), task.b.copy(), task.error.copy()))
        z_now, z_goal = T.rotation[:, 2], target.rotation[:, 2]
        swing = np.arccos(np.clip(z_now @ z_goal, -1.0, 1.0))
        assert np.linalg.norm(task.error[3:]) == pytest.approx(swing, abs=1e-12)
        assert abs(task.error[5]) < 1e-12
    # The rows are written in the (rolled) target's axes, so they turn with the roll about z;
    # what the QP sees, the weighted normal equations, does not.
    D = np.diag([1.0, 1, 1, 1, 1, 0])
    A0, b0, e0 = rows[0]
    for A, b, e in rows[1:]:
        assert np.allclose(A.T @ D @ A, A0.T @ D @ A0, atol=1e-10)
        assert np.allclose(A.T @ D @ b, A0.T @ D @ b0, atol=1e-10)
        assert np.linalg.norm(e[:3]) == pytest.approx(np.linalg.norm(e0[:3]), abs=1e-12)
    spin = np.zeros(system.nv)
    spin[system.velocity_names.index("A.joint6")] = 1.0
    assert np.abs(rows[0][0][3:] @ spin).max() < 1e-12  # the swing rows ignore the spin


@pytest.mark.parametrize("free", [3, 4, 5])
@pytest.mark.parametrize("cls", [RelativePoseTask, FramePoseTask])
def test_swing_rows_are_the_swing_rate(systems, rng, cls, free):
    """With one rotation axis free, ``A v`` is the rate of the swing error, checked against
    central finite differences of the task's own error at swings up to ~1.3 rad (mobile
    bases: the whole-body columns)."""
    system = systems["dual_ur5_omni", "omni"]
    weights = np.ones(6)
    weights[free] = 0.0
    pose = system.relative_pose if cls is RelativePoseTask else system.reference_pose
    for k in range(4):
        q = system.random_configuration(rng)
        axis = rng.normal(size=3)
        tilt = pin.exp3(0.3 * (k + 1) * axis / np.linalg.norm(axis))
        target = pose(q) * pin.SE3(tilt, rng.normal(scale=0.02, size=3))

        def error(qq, target=target):
            t = bound_task(system, cls(axis_weights=weights, max_target_speed=None))
            t.set_target(target)
            t.compute(system.update(qq, system.new_kinematics()), 1e-3)
            return t, t.error.copy()

        task, _ = error(q)
        v = rng.normal(size=system.nv)
        h = 1e-6
        rate = (error(system.integrate(q, v, h))[1] - error(system.integrate(q, v, -h))[1]) / (
            2 * h
        )
        rows = [i for i in range(6) if i != free]
        assert np.allclose((task.A @ v)[rows], rate[rows], atol=1e-6)


def test_axis_weights_and_hard_penalty(systems):
    system = systems["dual_ur5_omni", "fixed"]
    soft = bound_task(
        system, RelativePoseTask(hard=False, weight=2.0, axis_weights=[1, 1, 1, 0, 0, 0])
    )
    assert np.allclose(soft.sqrt_weight**2, [2, 2, 2, 0, 0, 0])
    hard = bound_task(system, RelativePoseTask(hard=True, weight=2.0, slack_penalty=1e4))
    assert np.allclose(hard.sqrt_weight**2, 2e4)
    hard.set_hard(False)
    assert np.allclose(hard.sqrt_weight**2, 2.0)
    with pytest.raises(ValueError, match="weight"):
        soft.set_weight(-1.0)
    with pytest.raises(ValueError, match="gain"):
        RelativePoseTask(gain=0.0)


def test_posture_base_and_damping_rows(systems):
    system = systems["dual_ur5_omni", "omni"]
    kin = system.new_kinematics()
    q = system.neutral()
    q[system.q_arm_a.start] += 0.1
    posture = bound_task(system, PostureTask(gain=2.0))
    posture.compute(system.update(q, kin), 1e-3)
    v = np.zeros(system.nv)
    v[system.v_arm_a.start] = 1.0
    # Posture rows select the arm joints only and ask them back toward q_ref.
    assert posture.nrows == 12 and (posture.A @ v)[0] == 1.0
    assert posture.b[0] == pytest.approx(-0.2)
    base = bound_task(system, BaseRegularizationTask(linear=3.0, angular=0.5))
    assert base.nrows == 6
    assert np.allclose(base.sqrt_weight**2, [3, 3, 0.5, 3, 3, 0.5])
    assert np.allclose(base.A[:, system.v_arm_a], 0.0)
    damping = bound_task(system, DampingTask(1e-3))
    assert np.allclose(damping.A, np.eye(system.nv))


def test_target_rate_limit_follows_the_geodesic():
    from dualarm_qp.control.tasks import PoseTarget

    t = PoseTarget(max_speed=(0.5, 1.0))
    start = pin.SE3.Identity()
    goal = pin.SE3(pin.exp3(np.array([0, 0, 1.0])), np.array([1.0, 0, 0]))
    t.start_at(start)
    t.set(goal, None)
    xi = pin.log6(start.actInv(goal)).vector  # the screw from start to goal
    steps, s_prev, prev = 0, 0.0, start
    while t.advance(0.01):
        steps += 1
        # On the geodesic: start * exp(s xi), s growing from 0 to 1 ...
        d = pin.log6(start.actInv(t.current)).vector
        s = float(d @ xi / (xi @ xi))
        assert s_prev < s < 1.0 and np.allclose(d, s * xi, atol=1e-9), (steps, s, d)
        # ... by at most 5 mm and 0.01 rad of screw motion per 10 ms step.
        step = pin.log6(prev.actInv(t.current)).vector
        assert (
            np.linalg.norm(step[:3]) <= 0.005 + 1e-12 and np.linalg.norm(step[3:]) <= 0.01 + 1e-12
        )
        s_prev, prev = s, t.current
    # The screw's linear part (1.04 m here) at 5 mm a step sets the count, not its 1 rad at
    # 0.01 rad a step: ceil(1.04 / 0.005) steps, the last one arriving (measured 208).
    need = max(np.linalg.norm(xi[:3]) / 0.005, np.linalg.norm(xi[3:]) / 0.01)
    assert steps == int(np.ceil(need)) - 1, (steps, need)
    assert np.allclose(t.current.homogeneous, goal.homogeneous)


def test_dropping_the_speed_limit_mid_walk_takes_the_goal_at_once(systems):
    system = systems["dual_ur5_omni", "omni"]
    ctrl = dq.Controller(system, collision=False)
    q = system.neutral()
    T = system.relative_pose(q)
    goal = pin.SE3(T.rotation, T.translation + np.array([0.3, 0.0, 0.0]))
    ctrl.set_relative_target(goal)
    ctrl.step(q)  # starts walking at 1 m/s
    target = ctrl.relative_task.target
    assert not target.settled
    target.max_speed = None
    ctrl.step(q)
    assert target.settled and target.current.isApprox(goal, 1e-12)
