"""The whole-body controller: tracking, limits, targets, safe stops and failures (the
hierarchies and backends: tests/control/test_hierarchy.py)."""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.solvers import QPSolver, make_solver
from dualarm_qp.robot import BASE_TYPES


def offset(T: pin.SE3, dp, rot=None) -> pin.SE3:
    R = T.rotation if rot is None else T.rotation @ rot
    return pin.SE3(R, T.translation + np.asarray(dp, float))


def within_limits(system, q, v, tol=1e-9):
    lo, hi = system.position_limits()
    vlo, vhi = system.velocity_limits()
    return bool(np.all(q >= lo - tol) and np.all(q <= hi + tol)), bool(
        np.all(v >= vlo - tol) and np.all(v <= vhi + tol)
    )


@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
@pytest.mark.parametrize("base", ["fixed", "omni"])
def test_circle_tracking_with_feed_forward_is_sub_millimetre(systems, hierarchy, base):
    system = systems["dual_ur5_omni", base]
    dt = 1e-3
    ctrl = dq.Controller(system, dt=dt, hierarchy=hierarchy)
    q = system.neutral()
    T0 = system.relative_pose(q)
    w, r = 2 * np.pi / 2.0, 0.1
    errors, reach = [], 0.0
    for k in range(2000):
        t = k * dt
        p = r * np.array([np.cos(w * t) - 1, np.sin(w * t), 0.0])
        dp = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
        # The target at t, with its velocity as feed-forward, in frame {2}.
        ctrl.set_relative_target(offset(T0, T0.rotation @ p), np.r_[T0.rotation @ dp, 0, 0, 0])
        v = ctrl.step(q)
        assert ctrl.last.status == "ok", ctrl.last.message
        q = system.integrate(q, v, dt)
        t1 = t + dt
        p1 = T0.translation + T0.rotation @ (r * np.array([np.cos(w * t1) - 1, np.sin(w * t1), 0]))
        p_now = system.relative_pose(q).translation
        errors.append(np.linalg.norm(p_now - p1))
        reach = max(reach, np.linalg.norm(p_now - T0.translation))
    rms = np.sqrt(np.mean(np.square(errors)))
    # Measured (mm, fixed/omni): weighted 0.00020/0.00019 with the shipped second-order tick
    # motion, 0.043/0.055 with first-order rows; strict 0.078/0.035, where its levels, not the
    # tick motion, set the error (first-order rows: 0.066/0.043). Each bound sits a few times
    # above its figure and, for weighted, well below the first-order rows'.
    bound = 5e-6 if hierarchy == "weighted" else 2e-4
    assert rms < bound, f"RMS {rms * 1e3:.5f} mm"
    # And it really went round the circle (diameter 0.2 m), not a trivially-passing static run.
    assert reach > 0.19


def test_without_feed_forward_the_same_circle_lags(systems):
    """The feed-forward twist matters: without it the error is an order of magnitude larger."""
    system = systems["dual_ur5_omni", "fixed"]
    dt = 1e-3
    results = {}
    for ff in (True, False):
        ctrl = dq.Controller(system, dt=dt)
        q = system.neutral()
        T0 = system.relative_pose(q)
        w, r = 2 * np.pi / 2.0, 0.1
        err = []
        for k in range(1000):
            t = k * dt
            p = r * np.array([np.cos(w * t) - 1, np.sin(w * t), 0.0])
            dp = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
            twist = np.r_[T0.rotation @ dp, 0, 0, 0] if ff else None
            ctrl.set_relative_target(offset(T0, T0.rotation @ p), twist)
            q = system.integrate(q, ctrl.step(q), dt)
            err.append(ctrl.last.relative_position_error)
        results[ff] = np.sqrt(np.mean(np.square(err)))
    assert results[False] > 10 * results[True]


@pytest.mark.parametrize("base", BASE_TYPES)
@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
def test_no_limit_is_ever_violated_over_long_random_runs(systems, base, hierarchy):
    system = systems["dual_ur5_omni", base]
    rng = np.random.default_rng(7)
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt, hierarchy=hierarchy)
    q = system.neutral()
    violations = 0
    for k in range(1500):
        if k % 100 == 0:
            T = system.relative_pose(system.neutral())
            # Far and rotated targets drive joints and bases into their limits.
            ctrl.set_relative_target(
                offset(T, rng.uniform(-0.6, 0.6, 3), pin.exp3(rng.uniform(-2, 2, 3)))
            )
            R = system.reference_pose(system.neutral())
            ctrl.set_reference_target(offset(R, rng.uniform(-1.0, 1.0, 3)))
        v = ctrl.step(q)
        q = system.integrate(q, v, dt)
        pos_ok, vel_ok = within_limits(system, q, v)
        violations += (not pos_ok) + (not vel_ok)
        assert np.all(np.isfinite(v))
    assert violations == 0


