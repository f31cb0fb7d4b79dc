"""The headless teleop loop: the recorder contract, failures it survives, and ``dualarm-qp
teleop`` end to end in its own process. Every run has a duration or a bounded wait."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from dualarm_qp.control.controller import HOLD_TICKS
from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.teleop.loop import TeleopLoop
from dualarm_qp.teleop.options import TeleopOptions
from dualarm_qp.tools.teleop import remote_warning
from dualarm_qp.transport import protocol as proto

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[2]  # the repository (tests, docs), installed or not
CALLS = ("set_relative_target", "set_reference_target", "set_base_goal", "step", "stop", "hold")
CALLS += ("reset", "set_joint_velocity")


class Tape:
    """What a recording proxy of the controller looks like: every call logged and forwarded."""

    def __init__(self, ctrl, log: list):
        self._ctrl, self._log, self.inside = ctrl, log, False

    def __getattr__(self, name):
        attr = getattr(self._ctrl, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            self._log.append(name)
            self.inside = True
            try:
                return attr(*args, **kwargs)
            finally:
                self.inside = False

        return call


class FakeRecorder:
    def __init__(self, plant_check: bool = True):
        self.calls: list[str] = []
        self.direct: list[str] = []  # calls that reached the controller around the tape
        self.inputs: list[tuple[dict, float]] = []
        self.ticks: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self.events: list[tuple[str, dict]] = []
        self.closed = 0
        self.loop = None
        self.tape_obj = None

    def tape(self, ctrl):
        self.tape_obj = Tape(ctrl, self.calls)
        for name in CALLS:
            self._guard(ctrl, name)
        return self.tape_obj

    def _guard(self, ctrl, name):
        real = getattr(ctrl, name)

        def guarded(*args, **kwargs):
            if not self.tape_obj.inside:
                self.direct.append(name)
            return real(*args, **kwargs)

        setattr(ctrl, name, guarded)

    def input(self, msg: dict, received: float) -> None:
        assert isinstance(msg, dict) and msg["type"] == "input"
        self.inputs.append((msg, received))

    def tick(self, t, q, v, v_measured) -> None:
        if self.loop is not None:  # after plant.send(v): the plant holds that command
            assert np.array_equal(self.loop.plant.v, v)
        self.ticks.append((t, np.array(q), np.array(v), np.array(v_measured)))

    def event(self, kind: str, **fields) -> None:
        self.events.append((kind, fields))

    def close(self) -> None:
        self.closed += 1


def make_loop(**kw) -> TeleopLoop:
    kw.setdefault("base", "fixed")
    return TeleopLoop(input_port=0, status=lambda line: None, **kw)


def connected_client(loop: TeleopLoop, device: str = "test") -> InputClient:
    """A client whose messages the loop's server hears (probed; the probes drained)."""
    c = InputClient(port=loop.server.port, device=device)
    end = time.monotonic() + 20
    while time.monotonic() < end:
        c.twist("relative", [0.0] * 6, clutch=False)
        time.sleep(0.02)
        if loop.server.poll():
            time.sleep(0.05)
            loop.server.poll()
            return c
    c.close()
    raise AssertionError("never connected")


def wait_messages(loop: TeleopLoop, n: int) -> list:
    out: list = []
    end = time.monotonic() + 20
    while len(out) < n and time.monotonic() < end:
        out += loop.server.poll()
        time.sleep(0.002)
    assert len(out) >= n
    return out


