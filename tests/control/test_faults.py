"""Library-level faults: failing, slow and misbehaving solvers, jumping targets, and teleop
input that stops mid-drag.

Extends tests/control/test_controller.py (one injected failure window in weighted mode, one slow
tick, one rate-limited jump, NaN rejection) to every backend and both QP hierarchies,
partial (level-2) failures, intermittent timeouts, garbage solver output, rotation jumps,
jumps of the reference target, and stopped drags with and without feed-forward. The
regression tests marked xfail are bugs found by the property search (tests/test_properties.py)
and reported to the lead.
"""

import time

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.controller import HOLD_DECAY, HOLD_TICKS
from dualarm_qp.control.solvers import QPSolver, make_solver
from dualarm_qp.robot import BASE_TYPES

SOLVERS = ("proxsuite", "osqp", "daqp")


def moved(T: pin.SE3, dp=(0.0, 0.0, 0.0), axis=(1.0, 0.0, 0.0), angle=0.0) -> pin.SE3:
    axis = np.asarray(axis, float)
    return pin.SE3(T.rotation @ pin.exp3(axis / np.linalg.norm(axis) * angle), T.translation + dp)


def within_velocity_limits(system, v, tol=0.0) -> bool:
    vlo, vhi = system.velocity_limits()
    return bool(np.all(np.isfinite(v)) and np.all(v <= vhi + tol) and np.all(v >= vlo - tol))


class Faulty(QPSolver):
    """A real backend behind a switch: ``mode[0]`` is None (pass through), "fail", "slow",
    "raise" or a callable ``n -> x`` returning what the backend should claim is a solution.
    ``only_eq`` restricts the fault to the problems with equality rows (strict levels >= 2).
    """

    def __init__(self, n, n_eq, n_in, backend, mode, only_eq=False, sleep=0.02):
        super().__init__(n, n_eq, n_in)
        self.inner = make_solver(backend, n, n_eq, n_in)
        self.mode, self.only_eq, self.sleep = mode, only_eq, sleep

    def solve(self, *args, **kwargs):
        m = self.mode[0]
        if m is None or (self.only_eq and self.n_eq == 0):
            return self.inner.solve(*args, **kwargs)
        if m == "fail":
            return None, "failed: injected"
        if m == "raise":
            raise RuntimeError("injected crash")
        if m == "slow":
            time.sleep(self.sleep)
            return self.inner.solve(*args, **kwargs)
        return m(self.n), "ok"

    def reset(self):
        self.inner.reset()


def faulty_controller(system, backend, mode, hierarchy="weighted", **kw):
    only_eq = kw.pop("only_eq", False)
    # The faults are injected; the tick's deadline is tested on its own (test_bounded_tick.py).
    kw.setdefault("tick_budget", None)
    return dq.Controller(
        system,
        hierarchy=hierarchy,
        solver=lambda n, ne, ni: Faulty(n, ne, ni, backend, mode, only_eq),
        **kw,
    )


# -- solver failure and timeout -----------------------------------------------------------


@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
@pytest.mark.parametrize("backend", SOLVERS)
@pytest.mark.parametrize("fault", ["fail", "raise"])
def test_failure_is_a_safe_stop_then_recovery_for_every_backend(systems, backend, hierarchy, fault):
    system = systems["dual_ur5_omni", "omni"]
    mode = [None]
    ctrl = faulty_controller(system, backend, mode, hierarchy, dt=1e-2)
    q = system.neutral()
    target = moved(system.relative_pose(q), dp=(0.05, 0.0, 0.03))
    ctrl.set_relative_target(target)
    for k in range(300):
        mode[0] = fault if 20 <= k < 30 else None
        v = ctrl.step(q)
        if 20 <= k < 30:
            assert ctrl.last.status == "solver_failed" and not ctrl.last.solver_ok
            assert np.all(v == 0.0), "safe stop: zero velocity without an acceleration limit"
        else:
            assert ctrl.last.solver_ok, ctrl.last.message
        assert within_velocity_limits(system, v)
        q = system.integrate(q, v, 1e-2)
    assert ctrl.last.failures == 10
    assert ctrl.last.relative_position_error < 1e-4


@pytest.mark.parametrize("backend", SOLVERS)
def test_failing_secondary_level_never_raises_and_recovers(systems, backend):
    """Strict mode: level 1 solves, level 2 fails. Safe stop (or level 1's solution), then
    recovery when level 2 solves again."""
    system = systems["dual_ur5_omni", "fixed"]
    mode = [None]
    ctrl = faulty_controller(system, backend, mode, "strict", dt=1e-2, only_eq=True)
    q = system.neutral()
    target = moved(system.relative_pose(q), dp=(0.0, 0.04, 0.0))
    ctrl.set_relative_target(target)
    for k in range(300):
        mode[0] = "fail" if 10 <= k < 15 else None
        v = ctrl.step(q)
        assert within_velocity_limits(system, v)
        if k >= 15:
            assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-2)
    assert ctrl.last.relative_position_error < 1e-4


