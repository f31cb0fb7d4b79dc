"""The viewer's control loop (dualarm_qp.web.control_loop), in this process: driven tick by tick
from the test through the viewer's ControlProcess handle (its shared blocks; no second
process). Commands, the watchdog on a lost browser, out-of-reach goals, malformed commands,
rebuilds, spin, speed caps, a failing tick, scenarios and the MuJoCo plant.

Timings are never asserted here (the machine is shared).
"""

from __future__ import annotations

import logging

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.web.control_loop import ControlLoop
from dualarm_qp.web.control_process import ControlProcess
from dualarm_qp.web.settings import Settings
from dualarm_qp.web.shared_state import (
    STATUS_CODES,
    pose_from7,
    pose_to7,
)


# -- the control loop, in this process ---------------------------------------------------------
@pytest.fixture
def loop():
    """A ControlLoop driven tick by tick from the test, with the viewer's ControlProcess handle
    for commands and state (no second process)."""
    proc = ControlProcess("dual_ur5_omni", rate=1000.0)
    lp = ControlLoop("dual_ur5_omni", 1000.0, proc.state, proc.cmd, [])
    yield lp, proc
    proc.close()


def _ticks(lp, n):
    for _ in range(n):
        lp.safe_tick()


def test_loop_tracks_a_relative_goal_and_reports_it(loop):
    lp, proc = loop
    _ticks(lp, 5)
    m = proc.read()
    start = pose_from7(m.f.rel_goal.copy())
    goal = start * pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.3])), np.array([0.05, -0.03, 0.02]))
    proc.set_relative_goal(pose_to7(goal))
    _ticks(lp, 1500)
    m = proc.read()
    assert np.allclose(m.f.rel_goal, pose_to7(goal), atol=1e-9)
    measured = pose_from7(m.f.rel_pose.copy())
    assert np.linalg.norm(measured.translation - goal.translation) < 1e-3
    assert np.linalg.norm(pin.log3(measured.rotation.T @ goal.rotation)) < 1e-2


def _drag_four_updates(lp, proc, now):
    """Start a drag of the relative gizmo and send four updates at 20 Hz, 1 cm each; the
    browser's liveness stamp is ``now[0]`` (the loop's clock, see :func:`_fake_clock`)."""
    start = pose_from7(proc.read().f.rel_goal.copy())
    proc.set_drag("rel", True, alive=now[0])
    last = None
    for k in range(1, 5):
        last = start * pin.SE3(np.eye(3), np.array([0.01 * k, 0.0, 0.0]))
        proc.set_relative_goal(pose_to7(last))
        proc.set_alive("rel", now[0])
        _ticks(lp, 50)
    return last


def _fake_clock(lp):
    """The loop's wall clock, moved by the test alone: no timing in the assertions."""
    now = [1000.0]
    lp.clock = lambda: now[0]
    return now


def test_loop_watchdog_ignores_a_pointer_held_still(loop):
    lp, proc = loop
    now = _fake_clock(lp)
    _ticks(lp, 5)
    notices = proc.read().f.notice_id[()]
    last = _drag_four_updates(lp, proc, now)
    # The user holds the gizmo still for 1.2 s (the old rule fired after 0.25 s): no update,
    # but the browser keeps answering the viewer's pings, so its stamp stays fresh.
    for _ in range(12):
        now[0] += 0.1
        proc.set_alive("rel", now[0])
        _ticks(lp, 100)
        assert not proc.read().f.stale[()]
    m = proc.read()
    assert m.f.notice_id[()] == notices, m.text("notice")  # no warning at all
    assert np.allclose(lp.ctrl.relative_task.target.goal.translation, last.translation)
    # The drag goes on from where it paused.
    on = last * pin.SE3(np.eye(3), np.array([0.01, 0.0, 0.0]))
    proc.set_relative_goal(pose_to7(on))
    _ticks(lp, 200)
    assert np.allclose(lp.ctrl.relative_task.target.goal.translation, on.translation)
    proc.set_drag("rel", False)


