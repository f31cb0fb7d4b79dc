"""The network plant against a driver that lies about the robot: the plausibility layer.

Each driver is ``python -m dualarm_qp.plants.drivers.fake`` in its own process on 127.0.0.1 (free
ports, a ``--duration`` bound, killed in a ``finally``), told by ``--fault`` to corrupt the
states it publishes from ``--fault-at`` s after its first applied command while the simulated
robot moves on as commanded. The loop is the one every loop of the project runs: read, step
the controller (or its safe stop once the plant faults), send, advance; every loop here is
bounded in ticks and time. For each fault: the plant faults naming the kind, the controller's
next ticks are the safe stop (zero velocity: no acceleration limit), the counter rose, and no
implausible q ever reached the controller. Healthy drivers (1 kHz and 250 Hz, with latency and
jitter) never fault.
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
import pytest

import dualarm_qp
from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.network import NetworkPlant
from dualarm_qp.plants.state_check import IMPLAUSIBLE, StateCheck
from dualarm_qp.preset import load_system
from dualarm_qp.tools.scenario_file import ControllerOptions
from dualarm_qp.transport import protocol as proto

pytest.importorskip("msgpack")
pytest.importorskip("zmq")

ROOT = Path(dualarm_qp.__file__).resolve().parent.parent
BOUND = 60.0  # s: every driver exits by itself after this
DT = 0.002  # s: the loop's period
JOINT = "A.joint2"  # the joint the faults concern


@contextlib.contextmanager
def driver(*args: str):
    """A fake driver process; yields ``(proc, lines, ports)``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    cmd = [sys.executable, "-m", "dualarm_qp.plants.drivers.fake", "--state-port", "0"]
    cmd += ["--command-port", "0", "--duration", str(BOUND), *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        try:
            ready = json.loads(lines.get(timeout=60))
        except queue.Empty:
            pytest.fail(f"the fake driver printed nothing within 60 s: {proc.stderr.read()}")
        ports = {
            "state_port": int(ready["state"].rsplit(":", 1)[1]),
            "command_port": int(ready["command"].rsplit(":", 1)[1]),
        }
        yield proc, lines, ports
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=20)
        for pipe in (proc.stdout, proc.stderr):
            pipe.close()


def run(args, seconds: float, imposed: dict | None = None, moving: bool = False,
        base: str = "fixed", after: int = 25, acceleration: bool = False,
        **options) -> dict:  # fmt: skip
    """Drive the fake driver started with ``args`` for at most ``seconds`` (and at most
    ``after`` ticks past a fault); what the loop saw and sent, tick by tick."""
    system = load_system("dual_ur5_omni", base=base)
    q0 = system.neutral()
    ctrl = ControllerOptions(acceleration_limit=acceleration).build(system, DT, with_reference=True)
    T23, T02 = system.relative_pose(q0), system.reference_pose(q0)
    for name, value in (imposed or {}).items():
        ctrl.set_joint_velocity(name, value)
    out = {"q": [], "v": [], "status": [], "message": [], "t": [], "fault_tick": None}
    with driver("--base", base, *args) as (proc, lines, ports):
        # A 500 ms watchdog, not the default 100: a driver stalled by this shared machine must
        # not trip it before the fault under test.
        plant = NetworkPlant(system, watchdog=500, **ports, **options)
        try:
            plant.reset(q0)
            t_start = time.monotonic()
            k = 0
            while time.monotonic() - t_start < seconds and k < seconds / DT:
                t = k * DT
                q, _, _ = plant.read()
                if moving:  # a slow circle of B's tool in A's hand, and a sway of A's hand
                    s, c = math.sin(2 * math.pi * 0.5 * t), math.cos(2 * math.pi * 0.5 * t)
                    ctrl.set_relative_target(T23 * pin.SE3(np.eye(3), 0.03 * np.r_[s, c - 1, 0]))
                    ctrl.set_reference_target(T02 * pin.SE3(np.eye(3), 0.04 * np.r_[0, s, 0]))
                else:
                    ctrl.set_relative_target(T23)
                    ctrl.set_reference_target(T02)
                if "A.joint6" in (imposed or {}) and moving:
                    ctrl.set_joint_velocity("A.joint6", 1.5 * math.sin(2 * math.pi * t))
                v = ctrl.step(q) if plant.fault is None else ctrl.stop(q, plant.fault)
                out["q"].append(q)
                out["v"].append(v)
                out["status"].append(ctrl.last.status)
                out["message"].append(ctrl.last.message)
                out["t"].append(time.monotonic())
                plant.send(v)
                plant.advance(DT)
                k += 1
                if plant.fault is not None and out["fault_tick"] is None:
                    out["fault_tick"] = k  # the first tick that sees the fault is tick k
                if out["fault_tick"] is not None and k - out["fault_tick"] >= after:
                    break
            out["stats"] = plant.stats()
            out["fault"] = plant.fault
            out["implausible"] = plant.implausible
            out["disconnects"] = plant.disconnects
            out["last_stamp"] = float(plant._latest["stamp"])  # the newest state applied
        finally:
            plant.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        printed = []
        with contextlib.suppress(queue.Empty):
            while True:
                printed.append(json.loads(lines.get(timeout=2)))
    out["injected"] = next((x for x in printed if "fault" in x and "at" in x), None)
    out["exit"] = next((x for x in printed if x.get("exit")), None)
    out["system"] = system
    out["ctrl"] = ctrl
    return out


