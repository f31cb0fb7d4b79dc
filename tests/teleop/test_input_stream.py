"""The input stream: its checks, the arbiter's rules, and both end to end.

End to end, a real device process (``tests/input_sender.py``, a ZeroMQ PUB in another
process) sends to the :class:`InputServer` of a :class:`TeleopLoop` that runs the real teleop
controller on a :class:`KinematicPlant`, ticked by the test (``loop.step``) so that what each
tick sees is known. The arbiter's rules are also checked alone, on a fake controller that logs
its calls. Every wait is bounded; no assertion is on a duration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.teleop.input_stream import (
    DEFAULT_INPUT_PORT,
    INPUT_DROP_REASONS,
    InputArbiter,
    InputMessage,
    InputServer,
    LatencyStats,
    compose_base,
    compose_pose,
    parse_input,
    se3_from7,
    se3_to7,
)
from dualarm_qp.teleop.loop import TeleopLoop
from dualarm_qp.teleop.options import base_task
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import INPUT_BUDGET
from dualarm_qp.transport.protocol import Dropped

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[2]  # the repository (tests, docs), installed or not
SENDER = Path(__file__).resolve().parents[1].joinpath("input_sender.py")
TOKEN = "input-test-token"
IDENT = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


# -- a device process ---------------------------------------------------------------------------
class Sender:
    """``tests/input_sender.py`` in its own process; calling it sends one command."""

    def __init__(self, port: int, token: str | None = None):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
        env.pop(proto.TOKEN_ENV, None)
        cmd = [sys.executable, str(SENDER), str(port), *([token] if token else [])]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(
            target=lambda: [self.lines.put(x) for x in self.proc.stdout], daemon=True
        ).start()

    def __call__(self, **cmd) -> int:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        line = self.lines.get(timeout=30)
        assert line.startswith("ok"), line
        return int(line.split()[1])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def sender(server: InputServer, token: str | None = None):
    s = Sender(server.port, token)
    try:
        connect(s, server)
        yield s
    finally:
        s.close()


def connect(send: Sender, server: InputServer) -> None:
    """Probe until the server hears the process (a PUB drops what it sends before ZeroMQ has
    connected), then drain the probes still in flight."""
    end = time.monotonic() + 20
    while time.monotonic() < end:
        send(op="pose", device="probe", target="relative", values=IDENT, clutch=False)
        time.sleep(0.02)
        if server.poll():
            time.sleep(0.1)
            server.poll()
            return
    raise AssertionError("the device process never reached the server")


def handled(server: InputServer) -> int:
    return server.accepted + sum(server.dropped.values())


def receive(server: InputServer, count: int, timeout: float = 20.0) -> list[InputMessage]:
    """Poll until ``count`` more messages have been accepted or dropped; the accepted ones."""
    start = handled(server)
    out: list[InputMessage] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out += server.poll()
        if handled(server) - start >= count:
            return out
        time.sleep(0.002)
    raise AssertionError(f"{handled(server) - start} of {count} messages arrived")


# -- the loop -------------------------------------------------------------------------------------
def make_loop(**kw) -> TeleopLoop:
    kw.setdefault("base", "fixed")
    kw.setdefault("stale", 30.0)  # no stale holds while the test ticks, unless asked for
    return TeleopLoop(input_port=0, status=lambda line: None, **kw)


def ee(loop: TeleopLoop) -> np.ndarray:
    """A's end-effector {2} and B's tool {3} in the world (m), stacked."""
    q = loop.plant.read()[0]
    s = loop.system
    return np.r_[s.reference_pose(q).translation, s.tool_pose(q).translation]


def rel(loop: TeleopLoop) -> np.ndarray:
    """{3}'s position in {2}."""
    return loop.system.relative_pose(loop.plant.read()[0]).translation.copy()


def ref(loop: TeleopLoop) -> np.ndarray:
    return loop.system.reference_pose(loop.plant.read()[0]).translation.copy()


def run(loop: TeleopLoop, n: int, messages: list[InputMessage] | None = None) -> float:
    """``n`` ticks (the first with ``messages``, the others with none); the largest motion of
    either end point away from where it started (m)."""
    x0 = ee(loop)
    worst = 0.0
    for k in range(n):
        loop.step(messages=(messages or []) if k == 0 else [])
        worst = max(worst, float(np.abs(ee(loop) - x0).max()))
    return worst


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, base: list[float] | None = None):
    """A device pose far from any target's: 3 m out, turned 120 deg about (1, 1, 1)."""
    p = [3.0 + x, -2.0 + y, 1.5 + z]
    return [*p, 0.5, 0.5, 0.5, 0.5] if base is None else base