def test_joint_position_limits_become_active_and_hold(systems):
    system = systems["dual_ur5_omni", "fixed"]
    # A tight artificial limit on A's joint 1, right next to the start.
    q0 = system.neutral()
    j = system.q_arm_a.start
    robot = system.robot_a
    old = robot.arm_upper.copy()
    try:
        robot.arm_upper[0] = q0[j] + 0.02
        ctrl = dq.Controller(system, dt=1e-2)
        q = q0.copy()
        R = system.reference_pose(q)
        ctrl.set_reference_target(offset(R, [0.0, 0.4, 0.0]))  # swings joint 1 up
        seen_active = False
        for _ in range(300):
            q = system.integrate(q, ctrl.step(q), 1e-2)
            assert q[j] <= q0[j] + 0.02 + 1e-12
            seen_active |= "A.joint1" in ctrl.last.active_limits
        assert seen_active
        assert q[j] > q0[j] + 0.019  # it went right up to the limit
    finally:
        robot.arm_upper[:] = old


@pytest.mark.parametrize("collision", [False, True])
@pytest.mark.parametrize("base", BASE_TYPES)
def test_unreachable_target_no_exception_limits_held_error_to_reachable_minimum(
    systems, base, collision
):
    system = systems["dual_ur5_omni", base]
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt, collision=collision)
    q = system.neutral()
    T = system.relative_pose(q)
    ctrl.set_relative_target(offset(T, [0.0, 0.0, 3.0]))  # 3 m apart: out of reach of both arms
    ctrl.set_reference_target(None)
    errs = []
    unmet = 0
    goal = ctrl.relative_task.target.goal
    for _ in range(900):
        v = ctrl.step(q)
        q = system.integrate(q, v, dt)
        pos_ok, vel_ok = within_limits(system, q, v)
        assert pos_ok and vel_ok
        if ctrl.relative_task.target.settled:  # the tracked target has reached the goal
            errs.append(ctrl.last.relative_position_error)
        unmet += ctrl.last.status == "task_unmet"
    assert ctrl.relative_task.target.current.isApprox(goal, 0.0)  # walked there at 1 m/s, ~3 s
    errs = np.array(errs)
    assert len(errs) > 500
    if base == "fixed":
        assert unmet > 0  # step() said the task was not met
        # Once the tracked target stands at the goal, the error decreases and settles at its
        # minimum. With collision rows on, a pair that reaches d_s is pushed back out, which
        # may cost the task a few micrometres at once.
        assert np.all(np.diff(errs) < (2e-5 if collision else 1e-6))
        assert errs[-1] < 3.0 - 0.3  # the arms stretched toward it
        assert abs(errs[-1] - errs[-50]) < 1e-3
        assert errs[-1] > 0.3  # and it really is unreachable
        assert np.abs(v).max() < 1e-3  # settled at the optimum: no chatter at the limits
    else:
        # Mobile bases drive 3 m apart (at 0.5 m/s each they keep up with the tracked target's
        # 1 m/s): the goal is reachable after all.
        assert errs[-1] < 1e-3


def test_unknown_solver_is_a_clear_error(systems):
    with pytest.raises(ValueError, match="solver"):
        dq.Controller(systems["dual_ur5_omni", "fixed"], solver="no_such_solver")