# -- the recorder contract -----------------------------------------------------------------------
def test_recorder_sees_every_call_input_tick_and_closes():
    rec = FakeRecorder()
    loop = make_loop(recorder=rec)
    rec.loop = loop
    assert loop.ctrl is rec.tape_obj  # the taped controller is the one the loop uses
    with connected_client(loop) as c:
        c.twist("relative", [0.01, 0, 0, 0, 0, 0])
        c.twist("reference", [0, 0, 0.01, 0, 0, 0])
        msgs = wait_messages(loop, 2)
        loop.step(messages=msgs)
        for _ in range(20):
            loop.step(messages=[])
        c.twist("relative", [0.01, 0, 0, 0, 0, 0], deadman=False)
        loop.step(messages=wait_messages(loop, 1))
    loop.plant.fault = "a test fault"  # a plant fault: the loop commands the safe stop
    loop.step(messages=[])
    loop.plant.fault = None
    loop.set_options(TeleopOptions(rel_gain=15.0))
    loop.close()
    loop.close()  # twice: harmless
    assert rec.direct == []
    assert {"set_relative_target", "set_reference_target", "step", "stop"} <= set(rec.calls)
    assert rec.calls.count("step") == 22 and rec.calls.count("stop") == 1
    # One input() per accepted message, with the decoded map; on the loop's clock, before the
    # tick that used it.
    assert [m["target"] for m, _ in rec.inputs] == ["relative", "reference", "relative"]
    assert rec.inputs[0][1] <= rec.ticks[0][0]
    assert len(rec.ticks) == loop.ticks == 23
    ts = [t for t, *_ in rec.ticks]
    assert ts == sorted(ts)
    assert any(np.any(v != 0) for _, _, v, _ in rec.ticks)
    assert ("options", TeleopOptions(rel_gain=15.0).to_dict()) in rec.events
    assert loop.controller.relative_task.gain == 15.0
    assert rec.closed == 1


def test_options_needing_a_new_controller_are_refused():
    loop = make_loop()
    try:
        with pytest.raises(DualArmError, match="argument 'options'.*restart"):
            loop.set_options(TeleopOptions(hierarchy="strict"))
    finally:
        loop.close()


def test_latency_events_once_a_second_and_close_in_real_time():
    rec = FakeRecorder()
    loop = make_loop(recorder=rec)
    lines: list[str] = []
    loop.status_out = lines.append
    c = connected_client(loop)
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            c.twist("relative", [0.01, 0, 0, 0, 0, 0])
            time.sleep(0.01)

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    accepted0 = loop.server.accepted  # the probes
    try:
        summary = loop.run(duration=2.5)
    finally:
        stop.set()
        th.join(timeout=5)
        c.close()
    kinds = [k for k, _ in rec.events]
    assert kinds.count("latency") == len(lines) and 1 <= len(lines) <= 2  # at 1 s and 2 s
    lat = dict(rec.events[-1][1])
    assert set(lat) == {"transport", "wait", "tick", "total", "dropped"}
    assert lat["wait"]["n"] > 10 and lat["wait"]["p99_ms"] >= lat["wait"]["p50_ms"] >= 0
    assert rec.closed == 1
    assert summary["inputs"]["accepted"] - accepted0 == len(rec.inputs) > 10
    assert summary["targets"]["relative"]["owner"] == "test"
    assert summary["ticks"] == len(rec.ticks) > 100
    assert "relative: test following twist" in lines[-1] and " ms | " in lines[-1]
    assert len(lines[-1]) <= 100, lines[-1]
    # Stopped on exit: the last command to the plant is zero velocity.
    assert np.all(loop.plant.v == 0) and summary["moved"]["B_tool_m"] > 1e-3


class FailingPlant:
    """Wraps a plant; its send raises from the ``fail_at``-th call on."""

    def __init__(self, plant, fail_at: int):
        self.plant, self.fail_at, self.sends = plant, fail_at, []

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def send(self, v):
        self.sends.append(np.array(v))
        if len(self.sends) >= self.fail_at:
            raise RuntimeError("the robot's link broke")
        self.plant.send(v)


def test_recorder_closed_and_plant_stopped_when_an_error_ends_the_loop():
    rec = FakeRecorder()
    loop = make_loop(recorder=rec)
    loop.plant = FailingPlant(loop.plant, fail_at=5)
    with pytest.raises(RuntimeError, match="link broke"):
        loop.run(duration=5.0)
    assert rec.closed == 1
    assert len(loop.plant.sends) >= 6 and np.all(loop.plant.sends[-1] == 0)  # zero on exit


