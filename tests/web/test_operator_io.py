"""The viewer's control loop with a device stream and session recording (web/operator_io.py).

Loop level (the control loop stepped by hand, no browser): a real ZeroMQ device engages the
relative target without a jump and drives it, the panel says who has it and the latency per
stage, a gizmo drag takes the target back, the device re-engages without a jump; a session
recorded through the Record command replays bit for bit on the kinematic plant; a reset stops
the recording with a notice.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.replay import replay
from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.urdf import robot_data_dir
from dualarm_qp.web.control_loop import ControlLoop
from dualarm_qp.web.control_process import ControlProcess
from dualarm_qp.web.shared_state import pose_from7, pose_to7


def _ticks(lp, n):
    for _ in range(n):
        lp.safe_tick()


def _loop(tmp_path, **io):
    proc = ControlProcess("dual_ur5_omni", rate=1000.0)
    io = {"input_host": "127.0.0.1", "input_port": 0, "record": str(tmp_path), **io}
    lp = ControlLoop("dual_ur5_omni", 1000.0, proc.state, proc.cmd, [], io=io)
    return lp, proc


def _connect(lp, device: str) -> InputClient:
    """A client whose messages the loop's server hears: probes (disengaged) until one lands."""
    c = InputClient(port=lp.inputs.server.port, device=device)
    end = time.monotonic() + 20
    while time.monotonic() < end:
        c.twist("relative", [0.0] * 6, clutch=False)
        time.sleep(0.02)
        _ticks(lp, 1)
        if lp.inputs.server.accepted:
            return c
    c.close()
    raise AssertionError("the device never reached the loop's stream")


def _b_tool(lp) -> np.ndarray:
    return lp.system.tool_pose(lp.q).translation.copy()


def _send_ticks(lp, c, n, pose, **kw):
    """n ticks, the device sending ``pose`` (a device-frame pose) before each (real time)."""
    for _ in range(n):
        c.pose("relative", pose, **kw)
        time.sleep(0.0005)
        _ticks(lp, 1)


def test_a_device_engages_without_a_jump_drives_the_target_and_yields_to_the_gizmo(tmp_path):
    lp, proc = _loop(tmp_path)
    try:
        _ticks(lp, 200)  # settled at the start pose
        c = _connect(lp, "hand")
        far = [0.4, -0.2, 0.9, 0.3, 0.1, 0.2, 0.927]  # the device far from the target's pose
        far[3:] = list(np.array(far[3:]) / np.linalg.norm(far[3:]))
        before = _b_tool(lp)
        goal0 = pin.SE3(lp.ctrl.relative_task.target.goal)
        _send_ticks(lp, c, 100, far)  # engaged, held still: anchored, nothing moves
        assert lp.inputs.owner("relative") == "hand"
        assert np.linalg.norm(_b_tool(lp) - before) < 1e-6
        goal = lp.ctrl.relative_task.target.goal
        assert np.linalg.norm(goal.translation - goal0.translation) < 1e-9
        moved = list(far)
        moved[0] += 0.02  # 2 cm along the device's x: the goal follows by 2 cm
        _send_ticks(lp, c, 600, moved)
        goal = lp.ctrl.relative_task.target.goal
        assert abs(np.linalg.norm(goal.translation - goal0.translation) - 0.02) < 1e-6
        assert np.linalg.norm(_b_tool(lp) - before) > 0.015  # the robot followed
        _ticks(lp, 50)  # the panel text is refreshed every 50 ticks
        io = proc.read().text("io_text")
        assert "relative: hand" in io and "Input latency" in io and "recv→tick" in io
        # The gizmo's drag takes the target back; the device's messages then move nothing.
        proc.set_drag("rel", True, alive=time.monotonic())
        m = proc.read()
        proc.set_relative_goal(m.f.rel_goal.copy())
        _ticks(lp, 2)
        assert lp.inputs.owner("relative") == "gizmo"
        held = pin.SE3(lp.ctrl.relative_task.target.goal)
        moved2 = list(moved)
        moved2[1] += 0.05
        _send_ticks(lp, c, 100, moved2)  # still "engaged" on the device: not the owner now
        assert (
            np.linalg.norm(lp.ctrl.relative_task.target.goal.translation - held.translation) < 1e-9
        )
        proc.set_drag("rel", False)
        # Re-clutch: release, move the device, engage again: no jump.
        _send_ticks(lp, c, 20, moved2, clutch=False)
        _ticks(lp, 1500)  # the robot settles on the goal (it still converges after the move)
        before = _b_tool(lp)
        moved3 = list(moved2)
        moved3[2] += 0.1
        _send_ticks(lp, c, 100, moved3)
        assert lp.inputs.owner("relative") == "hand"
        assert (
            np.linalg.norm(lp.ctrl.relative_task.target.goal.translation - held.translation) < 1e-9
        )
        assert np.linalg.norm(_b_tool(lp) - before) < 1e-6
        c.close()
    finally:
        lp.close_io()
        proc.close()


