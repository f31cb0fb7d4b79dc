"""The network plant against the fake driver in another process, and both against bad input.

Every driver runs as ``python -m dualarm_qp.plants.drivers.fake`` on 127.0.0.1 with free ports,
with a ``--duration`` bound, and is killed in a ``finally``; every loop here is bounded in time. Raw
ZeroMQ sockets play the other side where a test needs to send what no honest peer would.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import hmac
import importlib.util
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
import pytest

import dualarm_qp
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.plants.network import NetworkPlant
from dualarm_qp.plants.registry import make_plant
from dualarm_qp.preset import load_system
from dualarm_qp.tools.scenario import STATUSES, Scenario
from dualarm_qp.transport import protocol as proto

msgpack = pytest.importorskip("msgpack")
zmq = pytest.importorskip("zmq")

ROOT = Path(dualarm_qp.__file__).resolve().parent.parent
TOKEN = "s3cret-for-tests"
BOUND = 60.0  # s: every driver exits by itself after this, whatever the test does


class Driver:
    """A fake driver process and the endpoints it printed."""

    def __init__(self, proc: subprocess.Popen, lines: queue.Queue, ready: dict):
        self.proc, self.lines, self.ready = proc, lines, ready
        self.state_port = int(ready["state"].rsplit(":", 1)[1])
        self.command_port = int(ready["command"].rsplit(":", 1)[1])

    def options(self, **extra) -> dict:
        return {"state_port": self.state_port, "command_port": self.command_port, **extra}

    def stop(self) -> dict:
        """SIGTERM, and the counters the driver prints on its way out."""
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=20)
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self.lines.get(timeout=2))
        exits = [json.loads(line) for line in out if line.startswith('{"exit"')]
        assert exits, f"no exit line from the driver: {out}"
        return exits[-1]


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    cmd = [sys.executable, "-m", "dualarm_qp.plants.drivers.fake", *args]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )


@contextlib.contextmanager
def fake_driver(*args: str):
    proc = _spawn("--state-port", "0", "--command-port", "0", "--duration", str(BOUND), *args)
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True)
    reader.start()
    try:
        try:
            first = lines.get(timeout=60)
        except queue.Empty:
            pytest.fail("the fake driver printed nothing within 60 s")
        ready = json.loads(first)
        assert ready["ready"] and ready["state"].startswith("tcp://127.0.0.1:")
        yield Driver(proc, lines, ready)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=20)
        for pipe in (proc.stdout, proc.stderr):
            pipe.close()


@pytest.fixture(autouse=True)
def _no_token_in_env(monkeypatch):
    monkeypatch.delenv(proto.TOKEN_ENV, raising=False)


SCENARIO = """
name = "network_line"
system = "dual_ur5_omni"
base = "omni"
dt = {dt}
duration = 2.5
plant = "network"
[metrics]
start = 0.2
[plant_options]
state_port = {state_port}
command_port = {command_port}
watchdog = 500
[relative]
[[relative.segments]]
type = "line"
start = 0.2
end = 1.2
to = [0.05, 0.0, -0.03]
[reference]
[[reference.segments]]
type = "line"
start = 0.2
end = 1.5
to = [0.0, 0.1, 0.0]
"""


def test_a_scenario_runs_over_the_network(tmp_path):
    """A scenario with ``plant = "network"`` tracks a moving target through the fake driver.

    The loop is asynchronous: the driver integrates each command from when it arrives, at its
    own 1 kHz clock, and the state the controller sees is up to a driver period (plus the
    transport) old, more when this shared machine is busy. While the targets move, the
    relative task's error, 4e-5 m with the kinematic plant, was 6e-4 m here with the machine
    idle and 1.4e-2 m with a load average of 12 on its 2 cores: we allow 3 cm (the reference
    task, the secondary one, lags its line by ~3.5 mm with either plant). Once the targets
    hold, the errors settle where the kinematic plant's do, within 1 mm.
    """
    with fake_driver("--base", "omni") as driver:
        path = tmp_path / "network_line.toml"
        path.write_text(SCENARIO.format(dt=0.005, **driver.options()))
        sc = Scenario.load(path)
        plants = []

        def keep():
            plants.append(Scenario.make_plant(sc))
            return plants[-1]

        sc.make_plant = keep
        result = sc.run()
        counters = driver.stop()
    (plant,) = plants
    log = result.log
    codes = [STATUSES[s] for s in log.status]
    assert "plant_fault" not in codes and codes.count("ok") > 0.95 * len(codes)
    assert plant.fault is None and plant.received > 300  # the run took real time
    assert not any(plant.dropped.values())
    moved = np.linalg.norm(log.tool_b[-1] - log.tool_b[0])
    assert moved > 0.05  # the bases and arms really moved the robot
    assert np.abs(log.v_measured).max() > 0.01
    w = log.t >= 0.2
    # Load sets these (measured 1.4 and 4.3 mm at a load average of 12); 3 cm is about half
    # of what the targets travel (5.8 cm relative, 10 cm reference), which a plant that
    # applied nothing would be off by at the end of the lines.
    assert log.relative_position_error[w].max() < 3e-2
    assert log.reference_position_error[w].max() < 3e-2
    kin = dataclasses.replace(sc, plant="kinematic", plant_options={}).run().log
    assert log.relative_position_error[-1] < kin.relative_position_error[-1] + 1e-3
    assert log.reference_position_error[-1] < kin.reference_position_error[-1] + 1e-3
    # The driver applied what it was sent and dropped nothing malformed (a "stale" or two at
    # the start is legitimate: a first controller tick may take long).
    bad = {k: n for k, n in counters["dropped"].items() if n and k != "stale"}
    assert not bad, bad
    assert counters["applied"] > 200
    # The driver's q is the last state the loop read plus what it integrated since: measured
    # 6.9e-4 rad apart (load 12), with the robot settled on held targets; 5e-3 is 7x that.
    assert np.allclose(counters["q"], log.q[-1], atol=5e-3)
    stats = plant.stats()
    # Round trips at loopback: measured p50 4.6 ms, p99 21 ms at load 12 (the driver's period
    # is 1 ms, the loop's 5 ms); a plant that reads old states from a queue would grow them
    # without bound. 50 ms is 10x the median.
    assert stats["round_trips"] > 100 and 0 < stats["round_trip_ms"]["p50"] < 50.0
    # Counted, not timed (a driver catching up after a stall publishes in bursts, so a windowed
    # rate read 1.78 kHz once): a plant counting a state twice would receive more than the
    # driver published, one losing most of them less than a fifth; and it measures a rate.
    assert 0.2 * counters["published"] < plant.received <= counters["published"], (
        plant.received,
        counters["published"],
    )
    assert plant.rate_hz > 0


def test_killing_the_driver_trips_the_watchdog_and_the_safe_stop(tmp_path):
    """SIGKILL the driver mid-run: within the watchdog time (+ 1 s of slack for this busy
    machine) the plant reports why, and the loop's next tick is the controller's safe stop."""
    with fake_driver("--base", "fixed") as driver:
        path = tmp_path / "network_line.toml"
        path.write_text(
            SCENARIO.format(dt=0.005, **driver.options()).replace('base = "omni"', 'base = "fixed"')
        )
        sc = Scenario.load(path)
        q0, rel, ref = sc.start_configuration()
        ctrl = sc.variants[0].controller.build(sc.system, sc.dt, with_reference=True)
        # 250 ms rather than the default 100: a driver stalled by this busy machine must not
        # trip it before the kill.
        plant = NetworkPlant(sc.system, watchdog=250, **driver.options())
        try:
            plant.reset(q0)
            t_kill = t_fault = None
            statuses = []
            after = 0  # ticks since the fault
            t_end = time.monotonic() + 20.0
            k = 0
            t_start = window = None  # this tick's start; the detecting and previous ticks' span
            while time.monotonic() < t_end and after < 5:
                t_prev, t_start = t_start, time.monotonic()
                t = k * sc.dt
                q, _, _ = plant.read()
                ctrl.set_relative_target(*rel.sample(t))
                ctrl.set_reference_target(*ref.sample(t))
                v = ctrl.step(q) if plant.fault is None else ctrl.stop(q, plant.fault)
                statuses.append(ctrl.last.status)
                plant.send(v)
                plant.advance(sc.dt)
                k += 1
                if k == 60:
                    driver.proc.send_signal(signal.SIGKILL)
                    t_kill = time.monotonic()
                if plant.fault is not None:
                    if t_fault is None:
                        t_fault = time.monotonic()
                        window = t_fault - t_prev
                    after += 1
        finally:
            plant.close()
    assert t_kill is not None and t_fault is not None, "the watchdog never fired"
    assert t_fault > t_kill
    assert "no valid state" in plant.fault and "(watchdog 250 ms)" in plant.fault
    silent_ms = float(plant.fault.split(" for ")[1].split(" ms")[0])
    # Fired on the first check past the watchdog time, counted in ticks, not against a
    # wall-clock window: the previous tick's check saw less than 250 ms of silence, so the
    # silence reported is at most 250 ms plus the span of that tick and this one.
    assert 250 < silent_ms < 250 + 1e3 * window, (silent_ms, window)
    assert "plant_fault" not in statuses[:60], plant.fault
    first = statuses.index("plant_fault")
    assert set(statuses[first:]) == {"plant_fault"}
    assert "no valid state" in ctrl.last.message and "safe stop" in ctrl.last.message
    assert not v.any()  # no acceleration limit: the stop is immediate


# -- malformed states, sent to the plant from raw sockets ---------------------------------------
class RawDriver:
    """The driver's two sockets, bound on free loopback ports, driven by the test."""

    def __init__(self, system, token: str | None = TOKEN):
        self.system = system
        self.token = token.encode() if token else None
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.PUB)
        self.sub = self.ctx.socket(zmq.SUB)
        for s in (self.pub, self.sub):
            s.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.pub.bind("tcp://127.0.0.1:*")
        self.sub.bind("tcp://127.0.0.1:*")
        self.state_port = int(self.pub.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self.command_port = int(self.sub.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self.session = proto.new_session()
        self.seq = -1
        self.echo = None
        self.q = system.neutral()

    def state(self, q=None, **over) -> dict:
        self.seq += 1
        msg = {
            "type": "state",
            "version": 1,
            "session": self.session,
            "seq": self.seq,
            "stamp": time.monotonic(),
            "q_names": proto.q_names(self.system),
            "v_names": list(self.system.velocity_names),
            "q": (self.q if q is None else q).tolist(),
            "v": [0.0] * self.system.nv,
            "echo": self.echo,
        }
        msg.update(over)
        return msg

    def frames(self, msg, token: bytes | str | None = "own") -> list[bytes]:
        payload = msgpack.packb(msg) if not isinstance(msg, bytes) else msg
        key = self.token if token == "own" else token
        return [payload, hmac.new(key, payload, hashlib.sha256).digest() if key else b""]

    def publish(self, frames: list[bytes]) -> None:
        self.pub.send_multipart(frames)

    def answer(self) -> None:
        """Echo the newest command, then publish a valid state."""
        with contextlib.suppress(zmq.Again):
            while True:
                payload = self.sub.recv_multipart(zmq.NOBLOCK)[0]
                c = msgpack.unpackb(payload)
                self.echo = {"session": c["session"], "seq": c["seq"], "stamp": c["stamp"]}
        self.publish(self.frames(self.state()))

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def _reset_against(raw: RawDriver, plant: NetworkPlant, q) -> None:
    """``plant.reset(q)`` in a thread while ``raw`` answers, bounded."""
    errors = []

    def reset():
        try:
            plant.reset(q)
        except Exception as exc:
            errors.append(exc)

    th = threading.Thread(target=reset, daemon=True)
    th.start()
    t_end = time.monotonic() + 15
    while th.is_alive() and time.monotonic() < t_end:
        raw.answer()
        time.sleep(0.002)
    th.join(timeout=5)
    assert not th.is_alive() and not errors, errors


def _drain_until(plant: NetworkPlant, done, timeout: float = 10.0, publish=None) -> None:
    t_end = time.monotonic() + timeout
    while not done() and time.monotonic() < t_end:
        if publish is not None:
            publish()
        plant.advance(0.005)
    assert done(), (plant.dropped, plant.received)


def test_malformed_states_are_dropped_counted_and_never_applied():
    system = load_system("dual_ur5_omni", base="omni")
    raw = RawDriver(system)
    plant = NetworkPlant(
        system, token=TOKEN, watchdog=60_000, state_port=raw.state_port,
        command_port=raw.command_port,
    )  # fmt: skip
    try:
        _reset_against(raw, plant, system.neutral())
        _drain_until(plant, lambda: not plant._sub.poll(50))
        # The out-of-order state below takes the seq before the last one: a reset that needed
        # a single state leaves seq 0, and -1 would be a schema error, so one more state first.
        before = plant.received
        raw.publish(raw.frames(raw.state(raw.q)))
        _drain_until(plant, lambda: plant.received > before)
        assert raw.seq >= 1
        received, base = plant.received, plant.dropped
        good = raw.q.copy()
        bad_q = good + 0.5
        nan_q = bad_q.copy()
        nan_q[3] = math.nan
        names = proto.q_names(system)
        names[3], names[4] = names[4], names[3]
        last = raw.seq
        sends = [
            ("frames", [b"garbage"]),
            ("frames", [*raw.frames(raw.state(bad_q)), b"extra"]),
            ("auth", raw.frames(raw.state(bad_q), token=b"another token")),
            ("auth", raw.frames(raw.state(bad_q), token=None)),  # unsigned
            ("auth", [raw.frames(raw.state(bad_q))[0], b"\x00" * 32]),
            ("decode", raw.frames(b"\xc1 not msgpack")),
            ("decode", raw.frames([1, 2, 3])),
            ("type", raw.frames(raw.state(bad_q, type="command"))),
            ("version", raw.frames(raw.state(bad_q, version=2))),
            # q of the wrong length and NaN come from another session here: from the driver's
            # own session they fault the plant (tests/plants/test_hostile_plant.py)
            ("schema", raw.frames(raw.state(bad_q[:-1], session=raw.session + 1))),
            ("schema", raw.frames(raw.state(v=["fast"] * system.nv))),
            ("schema", raw.frames(raw.state(bad_q, seq="7"))),
            ("schema", raw.frames(raw.state(bad_q, echo=[1, 2]))),
            ("names", raw.frames(raw.state(bad_q, q_names=names))),
            ("nonfinite", raw.frames(raw.state(nan_q, session=raw.session + 1))),
            ("nonfinite", raw.frames(raw.state(bad_q, stamp=math.inf, session=raw.session + 2))),
            ("session", raw.frames(raw.state(bad_q, session=raw.session + 1))),
            ("duplicate", raw.frames(raw.state(bad_q, seq=last))),
            ("out_of_order", raw.frames(raw.state(bad_q, seq=last - 1))),
        ]
        for _, frames in sends:
            raw.publish(frames)
        good[2] += 0.01  # then a valid one: it is the one applied
        raw.seq = last
        raw.publish(raw.frames(raw.state(good)))
        _drain_until(plant, lambda: plant.received > received)
        _drain_until(plant, lambda: sum(plant.dropped.values()) - sum(base.values()) >= len(sends))
        want = dict.fromkeys(proto.DROP_REASONS, 0)
        for reason, _ in sends:
            want[reason] += 1
        got = {k: plant.dropped[k] - base[k] for k in want}
        assert got == want
        assert plant.received == received + 1 and plant.fault is None
        q, _, _ = plant.read()
        assert np.array_equal(q, good)
    finally:
        plant.close()
        raw.close()


def test_the_watchdog_latches_until_reset():
    """A driver quiet for longer than the watchdog faults the plant, and says what it dropped
    meanwhile; fresh states do not clear the fault, an explicit reset does."""
    system = load_system("dual_ur5_omni", base="fixed")
    raw = RawDriver(system)
    plant = NetworkPlant(
        system, token=TOKEN, watchdog=300, state_port=raw.state_port,
        command_port=raw.command_port,
    )  # fmt: skip
    try:
        _reset_against(raw, plant, system.neutral())
        t_end = time.monotonic() + 10
        while plant.fault is None and time.monotonic() < t_end:
            raw.publish(raw.frames(raw.state(), token=b"an impostor"))
            plant.advance(0.01)
        assert plant.fault is not None
        assert "(watchdog 300 ms); dropped meanwhile: {'auth': " in plant.fault
        fault = plant.fault
        received = plant.received
        _drain_until(plant, lambda: plant.received > received + 3, publish=raw.answer)
        assert plant.fault == fault  # latched
        _reset_against(raw, plant, system.neutral())
        assert plant.fault is None
        plant.advance(0.01)
        assert plant.fault is None
    finally:
        plant.close()
        raw.close()


# -- malformed commands, sent to the fake driver from raw sockets -------------------------------
class RawPlant:
    def __init__(self, driver: Driver, system, token: str | None = TOKEN):
        self.system, self.token = system, token.encode() if token else None
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.pub = self.ctx.socket(zmq.PUB)
        for s in (self.sub, self.pub):
            s.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(f"tcp://127.0.0.1:{driver.state_port}")
        self.pub.connect(f"tcp://127.0.0.1:{driver.command_port}")
        self.session, self.seq, self.latest = proto.new_session(), -1, None

    def poll_state(self) -> dict | None:
        with contextlib.suppress(zmq.Again):
            while True:
                payload, _ = self.sub.recv_multipart(zmq.NOBLOCK)
                self.latest = msgpack.unpackb(payload)
        return self.latest

    def command(self, v=None, **over) -> dict:
        self.seq += 1
        s = self.latest
        msg = {
            "type": "command",
            "version": 1,
            "session": self.session,
            "seq": self.seq,
            "stamp": time.monotonic(),
            "v_names": list(self.system.velocity_names),
            "v": (np.zeros(self.system.nv) if v is None else v).tolist(),
            "echo": {"session": s["session"], "seq": s["seq"], "stamp": s["stamp"]},
        }
        msg.update(over)
        return msg

    def frames(self, msg, token="own") -> list[bytes]:
        payload = msgpack.packb(msg) if not isinstance(msg, bytes) else msg
        key = self.token if token == "own" else token
        return [payload, hmac.new(key, payload, hashlib.sha256).digest() if key else b""]

    def handshake(self, timeout: float = 15.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            s = self.poll_state()
            if s and s["echo"] and s["echo"]["session"] == self.session:
                return
            if s:
                self.pub.send_multipart(self.frames(self.command()))
            time.sleep(0.002)
        pytest.fail("the driver never echoed this raw plant's commands")

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def test_malformed_commands_are_dropped_counted_and_never_applied():
    system = load_system("dual_ur5_omni", base="omni")
    # A long command timeout, so that a stall of this busy machine cannot make the valid
    # commands below stale; the stale ones are older than it.
    with fake_driver("--base", "omni", "--token", TOKEN, "--command-timeout", "2000") as driver:
        raw = RawPlant(driver, system)
        try:
            raw.handshake()
            fast = np.full(system.nv, 0.2)
            nan_v = fast.copy()
            nan_v[1] = math.nan
            names = list(system.velocity_names)
            names[0], names[1] = names[1], names[0]
            s = raw.poll_state()
            old = {"session": s["session"], "seq": s["seq"], "stamp": s["stamp"] - 10.0}
            other = {"session": s["session"] + 1, "seq": s["seq"], "stamp": s["stamp"]}
            future = {"session": s["session"], "seq": s["seq"] + 10**6, "stamp": s["stamp"]}
            intruder = proto.new_session()
            sends = [
                ("frames", [b"garbage"]),
                ("auth", raw.frames(raw.command(fast), token=b"wrong token")),
                ("auth", raw.frames(raw.command(fast), token=None)),
                ("auth", [raw.frames(raw.command(fast))[0], b"\x01" * 32]),
                ("decode", raw.frames(b"\xc1\xc1")),
                ("type", raw.frames(raw.command(fast, type="state"))),
                ("version", raw.frames(raw.command(fast, version=0))),
                ("schema", raw.frames(raw.command(fast[:-1]))),
                ("schema", raw.frames(raw.command(fast, stamp="now"))),
                ("names", raw.frames(raw.command(fast, v_names=names))),
                ("nonfinite", raw.frames(raw.command(nan_v))),
                ("stale", raw.frames(raw.command(fast, echo=None))),
                ("stale", raw.frames(raw.command(fast, echo=old))),
                ("stale", raw.frames(raw.command(fast, echo=other))),
                ("stale", raw.frames(raw.command(fast, echo=future))),
            ]
            for _, frames in sends:
                raw.pub.send_multipart(frames)
            # Sequence rules need a valid command first; a second controller is refused
            # while this one is in charge.
            raw.poll_state()
            valid = raw.command()
            raw.pub.send_multipart(raw.frames(valid))
            raw.pub.send_multipart(raw.frames(raw.command(fast, seq=valid["seq"])))
            raw.pub.send_multipart(raw.frames(raw.command(fast, seq=valid["seq"] - 1)))
            raw.pub.send_multipart(raw.frames(raw.command(fast, session=intruder)))
            sends += [("duplicate", None), ("out_of_order", None), ("session", None)]
            # Keep commanding zero for a while: the robot must not have moved at all.
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                raw.poll_state()
                raw.pub.send_multipart(raw.frames(raw.command()))
                time.sleep(0.005)
            q_seen = raw.poll_state()["q"]
        finally:
            raw.close()
        counters = driver.stop()
    want = dict.fromkeys(proto.DROP_REASONS, 0)
    for reason, _ in sends:
        want[reason] += 1
    assert counters["dropped"] == want
    neutral = system.neutral().tolist()
    assert counters["q"] == neutral and q_seen == neutral  # exactly: only zeros were applied


# -- configuration errors -----------------------------------------------------------------------
@pytest.mark.parametrize("bind", ["0.0.0.0", "192.0.2.7", "*"])
def test_the_driver_refuses_a_network_address_without_a_token(bind):
    proc = _spawn("--bind", bind, "--state-port", "0", "--command-port", "0", "--duration", "5")
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=20)
    assert proc.returncode == 2 and not out
    assert "--bind" in err and "not a loopback address" in err and "--token" in err


def test_the_plant_refuses_a_network_host_without_a_token():
    system = load_system("dual_ur5_omni", base="fixed")
    for host in ("192.0.2.7", "robot.example", "0.0.0.0"):
        with pytest.raises(DualArmError, match=r"option 'host'.*not a loopback.*token"):
            NetworkPlant(system, host=host)
    NetworkPlant(system, host="192.0.2.7", token=TOKEN).close()  # connects lazily: no traffic
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        NetworkPlant(system, host=host).close()


def test_a_wrong_token_is_dropped_and_counted_on_both_sides():
    system = load_system("dual_ur5_omni", base="fixed")
    with fake_driver("--base", "fixed", "--token", TOKEN) as driver:
        plant = NetworkPlant(system, token="not the token", connect_timeout=1.0, **driver.options())
        try:
            with pytest.raises(DualArmError, match=r"none valid \(the tokens differ\?\).*'auth'"):
                plant.reset(system.neutral())
            assert plant.dropped["auth"] > 0 and plant.received == 0
        finally:
            plant.close()
        counters = driver.stop()
    assert counters["dropped"]["auth"] > 0 and counters["applied"] == 0


def test_mismatched_names_and_a_robot_elsewhere_are_refused_clearly():
    fixed = load_system("dual_ur5_omni", base="fixed")
    omni = load_system("dual_ur5_omni", base="omni")
    start = fixed.neutral()
    start[1] += 0.3  # A.joint2
    with fake_driver("--base", "fixed", "--initial-q", ",".join(map(str, start))) as driver:
        others = [(omni, "entry 0 is 'A.joint1' there and 'A.x' here")]
        others.append((load_system("ur5_srs7_omni", base="fixed"), "missing there: ['B.joint7']"))
        for system, why in others:
            plant = NetworkPlant(system, **driver.options())
            try:
                with pytest.raises(DualArmError, match="serves another system") as info:
                    plant.reset(system.neutral())
            finally:
                plant.close()
            assert "'q_names'" in str(info.value) and why in str(info.value)
        plant = NetworkPlant(fixed, **driver.options())
        try:
            with pytest.raises(DualArmError, match=r"not at the requested.*A\.joint2 is") as info:
                plant.reset(fixed.neutral())
            assert "--initial-q" in str(info.value)
            plant.reset(start)  # where the robot is: fine
            q, v, _ = plant.read()
            assert np.allclose(q, start) and not v.any() and plant.fault is None
        finally:
            plant.close()


@pytest.mark.parametrize(
    "option, value",
    [
        ("watchdog", -1),
        ("watchdog", "fast"),
        ("watchdog", math.nan),
        ("state_port", 70000),
        ("command_port", 0),
        ("command_port", proto.DEFAULT_STATE_PORT),  # the same as state_port
        ("token", 3),
        ("token", ""),
        ("host", ""),
        ("connect_timeout", 0),
        ("reset_tolerance", -0.1),
        ("latency_samples", 0),
    ],
)
def test_bad_plant_options_are_named(option, value):
    system = load_system("dual_ur5_omni", base="fixed")
    with pytest.raises(DualArmError, match=f"'{option}'"):
        make_plant("network", system, 0.01, **{option: value})


def test_an_unknown_plant_option_names_plant_options(tmp_path):
    path = tmp_path / "s.toml"
    text = SCENARIO.format(dt=0.01, state_port=5560, command_port=5561)
    path.write_text(text.replace("watchdog = 500", "warp = 2"))
    with pytest.raises(ConfigError, match="plant_options.*warp"):
        Scenario.load(path).run()


def test_driver_arguments_are_checked():
    cases = [
        (["--state-port", "70000"], "--state-port"),
        (["--state-port", "6000", "--command-port", "6000"], "must differ"),
        (["--initial-q", "1,2,3"], "--initial-q"),
        (["--rate", "0"], "--rate"),
        (["--duration", "-1"], "--duration"),
        (["--system", "no_such_robot"], "unknown preset"),
    ]
    if importlib.util.find_spec("dualarm_qp.plants.mujoco") is None:
        cases.append((["--sim", "mujoco"], "--sim mujoco is not available"))
    for args, message in cases:
        # Free ports and a bound, should a case wrongly start (later flags win).
        proc = _spawn("--state-port", "0", "--command-port", "0", "--duration", "5", *args)
        try:
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=20)
        assert proc.returncode == 2 and message in err, (args, err)


def test_the_viewer_loop_drives_a_network_plant():
    """``dualarm-qp web --plant network`` at the control loop's level: the viewer's loop sends
    its commands to the fake driver and steps from the states it receives; a relative goal
    from the gizmo is tracked; the panel's plant line names the network plant."""
    import time as _time

    from dualarm_qp.web.control_loop import ControlLoop
    from dualarm_qp.web.control_process import ControlProcess
    from dualarm_qp.web.shared_state import pose_from7, pose_to7

    with fake_driver("--base", "omni") as driver:
        options = driver.options(watchdog=500)
        proc = ControlProcess("dual_ur5_omni", rate=500.0, plant="network", plant_options=options)
        lp = ControlLoop(
            "dual_ur5_omni", 500.0, proc.state, proc.cmd, [], "network", options,
            io={"input_port": None},
        )  # fmt: skip
        try:

            def run(seconds):
                end = _time.monotonic() + seconds
                nxt = _time.perf_counter()
                while _time.monotonic() < end:
                    lp.safe_tick()
                    nxt += lp.dt
                    _time.sleep(max(0.0, nxt - _time.perf_counter()))

            run(0.5)
            m = proc.read()
            assert m.text("plant").startswith("network"), m.text("plant")
            assert m.text("plant_fault") == ""
            start = pose_from7(m.f.rel_goal.copy())
            goal = start * pin.SE3(np.eye(3), np.array([0.03, -0.02, 0.02]))
            proc.set_relative_goal(pose_to7(goal))
            run(3.0)
            m = proc.read()
            measured = pose_from7(m.f.rel_pose.copy())
            assert np.linalg.norm(measured.translation - goal.translation) < 2e-3
            assert m.text("plant_fault") == "" and lp.plant.received > 500
        finally:
            lp.close_io()
            if lp.plant is not None:
                lp.plant.close()
            proc.close()
        counters = driver.stop()
    assert counters["applied"] > 500