def test_solver_failures_never_end_the_loop():
    loop = make_loop()
    loop.controller.tick_budget = 1e-12  # every solve out of time: holds, then safe stops
    summary = loop.run(duration=0.3)
    assert summary["ticks"] > 10 + HOLD_TICKS
    assert loop.controller.last.deadline_holds == HOLD_TICKS
    assert summary["controller"]["failures"] >= summary["ticks"] - 1 - HOLD_TICKS
    assert summary["controller"]["status"] == "solver_timeout"


class NanPlant:
    def __init__(self, plant):
        self.plant = plant
        self.reads = 0

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def read(self):
        q, v, t = self.plant.read()
        self.reads += 1
        if self.reads % 2:
            q = q.copy()
            q[0] = np.nan
        return q, v, t


def test_a_step_the_controller_refuses_is_a_zero_command():
    loop = make_loop()
    loop.plant = NanPlant(loop.plant)
    try:
        for _ in range(6):
            loop.step(messages=[])
        assert loop.step_errors == 3 and "non-finite" in loop.last_error
        assert np.all(loop.v == 0)
    finally:
        loop.close()


# -- record_dir -----------------------------------------------------------------------------------
def test_record_dir_needs_the_recording_module(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "dualarm_qp.sessions.recorder", None)  # as if it were missing
    with pytest.raises(DualArmError, match="argument 'record_dir'.*dualarm_qp.sessions.recorder"):
        make_loop(record_dir=tmp_path)


def test_record_dir_builds_a_session_recorder_with_the_meta(monkeypatch, tmp_path):
    made = {}

    class SessionRecorder(FakeRecorder):
        def __init__(self, path, meta):
            super().__init__()
            made.update(path=path, meta=meta, rec=self)

    module = types.ModuleType("dualarm_qp.sessions.recorder")
    module.SessionRecorder = SessionRecorder
    monkeypatch.setitem(sys.modules, "dualarm_qp.sessions.recorder", module)
    loop = make_loop(record_dir=tmp_path, plant_options={}, rate=500.0)
    try:
        assert loop.recorder is made["rec"] and loop.ctrl is made["rec"].tape_obj
        meta = made["meta"]
        assert made["path"] == tmp_path
        assert meta == {
            "preset": "dual_ur5_omni",
            "base": "fixed",
            "dt": 0.002,
            "controller": TeleopOptions().to_dict(),
            "plant": {"name": "kinematic", "options": {}},
            "q0": [float(x) for x in loop.system.neutral()],
            "source": "teleop",
        }
        json.dumps(meta)  # plain data
    finally:
        loop.close()
    assert made["rec"].closed == 1


def test_bad_arguments_name_themselves():
    with pytest.raises(DualArmError, match="argument 'rate'"):
        TeleopLoop(rate=0.5, input_port=0)
    with pytest.raises(DualArmError, match="'recorder' and 'record_dir'"):
        TeleopLoop(recorder=FakeRecorder(), record_dir="x", input_port=0)


def test_remote_warning():
    assert remote_warning("127.0.0.1", 5562) is None
    w = remote_warning("0.0.0.0", 5562)
    assert w.startswith("warning:") and "anyone who can reach" in w and "\n" not in w


# -- the command line, end to end --------------------------------------------------------------
def _status_lines(loop: TeleopLoop, times) -> list[tuple[float, str]]:
    """Tick the loop at the given (fake) times; the status lines printed, with their time."""
    out: list[tuple[float, str]] = []
    for t in times:
        loop.status_out = lambda line, t=t: out.append((t, line))
        loop.step(messages=[], now=t)
    return out


def test_status_rate_is_ticks_counted_when_the_loop_is_slow():
    """Ticks 1.4 s apart (0.7 ticks/s): the line says 1/s, never the 1000 Hz of a period."""
    loop = make_loop()
    try:
        times = [100.0, 100.001] + [100.001 + k / 0.7 for k in range(1, 6)]
        lines = _status_lines(loop, times)
        assert len(lines) >= 3
        for _, line in lines:
            assert " 1/s " in line, line
            assert "1000" not in line
    finally:
        loop.close()