def test_a_recorded_viewer_session_replays_bit_for_bit(tmp_path):
    lp, proc = _loop(tmp_path)
    try:
        _ticks(lp, 50)
        proc.toggle_recording()  # the Record button
        _ticks(lp, 1)
        assert lp.session.active
        path = lp.session.path
        c = _connect(lp, "hand")
        pose = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]
        _send_ticks(lp, c, 50, pose)
        for _ in range(300):  # the device draws a line, the gizmo then drags A's target
            pose[1] += 1e-4
            c.pose("relative", pose)
            time.sleep(0.0003)
            _ticks(lp, 1)
        ref = pose_from7(proc.read().f.ref_goal.copy())
        proc.set_drag("ref", True, alive=time.monotonic())
        for _ in range(20):
            ref = ref * pin.SE3(np.eye(3), np.array([0.002, 0.0, 0.0]))
            proc.set_reference_goal(pose_to7(ref))
            _ticks(lp, 25)
        proc.set_drag("ref", False)
        proc.update_settings(rel_gain=12.0)  # an option change mid-session
        proc.set_spin(0.5)
        _ticks(lp, 300)
        proc.hold(True)
        _ticks(lp, 50)
        proc.hold(False)
        _ticks(lp, 100)
        proc.toggle_recording()  # stop
        _ticks(lp, 1)
        assert not lp.session.active
        assert "recording stopped" in proc.read().text("notice")
        c.close()
    finally:
        lp.close_io()
        proc.close()
    session = load_session(path)
    assert session.closed and session.meta["source"] == "web"
    assert len(session.t) > 1000 and len(session.inputs) >= 300
    assert np.abs(session.v).max() > 1e-3
    result = replay(session)
    assert result.max_dv <= 1e-9, result.report()


def test_a_reset_ends_the_recording_and_says_why(tmp_path):
    lp, proc = _loop(tmp_path, record_at_start=True)
    try:
        _ticks(lp, 20)
        assert lp.session.active
        proc.reset()
        _ticks(lp, 2)
        assert not lp.session.active
        assert "reset to the start pose" in proc.read().text("notice")
    finally:
        lp.close_io()
        proc.close()


def test_no_device_stream_on_a_busy_port_is_a_warning_not_a_dead_viewer(tmp_path):
    zmq = pytest.importorskip("zmq")
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    try:
        lp, proc = _loop(tmp_path, input_port=port)
        try:
            assert lp.inputs is None
            _ticks(lp, 5)
            assert "no device stream" in proc.read().text("notice")
        finally:
            lp.close_io()
            proc.close()
    finally:
        sock.close(0)


def test_a_device_keeps_its_target_across_a_rebuild(tmp_path):
    """A new solver rebuilds the controller: the device that has the relative target keeps it,
    and its goal goes on from where it was (no re-engage, no jump)."""
    lp, proc = _loop(tmp_path)
    try:
        _ticks(lp, 100)
        c = _connect(lp, "hand")
        pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        _send_ticks(lp, c, 50, pose)
        pose[0] += 0.01
        _send_ticks(lp, c, 400, pose)
        goal = pin.SE3(lp.ctrl.relative_task.target.goal)
        proc.update_settings(solver="proxsuite", max_lin_speed=0.3)
        _ticks(lp, 2)
        assert lp.settings.solver == "proxsuite"
        assert lp.inputs.owner("relative") == "hand"
        assert lp.inputs.arbiter.speed_limits["relative"][0] == 0.3
        _send_ticks(lp, c, 50, pose)  # the device held still: the goal stays where it was
        now = lp.ctrl.relative_task.target.goal
        assert np.linalg.norm(now.translation - goal.translation) < 1e-9
        pose[1] += 0.01
        _send_ticks(lp, c, 400, pose)  # and it still drives it
        now = lp.ctrl.relative_task.target.goal
        assert abs(np.linalg.norm(now.translation - goal.translation) - 0.01) < 1e-6
        c.close()
    finally:
        lp.close_io()
        proc.close()


def test_a_stream_gripper_for_an_arm_without_one_is_left_out_and_counted(tmp_path):
    """panda_ur5_omni: B (the relative target's arm) has no gripper; a device's gripper for it
    is left out of the message and counted, as in ``dualarm-qp teleop``, never a refused call."""
    if robot_data_dir() is None:
        pytest.skip("panda_ur5_omni needs example-robot-data: pip install 'dualarm-qp[robots]'")
    proc = ControlProcess("panda_ur5_omni", rate=1000.0)
    io = {"input_host": "127.0.0.1", "input_port": 0, "record": None}
    lp = ControlLoop("panda_ur5_omni", 1000.0, proc.state, proc.cmd, [], io=io)
    try:
        _ticks(lp, 50)
        c = _connect(lp, "hand")
        pose = [0.4, -0.2, 0.9, 0.0, 0.0, 0.0, 1.0]
        for _ in range(20):
            c.pose("relative", pose, gripper=1.0)
            time.sleep(0.0005)
            _ticks(lp, 1)
        assert lp.inputs.owner("relative") == "hand"
        assert lp.inputs.server.ignored_grippers >= 1
        assert lp.inputs.arbiter.errors == 0
        c.close()
    finally:
        lp.close_io()
        proc.close()