def settle(loop: TeleopLoop) -> None:
    """3 s of control time: after a 5 cm move the end points are still by ~1e-9 m per tick
    window (the slowest mode, the weighted reference task, decays ~8x per 0.3 s)."""
    run(loop, 3000)


@pytest.fixture
def loop():
    lp = make_loop()
    try:
        run(lp, 50)
        yield lp
    finally:
        lp.close()


def status(loop: TeleopLoop, target: str):
    return loop.arbiter.status()[target]


# -- engage, re-clutch, deadman, stale: end to end ----------------------------------------------
def test_engage_without_jump_follow_and_reclutch(loop):
    server = loop.server
    with sender(server) as send:
        before = run(loop, 200)
        assert before < 1e-9  # at rest before anything is sent
        rel0 = rel(loop)
        # Engage with the device 3 m away and turned: the goal is the target's goal, not that.
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        jump = run(loop, 400, receive(server, 1))
        assert jump < 1e-6, f"engaging moved an end point by {jump:.2e} m"
        st = status(loop, "relative")
        assert (st.owner, st.state, st.mode) == ("hand", "following", "pose")
        # The device moves 5 cm along x of its fixed frame = {2}'s axes: {3} follows in {2}.
        send(op="pose", device="hand", target="relative", values=pose(x=0.05), clutch=True)
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.05, 0, 0], atol=1e-4)
        # Disengage, move the device a long way, engage again: no jump.
        send(op="pose", device="hand", target="relative", values=pose(x=0.05), clutch=False)
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.3, 0.2), clutch=False)
        moved = run(loop, 300, receive(server, 2))
        assert moved < 1e-6
        st = status(loop, "relative")
        assert (st.owner, st.state, st.reason) == ("hand", "hold", "disengaged")
        rel1 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.3, 0.2))
        jump = run(loop, 400, receive(server, 1))
        assert jump < 1e-6, f"re-engaging moved an end point by {jump:.2e} m"
        # Only the motion since the re-engage counts: 2 cm, not the 0.5 m moved while off.
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.32, 0.2))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel1, [0, 0.02, 0], atol=1e-4)
    lat = loop.latency
    assert lat.count("transport") >= 5  # every accepted message
    used = lat.count("wait")
    assert used >= 4 and lat.count("tick") == used == lat.count("total")
    assert (lat.samples("wait") >= 0).all() and (lat.samples("tick") >= 0).all()


def test_deadman_release_holds_then_reanchors(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # Deadman released while the device moves on: the goal holds still.
        send(op="pose", device="hand", target="relative", values=pose(y=0.1), deadman=False)
        send(op="pose", device="hand", target="relative", values=pose(y=0.2), deadman=False)
        moved = run(loop, 600, receive(server, 2))
        assert moved < 1e-6
        st = status(loop, "relative")
        assert (st.state, st.reason) == ("hold", "deadman released")
        # Pressed again: anchored where the device is now, so no jump, then only new motion.
        send(op="pose", device="hand", target="relative", values=pose(y=0.2))
        assert run(loop, 400, receive(server, 1)) < 1e-6
        send(op="pose", device="hand", target="relative", values=pose(y=0.2, z=0.03))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0, 0, 0.03], atol=1e-4)