def _assert_stopped_on(out: dict, kind: str, counter: str | None = None) -> None:
    """The plant faulted naming ``kind``; every tick from then on was the safe stop."""
    assert out["injected"] is not None, "the driver never injected its fault"
    assert out["fault_tick"] is not None, f"never faulted: {out['stats']}"
    assert kind in out["fault"], out["fault"]
    first = out["fault_tick"]
    assert "plant_fault" not in out["status"][: first - 1] or kind == "oversized"
    after = out["status"][first:]
    assert after and set(after) == {"plant_fault"}, after
    assert all(kind in m for m in out["message"][first:])
    stops = np.array(out["v"][first:])
    assert not stops.any(), "a command after the fault was not the stop"
    if counter is not None:
        assert out["implausible"][counter] >= 1, out["implausible"]
        others = {k: n for k, n in out["implausible"].items() if n and k != counter}
        assert not others, others


def _assert_no_implausible_q(out: dict, bound: float) -> None:
    """Every q the controller saw stayed within ``bound`` of the robot's neutral."""
    q = np.array(out["q"])
    assert np.isfinite(q).all()
    assert np.abs(q - q[0]).max() < bound, np.abs(q - q[0]).max()


def test_a_joint_jump_while_released_stops_the_robot():
    """The issue's case: a 0.5 rad jump on one joint with the operator released (a fixed
    target). Before the plausibility layer the controller commanded 3.15 rad/s to follow it."""
    out = run(["--fault", "jump", "--fault-at", "0.3", "--fault-joint", JOINT], 5.0)
    _assert_stopped_on(out, "jump", "jump")
    assert JOINT in out["fault"]
    _assert_no_implausible_q(out, 0.05)
    # Detected on the first corrupted state, seen by the next tick.
    assert out["implausible"]["jump"] == 1


def test_a_frozen_encoder_while_moving_stops_the_robot():
    """q stops updating while a joint is commanded to move (0.4 rad/s imposed on it)."""
    out = run(
        ["--fault", "frozen", "--fault-at", "0.3"],
        5.0,
        imposed={JOINT: 0.4},
    )
    _assert_stopped_on(out, "frozen", "frozen")
    # The whole q froze: the first entry caught may be another joint the controller moves to
    # keep B's tool in A's hand while this one turns.
    # Caught within the motion window (0.2 s) plus this machine's slack: the real joint ran on
    # for that long at 0.4 rad/s, a few hundredths of a rad (the ran 1.61 rad).
    ran = (
        out["exit"]["q"][out["system"].position_names.index(JOINT)]
        - out["q"][-1][out["system"].position_names.index(JOINT)]
    )
    assert 0 < ran < 0.4 * 0.2 + 0.1, ran


def test_with_an_acceleration_limit_the_stop_decelerates_within_it():
    """The same frozen encoder with the acceleration limit on: after the fault each command is
    the previous one moved toward zero by at most the limit's step, and it reaches zero."""
    out = run(
        ["--fault", "frozen", "--fault-at", "0.3"],
        5.0,
        imposed={JOINT: 0.4},
        acceleration=True,
        after=150,
    )
    assert out["fault_tick"] is not None and "frozen" in out["fault"], out["fault"]
    first = out["fault_tick"]
    assert set(out["status"][first:]) == {"plant_fault"}
    step = out["ctrl"].acceleration.max_change(DT)
    v = np.array(out["v"][first - 1 :])
    assert np.abs(v[0]).max() > 0.3  # it was moving when the fault came
    change = np.abs(np.diff(v, axis=0))
    assert (change <= step + 1e-12).all()
    assert (np.abs(v[1:]) <= np.abs(v[:-1]) + 1e-12).all()  # never speeding up
    assert not v[-1].any()  # and stopped


