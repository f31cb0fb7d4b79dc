"""The browser teleoperation viewer (dualarm_qp.web).

Two groups:

- in-process tests of the pieces (seqlock, interpolation, base task, the control loop's
  command handling) with no server and no second process: fast;
- end-to-end tests against one running app (viser on 127.0.0.1, a free port, the control loop
  in its own process), driven by a programmatic client that speaks viser's websocket protocol
  (:class:`dualarm_qp.web.client.ViserClient`), exactly the messages a browser sends.

Timings are never asserted here (the machine is shared); the real-browser test is in
tests/web/test_browser.py.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.web.control_process import ControlLoop, ControlProcess, Settings
from dualarm_qp.web.shared_state import (
    STATUS_CODES,
    Layout,
    Mirror,
    SharedBlock,
    pose_from7,
    pose_to7,
)
from dualarm_qp.web.teleop import BasePoseTask, GoalInterpolator

from waiting import wait_for as _wait

REL = "/ee_a/relative_target"


# -- shared memory -----------------------------------------------------------------------------
def _writer(name: str, n: int) -> None:
    layout = Layout([("a", "f8", (2000,)), ("b", "i8", ())])
    block = SharedBlock.attach(layout, name)
    for k in range(1, n + 1):
        with block.write() as f:
            f.a[:] = k  # ~16 kB: a reader copying mid-write would see two values
            f.b[()] = k
    block.close()


def test_seqlock_reader_never_sees_a_torn_write():
    layout = Layout([("a", "f8", (2000,)), ("b", "i8", ())])
    block = SharedBlock.create(layout)
    try:
        proc = mp.get_context("fork").Process(target=_writer, args=(block.name, 200_000))
        proc.start()
        mirror = Mirror(layout)
        reads = 0
        seen = set()
        while proc.is_alive() or reads == 0:
            if block.read_into(mirror, retries=100):
                a = mirror.f.a
                assert a.min() == a.max() == mirror.f.b[()], "torn read"
                seen.add(int(mirror.f.b[()]))
                reads += 1
        proc.join()
        assert reads > 100 and len(seen) > 10  # the reads really overlapped the writes
    finally:
        block.close()


def test_pose7_round_trip(rng):
    for _ in range(20):
        T = pin.SE3.Random()
        back = pose_from7(pose_to7(T))
        assert np.allclose(back.homogeneous, T.homogeneous, atol=1e-12)


# -- interpolation and the base task -------------------------------------------------------------
def _sample_path(k: int) -> pin.SE3:
    """A pose moving 2 cm and 0.05 rad per sample."""
    return pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.05 * k])), np.array([0.02 * k, 0.0, 0.3]))


def test_interpolator_is_smooth_lags_one_sample_and_never_extrapolates():
    ip = GoalInterpolator()
    dt, t = 1e-3, 0.0
    out, twists = [], []
    for k in range(6):  # samples every 50 ms
        ip.push(_sample_path(k), t)
        for _ in range(50):
            T, tw = ip.sample(t)
            out.append(T.translation.copy())
            twists.append(np.zeros(6) if tw is None else tw)
            t += dt
    out = np.array(out)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    # Smooth: 2 cm per 50 ms is 0.4 mm per tick, never a jump of a whole sample.
    assert steps.max() < 0.5e-3
    # One interval behind: at the arrival of sample k, the output is at sample k-1.
    assert np.allclose(out[50 * 3], _sample_path(2).translation, atol=1e-9)
    # The feed-forward is the ramp's velocity: 0.4 m/s and 1 rad/s about z.
    assert np.allclose(twists[50 * 3 + 10], [0.4, 0, 0, 0, 0, 1.0], atol=1e-9)
    # No new sample: the output stops at the last one and stays.
    T_end, tw_end = ip.sample(t + 1.0)
    assert np.allclose(T_end.translation, _sample_path(5).translation)
    assert tw_end is None


def test_base_pose_task_drives_omni_and_diff_drive_bases(systems):
    import dualarm_qp as dq

    for base in ("omni", "diff_drive"):
        system = systems[("dual_ur5_omni", base)]
        task = BasePoseTask()
        from dualarm_qp.control.tasks import (
            BaseRegularizationTask,
            DampingTask,
            FramePoseTask,
            PostureTask,
            RelativePoseTask,
        )

        tasks = [RelativePoseTask(), FramePoseTask(), PostureTask(), BaseRegularizationTask()]
        ctrl = dq.Controller(system, dt=0.01, tasks=[*tasks, DampingTask(), task])
        ctrl.set_reference_target(None)  # let A's end-effector travel with its base
        q = system.neutral()
        goal = np.array([0.4, 0.0, 0.3]) if base == "diff_drive" else np.array([0.3, -0.2, 0.4])
        task.set_goal(0, goal)
        for _ in range(600):
            q = system.integrate(q, ctrl.step(q), 0.01)
        pose = q[system.q_base_a]
        assert np.linalg.norm(pose[:2] - goal[:2]) < 0.03, (base, pose)
        assert abs(pose[2] - goal[2]) < 0.05, (base, pose)
        # B was left to the QP and followed A (the relative task held).
        assert ctrl.last.relative_position_error < 2e-3
        task.set_goal(0, None)  # released: the rows drop out of the QP
        assert not np.any(task.sqrt_weight)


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


def test_bad_plant_is_named():
    with pytest.raises(DualArmError, match="argument '--plant'"):
        ControlProcess("dual_ur5_omni", plant="gazebo")


# -- processes: the CLI and a killed viewer (before the shared app starts, for CPU) ------------
def test_cli_moves_off_a_busy_port_prints_the_real_url_and_stops_on_ctrl_c(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dualarm_qp.tools.cli",
            "web",
            "--port",
            str(port),
            "--rate",
            "500",
            "--priority",
            "normal",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # Not the repository root: `-m` puts the cwd first on sys.path, and the source tree's
        # dualarm_qp/ has no web/ (it is installed into the package from the top-level web/).
        cwd=tmp_path,
    )
    try:
        url = None
        t_end = time.monotonic() + 60
        lines = []
        while time.monotonic() < t_end and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("dualarm-qp web: open "):
                url = line.split()[3]
        assert url is not None, "".join(lines)
        real = int(url.rsplit(":", 1)[1])
        assert real != port
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        with contextlib.suppress(Exception):
            proc.kill()
        busy.close()


ORPHAN_SCRIPT = """
import sys, time
from dualarm_qp.web.control_process import ControlProcess
if __name__ == "__main__":
    proc = ControlProcess("dual_ur5_omni", rate=500.0, priority="normal")
    proc.start()
    assert proc.wait_ready(60)
    print(proc.process.pid, flush=True)
    time.sleep(120)