def test_loop_watchdog_holds_the_last_target_when_the_browser_is_lost(loop):
    lp, proc = loop
    now = _fake_clock(lp)
    _ticks(lp, 5)
    last = _drag_four_updates(lp, proc, now)
    assert not proc.read().f.stale[()]
    now[0] += lp.settings.stale_timeout * 0.9  # not yet
    _ticks(lp, 10)
    assert not proc.read().f.stale[()]
    now[0] += lp.settings.stale_timeout * 0.2  # no sign of life for longer than the timeout
    _ticks(lp, 10)
    m = proc.read()
    assert m.f.stale[()] == 1 and m.f.stale_mask[()] == 1  # bit 0: the relative gizmo
    assert "teleop input lost" in m.text("notice") and "relative target" in m.text("notice")
    assert np.allclose(lp.ctrl.relative_task.target.goal.translation, last.translation)
    _ticks(lp, 100)
    assert np.allclose(lp.ctrl.relative_task.target.goal.translation, last.translation)
    # The browser answers again (a network hiccup): the drag is live again.
    proc.set_alive("rel", now[0])
    _ticks(lp, 2)
    assert proc.read().f.stale[()] == 0
    proc.set_drag("rel", False)
    _ticks(lp, 2)
    assert proc.read().f.stale[()] == 0


def test_loop_watchdog_holds_a_drag_whose_browser_disconnected(loop):
    lp, proc = loop
    now = _fake_clock(lp)
    _ticks(lp, 5)
    last = _drag_four_updates(lp, proc, now)
    proc.drag_lost("rel")  # what the viewer does when viser ends the drag of a closed socket
    _ticks(lp, 5)
    m = proc.read()
    assert "disconnected mid-drag" in m.text("notice")
    assert m.f.stale[()] == 0  # the drag is over; the notice says what happened
    assert np.allclose(lp.ctrl.relative_task.target.goal.translation, last.translation)


def test_a_restarted_loop_does_not_report_a_loss_from_before_it_started():
    proc = ControlProcess("dual_ur5_omni", rate=1000.0)
    try:
        proc.drag_lost("rel")  # a browser lost while the previous control process ran
        lp = ControlLoop("dual_ur5_omni", 1000.0, proc.state, proc.cmd, [])
        _ticks(lp, 5)
        assert "disconnected" not in proc.read().text("notice")
        proc.set_drag("rel", True)
        proc.drag_lost("rel")  # a new loss is reported
        _ticks(lp, 5)
        assert "disconnected mid-drag" in proc.read().text("notice")
    finally:
        proc.close()


def test_loop_watchdog_covers_the_reference_and_base_gizmos(loop):
    """Siblings: A's world target and the base targets had no watchdog at all."""
    lp, proc = loop
    now = _fake_clock(lp)
    _ticks(lp, 5)
    start = pose_from7(proc.read().f.ref_goal.copy())
    goal = start * pin.SE3(np.eye(3), np.array([0.02, 0.0, 0.0]))
    proc.set_drag("ref", True, alive=now[0])
    proc.set_drag("base1", True, alive=now[0])
    proc.set_reference_goal(pose_to7(goal))
    _ticks(lp, 50)
    now[0] += 2 * lp.settings.stale_timeout
    _ticks(lp, 5)
    m = proc.read()
    assert m.f.stale[()] == 1 and m.f.stale_mask[()] == 0b1010  # ref and base B
    assert np.allclose(lp.ctrl.reference_task.target.goal.translation, goal.translation)
    proc.set_drag("ref", False)
    proc.set_drag("base1", False)
    _ticks(lp, 2)
    assert proc.read().f.stale[()] == 0


def test_loop_pulls_an_unreachable_goal_back_and_says_so(loop):
    lp, proc = loop
    proc.update_settings(base="fixed", max_lin_speed=2.0)
    _ticks(lp, 5)
    assert lp.system.base_types == ("fixed", "fixed")
    start = pose_from7(proc.read().f.rel_goal.copy())
    far = start * pin.SE3(np.eye(3), np.array([0.0, 0.0, 4.0]))  # 4 m: beyond both arms
    proc.set_drag("rel", True)
    proc.set_relative_goal(pose_to7(far))
    flagged = False
    for _ in range(60):
        _ticks(lp, 100)
        if proc.read().f.unreachable[()]:
            flagged = True
            break
    assert flagged, "an unreachable target was not flagged"
    assert proc.read().f.clamped[()] == 0  # not while the user still drags
    proc.set_drag("rel", False)
    _ticks(lp, 1000)
    m = proc.read()
    assert m.f.clamped[()] >= 1
    assert "out of reach" in m.text("notice")
    goal = pose_from7(m.f.rel_goal.copy())
    # The goal moved back toward the robot: reachable, and where the robot got to.
    assert np.linalg.norm(goal.translation - far.translation) > 0.3
    assert np.linalg.norm(goal.translation - pose_from7(m.f.rel_pose.copy()).translation) < 0.01