def test_status_rate_at_440_ticks_per_second():
    loop = make_loop()
    try:
        lines = _status_lines(loop, [50.0 + k / 440 for k in range(2 * 440 + 2)])
        assert lines and all(" 440/s " in line or " 441/s " in line for _, line in lines), lines
    finally:
        loop.close()


def test_status_never_says_ok_after_a_safe_stop_in_its_window():
    """Solver timeouts for 1.5 s (fake clock, 100 ticks/s), then good ticks: the first
    HOLD_TICKS misses are bridged by the decaying last command (deadline_hold), the rest are
    safe stops; every line with a stop in its last second says STOP and counts it; ok only
    once a whole second has passed without one. The summary counts the same stops and holds."""
    loop = make_loop()
    try:
        dt = 0.01
        loop.controller.tick_budget = 1e-12  # every solve out of time: a safe stop
        bad = _status_lines(loop, [10.0 + k * dt for k in range(150)])
        holds = HOLD_TICKS  # the controller's bound on held ticks in a row
        last_bad = 10.0 + 149 * dt
        loop.controller.tick_budget = None
        good = _status_lines(loop, [last_bad + k * dt for k in range(1, 300)])
        assert bad and good
        for t, line in bad + good:
            assert len(line) <= 100, line
            verdict = line.rsplit(" | ", 1)[1]
            if t - last_bad < 1.0 - 1e-9:
                assert verdict.startswith("STOP solver_timeout"), line
                assert "ok" not in verdict
            else:
                assert verdict == f"ok (stops total {150 - holds})", line
        assert " 100/s " in bad[0][1]
        # The first line comes after tick 101 (t = 11.00); its window holds the last 100,
        # and the held ticks are the first `holds` of all 101 (t = 10.00 left the window).
        assert bad[0][1].rsplit(" | ", 1)[1] == (
            f"STOP solver_timeout {101 - holds} (total {101 - holds})"
        )
        summary = loop.summary()
        assert summary["controller"]["safe_stops"] == {"solver_timeout": 150 - holds}
        assert summary["controller"]["deadline_holds"] == holds
        assert summary["ticks"] == 449
    finally:
        loop.close()


def test_status_names_a_plant_fault_and_a_refused_step():
    loop = make_loop()
    try:
        loop.step(messages=[], now=1.0)
        loop.plant = NanPlant(loop.plant)  # q with NaN: the controller refuses the step
        for k in range(1, 5):
            loop.step(messages=[], now=1.0 + 0.01 * k)
        verdict = loop.status_line(now=1.05).rsplit(" | ", 1)[1]
        assert verdict == "STOP step_refused 2 (total 2)"  # every other read has a NaN
        assert loop.summary()["controller"]["safe_stops"] == {"step_refused": 2}
    finally:
        loop.close()


def test_status_line_shows_a_terminal_escape_in_a_device_id_and_never_sends_it():
    from dualarm_qp.teleop.arbiter import TargetStatus

    loop = make_loop()
    try:
        loop.step(messages=[], now=1.0)
        evil = TargetStatus("relative", "\x1b[2J\x1b]0;owned\x07pad", "following", "", "twist")
        loop.arbiter.status = lambda now=None: {"relative": evil}
        line = loop.status_line(now=1.0)
        assert "\x1b" not in line and "\x07" not in line
        assert "relative: \\x1b[2J\\x1b]0;owned\\x07pad following twist" in line
    finally:
        loop.close()


def _spawn(*args: str, env_extra: dict | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    env.update(env_extra or {})
    cmd = [sys.executable, "-m", "dualarm_qp", "teleop", *args]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )


@contextlib.contextmanager
def teleop_process(*args: str, **kw):
    proc = _spawn(*args, **kw)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        yield proc, lines
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=20)