"""


def test_control_process_never_outlives_a_killed_viewer(tmp_path):
    script = tmp_path / "viewer.py"
    script.write_text(ORPHAN_SCRIPT)
    viewer = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(viewer.stdout.readline())
        assert os.path.exists(f"/proc/{pid}")
        viewer.kill()  # SIGKILL: no cleanup, no quit command
        viewer.wait(10)
        _wait(lambda: not os.path.exists(f"/proc/{pid}"), 10.0, "the orphan to exit")
    finally:
        with contextlib.suppress(Exception):
            viewer.kill()


# -- end to end ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from dualarm_qp.web.app import WebApp

    # nice -10 rather than SCHED_FIFO: on a shared 2-core machine two real-time loops (this
    # app's and the CLI test's) would starve everything else in the run.
    a = WebApp(
        system="dual_ur5_omni", host="127.0.0.1", port=0, rate=1000.0, verbose=False,
        priority="high", record_folder=tmp_path_factory.mktemp("sessions"),
    )  # fmt: skip
    a.start()
    assert a.wait_ready(60), a.proc.read().text("error")
    yield a
    a.stop()


@pytest.fixture
def client(app):
    from dualarm_qp.web.client import ViserClient

    c = ViserClient(app.url)
    c.uuid("Reset")
    yield c
    c.close()


def _state(app):
    return app.proc.read()


def _fresh(app, client):
    """Back to the start pose with default settings, and wait until the robot is there."""
    client.set_value("Base type", "preset")  # what a failed test may have left changed
    client.set_value("Target speed cap (m/s)", 0.5)
    _wait(lambda: app.proc.settings.base == "preset", 5.0, "default settings")
    _wait(lambda: list(_state(app).f.base_kind) == [1, 1], 10.0, "omni bases")
    client.click("Reset")
    _wait(lambda: _state(app).f.sim_time[()] < 0.5 and _state(app).f.tick[()] > 0, what="reset")
    _wait(lambda: _state(app).f.rel_goal_version[()] > 0, what="targets latched")
    time.sleep(0.2)


def test_app_serves_the_viewer_on_the_port_it_reports(app):
    assert app.url == f"http://127.0.0.1:{app.port}"
    with urllib.request.urlopen(app.url, timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()


def test_drag_relative_gizmo_moves_the_target_and_the_robot_converges(app, client):
    _fresh(app, client)
    m = _state(app)
    g0 = m.f.rel_goal.copy()
    start = pose_from7(g0)
    final = start * pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.35])), np.array([0.08, 0.0, -0.04]))
    poses = []
    for k in range(1, 21):  # a 1 s drag at 20 Hz, as the browser sends it
        s = k / 20
        T = pin.SE3.Interpolate(start, final, s)
        x = pose_to7(T)
        poses.append((x[:3], x[3:]))
    client.drag(REL, poses, rate_hz=20.0)
    want = pose_to7(final)

    def target_is_final():
        g = _state(app).f.rel_goal
        return (
            np.allclose(g[:3], want[:3], atol=1e-6) and abs(abs(np.dot(g[3:], want[3:])) - 1) < 1e-9
        )

    _wait(target_is_final, 5.0, "the controller's target to be the dragged pose")

    def converged():
        m = _state(app)
        T = pose_from7(m.f.rel_pose.copy())
        dp = np.linalg.norm(T.translation - final.translation)
        dr = np.linalg.norm(pin.log3(T.rotation.T @ final.rotation))
        return dp < 1e-3 and dr < math.radians(0.5)

    _wait(converged, 15.0, "the measured relative pose to converge to the target")


def test_hold_button_commands_zero_velocity(app, client):
    _fresh(app, client)
    client.set_value("Spin A's joint six (rev/s)", 0.5)  # keep the robot moving
    _wait(lambda: np.abs(_state(app).f.v).max() > 1.0, 5.0, "motion from the spin")
    client.click("Hold (E-stop)")
    _wait(lambda: _state(app).f.hold[()] == 1, 5.0, "hold")
    for _ in range(10):  # it stays at zero while held
        m = _state(app)
        assert STATUS_CODES[m.value("status")] == "hold"
        assert not np.any(m.f.v[: int(m.f.nv[()])])
        time.sleep(0.05)
    client.wait_text("HOLD: zero velocity")
    client.click("Release hold")
    _wait(lambda: np.abs(_state(app).f.v).max() > 1.0, 5.0, "motion after release")
    client.set_value("Spin A's joint six (rev/s)", 0.0)


def test_play_a_scenario_from_the_gui(app, client):
    _fresh(app, client)
    client.set_value("Scenario", "handover_omni")
    time.sleep(0.2)
    client.click("Play")
    _wait(lambda: _state(app).f.scenario_playing[()] == 1, 20.0, "the scenario to start")
    z0 = _state(app).f.rel_goal[2]
    _wait(lambda: _state(app).f.scenario_time[()] > 1.5, 20.0, "scenario time to advance")
    assert _state(app).f.rel_goal[2] < z0 - 0.02  # B's tool target moves along A's tool axis
    client.wait_text("handover_omni** playing")
    client.click("Pause")
    _wait(lambda: _state(app).f.scenario_playing[()] == 0, 5.0, "pause")
    t_paused = _state(app).f.scenario_time[()]
    time.sleep(0.5)
    assert _state(app).f.scenario_time[()] == pytest.approx(t_paused)
    # Paused, the robot settles on the frozen targets (no leftover feed-forward).
    _wait(lambda: _state(app).f.ref_pos_err[()] < 2e-3, 5.0, "settling while paused")
    client.click("Stop")
    _wait(lambda: _state(app).f.scenario_index[()] == -1, 10.0, "stop")


def test_drag_that_pauses_a_second_midway_raises_no_warning(app, client):
    """A pointer held still sends no update; the browser is still there (it answers the
    viewer's websocket pings), so nothing is lost and nothing is said."""
    _fresh(app, client)
    # A 3 s hold rather than the default 1 s: the pings (every 0.1 s) keep the browser live
    # either way, and 30 ping periods leave room for a loaded machine's late pongs.
    client.set_value("Lost input hold (s)", 3.0)
    _wait(lambda: app.proc.settings.stale_timeout == 3.0, 5.0, "the 3 s hold")
    m = _state(app)
    g, notices = m.f.rel_goal.copy(), m.f.notice_id[()]
    try:
        client.drag_start(REL)
        for k in range(1, 6):
            client.drag_update(REL, g[:3] + np.array([0.004 * k, 0, 0]), g[3:])
            time.sleep(0.05)
        # Held still for longer than the hold, and until the viewer has heard ten pongs since
        # (events, not a window: a slow machine only makes the wait longer; bounded).
        liveness = app.panel.liveness
        t_still, heard, last = time.monotonic(), 0, None
        t_end = t_still + 60.0
        while time.monotonic() < t_end:
            assert _state(app).f.stale[()] == 0
            now_heard = max(liveness._last.values(), default=None)
            heard, last = heard + (now_heard != last), now_heard
            if heard > 10 and time.monotonic() - t_still > 3.5:
                break
            time.sleep(0.02)
        assert heard > 10, heard
        final = g[:3] + np.array([0.04, 0, 0])
        for k in range(6, 11):
            client.drag_update(REL, g[:3] + np.array([0.004 * k, 0, 0]), g[3:])
            time.sleep(0.05)
        client.drag_end(REL)
    finally:
        client.set_value("Lost input hold (s)", 1.0)
    _wait(lambda: app.proc.settings.stale_timeout == 1.0, 5.0, "the default hold")
    _wait(lambda: np.allclose(_state(app).f.rel_goal[:3], final, atol=1e-9), 5.0, "final goal")
    m = _state(app)
    assert m.f.stale[()] == 0
    assert m.f.notice_id[()] == notices, m.text("notice")  # no warning of any kind
    assert not any("input lost" in t for t in client.markdown())


LOST_CLIENT = """
import sys, time
from dualarm_qp.web.client import ViserClient
url, name, g = sys.argv[1], sys.argv[2], [float(x) for x in sys.argv[3:10]]
c = ViserClient(url)
c.uuid("Reset")
c.drag_start(name)
for k in range(1, 4):
    c.drag_update(name, [g[0] + 0.01 * k, g[1], g[2]], g[3:])
    time.sleep(0.05)
print("dragging", flush=True)
time.sleep(120)
"""


def test_lost_browser_is_held_and_shown(app, client, tmp_path):
    """A browser that stops answering (its process stopped, as a machine asleep or a network
    gone would) mid-drag: the target holds and the panel says so; once its socket closes,
    viser ends the drag and the panel says that too."""
    _fresh(app, client)
    g = _state(app).f.rel_goal.copy()
    script = tmp_path / "lost_client.py"
    script.write_text(LOST_CLIENT)
    argv = [sys.executable, str(script), app.url, REL, *(repr(float(x)) for x in g)]
    other = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert other.stdout.readline().strip() == "dragging"
        held = g[:3] + np.array([0.03, 0, 0])
        _wait(lambda: np.allclose(_state(app).f.rel_goal[:3], held, atol=1e-9), 5.0, "3 cm")
        assert _state(app).f.stale[()] == 0  # a live browser, however still
        other.send_signal(signal.SIGSTOP)  # no more pongs; its socket stays open
        client.wait_text("Teleop input lost", timeout=10.0)
        m = _state(app)
        assert m.f.stale[()] == 1 and m.f.stale_mask[()] & 1
        assert "teleop input lost" in m.text("notice")
        assert np.allclose(m.f.rel_goal[:3], held, atol=1e-9)  # held where it was last sent
        other.kill()  # the socket closes: viser ends the drag
        other.wait(10)
        _wait(lambda: "disconnected mid-drag" in _state(app).text("notice"), 10.0, "notice")
        assert _state(app).f.stale[()] == 0
        assert np.allclose(_state(app).f.rel_goal[:3], held, atol=1e-9)
    finally:
        with contextlib.suppress(Exception):
            other.kill()
        other.wait(10)


def test_bad_gui_values_are_ignored_with_a_log_line(app, client, caplog):
    _fresh(app, client)
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    tick0 = _state(app).f.tick[()]
    gain0 = app.proc.settings.rel_gain
    client.set_value("Relative gain (1/s)", 1e9)  # out of range
    client.set_value("Relative gain (1/s)", float("nan"))
    client.set_value("Relative gain (1/s)", "abc")  # viser itself rejects this one
    client.set_value("Hierarchy", "chaos")  # not an option
    client.set_value("Spin A's joint six (rev/s)", float("inf"))
    g = _state(app).f.rel_goal.copy()
    client.drag(REL, [([np.nan, 0.0, 0.0], [1.0, 0, 0, 0]), (g[:3], [0.0, 0, 0, 0])])
    # Dropped by the guard before viser applied them, each counted (tests/web/test_hostile_panel.py
    # covers every class); the log has one line per burst, so at least one.
    _wait(lambda: app.guard.dropped >= 6, 5.0, "six values dropped")
    assert "ignored bad GUI value" in caplog.text
    assert app.proc.alive
    # Still ticking: waited for, not timed (100 ticks are 0.1 s at 1 kHz when it keeps up).
    _wait(lambda: _state(app).f.tick[()] > tick0 + 100, 10.0, "100 more ticks")
    assert app.proc.settings.rel_gain == gain0
    assert app.proc.settings.hierarchy == "weighted"
    assert _state(app).f.spin[()] == 0.0
    assert STATUS_CODES[_state(app).value("status")] in ("ok", "task_unmet")
    assert np.all(np.isfinite(_state(app).f.rel_goal))


def test_a_public_share_link_is_refused(app, client, caplog):
    """viser lets any browser ask for a public share link (a tunnel through viser's server):
    with it anyone could move the robot, whatever --host says. The app refuses."""
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    client.send("ShareUrlRequest")
    _wait(lambda: "refused a browser's request for a public share link" in caplog.text, 5.0,
          "the refusal")  # fmt: skip
    assert app.server._share_tunnel is None  # no tunnel was opened


def test_unreachable_drag_is_reported_and_the_target_pulled_back(app, client):
    _fresh(app, client)
    client.set_value("Base type", "fixed")  # rebuilds the controller with fixed bases
    client.set_value("Target speed cap (m/s)", 2.0)  # the target gets out there in 2 s
    _wait(lambda: list(_state(app).f.base_kind) == [0, 0], 10.0, "fixed bases")
    _wait(lambda: app.proc.settings.max_lin_speed == 2.0, 5.0, "speed cap")
    time.sleep(0.3)
    g = _state(app).f.rel_goal.copy()
    far = g[:3] + np.array([0.0, 0.0, 4.0])  # 4 m along A's tool axis: out of reach
    client.drag_start(REL)
    t_end = time.monotonic() + 30.0
    while time.monotonic() < t_end:  # hold the gizmo out there, updating at 20 Hz
        client.drag_update(REL, far, g[3:])
        time.sleep(0.05)
        if any("Target out of reach" in t for t in client.markdown()):
            break
    client.wait_text("Target out of reach", timeout=1.0)
    client.drag_end(REL)
    client.wait_text("moved it to the closest reachable pose", timeout=15.0)
    m = _state(app)
    assert np.linalg.norm(m.f.rel_goal[:3] - far) > 0.3
    client.set_value("Base type", "preset")
    client.set_value("Target speed cap (m/s)", 0.5)
    _wait(lambda: list(_state(app).f.base_kind) == [1, 1], 10.0, "omni bases again")


def test_base_gizmo_commands_the_base(app, client):
    _fresh(app, client)
    x, y, yaw = _state(app).f.base_pose[0]
    goal = (x - 0.25, y + 0.15, yaw + 0.4)
    wxyz = (math.cos(goal[2] / 2), 0.0, 0.0, math.sin(goal[2] / 2))
    client.drag("/base_target_a", [((goal[0], goal[1], 0.02), wxyz)] * 3)
    _wait(lambda: _state(app).f.base_cmd[0] == 1, 5.0, "base A commanded")

    def arrived():
        p = _state(app).f.base_pose[0]
        return np.hypot(p[0] - goal[0], p[1] - goal[1]) < 0.01 and abs(p[2] - goal[2]) < 0.02

    _wait(arrived, 15.0, "base A at its gizmo's pose")
    assert _state(app).f.rel_pos_err[()] < 2e-3  # B kept its pose relative to A meanwhile
    client.set_value("Command base A", False)
    _wait(lambda: _state(app).f.base_cmd[0] == 0, 5.0, "base A back to the QP")


def test_collision_geometry_checkbox(app, client):
    _fresh(app, client)
    client.set_value("Show collision geometry", True)
    client.wait_for(
        lambda c: sum(n.startswith("/collision/") for n in c.nodes) >= 16, 10.0, "shapes"
    )
    text = client.wait_text("Closest pair", timeout=10.0)
    assert " mm " in text
    client.set_value("Show collision geometry", False)


def test_each_browser_gets_a_camera_framing_both_robots_for_its_canvas(app):
    """A phone-shaped canvas is framed with both robots above viser's bottom sheet; the framer
    follows a resize, and lets go once the user moves the camera."""
    from dualarm_qp.web.camera import PORTRAIT_REGION, camera_axes, project
    from dualarm_qp.web.client import ViserClient

    phone = ViserClient(app.url, image_size=(390, 844))
    try:
        cam = phone.wait_for(lambda c: len(c.camera) == 2 and dict(c.camera), 10.0, "a camera")
        pos, look = np.array(cam["position"]), np.array(cam["look_at"])
        r, u, d = camera_axes(look - pos, (0.0, 0.0, 1.0))
        q = pin.Quaternion(np.column_stack([r, -u, d]))
        pts = app.scene.framing_points()
        uv, depth = project(pts, pos, [q.w, q.x, q.y, q.z], 1.0, 390, 844)  # the client's fov
        assert np.all(depth > 0)
        assert np.all((uv[:, 0] >= 0) & (uv[:, 0] <= 390)), "a robot leaves the sides"
        assert np.all((uv[:, 1] >= 0) & (uv[:, 1] <= PORTRAIT_REGION[3] * 844)), "under the sheet"
        # The phone turns: its canvas is now landscape, the camera still ours: framed again.
        phone.camera.clear()
        phone.send_camera(pos, look, image_size=(844, 390))
        turned = phone.wait_for(lambda c: len(c.camera) == 2 and dict(c.camera), 10.0, "reframe")
        assert not np.allclose(turned["position"], pos)
        # The user orbits: from now on the camera is theirs, even if the canvas changes again.
        (cid,) = [c for c, h in app.server.get_clients().items() if h.camera.image_width == 844]
        seen = app.framer.handled[cid]
        phone.send_camera((2.0, -3.0, 2.0), (0.6, 0.0, 0.4), image_size=(844, 390))
        phone.send_camera((2.0, -3.0, 2.0), (0.6, 0.0, 0.4), image_size=(390, 844))
        _wait(lambda: app.framer.handled[cid] >= seen + 2, 10.0, "both reports handled")
        assert not app.framer.framed(cid)
        assert np.allclose(app.server.get_clients()[cid].camera.position, (2.0, -3.0, 2.0))
    finally:
        phone.close()


def test_second_browser_sees_the_same_robot_and_disconnects_harmlessly(app, client):
    from dualarm_qp.web.client import ViserClient

    _fresh(app, client)
    other = ViserClient(app.url)
    try:
        other.uuid("Hold (E-stop)")
        assert set(el["label"] for el in other.gui.values()) == set(
            el["label"] for el in client.gui.values()
        )
        other.click("Hold (E-stop)")  # a command from one browser...
        client.wait_text("HOLD: zero velocity")  # ...shows in the other
    finally:
        other.close()
    tick = _state(app).f.tick[()]
    # The controller did not notice the goodbye: it goes on ticking (waited for, not timed).
    _wait(lambda: _state(app).f.tick[()] > tick + 100, 10.0, "100 more ticks")
    assert app.proc.alive
    client.click("Release hold")
    _wait(lambda: _state(app).f.hold[()] == 0, 5.0, "release")


def test_killed_control_process_is_reported_and_restartable(app, client, monkeypatch):
    _fresh(app, client)
    refreshes = []  # (time, says it stopped) of each status refresh of the panel
    status_text = app.panel.status_text

    def recorded(m, now):
        text = status_text(m, now)
        refreshes.append((now, "Control process stopped" in text))
        return text

    monkeypatch.setattr(app.panel, "status_text", recorded)
    t_kill = time.monotonic()
    os.kill(app.proc.process.pid, signal.SIGKILL)
    _wait(lambda: not app.proc.alive, 10.0, "the process to be gone")
    t_dead = time.monotonic()
    client.wait_text("Control process stopped", timeout=10.0)
    # A status refresh (every 0.2 s) begun after the kill said so, and every one begun once
    # this test saw the process gone says so: counted in refreshes, not timed. (The panel may
    # see the death before this test's poll does: then the saying refresh precedes t_dead.)
    since_kill = [(now, said) for now, said in refreshes if now >= t_kill]
    assert any(said for _, said in since_kill), refreshes[-5:]
    assert all(said for now, said in since_kill if now > t_dead), refreshes[-5:]
    with urllib.request.urlopen(app.url, timeout=5) as r:  # the viewer still serves
        assert r.status == 200
    dead_pid = app.proc.process.pid
    client.click("Restart controller")
    _wait(lambda: app.proc.process is not None and app.proc.process.pid != dead_pid, 10.0,
          "a new control process")  # fmt: skip
    assert app.wait_ready(60)
    tick = _state(app).f.tick[()]
    _wait(lambda: _state(app).f.tick[()] > tick + 100, 10.0, "ticks after the restart")
    client.wait_text("**Tick**", timeout=10.0)


def test_record_button_and_a_device_in_the_running_app(app, client):
    """The app end to end: the Record button records a session while a device process drives
    the relative target over the app's input stream; the panel shows the device as the owner
    and the recording; the session replays bit for bit on the kinematic plant."""
    import re

    from dualarm_qp.sessions.reader import load_session
    from dualarm_qp.sessions.replay import replay
    from dualarm_qp.teleop.input_client import InputClient

    _fresh(app, client)
    io = _wait(lambda: _state(app).text("io_text"), 10.0, "the input stream's panel line")
    port = int(re.search(r"tcp://127\.0\.0\.1:(\d+)", io).group(1))
    client.click("Record / stop")
    _wait(lambda: _state(app).f.recording[()] == 1, 10.0, "recording")
    with InputClient(port=port, device="e2e-device") as c:
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            c.twist("relative", [0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
            time.sleep(0.01)
        _wait(lambda: "relative: e2e-device" in _state(app).text("io_text"), 5.0, "ownership")
        client.wait_text("Recording")
        c.twist("relative", [0.0] * 6, clutch=False)
    client.click("Record / stop")
    _wait(lambda: _state(app).f.recording[()] == 0, 10.0, "the recording to stop")
    notice = _wait(lambda: "recording stopped" in _state(app).text("notice")
                   and _state(app).text("notice"), 5.0, "the stop notice")  # fmt: skip
    path = notice.split(": ", 1)[1].rsplit(", ", 1)[0]
    session = load_session(path)
    assert session.meta["source"] == "web" and len(session.inputs) > 50
    result = replay(session)
    assert result.max_dv <= 1e-9, result.report()