def test_twist_moves_while_engaged_and_deadman_release_holds(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        tw = [0.02, 0, 0, 0, 0, 0]  # m/s along {2}'s x
        send(op="twist", device="mouse", target="relative", values=tw)
        run(loop, 250, receive(server, 1))  # 0.25 s of control time: the goal moves 5 mm
        send(op="twist", device="mouse", target="relative", values=tw, deadman=False)
        run(loop, 1, receive(server, 1))
        settle(loop)
        assert status(loop, "relative").reason == "deadman released"
        np.testing.assert_allclose(rel(loop) - rel0, [0.02 * 0.25, 0, 0], atol=2e-4)
        # Held: the twist keeps coming with the deadman released, nothing moves.
        send(op="twist", device="mouse", target="relative", values=tw, deadman=False)
        assert run(loop, 500, receive(server, 1)) < 1e-6


def test_stale_input_holds_and_says_so():
    loop = make_loop(stale=0.2)
    server = loop.server

    def run_from(msgs, n):
        """``n`` ticks timed from the arrival of ``msgs`` (their ``received`` stamp), not by the
        wall clock: a round trip to the sender process that takes longer than ``stale`` on a
        loaded machine cannot make the device stale between its messages."""
        t0 = msgs[-1].received
        x0, worst = ee(loop), 0.0
        for k in range(n):
            loop.step(messages=msgs if k == 0 else [], now=t0 + k * loop.dt)
            worst = max(worst, float(np.abs(ee(loop) - x0).max()))
        return worst

    try:
        with sender(server) as send:
            rel0 = rel(loop)
            send(op="pose", device="vr", target="relative", values=pose(), clutch=True)
            run_from(receive(server, 1), 5)
            send(op="pose", device="vr", target="relative", values=pose(x=0.02), clutch=True)
            last = receive(server, 1)
            run_from(last, 5)
            # Longer than stale after the last message (a lower bound: later is as good), with
            # nothing arriving meanwhile; the clock stays the real one from here on.
            while time.monotonic() < last[-1].received + 0.5:
                time.sleep(0.05)
            loop.step(messages=[])
            st = status(loop, "relative")
            assert st.state == "hold" and st.reason.startswith("stale: nothing from vr for")
            assert "relative: vr hold (stale" in loop.status_line()
            settle(loop)  # the goal held is the last one the device sent
            np.testing.assert_allclose(rel(loop) - rel0, [0.02, 0, 0], atol=1e-4)
            # The tracking comes back with the device elsewhere: anchored again, no jump.
            send(op="pose", device="vr", target="relative", values=pose(x=0.4), clutch=True)
            jump = run_from(receive(server, 1), 3)
            assert jump < 1e-6
            assert status(loop, "relative").state == "following"
    finally:
        loop.close()


def test_a_base_target_on_mobile_bases():
    loop = make_loop(base="omni")
    server = loop.server
    try:
        run(loop, 20)
        qs = loop.system.bases[0][1]
        xy0 = loop.plant.read()[0][qs].copy()
        assert loop.targets == ("relative", "reference", "base_a", "base_b")
        with sender(server) as send:
            send(op="pose", device="pad", target="base_a", values=[7.0, -3.0, 1.0])
            assert run(loop, 300, receive(server, 1)) < 1e-6
            send(op="pose", device="pad", target="base_a", values=[7.1, -3.0, 1.0])
            run(loop, 1, receive(server, 1))
            run(loop, 4000)
        # 10 cm along the world's x (the base task, gain 2/s, weighted against the bases'
        # regularisation: within a mm after 4 s)
        np.testing.assert_allclose(loop.plant.read()[0][qs] - xy0, [0.1, 0, 0], atol=2e-3)
        goal = base_task(loop.controller).goals[0]
        np.testing.assert_allclose(goal - xy0, [0.1, 0, 0], atol=1e-12)  # exactly the device's
        assert status(loop, "base_a").owner == "pad"
    finally:
        loop.close()


# -- bad messages -------------------------------------------------------------------------------
def _map(**fields) -> dict:
    msg = {
        "type": "input",
        "version": 1,
        "session": 77,
        "seq": 0,
        "stamp": time.time(),
        "device": "evil",
        "target": "relative",
        "pose": pose(x=0.3),
        "clutch": True,
        "deadman": True,
    }
    msg.update(fields)
    return {k: v for k, v in msg.items() if v is not Ellipsis}


def test_malformed_out_of_order_and_stale_sessions_are_dropped_never_applied(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # Honest: out to +10 cm and back.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        send(op="pose", device="hand", target="relative", values=pose())
        run(loop, 5, receive(server, 2))
        bad = {
            "frames": [dict(op="raw", frames=["00"])],
            "auth": [dict(op="signed", map=_map(), token="someone-else")],
            "decode": [
                dict(op="raw", frames=["c1", ""]),  # 0xc1: never used in msgpack
                dict(op="raw", frames=["93010203", ""]),  # a msgpack list
            ],
            "type": [dict(op="signed", map=_map(type="command"))],
            "version": [dict(op="signed", map=_map(version=2))],
            "schema": [
                dict(op="signed", map=_map(clutch=...)),
                dict(op="signed", map=_map(clutch=1)),
                dict(op="signed", map=_map(pose=[0.3, 0, 0, 0, 0, 1])),
                dict(op="signed", map=_map(pose=[0.3, 0, 0, 0, 0, 0, 2.0])),
                dict(op="signed", map=_map(twist=[0.0] * 6)),
                dict(op="signed", map=_map(pose=..., twist=...)),
                dict(op="signed", map=_map(target="elbow")),
                dict(op="signed", map=_map(device="")),
                dict(op="signed", map=_map(frame="camera")),
                dict(op="signed", map=_map(seq=-1)),
                dict(op="signed", map=_map(stamp="now")),
            ],
            "nonfinite": [dict(op="signed", map=_map(pose=[math.nan, 0, 0, 0, 0, 0, 1]))],
            "target": [dict(op="signed", map=_map(target="base_b", pose=[1.0, 0.0, 0.0]))],
            # The +10 cm message again: after a newer one (out of order), and the newer again.
            "out_of_order": [dict(op="resend", device="hand", back=2)],
            "duplicate": [dict(op="resend", device="hand", back=1)],
        }
        n = 0
        for cmds in bad.values():
            for c in cmds:
                send(**c)
                n += 1
        assert receive(server, n) == []
        # A restarted device: a new session while the old one is live is refused (one forged
        # message cannot lock a live device out) ...
        send(op="restart", device="hand")
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        assert receive(server, 1) == []
        # ... and taken over once the old one has been silent for the takeover time, from 0 ...
        time.sleep(server.takeover + 0.1)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        msgs = receive(server, 1)
        assert len(msgs) == 1
        run(loop, 1, msgs)
        # ... and its earlier session is not, while the new one is live: the +10 cm message
        # of the old one, replayed.
        send(op="resend", device="hand", back=4)
        assert receive(server, 1) == []
        settle(loop)
        dropped = server.drop_counts()
        want = {r: len(bad.get(r, [])) for r in INPUT_DROP_REASONS}
        want["session"] = 2
        assert dropped == want
        assert server.last_drop.reason == "session"
        # Never applied: the robot is where the honest messages left it (back at the start).
        np.testing.assert_allclose(rel(loop), rel0, atol=1e-5)
        assert status(loop, "relative").owner == "hand"
        assert "evil" not in server.devices()


def test_wrong_token_is_dropped_and_never_moves_the_robot():
    loop = make_loop(token=TOKEN)
    server = loop.server
    try:
        with sender(server, token=TOKEN) as send:
            x0 = ee(loop)
            for key in ("wrong-token", None):  # a wrong MAC, and none at all
                for seq in range(3):
                    m = _map(device="intruder", seq=seq, pose=pose(x=0.1 * seq))
                    send(op="signed", map=m, token=key)
            assert receive(server, 6) == []
            assert server.dropped["auth"] == 6
            moved = run(loop, 300)
            assert moved < 1e-9 and np.abs(ee(loop) - x0).max() < 1e-9
            assert status(loop, "relative").owner is None
            # The right token: accepted.
            send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
            assert [m.device for m in receive(server, 1)] == ["hand"]
    finally:
        loop.close()


# -- two devices, and the gizmo ----------------------------------------------------------------
def test_two_devices_command_the_two_targets_at_once(loop):
    server = loop.server
    with sender(server) as send:
        rel0, ref0 = rel(loop), ref(loop)
        ref_goal0 = loop.controller.reference_task.target.goal.translation.copy()
        send(op="pose", device="left", target="relative", values=pose(), clutch=True)
        send(op="pose", device="right", target="reference", values=pose(), clutch=True)
        assert run(loop, 300, receive(server, 2)) < 1e-6
        send(op="pose", device="left", target="relative", values=pose(x=0.03))
        send(op="pose", device="right", target="reference", values=pose(z=0.03))
        run(loop, 1, receive(server, 2))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.03, 0, 0], atol=1e-4)
        # The reference goal moved 3 cm up the world's z; the weighted QP trades the last
        # fraction of a mm of it for the posture task.
        ref_goal = loop.controller.reference_task.target.goal.translation
        np.testing.assert_allclose(ref_goal - ref_goal0, [0, 0, 0.03], atol=1e-12)
        np.testing.assert_allclose(ref(loop) - ref0, [0, 0, 0.03], atol=1e-3)
        st = loop.arbiter.status()
        assert (st["relative"].owner, st["relative"].state) == ("left", "following")
        assert (st["reference"].owner, st["reference"].state) == ("right", "following")
        line = loop.status_line()
        assert "relative: left following pose" in line and "reference: right following" in line


