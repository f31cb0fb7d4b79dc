"""The browser teleoperation viewer (dualarm_qp.web).

Two groups:

- in-process tests of the pieces (seqlock, interpolation, base task) with no server and no
  second process: fast (the control loop's own are in tests/web/test_control_loop.py, the
  control process's in tests/web/test_control_process.py);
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


# -- the CLI (before the shared app starts, for CPU) ---------------------------------------------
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