def test_nan_targets_and_q_are_rejected_and_the_last_target_kept(systems):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, dt=1e-2)
    q = system.neutral()
    good = offset(system.relative_pose(q), [0.02, 0, 0])
    ctrl.set_relative_target(good)
    bad = pin.SE3(good)
    bad.translation = np.array([np.nan, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.set_relative_target(bad)
    with pytest.raises(ValueError, match="twist"):
        ctrl.set_relative_target(good, twist=[0, 0, np.inf, 0, 0, 0])
    inf_ref = pin.SE3(system.reference_pose(q))
    inf_ref.translation = np.array([np.inf, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.set_reference_target(inf_ref)
    q_nan = q.copy()
    q_nan[3] = np.nan
    with pytest.raises(ValueError, match="'q'"):
        ctrl.step(q_nan)
    with pytest.raises(ValueError, match="'q'"):
        ctrl.step(q[:5])
    for _ in range(300):
        q = system.integrate(q, ctrl.step(q), 1e-2)
    assert np.linalg.norm(system.relative_pose(q).translation - good.translation) < 1e-4


class FlakySolver(QPSolver):
    """Wraps a real backend and fails on the ticks it is told to."""

    def __init__(self, n, n_eq, n_in, fail_on, calls):
        super().__init__(n, n_eq, n_in)
        self.inner = make_solver("proxsuite", n, n_eq, n_in)
        self.fail_on, self.calls = fail_on, calls

    def solve(self, *args, **kwargs):
        self.calls[0] += 1
        if self.calls[0] in self.fail_on:
            return None, "failed: injected infeasibility"
        return self.inner.solve(*args, **kwargs)

    def reset(self):
        self.inner.reset()


def test_injected_solver_failure_gives_safe_stop_then_recovery(systems):
    system = systems["dual_ur5_omni", "omni"]
    calls = [0]
    fail_on = set(range(50, 60))
    ctrl = dq.Controller(
        system, dt=1e-2, solver=lambda n, ne, ni: FlakySolver(n, ne, ni, fail_on, calls)
    )
    q = system.neutral()
    target = offset(system.relative_pose(q), [0.05, 0.0, 0.0])
    ctrl.set_relative_target(target)
    statuses = []
    for _k in range(400):
        v = ctrl.step(q)  # never raises
        statuses.append(ctrl.last.status)
        if ctrl.last.status == "solver_failed":
            assert np.all(v == 0.0)
            assert "injected" in ctrl.last.message and "safe stop" in ctrl.last.message
        q = system.integrate(q, v, 1e-2)
    assert statuses.count("solver_failed") == 10
    assert statuses[60:].count("ok") == len(statuses) - 60  # recovered at once
    assert ctrl.last.failures == 10
    assert np.linalg.norm(system.relative_pose(q).translation - target.translation) < 1e-4


def test_safe_stop_respects_the_acceleration_limit(systems):
    system = systems["dual_ur5_omni", "fixed"]
    calls = [0]
    ctrl = dq.Controller(
        system,
        dt=1e-2,
        acceleration_limit=True,
        solver=lambda n, ne, ni: FlakySolver(n, ne, ni, set(range(40, 1000)), calls),
    )
    q = system.neutral()
    ctrl.set_relative_target(offset(system.relative_pose(q), [0.2, 0.0, 0.0]))
    v_prev = np.zeros(system.nv)
    step = ctrl.acceleration.max_change(1e-2)
    for _ in range(80):
        v = ctrl.step(q)
        assert np.all(np.abs(v - v_prev) <= step + 1e-9)  # no jump, also when stopping
        q = system.integrate(q, v, 1e-2)
        v_prev = v
    assert np.abs(v).max() < 1e-12  # stopped, within its deceleration limit


def test_a_backend_that_raises_does_not_crash_step(systems):
    class Boom(QPSolver):
        def solve(self, *a, **k):
            raise RuntimeError("backend exploded")

    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, solver=lambda n, ne, ni: Boom(n, ne, ni))
    v = ctrl.step(system.neutral())
    assert ctrl.last.status == "solver_failed" and "exploded" in ctrl.last.message
    assert np.all(v == 0)


def test_slow_solve_is_a_timeout_and_a_safe_stop(systems):
    import time

    class Slow(QPSolver):
        def __init__(self, n, ne, ni):
            super().__init__(n, ne, ni)
            self.inner = make_solver("proxsuite", n, ne, ni)

        def solve(self, *a, **k):
            time.sleep(0.02)
            return self.inner.solve(*a, **k)

    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, solver=lambda n, ne, ni: Slow(n, ne, ni), solve_timeout=0.005)
    ctrl.set_relative_target(offset(system.relative_pose(system.neutral()), [0.05, 0, 0]))
    v = ctrl.step(system.neutral())
    # A late solve is discarded: the last command (zero, on a first tick) is held, decaying.
    assert ctrl.last.status == "deadline_hold" and np.all(v == 0)
    assert ctrl.last.deadline_holds == 1 and not ctrl.last.solver_ok


@pytest.mark.parametrize("base", BASE_TYPES)
def test_start_outside_the_limits_recovers(systems, base):
    system = systems["dual_ur5_omni", base]
    robot = system.robot_a
    old_lo, old_hi = robot.arm_lower.copy(), robot.arm_upper.copy()
    q = system.neutral()
    j = system.q_arm_a.start + 1  # A's joint 2
    try:
        # Limits that the start configuration violates by 0.3 rad on one side.
        robot.arm_upper[1] = q[j] - 0.3
        robot.arm_lower[1] = q[j] - 1.0
        ctrl = dq.Controller(system, dt=1e-2)
        vmax = system.velocity_limits()[1]
        for k in range(100):
            v = ctrl.step(q)
            assert ctrl.last.solver_ok
            assert np.all(np.abs(v) <= vmax + 1e-9)
            q_next = system.integrate(q, v, 1e-2)
            if q[j] > robot.arm_upper[1]:
                assert q_next[j] < q[j]  # moves back toward the limits every tick
            q = q_next
            if k > 20:
                assert q[j] <= robot.arm_upper[1] + 1e-9
    finally:
        robot.arm_lower[:], robot.arm_upper[:] = old_lo, old_hi


def test_hold_is_zero_velocity_at_once_and_release_resumes(systems):
    system = systems["dual_ur5_omni", "omni"]
    ctrl = dq.Controller(system, dt=1e-2)
    q = system.neutral()
    target = offset(system.relative_pose(q), [0.1, 0, 0])
    ctrl.set_relative_target(target)
    q = system.integrate(q, ctrl.step(q), 1e-2)
    ctrl.hold()
    v = ctrl.step(q)
    assert np.all(v == 0) and ctrl.last.status == "hold"
    ctrl.hold(False)
    for _ in range(300):
        q = system.integrate(q, ctrl.step(q), 1e-2)
    assert np.linalg.norm(system.relative_pose(q).translation - target.translation) < 1e-4


def test_imposed_joint_velocity_is_applied_and_compensated(systems):
    system = systems["dual_ur5_omni", "fixed"]
    for hierarchy in ("weighted", "strict", "eq18"):
        ctrl = dq.Controller(system, dt=1e-3, hierarchy=hierarchy)
        q = system.neutral()
        T = system.relative_pose(q)
        ctrl.set_relative_target(T)
        # B must counter-rotate its own wrist to hold the relative orientation, so the QP modes
        # spin at 0.4 rev/s (2.5 rad/s, within B's 3.15 rad/s); eq. (18) has no limits.
        spin = 2 * np.pi * (1.0 if hierarchy == "eq18" else 0.4)
        ctrl.set_joint_velocity("A.joint6", spin)
        err = []
        for _ in range(500):
            v = ctrl.step(q)
            assert v[system.velocity_names.index("A.joint6")] == pytest.approx(spin)
            q = system.integrate(q, v, 1e-3)
            err.append(np.linalg.norm(system.relative_pose(q).translation - T.translation))
        assert max(err) < 1e-3, hierarchy
    with pytest.raises(ValueError, match="index"):
        ctrl.set_joint_velocity("A.joint99", 1.0)


def test_jumping_goal_is_rate_limited(systems):
    system = systems["dual_ur5_omni", "fixed"]
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt)
    ctrl.relative_task.target.max_speed = (0.2, 1.0)
    q = system.neutral()
    T = system.relative_pose(q)
    ctrl.set_relative_target(T)
    ctrl.step(q)
    ctrl.set_relative_target(offset(T, [0.0, 0.0, 2.0]))  # 2 m in one tick
    prev = ctrl.relative_task.target.current.translation.copy()
    for _ in range(20):
        q = system.integrate(q, ctrl.step(q), dt)
        cur = ctrl.relative_task.target.current.translation
        assert np.linalg.norm(cur - prev) <= 0.2 * dt + 1e-12
        prev = cur.copy()


def test_position_only_axis_weights_leave_orientation_free(systems):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, dt=1e-2)
    ctrl.relative_task.set_axis_weights([1, 1, 1, 0, 0, 0])
    q = system.neutral()
    T = system.relative_pose(q)
    # Ask for a 90 degree turn and a small shift: only the shift is honoured.
    ctrl.set_relative_target(offset(T, [0.03, 0, 0], pin.exp3(np.array([0, 0, np.pi / 2]))))
    for _ in range(300):
        q = system.integrate(q, ctrl.step(q), 1e-2)
    T1 = system.relative_pose(q)
    assert np.linalg.norm(T1.translation - T.translation - [0.03, 0, 0]) < 1e-4
    assert np.linalg.norm(pin.log3(T.rotation.T @ T1.rotation)) < 0.3  # did not turn 90 degrees