def test_the_gizmo_takes_a_target_and_a_device_takes_it_back(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # A drag starts in the browser: the viewer takes the target and sets its goals.
        loop.arbiter.take("relative", source="gizmo")
        goal = loop.controller.relative_task.target.goal
        gizmo = goal.translation + np.array([0, 0.02, 0])
        loop.ctrl.set_relative_target(pin.SE3(goal.rotation, gizmo))
        # The device, clutch still held, moves: ignored, the gizmo has it.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0, 0.02, 0], atol=1e-4)
        st = status(loop, "relative")
        assert (st.owner, st.state) == ("gizmo", "external")
        assert loop.arbiter.counters()["ignored"]["relative"] == 1
        # Re-clutching takes it back, anchored to the gizmo's goal: no jump.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1), clutch=False)
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        assert run(loop, 400, receive(server, 2)) < 1e-6
        assert status(loop, "relative").owner == "hand"
        send(op="pose", device="hand", target="relative", values=pose(x=0.11))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.01, 0.02, 0], atol=1e-4)


# -- the server alone ----------------------------------------------------------------------------
def test_server_refuses_a_remote_host_without_a_token(monkeypatch):
    monkeypatch.delenv(proto.TOKEN_ENV, raising=False)
    with pytest.raises(DualArmError, match="argument 'host' '0.0.0.0' is not a loopback.*token"):
        InputServer(host="0.0.0.0", port=0)
    with pytest.raises(DualArmError, match="argument 'host' '10.1.2.3' is not a loopback"):
        InputClient(host="10.1.2.3", port=DEFAULT_INPUT_PORT)
    with pytest.raises(DualArmError, match="argument 'stale'"):
        InputServer(port=0, stale=0)
    with pytest.raises(DualArmError, match="argument 'targets'"):
        InputServer(port=0, targets=("relative", "elbow"))