def test_intermittent_timeouts_stop_safely_and_the_run_still_converges(systems):
    system = systems["dual_ur5_omni", "omni"]
    mode = [None]
    ctrl = faulty_controller(system, "proxsuite", mode, dt=1e-2, solve_timeout=0.01)
    q = system.neutral()
    target = moved(system.relative_pose(q), dp=(0.04, -0.03, 0.0), axis=(0, 0, 1), angle=0.3)
    ctrl.set_relative_target(target)
    timeouts = 0
    v_prev = np.zeros(system.nv)
    for k in range(400):
        mode[0] = "slow" if (k < 200 and k % 3 == 0) else None  # every third solve is slow
        v = ctrl.step(q)
        if mode[0] == "slow":
            assert ctrl.last.status == "deadline_hold"
        if ctrl.last.status == "deadline_hold":
            # One late tick between good ones: the last command held, decayed, not a stop.
            timeouts += 1
            assert np.all(np.abs(v) <= HOLD_DECAY * np.abs(v_prev) + 1e-12)
            assert "timeout" in ctrl.last.message and "holding" in ctrl.last.message
        assert within_velocity_limits(system, v)
        q = system.integrate(q, v, 1e-2)
        v_prev = v
    # Sleeps can only be longer than asked, so every slow solve timed out (on a loaded
    # machine an ordinary solve may time out too: that is a safe stop as well).
    assert timeouts >= len(range(0, 200, 3))
    assert ctrl.last.status == "ok"
    assert ctrl.last.relative_position_error < 1e-4


def test_timeout_with_acceleration_limit_decelerates_within_the_limit(systems):
    system = systems["dual_ur5_omni", "fixed"]
    mode = [None]
    ctrl = faulty_controller(
        system, "proxsuite", mode, dt=1e-2, solve_timeout=0.01, acceleration_limit=True
    )
    q = system.neutral()
    ctrl.set_relative_target(moved(system.relative_pose(q), dp=(0.3, 0.0, 0.0)))
    step = ctrl.acceleration.max_change(1e-2)
    v_prev = np.zeros(system.nv)
    for k in range(60):
        mode[0] = "slow" if k >= 30 else None
        v = ctrl.step(q)
        if k >= 30:  # held, decaying, for HOLD_TICKS ticks; then stopped
            late = "deadline_hold" if k < 30 + HOLD_TICKS else "solver_timeout"
            assert ctrl.last.status == late
        assert np.all(np.abs(v - v_prev) <= step + 1e-9)
        assert within_velocity_limits(system, v)
        q = system.integrate(q, v, 1e-2)
        v_prev = v
    assert np.abs(v).max() < 1e-12


@pytest.mark.parametrize(
    ("name", "out"),
    [
        ("nan", lambda n: np.full(n, np.nan)),
        ("inf", lambda n: np.r_[np.inf, np.zeros(n - 1)]),
        ("none", lambda n: None),
    ],
)
def test_nonfinite_solver_output_is_a_safe_stop(systems, name, out):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = faulty_controller(system, "proxsuite", [out], dt=1e-2)
    v = ctrl.step(system.neutral())
    assert ctrl.last.status == "solver_failed", name
    assert np.all(v == 0.0)


def test_out_of_bounds_solver_output_is_clipped_into_the_limits(systems):
    """A backend that claims success with a wild x: the command still respects every box."""
    system = systems["dual_ur5_omni", "omni"]
    lo, hi = system.position_limits()
    rng = np.random.default_rng(3)
    ctrl = faulty_controller(system, "proxsuite", [lambda n: rng.normal(scale=1e3, size=n)])
    q = system.neutral()
    q[system.q_arm_a.start] = hi[system.q_arm_a.start] - 1e-4  # one joint next to its limit
    for _ in range(50):
        v = ctrl.step(q)
        assert within_velocity_limits(system, v)
        q = system.integrate(q, v, ctrl.dt)
        assert np.all(q <= hi + 1e-12) and np.all(q >= lo - 1e-12)


@pytest.mark.parametrize(
    "out",
    [lambda n: np.zeros(n - 1), lambda n: np.zeros((n, 1)), lambda n: "x"],
    ids=["short", "column", "string"],
)
def test_malformed_solver_output_is_a_safe_stop(systems, out):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = faulty_controller(system, "proxsuite", [out])
    v = ctrl.step(system.neutral())
    assert ctrl.last.status == "solver_failed"
    assert np.all(v == 0.0)


# -- regressions from the property search --------------------------------------------------