def _ready_port(lines: queue.Queue) -> int:
    first = lines.get(timeout=120)
    assert first.startswith("teleop: "), first
    endpoint = first.split("input on ")[1].split()[0]
    return int(endpoint.rsplit(":", 1)[1])


def _rest(lines: queue.Queue) -> list[str]:
    out = []
    with contextlib.suppress(queue.Empty):
        while True:
            out.append(lines.get(timeout=5))
    return out


def test_teleop_cli_duration_headless_with_a_device(tmp_path):
    with teleop_process("--duration", "4", "--input-port", "0", "--base", "fixed") as (p, lines):
        port = _ready_port(lines)
        with InputClient(port=port, device="cli-test") as c:
            # Sends for as long as the run lasts, however late the client got going: the run's
            # end is the event, not a window that races it (bounded all the same).
            end = time.monotonic() + 60.0
            while p.poll() is None and time.monotonic() < end:
                c.twist("relative", [0.02, 0, 0, 0, 0, 0])
                time.sleep(0.01)
        assert p.wait(timeout=60) == 0, p.stderr.read()
        out = _rest(lines)
    status = [x for x in out if x.startswith("teleop ")]
    assert len(status) >= 3 and all(" | " in x for x in status)
    summary = json.loads(next(x for x in out if x.startswith("summary: "))[len("summary: ") :])
    assert summary["inputs"]["accepted"] > 50
    assert summary["targets"]["relative"]["owner"] == "cli-test"
    assert summary["moved"]["B_tool_m"] > 5e-3  # it moved the robot
    assert summary["latency"]["wait"]["n"] > 50


def test_teleop_cli_stops_on_sigint():
    with teleop_process("--input-port", "0", "--base", "fixed") as (p, lines):
        _ready_port(lines)
        time.sleep(1.5)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=60) == 0
        out = _rest(lines)
    assert any(x.startswith("summary: ") for x in out)


def test_teleop_cli_refuses_a_remote_host_without_a_token():
    with teleop_process("--input-host", "0.0.0.0", "--duration", "1") as (p, _):
        assert p.wait(timeout=60) == 2
        err = p.stderr.read()
    assert "--input-host" in err and "--token" in err and "not a loopback" in err


def test_teleop_cli_warns_off_loopback_only_once_bound(monkeypatch, capsys):
    """Off loopback the warning comes once the stream is bound; a bind that fails (here an
    address this machine does not have: nothing listens off loopback in the tests) is one
    error naming the flags, with no warning before it."""
    from dualarm_qp.tools import cli

    args = ["teleop", "--input-host", "192.0.2.1", "--token", "t", "--duration", "1"]
    code = cli.main([*args, "--base", "fixed"])
    err = capsys.readouterr().err
    assert code == 2
    assert "warning" not in err
    assert err.splitlines()[0].startswith(
        "dualarm-qp teleop: error: arguments '--input-host' and '--input-port': cannot bind "
        "192.0.2.1:5562"
    ), err


def test_teleop_cli_with_the_keyboard_on_a_pty():
    import pty
    import termios

    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    cmd = [sys.executable, "-m", "dualarm_qp", "teleop", "--keyboard", "--base", "fixed"]
    cmd += ["--input-port", "0", "--duration", "60"]
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env, cwd=ROOT)
    out = bytearray()
    lock = threading.Lock()

    def drain():
        with contextlib.suppress(OSError):
            while True:
                data = os.read(master, 4096)
                if not data:
                    return
                with lock:
                    out.extend(data)

    def seen(text: bytes) -> bool:
        with lock:
            return text in out

    threading.Thread(target=drain, daemon=True).start()
    try:
        end = time.monotonic() + 120
        while not seen(b"teleop 1.0 s") and time.monotonic() < end:  # running
            time.sleep(0.05)
        os.write(master, b"c")
        end = time.monotonic() + 30
        while not seen(b"relative: keyboard following") and time.monotonic() < end:
            os.write(master, b"w")  # a held key's auto-repeat
            time.sleep(0.03)
        for _ in range(30):
            os.write(master, b"w")
            time.sleep(0.03)
        os.write(master, b"q")  # quits the keyboard, and with it the loop
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    time.sleep(0.2)
    after = termios.tcgetattr(slave)
    os.close(slave)
    os.close(master)
    text = out.decode(errors="replace")
    assert "relative: keyboard following twist" in text
    summary = json.loads(text.split("summary: ", 1)[1].splitlines()[0])
    assert summary["targets"]["relative"]["owner"] == "keyboard"
    assert summary["moved"]["B_tool_m"] > 1e-3 and summary["seconds"] < 60
    assert after[3] == before[3]  # the terminal restored


