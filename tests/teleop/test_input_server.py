"""The input stream's server (dualarm_qp.teleop.input_server): what it drops, end to end from a
device process into a teleop loop (malformed, unauthenticated, out of order, another session:
counted, never applied), and alone (loopback by default, the per-poll bound, device sessions,
the age window, a release sent just before close), and its latency statistics. Every wait is
bounded; no assertion is on a duration.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.teleop.input_server import INPUT_DROP_REASONS, InputServer, LatencyStats
from dualarm_qp.teleop.messages import DEFAULT_INPUT_PORT
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import INPUT_BUDGET

from input_harness import (
    TOKEN,
    ee,
    input_map,
    make_loop,
    pose,
    receive,
    rel,
    run,
    sender,
    settle,
    status,
)

pytestmark = pytest.mark.timeout(300)


# -- bad messages, end to end ----------------------------------------------------------------------
def test_malformed_out_of_order_and_stale_sessions_are_dropped_never_applied(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # Honest: out to +10 cm and back.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        send(op="pose", device="hand", target="relative", values=pose())
        honest = receive(server, 2)
        run(loop, 5, honest)
        applied = time.monotonic()  # the ramp started at the first of those ticks
        # The goal's ramp from one sample to the next lasts the (wall-clock) interval between
        # their arrivals, up to 0.15 s on a loaded machine; the takeover below anchors the new
        # session where the goal is then, so the ramp ends first.
        ramp = min(max(honest[1].received - honest[0].received, 1e-3), 0.15)
        while time.monotonic() < applied + ramp + 0.01:
            run(loop, 1)
        bad = {
            "frames": [dict(op="raw", frames=["00"])],
            "auth": [dict(op="signed", map=input_map(), token="someone-else")],
            "decode": [
                dict(op="raw", frames=["c1", ""]),  # 0xc1: never used in msgpack
                dict(op="raw", frames=["93010203", ""]),  # a msgpack list
            ],
            "type": [dict(op="signed", map=input_map(type="command"))],
            "version": [dict(op="signed", map=input_map(version=3))],
            "schema": [
                dict(op="signed", map=input_map(clutch=...)),
                dict(op="signed", map=input_map(clutch=1)),
                dict(op="signed", map=input_map(pose=[0.3, 0, 0, 0, 0, 1])),
                dict(op="signed", map=input_map(pose=[0.3, 0, 0, 0, 0, 0, 2.0])),
                dict(op="signed", map=input_map(twist=[0.0] * 6)),
                dict(op="signed", map=input_map(pose=..., twist=...)),
                dict(op="signed", map=input_map(target="elbow")),
                dict(op="signed", map=input_map(device="")),
                dict(op="signed", map=input_map(frame="camera")),
                dict(op="signed", map=input_map(seq=-1)),
                dict(op="signed", map=input_map(stamp="now")),
            ],
            "nonfinite": [dict(op="signed", map=input_map(pose=[math.nan, 0, 0, 0, 0, 0, 1]))],
            "target": [dict(op="signed", map=input_map(target="base_b", pose=[1.0, 0.0, 0.0]))],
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
                    m = input_map(device="intruder", seq=seq, pose=pose(x=0.1 * seq))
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


# -- the server alone ------------------------------------------------------------------------------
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


# -- latency ---------------------------------------------------------------------------------------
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