def test_drift_while_commanded_zero_stops_the_robot():
    """The joint is commanded zero (imposed), its q runs away at 0.2 rad/s."""
    out = run(["--fault", "drift", "--fault-at", "0.3", "--fault-joint", JOINT], 5.0,
              imposed={JOINT: 0.0})  # fmt: skip
    _assert_stopped_on(out, "drift", "drift")
    assert JOINT in out["fault"]
    # No bound on the q seen before the fault: drift is plausible until it passes the
    # tolerance (0.01 rad here, 50 ms at 0.2 rad/s), and a loop stalled past the command gap by
    # this busy machine starts the window over, so how much drift got through depends on it.


@pytest.mark.parametrize(
    "fault, kind",
    [("limits", "limits"), ("nan", "nonfinite"), ("length", "length"), ("stamp", "stamp")],
)
def test_a_broken_state_stops_the_robot(fault, kind):
    """q past a joint limit, NaN, q one entry short, a stamp going backwards: the first such
    state faults the plant and is not applied."""
    out = run(["--fault", fault, "--fault-at", "0.3", "--fault-joint", JOINT], 5.0)
    _assert_stopped_on(out, kind, kind)
    _assert_no_implausible_q(out, 0.05)
    assert out["implausible"][kind] == 1


def test_oversized_states_trip_the_watchdog_and_are_counted():
    """States over the plant's message bound: ZeroMQ drops the connection before any is
    parsed (counted as disconnects); no valid state comes, so the watchdog stops the robot and
    its message says the connection dropped."""
    out = run(["--fault", "oversized", "--fault-at", "0.3"], 5.0)
    why = (out["fault"], out["injected"], out["stats"])
    assert out["injected"] is not None and out["fault_tick"] is not None, why
    assert "no valid state" in out["fault"] and "connection dropped" in out["fault"], why
    assert out["disconnects"] >= 1
    first = out["fault_tick"]
    assert set(out["status"][first:]) == {"plant_fault"}
    assert not np.array(out["v"][first:]).any()
    assert not any(out["implausible"].values())


def test_one_oversized_state_costs_a_reconnect_not_the_link():
    """libzmq ends a session for good on a message over MAXMSGSIZE; the plant connects again,
    so one oversized state is dropped and counted, and the states after it are taken."""
    out = run(["--fault", "oversized", "--fault-at", "0.3", "--fault-for", "0"], 2.0)
    assert out["injected"] is not None
    assert out["fault"] is None, out["fault"]
    assert out["disconnects"] == 1
    assert not any(out["implausible"].values())
    # States kept coming after it: the newest applied is well past the injection
    assert out["last_stamp"] > out["injected"]["at"] + 0.2


@pytest.mark.parametrize(
    "args",
    [
        ["--rate", "1000"],
        ["--rate", "250", "--latency", "3", "--jitter", "4", "--seed", "2"],
        ["--rate", "1000", "--latency", "1", "--jitter", "2", "--seed", "1"],
    ],
    ids=["1kHz", "250Hz-latency-jitter", "1kHz-latency-jitter"],
)
def test_a_healthy_driver_never_faults(args):
    """The shipped fake driver, moving an omni-base robot along a circle and a sway and
    spinning a wrist (1.5 rad/s peak), faults never; the motion check saw real motion."""
    out = run(args, 3.0, imposed={"A.joint6": 0.0}, moving=True, base="omni")
    assert out["fault"] is None, out["fault"]
    assert not any(out["implausible"].values())
    assert out["stats"]["received"] > 300
    q = np.array(out["q"])
    wrist = out["system"].position_names.index("A.joint6")
    assert np.ptp(q[:, wrist]) > 0.3  # it really moved
    assert np.ptp(q[:, 0]) + np.ptp(q[:, 1]) > 1e-3  # and so did a base