def test_teleop_cli_records_a_session_that_replays_bit_for_bit(tmp_path):
    """`dualarm-qp teleop --record DIR` with a device process: the session holds the inputs,
    and replaying it on the kinematic plant with the same options gives the same v."""
    from dualarm_qp.sessions.export_scenario import export_scenario
    from dualarm_qp.sessions.reader import load_session
    from dualarm_qp.sessions.replay import replay

    out = tmp_path / "session"
    args = ("--duration", "3", "--input-port", "0", "--base", "omni", "--record", str(out))
    with teleop_process(*args) as (p, lines):
        port = _ready_port(lines)
        with InputClient(port=port, device="rec-test") as c:
            end = time.monotonic() + 2.0
            k = 0
            while time.monotonic() < end:
                c.twist("relative", [0.03, 0, 0, 0, 0, 0.2])
                if k % 5 == 0:
                    c.twist("reference", [0, 0.05, 0, 0, 0, 0])
                k += 1
                time.sleep(0.01)
        assert p.wait(timeout=60) == 0, p.stderr.read()
        said = _rest(lines)
    summary = json.loads(next(x for x in said if x.startswith("summary: "))[9:])
    # Where the session went, said at the start and again after the summary.
    assert f"teleop: recording into {out}" in [x.strip() for x in said], said
    assert said[-1].strip() == f"teleop: session recorded in {out}", said[-2:]
    session = load_session(out)
    # Every tick the loop ran is in the session (how many there were in 3 s depends on the
    # machine: 642 of 3000 in one run on this shared 2-core machine).
    assert session.closed and len(session.t) == summary["ticks"] > 100
    assert {m["target"] for m in (i.msg for i in session.inputs)} == {"relative", "reference"}
    result = replay(session)
    assert result.max_dv <= 1e-9, result.report()
    # The device moved the target as it asked: twist mode moves it by twist * dt per tick, so
    # over the ticks that had relative input, 3 cm/s (and 0.2 rad/s) of them, and after the
    # last message until the 0.2 s stale hold (at most 200 ticks: 6 mm); measured 59.7 mm
    # against 53.6 + 6. The commanded v was not all zero.
    ticks = [i.tick for i in session.inputs if i.msg["target"] == "relative"]
    asked = 0.03 * session.dt * (max(ticks) - min(ticks))
    moved = np.linalg.norm(session.relative_target[-1, :3, 3] - session.relative_target[0, :3, 3])
    assert 0.5 * asked < moved < asked + 0.03 * 0.2 + 1e-3, (moved, asked)
    assert np.abs(session.v).max() > 1e-3
    # The export reproduces the recorded targets at every tick, as a scenario of the same length.
    export = export_scenario(session, tmp_path / "demo.toml")
    assert set(export.deviation) == {"relative", "reference"}
    assert all(dp <= 1e-4 + 1e-12 and dr <= 1e-4 + 1e-12 for dp, dr in export.deviation.values())
    from dualarm_qp.tools.scenario import load_scenario

    assert load_scenario(export.path).ticks == session.ticks


def test_a_busy_input_port_names_the_usual_holder():
    from dualarm_qp.teleop.input_server import InputServer

    with InputServer(port=0) as first:
        port = int(first.endpoint.rsplit(":", 1)[1])
        with pytest.raises(DualArmError, match=r"cannot bind .*'dualarm-qp web'.*port 0"):
            InputServer(port=port)
