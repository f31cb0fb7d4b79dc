"""Hostile input-stream messages, each class from a real separate process (tests/hostile_sender.py)
on 127.0.0.1, into the real headless teleop loop running in real time: nothing moves, the loop
keeps ticking, and the right drop counter rises (docs/reliability.md, docs/devices.md).

Every loop here runs for a bounded time and stops by itself; every sender exits after 120 s
whatever happens.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from dualarm_qp.teleop.loop import TeleopLoop
from dualarm_qp.transport import protocol as proto

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[2]
SENDER = Path(__file__).resolve().parents[1].joinpath("hostile_sender.py")
TOKEN = "hostile-test-token"
RATE = 500.0  # Hz: real time, on a shared machine
FAR = [3.3, -2.0, 1.5, 0.5, 0.5, 0.5, 0.5]  # a device pose far from any target's
# s: a tick gap above this is a stall. The flood once froze the loop for 57 s; a machine shared
# by many processes (load 19 on 2 cores) shows gaps of 0.4 s with no input at all, so this is
# a bound against a stall, not a timing goal (benchmarks/input_flood.py measures the gaps).
STALL = 2.0


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    return env


class Sender:
    """``tests/hostile_sender.py`` in its own process; calling it runs one command."""

    def __init__(self, port: int, token: str | None = TOKEN):
        cmd = [sys.executable, str(SENDER), str(port), *([token] if token else [])]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env(), cwd=ROOT
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(
            target=lambda: [self.lines.put(x) for x in self.proc.stdout], daemon=True
        ).start()

    def __call__(self, **cmd):
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        line = self.lines.get(timeout=60)
        assert line.startswith("ok "), line
        return json.loads(line[3:])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


class Probe:
    """A recorder (the loop's duck-typed interface) that watches every tick: the largest
    motion of q from the first tick's, the largest gap between ticks, the inputs recorded."""

    def __init__(self):
        self.q0 = None
        self.moved = 0.0
        self.ticks = 0
        self.last_t = None
        self.worst_gap = 0.0
        self.inputs: list[dict] = []

    def tape(self, ctrl):
        return ctrl

    def input(self, msg: dict, received: float) -> None:
        self.inputs.append(msg)

    def tick(self, t, q, v, vm) -> None:
        if self.q0 is None:
            self.q0 = np.array(q, dtype=float)
        self.moved = max(self.moved, float(np.abs(q - self.q0).max()))
        if self.last_t is not None:
            self.worst_gap = max(self.worst_gap, t - self.last_t)
        self.last_t = t
        self.ticks += 1

    def event(self, kind: str, **fields) -> None:
        pass

    def close(self) -> None:
        pass


class Running:
    """The real loop (``TeleopLoop.run``) in a thread for at most ``seconds``; :meth:`stop`
    ends it early. Its signals stay the main thread's (run() installs none off it)."""

    def __init__(self, seconds: float = 60.0, **kw):
        kw.setdefault("base", "fixed")
        kw.setdefault("token", TOKEN)
        self.probe = kw.pop("recorder", None) or Probe()
        self.loop = TeleopLoop(
            rate=RATE, input_port=0, status=lambda line: self.lines.append(line),
            recorder=self.probe, **kw,
        )  # fmt: skip
        self.lines: list[str] = []
        self.summary = None
        self.error = None
        self.thread = threading.Thread(target=self._run, args=(seconds,), daemon=True)
        self.thread.start()

    def _run(self, seconds):
        try:
            self.summary = self.loop.run(seconds)
        except BaseException as exc:  # reported by stop()
            self.error = exc

    @property
    def server(self):
        return self.loop.server

    def handled(self) -> int:
        return self.server.accepted + sum(self.server.dropped.values())

    def stop(self) -> dict:
        self.loop.stop()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive(), "the loop did not stop"
        assert self.error is None, self.error
        return self.summary


def wait_for(cond, timeout: float = 20.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def connect(send: Sender, run: Running) -> None:
    """Honest released probes until the loop hears the process (a PUB drops what it sends
    before ZeroMQ has connected)."""
    end = time.monotonic() + 20
    while time.monotonic() < end:
        send(op="honest", device="probe", target="relative", values=FAR, clutch=False)
        time.sleep(0.05)
        if run.server.accepted:
            time.sleep(0.1)
            return
    raise AssertionError("the sender never reached the loop")


@contextlib.contextmanager
def hostile(**kw):
    run = Running(**kw)
    send = Sender(run.server.port)
    try:
        connect(send, run)
        yield run, send
    finally:
        send.close()
        if run.thread.is_alive():
            run.loop.stop()
            run.thread.join(timeout=30)


def assert_still(run: Running) -> None:
    """Nothing moved (q exactly where it started, every tick), no target owned by anyone but
    the honest probes, the loop ticked without a stall."""
    p = run.probe
    assert p.moved == 0.0, f"q moved {p.moved} rad"
    for st in run.loop.arbiter.status().values():
        assert st.owner in (None, "probe"), st
    assert p.ticks > 0.3 * RATE  # it ran (at least 0.3 s worth of ticks)
    assert p.worst_gap < STALL, f"a {p.worst_gap:.3f} s stall"


# -- one class at a time ------------------------------------------------------------------------
# kind -> (reason that counts it, how many of count): None: ZeroMQ disconnects the sender (a
# frame over MAXMSGSIZE): nothing reaches the server, so no counter moves at all.
CLASSES = {
    "small": ("auth", 1.0),
    "large": ("size", 1.0),
    "slow_small": ("decode", 1.0),
    "deep": ("depth", 1.0),
    "mac": ("auth", 1.0),
    "frames3": ("frames", 1.0),
    "frames1": ("frames", 1.0),
    "device_ansi": ("device", 1.0),
    "device_md": ("device", 1.0),
    "device_long": ("schema", 1.0),
    "oversized": (None, 0),
    "slow": (None, 0),
    "mac_big": (None, 0),
}


@pytest.mark.parametrize("kind", list(CLASSES))
def test_each_hostile_class_is_dropped_by_reason_and_moves_nothing(kind):
    reason, _ = CLASSES[kind]
    count = 20
    with hostile() as (run, send):
        before = dict(run.server.dropped)
        handled0, accepted0 = run.handled(), run.server.accepted
        send(op="send", kind=kind, count=count)
        if reason is not None:
            wait_for(lambda: run.handled() - handled0 >= count, what=f"{count} {kind} drops")
        else:
            time.sleep(1.0)  # what ZeroMQ refuses never arrives: give it time to (not) arrive
        time.sleep(0.3)
        run.stop()
        after = run.server.dropped
        rose = {r: after[r] - before[r] for r in after if after[r] != before[r]}
        assert rose == ({reason: count} if reason else {}), rose
        assert run.server.accepted == accepted0  # none of them accepted
        assert_still(run)
        for line in run.lines:
            assert "\x1b" not in line and "\x07" not in line and "**" not in line


def test_unknown_fields_are_dropped_at_parse_and_never_recorded():
    """Items 6/7: an accepted message carries only its known fields; one nested deep is
    refused before it reaches a recorder."""
    with hostile() as (run, send):
        a0 = run.server.accepted
        send(op="send", kind="extra", count=5)
        send(op="send", kind="deep", count=5)
        wait_for(lambda: run.server.dropped["depth"] == 5 and run.server.accepted - a0 == 5)
        run.stop()
        assert run.server.unknown_fields == 5
        extra = [m for m in run.probe.inputs if m["device"] == "extra"]
        assert len(extra) == 5
        for m in extra:
            assert "note" not in m and len(m) <= 11, sorted(m)
        assert all("pad" not in m for m in run.probe.inputs)
        assert_still(run)


def test_a_replayed_capture_is_dropped_after_a_restart():
    """Item 3: a signed stream captured from one run, replayed into a restarted loop once it
    is older than the age window (1 s by default), is dropped (``stale``) and moves nothing."""
    with hostile() as (run, send):
        for i in range(30):  # an engage, then 3 cm along x: it moves B's tool if accepted
            values = [FAR[0] + 0.001 * i, *FAR[1:]]
            send(op="honest", device="hand", target="relative", values=values)
            time.sleep(0.01)
        wait_for(lambda: run.loop.arbiter.owner("relative") == "hand", what="the hand engaged")
        captured = send(op="capture", device="hand")
        time.sleep(0.5)
        run.stop()
        assert run.probe.moved > 1e-3  # the capture moves the robot when it is live
    assert len(captured) == 30
    time.sleep(1.2)  # older than the age window
    with hostile() as (run, send):
        assert run.server.max_age == 1.0  # on by default
        h0 = run.handled()
        send(op="raw", messages=captured)
        wait_for(lambda: run.handled() - h0 >= len(captured), what="the replay")
        time.sleep(0.2)
        run.stop()
        assert run.server.dropped["stale"] == len(captured)
        assert run.loop.arbiter.owner("relative") is None
        assert_still(run)


def test_a_forged_session_cannot_take_a_live_device_over():
    """Item 3: one message under a live device's id and a new session (signed: an insider or
    a replay of another run) is dropped (``session``); the live device keeps its target."""
    with hostile() as (run, send):
        send(op="stream", device="hand", target="relative", values=FAR, seconds=3.0, rate=100)
        wait_for(lambda: run.loop.arbiter.owner("relative") == "hand", what="the hand engaged")
        time.sleep(0.3)
        # A forged message: the live one's payload with device "hand", a new session, seq 0,
        # a fresh stamp, correctly signed.
        m = msgpack.unpackb(bytes.fromhex(send(op="capture", device="hand")[-1][0]))
        honest0 = run.server.accepted
        m.update(session=m["session"] ^ 1, seq=0, stamp=time.time())
        p = msgpack.packb(m, use_bin_type=True)
        send(op="raw", messages=[[p.hex(), proto.sign(TOKEN.encode(), p).hex()]])
        wait_for(lambda: run.server.dropped["session"] >= 1, what="the forged message")
        time.sleep(0.5)
        st = run.loop.arbiter.status()["relative"]
        accepted_since = run.server.accepted - honest0
        run.stop()
        assert run.server.dropped["session"] == 1
        assert accepted_since >= 20  # the live stream is still accepted (100 Hz for 0.5 s)
        assert st.owner == "hand" and st.state == "following", st


def test_a_mixed_flood_keeps_the_loop_ticking_and_moves_nothing():
    """Item 5: 2 s of every kind at once, each from its own socket at the sender's top rate."""
    kinds = ["small", "oversized", "large", "slow", "slow_small", "deep", "mac", "mac_big",
             "frames3", "device_ansi"]  # fmt: skip
    with hostile() as (run, send):
        sent = send(op="flood", kinds=kinds, seconds=2.0)
        time.sleep(0.3)
        summary = run.stop()
    assert sum(sent.values()) > 1000, sent
    d = run.server.dropped
    for reason in ("auth", "size", "decode", "depth", "frames", "device"):
        assert d[reason] > 0, (reason, d)
    assert run.server.accepted == summary["inputs"]["accepted"]
    assert_still(run)


def _teleop(*extra: str, stderr=subprocess.DEVNULL) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "dualarm_qp", "teleop", "--base", "fixed", "--input-port", "0",
           "--token", TOKEN, *extra]  # fmt: skip
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, env=_env(), cwd=ROOT
    )