def test_loop_ignores_and_logs_malformed_commands(loop, caplog):
    lp, proc = loop
    _ticks(lp, 5)
    before = proc.read().f.rel_goal.copy()
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web.control")
    with proc.commands() as f:  # what a hostile viewer could write
        f.rel_goal[:] = [np.nan, 0, 0, 1, 0, 0, 0]
        f.rel_version[()] += 1
    _ticks(lp, 3)
    with proc.commands() as f:
        f.rel_goal[:] = [0.1, 0, 0, 0, 0, 0, 0]  # zero quaternion
        f.rel_version[()] += 1
        f.rel_gain[()] = 1e9
        f.max_lin_speed[()] = np.nan
        f.hierarchy[()] = 99
        f.spin[()] = np.inf
        f.scenario_index[()] = 42
        f.scenario_play[()] = 1
        f.settings_version[()] += 1
    _ticks(lp, 3)
    with proc.commands() as f:
        f.base_goal[0] = [np.inf, 0, 0]
        f.base_version[()] += 1
    _ticks(lp, 50)
    m = proc.read()
    assert STATUS_CODES[m.value("status")] == "ok"
    assert np.allclose(m.f.rel_goal, before)
    assert lp.settings.rel_gain == 200.0  # clamped to its range
    assert lp.settings.max_lin_speed == Settings().max_lin_speed  # NaN: kept the last good
    assert lp.settings.hierarchy == "weighted"
    assert lp.spin == 0.0
    assert np.all(np.isfinite(lp.q))
    text = caplog.text
    for fragment in ("malformed relative target", "rel_gain", "max_lin_speed", "hierarchy",
                     "spin", "scenario index", "base A"):  # fmt: skip
        assert fragment in text, fragment


def test_loop_rebuilds_for_another_base_type_where_the_robot_is(loop):
    lp, proc = loop
    _ticks(lp, 5)
    arm_before = lp.q[lp.system.q_arm_a].copy()
    proc.update_settings(base="diff_drive", hierarchy="strict", form="paper")
    _ticks(lp, 5)
    assert lp.system.base_types == ("diff_drive", "diff_drive")
    assert lp.system.nv == 16
    assert lp.ctrl.hierarchy == "strict" and lp.ctrl.relative_task.form == "paper"
    assert np.allclose(lp.q[lp.system.q_arm_a], arm_before, atol=1e-3)
    m = proc.read()
    assert m.f.nv[()] == 16 and STATUS_CODES[m.value("status")] in ("ok", "task_unmet")


def test_loop_spin_with_and_without_psi(loop):
    """The paper's effect, live: A's joint six spins at 1 rev/s; the exact JR keeps B on its
    target, JR0 (no Psi) lets it drift off by centimetres."""
    lp, proc = loop
    worst = {}
    for form in ("exact", "no_wrench"):
        proc.reset()
        # Collision rows off: near the start pose A's wrist links are within the influence
        # distance of each other, and those rows (rightly) win over the relative task.
        proc.update_settings(form=form, collision=False)
        proc.set_spin(1.0)
        _ticks(lp, 300)
        errs = []
        for _ in range(1200):
            lp.safe_tick()
            errs.append(lp.ctrl.last.relative_position_error)
        assert lp.imposed[lp.spin_index] and abs(lp.ctrl.v[lp.spin_index]) > 6.0
        worst[form] = max(errs)
        proc.set_spin(0.0)
    # Measured at 0fd913d (the same in repeated runs: the loop is stepped, not timed): worst
    # 3.2 mm with the exact JR, 61 mm with JR0, 19x. Bounds: 1 cm, 3x the exact figure and
    # 6x below JR0's (a Psi lost from the exact form fails it), and 10x between the two.
    assert worst["exact"] < 0.01, worst
    assert worst["no_wrench"] > 10 * worst["exact"], worst