@pytest.mark.parametrize("backend", SOLVERS)
def test_strict_mode_does_not_stop_on_a_far_rotated_target(systems, backend):
    """From the neutral pose, a target 0.3 m up and turned 1.5 rad. Before 3898658 the
    level-2 equality ``A1 v = A1 v1`` was infeasible at the solver tolerance once velocity
    limits were active (v1 sat on its box to ~1e-9): a safe stop every tick with proxsuite
    and osqp."""
    system = systems["dual_ur5_omni", "fixed"]
    # No deadline: strict ProxSuite/OSQP ticks toward this target take 0.3 ms (median) here,
    # more on a loaded machine; this is about level 2's feasibility, not time.
    ctrl = dq.Controller(system, dt=1e-3, hierarchy="strict", solver=backend, tick_budget=None)
    q = system.neutral()
    ctrl.set_relative_target(moved(system.relative_pose(q), dp=(0, 0, 0.3), angle=1.5))
    failed = 0
    for _ in range(200):
        v = ctrl.step(q)
        failed += not ctrl.last.solver_ok
        q = system.integrate(q, v, 1e-3)
    assert failed == 0


def test_weighted_acceleration_limited_run_from_outside_the_limits_does_not_fail(systems):
    system = systems["dual_ur5_omni", "fixed"]
    lo, hi = system.position_limits()
    q = system.neutral()
    q[[0, 1, 3]] = hi[[0, 1, 3]] + 0.03
    q[9] = lo[9] - 0.03
    ctrl = dq.Controller(system, dt=1e-2, acceleration_limit=True)
    ctrl.set_relative_target(moved(system.relative_pose(q), dp=(3.0, 0, 0), angle=2.0))
    for _ in range(30):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-2)


def test_osqp_on_every_lower_limit_with_one_joint_outside(systems):
    """Found by the 1000-example property search: every arm joint on its lower limit (-2 pi,
    the stretched, wrist-singular UR5 pose), A's joint 2 0.0625 rad beyond it, hold still."""
    system = systems["dual_ur5_omni", "fixed"]
    lo, _ = system.position_limits()
    q = lo.copy()
    q[1] -= 0.0625
    # No deadline: this is about the fallback on OSQP's stall, not about time.
    ctrl = dq.Controller(system, dt=1e-3, solver="osqp", collision=False, tick_budget=None)
    ctrl.set_relative_target(system.relative_pose(q))
    for _ in range(25):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-3)


@pytest.mark.parametrize("backend", ["proxsuite", "daqp"])
def test_other_backends_on_every_lower_limit_with_one_joint_outside(systems, backend):
    system = systems["dual_ur5_omni", "fixed"]
    lo, _ = system.position_limits()
    q = lo.copy()
    q[1] -= 0.0625
    ctrl = dq.Controller(system, dt=1e-3, solver=backend, collision=False)
    ctrl.set_relative_target(system.relative_pose(q))
    for _ in range(25):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-3)
    assert q[1] > lo[1] - 0.0625  # moving back in


def test_collision_limit_keeps_the_degenerate_pose_feasible(systems):
    system = systems["dual_ur5_omni", "fixed"]
    lo, _ = system.position_limits()
    q = lo.copy()
    q[1] -= 0.0625
    ctrl = dq.Controller(system, dt=1e-3)
    ctrl.set_relative_target(system.relative_pose(q))
    for _ in range(25):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-3)


# -- jumping targets ------------------------------------------------------------------------


@pytest.mark.parametrize("base", BASE_TYPES)
@pytest.mark.parametrize("which", ["relative", "reference"])
def test_jump_by_metres_and_pi_is_rate_limited_without_velocity_spike(systems, base, which):
    system = systems["dual_ur5_omni", base]
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt)
    task = ctrl.relative_task if which == "relative" else ctrl.reference_task
    setter = ctrl.set_relative_target if which == "relative" else ctrl.set_reference_target
    vmax, wmax = task.target.max_speed
    q = system.neutral()
    T = system.relative_pose(q) if which == "relative" else system.reference_pose(q)
    setter(T)
    q = system.integrate(q, ctrl.step(q), dt)
    setter(moved(T, dp=(2.0, -1.5, 1.0), axis=(0.3, 1.0, 0.2), angle=np.pi))
    prev = pin.SE3(task.target.current)
    for _ in range(150):
        v = ctrl.step(q)
        assert within_velocity_limits(system, v)
        d = pin.log6(prev.actInv(task.target.current)).vector
        assert np.linalg.norm(d[:3]) <= vmax * dt * (1 + 1e-9)
        assert np.linalg.norm(d[3:]) <= wmax * dt * (1 + 1e-9)
        prev = pin.SE3(task.target.current)
        q = system.integrate(q, v, dt)
    assert ctrl.last.solver_ok