class Lines:
    """A process's stdout lines as they come, each with the monotonic time it was read."""

    def __init__(self, proc: subprocess.Popen):
        self.q: queue.Queue = queue.Queue()
        threading.Thread(
            target=lambda: [self.q.put((time.monotonic(), x)) for x in proc.stdout], daemon=True
        ).start()

    def until(self, pattern: str, timeout: float = 120.0) -> tuple[float, re.Match]:
        """The first line matching ``pattern`` from now on: (its time, the match)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            t, line = self.q.get(timeout=max(0.01, end - time.monotonic()))
            m = re.search(pattern, line)
            if m:
                return t, m
        raise AssertionError(f"no line matching {pattern!r}")


def _flooded(proc: subprocess.Popen, seconds: float):
    """A warm sender flooding the teleop process in a thread; returns (lines, sender, thread)
    once the loop's status line counts the flood's drops."""
    lines = Lines(proc)
    _, m = lines.until(r"input on tcp://127\.0\.0\.1:(\d+)")
    send = Sender(int(m.group(1)))
    send(op="capture", device="none")  # the process is up (its imports take seconds)
    kinds = ["slow", "mac_big", "small", "slow_small", "deep"]
    t = threading.Thread(target=send, kwargs=dict(op="flood", kinds=kinds, seconds=seconds))
    t.start()
    lines.until(r"\| in \d+ drop [1-9]")  # the status line counts the drops
    return lines, send, t


def test_ctrl_c_and_duration_still_stop_teleop_under_a_flood():
    """Item 5: SIGINT stops `dualarm-qp teleop` promptly during a flood, and --duration ends
    one by itself (a bound against a stall, not a timing goal: benchmarks/input_flood.py)."""
    proc = _teleop("--duration", "60")
    try:
        lines, send, t = _flooded(proc, 8.0)
        try:
            t_int = time.monotonic()
            proc.send_signal(signal.SIGINT)
            t_sum, m = lines.until(r"^summary: (.*)$", timeout=30)
            assert proc.wait(timeout=60) == 0
            t.join(timeout=30)
        finally:
            send.close()
        assert t_sum - t_int < 3.0, t_sum - t_int  # the loop ended, summary printed
        summary = json.loads(m.group(1))
        assert summary["moved"]["B_tool_m"] == 0.0 and summary["moved"]["A_end_effector_m"] == 0.0
        assert sum(summary["inputs"]["dropped"].values()) > 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    proc = _teleop("--duration", "5")
    try:
        lines, send, t = _flooded(proc, 10.0)  # longer than the duration
        try:
            _, m = lines.until(r"^summary: (.*)$", timeout=60)
            assert proc.wait(timeout=60) == 0
            t.join(timeout=30)
        finally:
            send.close()
        summary = json.loads(m.group(1))
        assert summary["seconds"] < 5.0 + 1.0, summary["seconds"]  # the loop's own clock
        assert sum(summary["inputs"]["dropped"].values()) > 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_teleop_record_survives_deep_and_padded_inputs(tmp_path):
    """Items 6/7: `teleop --record` with inputs nested 1000 deep (dropped, ``depth``) and
    accepted inputs padded with an unknown field (recorded without it) ends by itself, exit 0,
    with its summary."""
    from dualarm_qp.sessions.reader import load_session

    out = tmp_path / "rec"
    proc = _teleop("--duration", "12", "--record", str(out))
    try:
        lines = Lines(proc)
        _, m = lines.until(r"input on tcp://127\.0\.0\.1:(\d+)")
        send = Sender(int(m.group(1)))
        try:
            send(op="capture", device="none")  # up
            time.sleep(0.5)  # connected
            send(op="send", kind="extra", count=40)
            send(op="send", kind="deep", count=40)
            _, m = lines.until(r"^summary: (.*)$", timeout=60)
            assert proc.wait(timeout=60) == 0
        finally:
            send.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    summary = json.loads(m.group(1))
    assert summary["inputs"]["dropped"]["depth"] > 0
    assert summary["inputs"]["accepted"] > 0
    session = load_session(out)
    extra = [i.msg for i in session.inputs if i.msg.get("device") == "extra"]
    assert len(extra) == summary["inputs"]["accepted"]
    assert all("note" not in m and "pad" not in m for m in extra)


@pytest.mark.parametrize(
    "flag, value",
    [("--stale", "1e300"), ("--stale", "0"), ("--max-age", "1e9"), ("--max-age", "nan")],
)
def test_teleop_refuses_out_of_range_stale_and_max_age(flag, value):
    """Item 14: a lost-input hold or an age window that is no hold is refused, by flag name."""
    proc = _teleop("--duration", "1", flag, value, stderr=subprocess.PIPE)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert f"argument '{flag}' must be a number of seconds in" in err, err
    assert "Traceback" not in err


# -- the pieces, without processes --------------------------------------------------------------
class _Sink:
    """A socket that keeps what is sent (frames made by the real client, no network)."""

    def __init__(self):
        self.sent: list[list[bytes]] = []

    def send_multipart(self, frames, flags=0):
        self.sent.append(list(frames))


def _frames(device: str = "hand", **kw) -> list[list[bytes]]:
    from dualarm_qp.teleop.input_client import InputClient

    sink = _Sink()
    c = InputClient(device=device, socket=sink)
    for _ in range(kw.get("n", 1)):
        c.pose("relative", FAR, clutch=False)
    return sink.sent


def test_check_depth_bounds_nesting_without_recursion():
    from dualarm_qp.transport.budget import check_depth
    from dualarm_qp.transport.protocol import Dropped

    check_depth({"a": [1, [2, {"b": 3}]]}, 4)
    with pytest.raises(Dropped) as e:
        check_depth({"a": [[[[1]]]]}, 4)
    assert e.value.reason == "depth"
    deep: list = []
    for _ in range(100_000):  # far past Python's recursion limit
        deep = [deep]
    with pytest.raises(Dropped):
        check_depth(deep, 4)


def test_an_over_long_multipart_message_is_dropped_and_the_next_one_read():
    import zmq

    from dualarm_qp.transport.budget import INPUT_BUDGET, BudgetedSocket

    ctx = zmq.Context()
    try:
        pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
        pull.bind("inproc://budget")
        push.connect("inproc://budget")
        push.send_multipart([b"a"] * 50)  # 50 frames
        push.send_multipart([b"x" * 4096, b""])  # a frame over max_bytes
        push.send_multipart([b"ok", b""])
        time.sleep(0.05)
        drops = []
        budget = dataclasses.replace(INPUT_BUDGET, poll_seconds=1.0)  # the frames, not time
        got = list(BudgetedSocket(pull, zmq, budget, drops.append).drain(until=None))
        assert got == [[b"ok", b""]]
        assert [d.reason for d in drops] == ["frames", "size"]
    finally:
        ctx.destroy(linger=0)


def test_sessions_are_taken_over_only_after_silence_and_old_seqs_stay_old():
    from dualarm_qp.teleop.input_server import InputServer

    with InputServer(port=0, stale=0.2) as server:
        live = _frames(n=3)
        wall = time.time()
        assert server.accept(live[0], now=10.0, now_wall=wall) is not None
        forged = _frames()[0]  # the same id, a new session
        assert server.accept(forged, now=10.1, now_wall=wall) is None
        assert server.last_drop.reason == "session"
        assert server.accept(live[1], now=10.15, now_wall=wall) is not None  # not locked out
        # Silent for longer than the takeover time: a restarted device takes the id over ...
        assert server.accept(forged, now=10.5, now_wall=wall) is not None
        # ... and the old session, back after the new one went silent, resumes after its seq:
        assert server.accept(live[0], now=11.0, now_wall=wall) is None
        assert server.last_drop.reason == "out_of_order"
        assert server.devices(now=11.0)["hand"]["seq"] == 0  # a drop switched no session
        assert server.accept(live[2], now=11.1, now_wall=wall) is not None
        # The age window, both ways (the sender's clock 2 s behind, or ahead):
        late = _frames(device="late")[0]
        assert server.accept(late, now=12.0, now_wall=wall + 2.0) is None
        assert server.accept(late, now=12.0, now_wall=wall - 2.0) is None
        assert server.dropped["stale"] == 2


def test_an_accepted_message_carries_only_its_known_fields():
    from dualarm_qp.teleop.messages import KNOWN_FIELDS, parse_input

    m = {"type": "input", "version": 1, "session": 1, "seq": 0, "stamp": time.time(),
         "device": "d", "target": "relative", "pose": FAR, "clutch": True, "deadman": True,
         "note": "x" * 200, "pad": [[[1]]]}  # fmt: skip
    msg = parse_input(m)
    assert set(msg.raw) <= KNOWN_FIELDS and msg.unknown == 2
    assert msg.raw["pose"] == list(msg.pose) and msg.raw["frame"] == "parent"


@pytest.mark.parametrize(
    "kw, what",
    [
        (dict(stale=1e300), "argument 'stale'"),
        (dict(stale=math.nan), "argument 'stale'"),
        (dict(max_age=1e9), "argument 'max_age'"),
        (dict(max_age=0), "argument 'max_age'"),
    ],
)
def test_the_server_refuses_unbounded_times(kw, what):
    from dualarm_qp.errors import DualArmError
    from dualarm_qp.teleop.input_server import InputServer

    with pytest.raises(DualArmError, match=what):
        InputServer(port=0, **kw)