def test_the_server_binds_loopback_by_default():
    with InputServer(port=0) as s:
        assert s.endpoint.startswith("tcp://127.0.0.1:") and s.port > 0


def test_a_flood_is_drained_a_bounded_number_per_poll():
    # The count bound alone: no time limit, and a queue deep enough for the 300 sent (the
    # shipped RCVHWM of 64 would let ZeroMQ drop some before the polls).
    budget = dataclasses.replace(INPUT_BUDGET, poll_seconds=1.0, hwm=1000)
    with InputServer(port=0, max_per_poll=50, budget=budget) as server:
        with InputClient(port=server.port, device="flood") as c:
            end = time.monotonic() + 20
            while not server.poll() and time.monotonic() < end:  # connected
                c.twist("relative", [0.0] * 6, clutch=False)
                time.sleep(0.01)
            time.sleep(0.05)
            server.poll()
            for k in range(300):
                c.twist("relative", [0.0] * 6, clutch=False)
                if k % 50 == 49:
                    time.sleep(0.01)  # within the sender's queue (a PUB drops beyond it)
            time.sleep(0.2)  # all of them waiting at the server
            sizes = [len(server.poll()) for _ in range(10)]
            # A PUB may drop on a loaded machine: what arrived, 50 per poll at most.
            assert sizes[:2] == [50, 50] and max(sizes) == 50 and 100 < sum(sizes) <= 300


def test_devices_report_their_sessions_and_staleness():
    with InputServer(port=0, stale=0.2) as server:
        frames = []
        for dev in ("a", "b"):
            c = InputClient(port=server.port, device=dev, socket=_NullSocket(frames))
            c.twist("relative", [0.0] * 6)
            c.twist("relative", [0.0] * 6)
        accepted = [server.accept(f, now=10.0, now_wall=time.time()) for f in frames]
        assert all(m is not None for m in accepted)
        d = server.devices(now=10.1)
        assert set(d) == {"a", "b"} and d["a"]["seq"] == 1 and not d["a"]["stale"]
        assert server.devices(now=10.5)["b"]["stale"]


class _NullSocket:
    """A socket that keeps what is sent (for checks without a network)."""

    def __init__(self, sink: list):
        self.sink = sink

    def send_multipart(self, frames, flags=0):
        self.sink.append(list(frames))


def test_max_age_drops_old_messages_by_the_sender_stamp():
    with InputServer(port=0, max_age=0.5) as server:
        frames: list = []
        c = InputClient(device="late", socket=_NullSocket(frames))
        c.twist("relative", [0.0] * 6)
        assert server.accept(frames[0], now=1.0, now_wall=time.time() + 2.0) is None
        assert server.dropped["stale"] == 1


def test_parse_input_names_the_field():
    base = _map()
    msg = parse_input(dict(base))
    assert msg.mode == "pose" and msg.frame == "parent" and len(msg.pose) == 7
    cases = {
        "'device'": dict(device=3),
        "'target'": dict(target=None),
        "'clutch'": dict(clutch="yes"),
        "'deadman'": dict(deadman=...),
        "'frame'": dict(frame="world"),
        "exactly one of 'pose' and 'twist'": dict(twist=[0.0] * 6),
        "'pose' must be a list of 7": dict(pose=[0.0] * 3),
        "quaternion": dict(pose=[0, 0, 0, 0, 0, 0, 0]),
        "more than 100 m": dict(pose=[1e3, 0, 0, 0, 0, 0, 1]),
        "'twist' must be a list of 3": dict(target="base_a", pose=..., twist=[0.0] * 6),
    }
    for text, fields in cases.items():
        with pytest.raises(Dropped, match=text):
            parse_input({k: v for k, v in {**base, **fields}.items() if v is not Ellipsis})
    # A slightly denormalised quaternion (a float32 bridge) is normalised.
    m = parse_input({**base, "pose": [0, 0, 0, 0, 0, 0, 1.004]})
    assert m.pose[6] == 1.0
    with pytest.raises(Dropped) as exc:
        parse_input({**base, "target": "base_b", "pose": [0.0] * 3}, targets=("relative",))
    assert exc.value.reason == "target"