def test_first_target_is_rate_limited_too(systems):
    system = systems["dual_ur5_omni", "fixed"]
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt)
    q = system.neutral()
    T = system.relative_pose(q)
    ctrl.set_relative_target(moved(T, dp=(0.0, 0.0, 2.0)))  # before the first step
    ctrl.step(q)
    vmax, _ = ctrl.relative_task.target.max_speed
    assert np.linalg.norm(ctrl.relative_task.target.current.translation - T.translation) <= (
        vmax * dt * (1 + 1e-9)
    )


# -- teleop that stops mid-drag -----------------------------------------------------------


def drag(ctrl, system, q, T, velocity, ticks, dt, feed_forward):
    tw = np.r_[velocity, 0.0, 0.0, 0.0]
    for _ in range(ticks):
        T = pin.SE3(T.rotation, T.translation + np.asarray(velocity) * dt)
        ctrl.set_relative_target(T, twist=tw if feed_forward else None)
        q = system.integrate(q, ctrl.step(q), dt)
    return q, T


@pytest.mark.parametrize("base", BASE_TYPES)
def test_stopped_drag_holds_the_last_target(systems, base):
    system = systems["dual_ur5_omni", base]
    dt = 1e-3
    ctrl = dq.Controller(system, dt=dt)
    q = system.neutral()
    q, last = drag(ctrl, system, q, system.relative_pose(q), (0.1, 0.05, 0.0), 300, dt, False)
    # Input stops mid-drag: no more calls. The robot settles on the last target and stays.
    for _ in range(1500):
        v = ctrl.step(q)
        assert within_velocity_limits(system, v)
        q = system.integrate(q, v, dt)
    assert ctrl.relative_task.target.goal.isApprox(last, 1e-12)
    err = np.linalg.norm(system.relative_pose(q).translation - last.translation)
    assert err < 1e-4
    assert np.abs(ctrl.step(q)).max() < 1e-2  # at rest, not drifting


def test_stopped_drag_with_feed_forward_holds_the_last_target(systems):
    system = systems["dual_ur5_omni", "fixed"]
    dt = 1e-3
    ctrl = dq.Controller(system, dt=dt)
    q = system.neutral()
    q, last = drag(ctrl, system, q, system.relative_pose(q), (0.2, 0.0, 0.0), 300, dt, True)
    for _ in range(2000):
        q = system.integrate(q, ctrl.step(q), dt)
    err = np.linalg.norm(system.relative_pose(q).translation - last.translation)
    assert err < 1e-3


def test_reset_mid_drag_holds_the_current_pose(systems):
    system = systems["dual_ur5_omni", "omni"]
    dt = 1e-2
    ctrl = dq.Controller(system, dt=dt)
    q = system.neutral()
    start = system.relative_pose(q)
    q, _ = drag(ctrl, system, q, start, (0.2, 0.0, 0.0), 5, dt, False)
    here = system.relative_pose(q)
    moved_by = np.linalg.norm(here.translation - start.translation)
    assert moved_by > 4e-3  # the drag moved the tool (measured 4.6 mm): a reset can be told apart
    ctrl.reset()
    for _ in range(100):
        q = system.integrate(q, ctrl.step(q), dt)
    # A correct reset drifts 2.5e-9 m; one that goes back to the pre-drag target (4.6 mm) or
    # on to the last dragged one (5.4 mm) is off by the drag's scale. 10 um sits between.
    assert np.linalg.norm(system.relative_pose(q).translation - here.translation) < 1e-5


@pytest.mark.parametrize(("primary", "fallback"), [("daqp", "proxsuite"), ("proxsuite", "daqp")])
def test_a_named_backend_that_fails_gets_the_other_kind_this_tick(
    systems, monkeypatch, primary, fallback
):
    """A failed tick of a named backend is solved again by the fallback, with no safe stop."""
    import dualarm_qp.control.hierarchy as hierarchy_module

    system = systems["dual_ur5_omni", "omni"]
    q = system.neutral()
    target = moved(system.relative_pose(q), dp=(0.05, 0.0, 0.03))
    reference = dq.Controller(system, solver=primary)
    reference.set_relative_target(target)
    v_ref = reference.step(q)

    made = []

    def make(name, n, n_eq=0, n_in=0):
        made.append(name)
        mode = ["fail" if name == primary else None]
        return Faulty(n, n_eq, n_in, name, mode)

    monkeypatch.setattr(hierarchy_module, "make_solver", make)
    ctrl = dq.Controller(system, solver=primary)
    ctrl.set_relative_target(target)
    v = ctrl.step(q)
    assert ctrl.last.status == "ok" and ctrl.last.solver_ok
    assert f"solved by the {fallback} fallback" in ctrl.last.message
    assert made[-1] == fallback
    assert np.abs(v - v_ref).max() < 1e-6