def test_a_healthy_mujoco_driver_never_faults():
    """The fake driver's MuJoCo robot (servos, inertia, gravity) follows the same run closely
    enough: it steps as many fixed steps as real time holds, so a busy machine does not make
    it a robot slower than its commands."""
    pytest.importorskip("mujoco")
    out = run(["--sim", "mujoco"], 3.0, imposed={"A.joint6": 0.0}, moving=True, base="omni")
    assert out["fault"] is None, out["fault"]
    assert not any(out["implausible"].values())
    q = np.array(out["q"])
    assert np.ptp(q[:, out["system"].position_names.index("A.joint6")]) > 0.3


# -- the check itself, without a process ------------------------------------------------------
@pytest.fixture(scope="module")
def system():
    return load_system("dual_ur5_omni", base="omni")


def test_the_jump_bound_is_the_velocity_limit_over_the_stamps(system):
    check = StateCheck(system)
    q = system.neutral()
    j = system.position_names.index(JOINT)
    vmax = system.velocity_limits()[1][system.velocity_names.index(JOINT)]
    assert check.start(q, 0.0, 0.0) is None
    allow = 1.1 * vmax * (0.001 + 0.02) + 1e-3
    ok = q.copy()
    ok[j] += 0.99 * allow
    assert check.state(ok, np.zeros(system.nv), 0.001) is None
    bad = ok.copy()
    bad[j] += 1.02 * allow
    reason = check.state(bad, np.zeros(system.nv), 0.002)
    assert reason is not None and reason.startswith("jump:") and JOINT in reason
    # A base's planar displacement against its linear limit, in the world
    far = ok.copy()
    far[0] += 0.5
    assert check.state(far, np.zeros(system.nv), 0.003).startswith("jump:")
    assert check.rejected["jump"] == 2
    # The yaw wraps: -pi + e after pi - e is a small turn
    q2 = q.copy()
    q2[2] = math.pi - 1e-3
    check.start(q2, 0.0, 0.0)
    q3 = q2.copy()
    q3[2] = -math.pi + 1e-3
    assert check.state(q3, np.zeros(system.nv), 0.001) is None


def test_motion_against_commands(system):
    """Commanded motion without measured motion is 'frozen', the reverse 'drift'; following
    the commands exactly, with a base turning, is neither."""
    check = StateCheck(system)
    q = system.neutral()
    check.start(q, 0.0, 0.0)
    v = np.zeros(system.nv)
    v[:3] = [0.3, -0.2, 0.8]  # A's base: vx, vy, w
    v[system.velocity_names.index(JOINT)] = 0.5
    t = 0.0
    for _ in range(400):
        check.command(v, t)
        t += 0.002
        q = system.integrate(q, v, 0.002)
        assert check.state(q, v, t) is None
        assert check.motion(q, t) is None
    frozen = q.copy()
    reason = None
    for _ in range(200):
        check.command(v, t)
        t += 0.002
        reason = check.motion(frozen, t)
        if reason:
            break
    assert reason is not None and reason.startswith("frozen:"), reason
    check.start(q, t, t)
    for _ in range(200):
        check.command(np.zeros(system.nv), t)
        t += 0.002
        q[system.position_names.index(JOINT)] += 0.2 * 0.002
        reason = check.motion(q, t)
        if reason:
            break
    assert reason is not None and reason.startswith("drift:") and JOINT in reason


def test_a_stall_in_the_commands_restarts_the_window(system):
    """A loop that stalled (the driver may have held the robot) compares nothing across it."""
    check = StateCheck(system)
    q = system.neutral()
    check.start(q, 0.0, 0.0)
    v = np.zeros(system.nv)
    v[system.velocity_names.index(JOINT)] = 0.5
    check.command(v, 0.0)
    check.motion(q, 0.01)
    # 0.3 s later, no command between, the robot did not move (the driver held it)
    assert check.motion(q, 0.31) is None
    check.command(v, 0.31)
    assert check.motion(q, 0.312) is None


def test_static_checks_and_their_kinds(system):
    check = StateCheck(system)
    q = system.neutral()
    assert check.start(q, 0.0, 0.0) is None
    assert check.state(q[:-1], np.zeros(system.nv), 0.1).startswith("length:")
    nan = q.copy()
    nan[4] = math.nan
    assert check.state(nan, np.zeros(system.nv), 0.1).startswith("nonfinite:")
    assert check.state(q, np.zeros(system.nv), -0.1).startswith("stamp:")
    _, hi = system.position_limits()
    j = system.position_names.index(JOINT)
    past = q.copy()
    past[j] = hi[j] + 0.2
    assert check.state(past, np.zeros(system.nv), 0.2).startswith("limits:")
    assert set(check.rejected) == set(IMPLAUSIBLE)
    assert sum(check.rejected.values()) == 4