def test_large_rotation_error_converges_along_the_geodesic(systems):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, dt=1e-2)
    q = system.neutral()
    T = system.relative_pose(q)
    axis = np.array([1.0, 0, 0])
    goal = offset(T, [0, 0, 0], pin.exp3(2.5 * axis))
    ctrl.set_relative_target(goal)
    for _ in range(400):
        q = system.integrate(q, ctrl.step(q), 1e-2)
        e = pin.log3(goal.rotation.T @ system.relative_pose(q).rotation)
        n = np.linalg.norm(e)
        if n > 0.5:  # while the error is large, the remaining rotation stays on the same axis
            assert np.degrees(np.arccos(min(1.0, abs(e @ axis) / n))) < 2.0
    assert ctrl.last.relative_rotation_error < 1e-4


def test_bad_arguments_are_clear_errors(systems):
    system = systems["dual_ur5_omni", "fixed"]
    with pytest.raises(ValueError, match="hierarchy"):
        dq.Controller(system, hierarchy="fuzzy")
    with pytest.raises(ValueError, match="dt"):
        dq.Controller(system, dt=0.0)
    with pytest.raises(ValueError, match="form"):
        dq.Controller(system, form="guess")
    ctrl = dq.Controller(system)
    with pytest.raises(ValueError, match="T23"):
        ctrl.set_relative_target(np.eye(4))