# -- latency -------------------------------------------------------------------------------------
def test_latency_stats_ring_buffer():
    stats = LatencyStats(size=10)
    for i in range(25):
        stats.add("wait", i * 1e-3)
    assert stats.count("wait") == 25 and stats.count("tick") == 0
    np.testing.assert_allclose(sorted(stats.samples("wait")), np.arange(15, 25) * 1e-3)
    p50, p99 = stats.percentiles("wait")
    assert p50 == pytest.approx(19.5e-3) and 23e-3 < p99 <= 24e-3
    s = stats.summary()
    assert s["wait"]["n"] == 25 and s["wait"]["max_ms"] == pytest.approx(24.0)
    assert s["tick"] == {"n": 0} and stats.percentiles("tick") is None


# -- the arbiter alone ---------------------------------------------------------------------------
class FakeController:
    """Logs the setter calls; its goals are what ``goal_of`` reads."""

    def __init__(self):
        self.calls: list[tuple] = []
        self.goals = {
            "relative": pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.24])),
            "reference": pin.SE3(pin.rpy.rpyToMatrix(0, 0, math.pi / 2), np.array([0.5, 0, 0.7])),
            "base_a": np.array([1.0, 2.0, math.pi / 2]),
            "base_b": np.array([0.0, 0.0, 0.0]),
        }
        self.refuse = False

    def set_relative_target(self, T, twist=None):
        self._set("relative", T, twist)

    def set_reference_target(self, T, twist=None):
        self._set("reference", T, twist)

    def set_base_goal(self, i, goal):
        self._set(("base_a", "base_b")[i], np.array(goal), None)

    def _set(self, target, goal, twist):
        if self.refuse:
            raise DualArmError("argument 'T23' has a rotation that is not orthonormal")
        self.calls.append((target, goal, None if twist is None else np.array(twist)))
        self.goals[target] = goal


def arbiter(**kw):
    c = FakeController()
    return c, InputArbiter(c, lambda t: c.goals[t], dt=1e-3, **kw)


def message(device="d", target="relative", t=0.0, session=1, **kw) -> InputMessage:
    kw.setdefault("clutch", True)
    kw.setdefault("deadman", True)
    if "pose" not in kw and "twist" not in kw:
        kw["twist"] = (0.0,) * (3 if target.startswith("base") else 6)
    return InputMessage(device, target, session, 0, time.time(), received=t, **kw)


def test_arbiter_twist_integrates_with_feed_forward_and_clips():
    c, arb = arbiter(speed_limits={"relative": (0.5, 2.0)})
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0), t=0.0))
    for k in range(100):
        arb.update(now=k * 1e-3)
    target, goal, twist = c.calls[-1]
    assert target == "relative" and len(c.calls) == 100
    np.testing.assert_allclose(goal.translation, [0.1 * 0.1, 0, 0.24], atol=1e-12)
    np.testing.assert_allclose(twist, [0.1, 0, 0, 0, 0, 0])
    # Too fast: clipped to the target's speed limits, each half by its norm.
    arb.offer(message(twist=(3.0, 4.0, 0, 0, 0, 10.0), t=0.1))
    arb.update(now=0.1)
    np.testing.assert_allclose(c.calls[-1][2], [0.3, 0.4, 0, 0, 0, 2.0])


def test_arbiter_twist_in_the_targets_own_axes():
    c, arb = arbiter()
    # The reference goal is turned 90 deg about z: its own x is the world's y.
    arb.offer(message(target="reference", twist=(0.1, 0, 0, 0, 0, 0), frame="target"))
    for k in range(10):
        arb.update(now=k * 1e-3)
    np.testing.assert_allclose(c.calls[-1][1].translation, [0.5, 0.1 * 0.01, 0.7], atol=1e-12)
    np.testing.assert_allclose(c.calls[-1][2], [0, 0.1, 0, 0, 0, 0], atol=1e-12)