@pytest.mark.parametrize(
    "option, value",
    [
        ("jump_margin", -1.0),
        ("limit_margin", math.nan),
        ("motion_window", 0),
        ("motion_tolerance", "x"),
    ],
)
def test_bad_plausibility_options_are_named(system, option, value):
    with pytest.raises(DualArmError, match=option):
        NetworkPlant(system, **{option: value})


# -- the wire budget: one drain for the plant, the driver and the input stream -----------------
def _queue(n: int, extra: list | None = None):
    """A PULL socket holding ``n`` valid two-frame messages (then ``extra``), on inproc."""
    import zmq

    ctx = zmq.Context()
    pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
    pull.bind("inproc://wire")
    push.connect("inproc://wire")
    for k in range(n):
        push.send_multipart([b"%d" % k, b""])
    for frames in extra or []:
        push.send_multipart(frames)
    deadline = time.monotonic() + 5.0
    while not pull.poll(0) and time.monotonic() < deadline:
        time.sleep(0.001)
    return ctx, pull


def test_a_drain_stops_at_its_count_and_counts_the_cut_only_with_messages_left():
    import zmq

    from dualarm_qp.transport.budget import WIRE_BUDGET, BudgetedSocket

    n = 2 * WIRE_BUDGET.max_per_poll + 10
    ctx, pull = _queue(n)
    try:
        drops = []
        sock = BudgetedSocket(pull, zmq, WIRE_BUDGET, drops.append, clock=lambda: 0.0)
        sizes = []
        for _ in range(5):  # bounded: three drains empty it
            time.sleep(0.01)  # inproc delivers the rest meanwhile
            sizes.append(len(list(sock.drain())))
        assert sizes[:3] == [WIRE_BUDGET.max_per_poll, WIRE_BUDGET.max_per_poll, 10]
        assert sizes[3:] == [0, 0] and sock.cut == 2 and not drops
    finally:
        ctx.destroy(linger=0)


def test_a_drain_keeps_to_its_deadline_on_the_callers_clock():
    """The network plant drains on its thread's CPU time: the deadline is read from the clock
    the socket was given, and the time spent on each message counts against it."""
    import zmq

    from dualarm_qp.transport.budget import WIRE_BUDGET, BudgetedSocket

    ctx, pull = _queue(50, extra=[[b"x" * (WIRE_BUDGET.max_bytes + 1), b""]])
    try:
        ticks = iter(range(10_000))  # a clock that moves one second a reading
        drops = []
        sock = BudgetedSocket(pull, zmq, WIRE_BUDGET, drops.append, clock=lambda: next(ticks))
        first = list(sock.drain(seconds=10.0))
        assert len(first) == 10 and sock.cut == 1  # one reading per message, then stop
        rest = list(sock.drain(seconds=1e6))
        assert len(first) + len(rest) == 50 and sock.cut == 1  # emptied: no cut
        assert [d.reason for d in drops] == ["size"]  # the budget's own checks still run
    finally:
        ctx.destroy(linger=0)


def test_the_plants_receive_socket_takes_its_limits_from_the_wire_budget(system):
    """One place for the state socket's limits: its queue, its largest message and the drain's
    clock (this thread's CPU time) are the budget's, with nothing set beside it."""
    import socket

    import zmq

    from dualarm_qp.transport.budget import WIRE_BUDGET

    ports = []
    for _ in range(2):  # nothing listens there: the plant connects, and the test only reads
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    plant = NetworkPlant(system, state_port=ports[0], command_port=ports[1])
    try:
        sub = plant._in.sock
        assert sub.getsockopt(zmq.RCVHWM) == WIRE_BUDGET.hwm
        assert sub.getsockopt(zmq.MAXMSGSIZE) == WIRE_BUDGET.transport_bytes
        assert plant._in.budget is WIRE_BUDGET and plant._in.clock is time.thread_time
        assert plant.drain_cut == 0 and plant.stats()["drain_cut"] == 0
    finally:
        plant.close()