def test_loop_caps_the_target_speed_of_a_fast_drag(loop):
    lp, proc = loop
    proc.update_settings(max_lin_speed=0.3)
    _ticks(lp, 5)
    start = pose_from7(proc.read().f.rel_goal.copy())
    jump = start * pin.SE3(np.eye(3), np.array([0.25, 0.0, 0.0]))  # 25 cm in one update
    proc.set_relative_goal(pose_to7(jump))
    lp.safe_tick()
    track = []
    for _ in range(1200):
        lp.safe_tick()
        track.append(lp.ctrl.relative_task.target.current.translation.copy())
    steps = np.linalg.norm(np.diff(np.array(track), axis=0), axis=1)
    assert steps.max() <= 0.3 * lp.dt * (1 + 1e-6)  # the tracked target moves at <= 0.3 m/s
    assert np.linalg.norm(track[-1] - jump.translation) < 1e-9  # and gets there
    _, vhi = lp.system.velocity_limits()
    assert np.all(np.abs(lp.ctrl.v) <= vhi + 1e-9)


def test_loop_exception_in_a_tick_stops_the_robot_and_carries_on(loop, monkeypatch):
    lp, proc = loop
    _ticks(lp, 5)

    def boom(q):
        raise RuntimeError("injected")

    monkeypatch.setattr(lp.ctrl, "step", boom)
    _ticks(lp, 3)
    m = proc.read()
    assert STATUS_CODES[m.value("status")] == "error"
    assert "injected" in m.text("error")
    assert not np.any(m.f.v)
    monkeypatch.undo()
    _ticks(lp, 10)
    assert STATUS_CODES[proc.read().value("status")] == "ok"


def test_loop_plays_a_shipped_scenario(loop):
    from dualarm_qp.web.scenarios import list_scenarios

    lp, proc = loop
    entries, _, _ = list_scenarios(lp.system)
    names = [e.label for e in entries]
    assert "handover_omni" in names
    lp.scenario_specs = [e.spec() for e in entries]
    proc.scenario(names.index("handover_omni"), play=True)
    _ticks(lp, 2)
    goal0 = proc.read().f.rel_goal.copy()
    _ticks(lp, 2000)
    m = proc.read()
    assert m.f.scenario_playing[()] == 1 and m.f.scenario_time[()] > 1.9
    # The scenario moves B's tool toward A's along A's tool axis from 0.5 s on.
    assert m.f.rel_goal[2] < goal0[2] - 0.02
    assert m.f.rel_pos_err[()] < 5e-3


def test_loop_drives_a_mujoco_plant_and_reports_it():
    """``dualarm-qp web --plant mujoco``: the loop reads q from the physics and sends it v;
    the state block says which plant, its rate and its torque saturations; a rebuild for a
    new solver keeps the physics (same robot), a new base type gets a new plant."""
    pytest.importorskip("mujoco", reason="the MuJoCo plant needs the sim extra (mujoco)")
    proc = ControlProcess("dual_ur5_omni", rate=500.0, plant="mujoco")
    lp = ControlLoop("dual_ur5_omni", 500.0, proc.state, proc.cmd, [], "mujoco", {})
    try:
        _ticks(lp, 5)
        m = proc.read()
        assert m.text("plant").startswith("mujoco 2000 Hz") and m.f.plant_rate[()] == 2000.0
        assert m.f.saturations[()] == 0 and m.text("plant_fault") == ""
        start = pose_from7(m.f.rel_goal.copy())
        goal = start * pin.SE3(np.eye(3), np.array([0.04, -0.02, 0.02]))
        proc.set_relative_goal(pose_to7(goal))
        _ticks(lp, 1000)
        m = proc.read()
        measured = pose_from7(m.f.rel_pose.copy())
        assert np.linalg.norm(measured.translation - goal.translation) < 1e-3
        plant = lp.plant
        before = plant.read()[0]
        lp.safe_tick()
        assert np.array_equal(lp.q, before)  # the tick stepped from the plant's measured q
        proc.update_settings(solver="proxsuite")
        _ticks(lp, 5)
        assert lp.plant is plant and lp.plant.system is lp.system
        proc.update_settings(base="fixed")
        _ticks(lp, 5)
        assert lp.plant is not plant and lp.system.base_types == ("fixed", "fixed")
        # A fault of the plant: the safe stop, and the panel says why.
        lp.plant.fault = "MuJoCo: the simulation diverged at t = 1.000 s"
        _ticks(lp, 100)  # the viewer's acceleration limit: a ramp down, not a jump
        m = proc.read()
        nv = int(m.f.nv[()])
        assert STATUS_CODES[m.value("status")] == "plant_fault" and not np.any(m.f.v[:nv])
        assert "diverged" in m.text("plant_fault") and "diverged" in m.text("message")
    finally:
        lp.plant.close()
        proc.close()