def test_arbiter_pose_frames():
    g0 = pin.SE3(pin.rpy.rpyToMatrix(0, 0, math.pi / 2), np.array([1.0, 0, 0]))
    d0 = pin.SE3(pin.rpy.rpyToMatrix(0.3, 0, 0), np.array([5.0, 5, 5]))
    step = pin.SE3(pin.rpy.rpyToMatrix(0, 0.1, 0), np.array([0.1, 0, 0]))
    d1 = d0 * step  # the device moved 10 cm along its own x and pitched
    same = compose_pose(g0, d0, d0, "parent")
    assert np.allclose(same.homogeneous, g0.homogeneous, atol=1e-15)
    t = compose_pose(g0, d0, d1, "target")
    assert np.allclose(t.homogeneous, (g0 * step).homogeneous, atol=1e-12)
    p = compose_pose(g0, d0, d1, "parent")
    np.testing.assert_allclose(p.translation, g0.translation + d1.translation - d0.translation)
    np.testing.assert_allclose(p.rotation, d1.rotation @ d0.rotation.T @ g0.rotation)
    # Bases: planar.
    step = np.array([0.1, 0, 0.2])
    b = compose_base(np.array([1.0, 2, math.pi / 2]), np.zeros(3), step, "target")
    np.testing.assert_allclose(b, [1.0, 2.1, math.pi / 2 + 0.2], atol=1e-12)
    b = compose_base(np.array([1.0, 2, 3.1]), np.zeros(3), step, "parent")
    np.testing.assert_allclose(b, [1.1, 2.0, 3.3 - 2 * math.pi], atol=1e-12)
    T = se3_from7(se3_to7(g0))
    assert np.allclose(T.homogeneous, g0.homogeneous)


def test_arbiter_bases_pose_and_twist():
    c, arb = arbiter(speed_limits={"base_a": (0.5, 1.0)})
    arb.offer(message(target="base_a", pose=(5.0, 5.0, 0.0)))
    arb.update(now=0.0)
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.0, math.pi / 2])  # no jump
    arb.offer(message(target="base_a", pose=(5.1, 5.0, 0.0), frame="target", t=0.01))
    arb.update(now=0.01)
    # The frame changed (parent -> target): anchored again, so this sample moves nothing ...
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.0, math.pi / 2], atol=1e-12)
    arb.offer(message(target="base_a", pose=(5.2, 5.0, 0.0), frame="target", t=0.02))
    arb.update(now=0.02)
    # ... the next one does: 10 cm along the base's own x, which faces world +y.
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.1, math.pi / 2], atol=1e-12)
    n = len(c.calls)
    arb.update(now=0.03)
    assert len(c.calls) == n  # nothing new: no call
    arb.offer(message(target="base_b", twist=(2.0, 0.0, 5.0), t=0.03, device="e"))
    arb.update(now=0.03)
    assert c.calls[-1][0] == "base_b"
    np.testing.assert_allclose(c.calls[-1][1], [2.0e-3, 0, 5.0e-3])  # no limits for base_b


def test_arbiter_stale_hold_is_reported_and_handed_over_once():
    c, arb = arbiter(stale=0.2)
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0), t=0.0))
    arb.update(now=0.1)
    arb.update(now=0.35)  # 0.35 s after the last message
    st = arb.status(now=0.35)["relative"]
    assert st.state == "hold" and st.reason == "stale: nothing from d for 0.35 s"
    assert c.calls[-1][2] is None  # the hold: the feed-forward twist dropped
    n = len(c.calls)
    arb.update(now=0.4)
    assert len(c.calls) == n


def test_arbiter_takes_ownership_on_a_rising_clutch_edge_only():
    _, arb = arbiter()
    arb.offer(message("a"))
    arb.offer(message("b", clutch=False))
    assert arb.owner("relative") == "a"
    arb.offer(message("b"))  # b engages: b has it
    assert arb.owner("relative") == "b"
    arb.offer(message("a"))  # a's clutch was never released: no edge
    assert arb.owner("relative") == "b" and arb.counters()["ignored"]["relative"] == 2
    arb.take("relative", "gizmo")
    assert arb.status()["relative"].state == "external"
    arb.offer(message("b", t=1.0))  # still held: nothing
    assert arb.owner("relative") == "gizmo"
    arb.offer(message("b", session=2, t=1.1))  # a restarted b: its first engaged message
    assert arb.owner("relative") == "b"
    with pytest.raises(DualArmError, match="argument 'target'"):
        arb.take("base_c")


def test_arbiter_survives_a_refused_goal():
    c, arb = arbiter()
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0)))
    c.refuse = True
    arb.update(now=0.0)
    st = arb.status(now=0.0)["relative"]
    assert st.state == "hold" and "refused" in st.reason
    assert arb.errors == 1 and "orthonormal" in arb.last_error


def test_arbiter_counts_superseded_messages():
    _, arb = arbiter()
    for k in range(3):
        arb.offer(message(twist=(0.01 * k, 0, 0, 0, 0, 0), t=k * 1e-4))
    used = arb.update(now=1e-3)
    assert len(used) == 1 and used[0].twist[0] == 0.02 and arb.superseded == 2


# -- the reference client of docs/devices.md ---------------------------------------------------
DOC = ROOT / "docs" / "devices.md"


def reference_client() -> str:
    """The code block under the reference-client marker in docs/devices.md."""
    text = DOC.read_text()
    start = text.index("```python\n", text.index("<!-- reference-client")) + len("```python\n")
    return text[start : text.index("```", start)]


