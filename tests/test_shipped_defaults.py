"""The shipped configuration, end to end: the viewer and ``teleop`` with their defaults.

tests/conftest.py sets ``DUALARM_TICK_BUDGET=none`` for the whole suite (tests check answers,
and this machine slows ticks for reasons that are not the controller's), every child process
inherits it, and the web fixtures run at priority "high". These tests take it out of the
environment the child starts with, so the control loop runs with the shipped tick budget
("auto") at the shipped priority ("realtime": SCHED_FIFO where permitted, else nice -10), and
drive it through its real inputs. They assert correctness and count the safe stops they saw,
without asserting there were none: on a loaded machine a tick may run out of budget, and a
safe stop is then the right answer (the count is printed and kept as a test property).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.transport import protocol as proto

sys.path.insert(0, str(Path(__file__).parent))
from waiting import wait_for as _wait

ROOT = Path(__file__).resolve().parents[1]
REL = "/ee_a/relative_target"  # the relative gizmo (as tests/web/test_app.py)


def test_viewer_with_the_shipped_budget_and_priority(monkeypatch, record_property):
    """The viewer's defaults (1 kHz, priority "realtime", the tick budget "auto"): a dragged
    relative gizmo is tracked to 1 mm; every safe stop is counted and shown as one."""
    from dualarm_qp.web.app import WebApp
    from dualarm_qp.web.client import ViserClient
    from dualarm_qp.web.shared_state import STATUS_CODES, pose_from7, pose_to7

    monkeypatch.delenv("DUALARM_TICK_BUDGET", raising=False)
    app = WebApp(system="dual_ur5_omni", host="127.0.0.1", port=0, verbose=False)
    assert app.priority == "realtime"  # the shipped default, not the fixtures' "high"
    app.start()
    client = None
    try:
        assert app.wait_ready(60), app.proc.read().text("error")
        client = ViserClient(app.url)
        client.uuid("Reset")
        m = app.proc.read()
        sched, failures0, tick0 = m.text("sched"), int(m.f.failures[()]), int(m.f.tick[()])
        _wait(lambda: app.proc.read().f.rel_goal_version[()] > 0, 10.0, "targets latched")
        start = pose_from7(app.proc.read().f.rel_goal.copy())
        final = start * pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.2])), np.array([0.05, 0.0, -0.03]))
        poses = []
        for k in range(1, 21):  # a 1 s drag at 20 Hz, as the browser sends it
            x = pose_to7(pin.SE3.Interpolate(start, final, k / 20))
            poses.append((x[:3], x[3:]))
        client.drag(REL, poses, rate_hz=20.0)
        want = pose_to7(final)
        _wait(lambda: np.allclose(app.proc.read().f.rel_goal[:3], want[:3], atol=1e-6), 10.0,
              "the dragged goal")  # fmt: skip

        def converged():
            T = pose_from7(app.proc.read().f.rel_pose.copy())
            dp = np.linalg.norm(T.translation - final.translation)
            dr = np.linalg.norm(pin.log3(T.rotation.T @ final.rotation))
            return dp < 1e-3 and dr < math.radians(0.5)

        _wait(converged, 30.0, "the measured relative pose to converge to the dragged goal")
        m = app.proc.read()
        stops = int(m.f.failures[()]) - failures0
        status = STATUS_CODES[m.value("status")]
        record_property("safe_stops", stops)
        record_property("sched", sched)
        print(f"viewer, shipped defaults ({sched}): {stops} safe stop(s), {m.f.tick[()]} ticks")
        assert app.proc.alive and m.f.tick[()] > tick0
        # A safe stop is never reported as ok: the status after convergence is a tracking one,
        # and any stop on the way was counted as a failure.
        assert status in ("ok", "task_unmet"), (status, m.text("message"))
    finally:
        if client is not None:
            client.close()
        app.stop()


@contextlib.contextmanager
def _teleop(*args: str):
    env = dict(os.environ)
    env.pop("DUALARM_TICK_BUDGET", None)  # the shipped budget
    env.pop(proto.TOKEN_ENV, None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "dualarm_qp", "teleop", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        yield proc, lines
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=20)


def test_teleop_with_the_shipped_defaults(record_property):
    """``dualarm-qp teleop`` with its defaults (the preset's bases, 1 kHz, the tick budget
    "auto"): a device's relative twist moves B's tool by what it asked; stopped by SIGINT once
    the device is done (not by a fixed duration that races it); safe stops counted."""
    with _teleop("--input-port", "0") as (p, lines):
        first = lines.get(timeout=120)
        assert first.startswith("teleop: "), first
        port = int(first.split("input on ")[1].split()[0].rsplit(":", 1)[1])
        with InputClient(port=port, device="shipped-test") as c:
            sent = 0
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                c.twist("relative", [0.02, 0, 0, 0, 0, 0])
                sent += 1
                time.sleep(0.01)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=60) == 0, p.stderr.read()
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(lines.get(timeout=5))
    summary = json.loads(next(x for x in out if x.startswith("summary: "))[len("summary: ") :])
    ctl = summary["controller"]
    record_property("safe_stops", ctl["failures"])
    print(f"teleop, shipped defaults: {ctl['failures']} safe stop(s), {summary['ticks']} ticks")
    assert summary["inputs"]["accepted"] > 0.5 * sent, (summary["inputs"], sent)
    assert summary["targets"]["relative"]["owner"] == "shipped-test"
    assert ctl["step_errors"] == 0 and summary["plant_fault"] is None
    # Twist mode moves the goal by twist * dt per tick, so the motion asked for is counted in
    # ticks, not seconds: on this loaded machine the 1 kHz loop ran 351-550 ticks in 2 s
    # (most of them late), asking 7-11 mm at 2 cm/s. B's tool gets most of it (measured 94%):
    # the tracking lag and the safe stops (a tick at zero velocity each) cost some, a
    # controller that ignored the device all of it, and none may move it further.
    asked = 0.02 * summary["ticks"] / summary["rate_hz"]
    moved = summary["moved"]["B_tool_m"]
    assert 0.5 * asked < moved < 1.05 * asked, (moved, asked, summary)