def test_the_reference_client_is_short_and_plain():
    import ast

    code = reference_client()
    assert len(code.strip().splitlines()) <= 40
    mods = set()
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mods.add(node.module.split(".")[0])
    assert mods == {"hashlib", "hmac", "math", "os", "secrets", "time", "msgpack", "zmq"}


@pytest.mark.parametrize(
    "server_token,client_token",
    [(None, None), (TOKEN, TOKEN), (TOKEN, "not-the-token")],
    ids=["loopback", "token", "wrong-token"],
)
def test_the_reference_client_drives_a_real_teleop_loop(server_token, client_token):
    loop = make_loop(token=server_token, stale=0.2)
    env = dict(os.environ, INPUT_PORT=str(loop.server.port), DURATION="2")
    env.pop(proto.TOKEN_ENV, None)
    if client_token:
        env[proto.TOKEN_ENV] = client_token
    proc = subprocess.Popen([sys.executable, "-c", reference_client()], env=env, cwd=ROOT)

    def stop_after_the_client():
        # The loop ends on the client's exit (however late it started), once its input has
        # gone stale: 0.5 s past the 0.2 s stale is a lower bound, later is as good.
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=60)
        time.sleep(0.5)
        loop.stop()

    threading.Thread(target=stop_after_the_client, daemon=True).start()
    try:
        summary = loop.run(duration=90.0)  # real time, the client streaming meanwhile; a bound
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    inputs, rel = summary["inputs"], summary["targets"]["relative"]
    if client_token != server_token:
        assert inputs["accepted"] == 0 and inputs["dropped"]["auth"] > 40
        assert rel["owner"] is None and summary["moved"]["B_tool_m"] < 1e-9
        return
    assert inputs["accepted"] > 40 and sum(inputs["dropped"].values()) == 0
    assert (rel["owner"], rel["state"]) == ("my-bridge", "hold")
    assert rel["reason"].startswith("disengaged; stale: nothing from my-bridge for")
    assert summary["moved"]["B_tool_m"] > 0.01  # the circle moved B's tool
    assert summary["latency"]["total"]["n"] > 40


def test_arbiter_clutch_memory_is_bounded():
    _, arb = arbiter()
    for k in range(4096):
        arb.offer(message(f"d{k}", clutch=False, t=0.0))
    arb.offer(message("held", t=30.0))  # engaged at 30 s: it has the target
    arb.offer(message("late", clutch=False, t=61.0))  # past the bound: the silent ones go
    assert len(arb._clutch) == 2 and arb.owner("relative") == "held"
    arb.offer(message("held", t=61.5))  # still held: no edge, nothing forgotten
    assert arb.status(now=61.5)["relative"].state == "following"


def test_the_readme_shows_the_same_reference_client():
    """The README's copy of the client is the one tested above, byte for byte."""
    assert reference_client() in (ROOT / "README.md").read_text()


def test_speed_limits_cap_pose_targets_at_the_rate_limit_and_bases_at_their_own():
    """One rule for the headless loop and the viewer (``input_stream.speed_limits``)."""
    import dualarm_qp as dq
    from dualarm_qp.teleop.input_stream import available_targets, speed_limits

    system = dq.load_system("dual_ur5_omni")  # omni bases
    lim = speed_limits(system, available_targets(system), 0.3, 1.5)
    assert lim["relative"] == lim["reference"] == (0.3, 1.5)
    for name, (base, _, _) in zip(("base_a", "base_b"), system.bases, strict=True):
        assert lim[name] == (base.max_linear, base.max_angular)
    fixed = dq.load_system("dual_ur5_omni", base="fixed")
    assert set(speed_limits(fixed, available_targets(fixed), 0.3, 1.5)) == {"relative", "reference"}


def test_a_client_closed_right_after_its_release_still_delivers_it():
    # A device's last message is its release; closing at once must not drop it.
    for trial in range(10):
        with InputServer(port=0) as server:
            client = InputClient("127.0.0.1", server.port, device=f"d{trial}")
            got = []
            end = time.monotonic() + 10
            while not got and time.monotonic() < end:  # connected: a message gets through
                client.twist("relative", [0.01, 0, 0, 0, 0, 0])
                time.sleep(0.01)
                got = server.poll()
            assert got
            for _ in range(50):  # a queue behind the release, as a busy device has
                client.twist("relative", [0.01, 0, 0, 0, 0, 0])
            client.release("relative")
            client.close()
            last = []
            end = time.monotonic() + 5
            while time.monotonic() < end and not (last and not last[-1].clutch):
                last += server.poll()
                time.sleep(0.01)
            assert last and not last[-1].clutch, f"trial {trial}: the release was dropped"
