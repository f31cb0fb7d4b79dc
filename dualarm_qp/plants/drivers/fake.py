"""A fake robot driver: a simulated robot behind the network protocol.

::

    python -m dualarm_qp.plants.drivers.fake --system dual_ur5_omni [--base omni] [--sim kinematic]
        [--rate 1000] [--bind 127.0.0.1] [--state-port 5560] [--command-port 5561]
        [--token T] [--command-timeout 100] [--initial-q q0,q1,...] [--duration S]
        [--latency MS] [--jitter MS] [--seed N]
        [--fault KIND] [--fault-at S] [--fault-joint NAME] [--fault-size X]

It binds a PUB socket (states) and a SUB socket (commands) on ``--bind`` (loopback by default;
any other address needs ``--token``, or the ``DUALARM_QP_TOKEN`` environment variable, which
keeps the token out of ``ps``), and then, every ``1 / --rate`` seconds of its own clock:

1. takes every command that arrived, keeping the newest valid one (the others are dropped and
   counted by reason, never applied);
2. holds the robot still (zero velocity) if no valid command arrived for ``--command-timeout``
   ms: a controller that crashed, hung or lost the network must not leave the robot driving
   on its last command. The fake robot stops at once; a real driver would decelerate within
   its limits. The state says so (``hold``);
3. clips the command to the system's velocity limits (counted: ``clipped``, the plant's
   ``saturations``), steps the simulation
   ([`dualarm_qp.plants.registry.make_plant`][dualarm_qp.plants.registry.make_plant] of ``--sim``)
   and publishes the state.

A command is valid only if it echoes a state of this driver's session younger than the
command timeout: commands computed from an old state, and replays, are dropped (``stale``).
One controller at a time: a command from another plant session is dropped (``session``) while
the current one keeps commanding; it takes over once the current one has been silent for the
command timeout.

The robot starts at the system's neutral configuration or ``--initial-q``. There is no "reset"
message that teleports it: a real driver cannot, so the plant's reset only checks the robot is where
the caller expects ([`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant]), and the tests go
through the same code path as a real robot would.

[`FakeDriver`][dualarm_qp.plants.drivers.fake.FakeDriver]'s loop takes any
[`Plant`][dualarm_qp.plants.plant.Plant] as the robot, so a bridge to a real one can reuse it and
its checks (``docs/network_protocol.md`` sketches one for ROS 2).

Imperfections a test or a benchmark can ask for:

- ``--latency MS`` and ``--jitter MS``: each state leaves ``latency + uniform(0, jitter)`` ms
  after its tick (in order, as TCP delivers it; seeded by ``--seed``);
- ``--fault KIND``: from ``--fault-at`` s after the driver first applied a command, every
  state it publishes lies about the robot (which moves on as commanded), on ``--fault-joint``
  (default: the first joint) by ``--fault-size`` (default per kind): ``jump`` (q offset by
  0.5 rad), ``frozen`` (q and v stuck where they were: a frozen encoder), ``drift`` (q runs
  away at 0.2 rad/s), ``limits`` (q 1 rad past the joint's limit), ``nan``, ``length`` (q one
  entry short), ``stamp`` (stamps 0.5 s earlier than the last one before the fault) or
  ``oversized`` (a padding field of 100 kB: over the plant's message bound), for good or
  for ``--fault-for`` s (0: one state). It prints
  ``{"fault": KIND, "at": stamp, "seq": n}`` at the first such state (the stamp clock is
  [`now`][dualarm_qp.transport.protocol.now]).

When ready it prints one JSON line on stdout: ``{"ready": true, "state": endpoint,
"command": endpoint, "session": id, ...}`` (with ``--state-port 0``/``--command-port 0`` the
endpoints name the free ports the system chose). It stops after ``--duration`` s, or on
SIGTERM/SIGINT, and prints a last JSON line with its counters: ``{"exit": true, "dropped":
{reason: n}, "accepted": n, "applied": n, "published": n, "clipped": n, "holds": n,
"late_ticks": n, "q": [...]}`` (valid commands; ticks that applied one; states; ticks
clipped; times it started holding; ticks that started late; the final configuration).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time

import numpy as np

from dualarm_qp.errors import DualArmError
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import WIRE_BUDGET, BudgetedSocket
from dualarm_qp.transport.protocol import Dropped

SPIN = 2e-4  # s: sleep until this close to a deadline, then spin
CATCH_UP = 50  # fixed simulation steps one tick may run to catch up with real time
FAULTS = ("jump", "frozen", "drift", "limits", "nan", "length", "stamp", "oversized")
FAULT_SIZES = {"jump": 0.5, "drift": 0.2, "limits": 1.0, "stamp": 0.5, "oversized": 100_000}


class FakeDriver:
    """The driver loop (see [the module docstring][dualarm_qp.plants.drivers.fake]); `run` until
    `stopping`."""

    def __init__(
        self,
        system,
        sim,
        bind: str = "127.0.0.1",
        state_port: int = proto.DEFAULT_STATE_PORT,
        command_port: int = proto.DEFAULT_COMMAND_PORT,
        token: str | None = None,
        rate: float = 1000.0,
        command_timeout: float = 100.0,
        initial_q: np.ndarray | None = None,
        latency: float = 0.0,
        jitter: float = 0.0,
        seed: int = 0,
        fault: str | None = None,
        fault_at: float = 1.0,
        fault_joint: str | None = None,
        fault_size: float | None = None,
        fault_for: float | None = None,
    ):
        self.system = system
        self.sim = sim
        self.token = proto.resolve_token(token, "--token")
        proto.require_token_off_loopback(bind, self.token, "--bind", "--token")
        if not (math.isfinite(rate) and rate > 0):
            raise DualArmError(f"--rate must be a positive number of Hz, got {rate}")
        if not (math.isfinite(command_timeout) and command_timeout > 0):
            raise DualArmError(
                f"--command-timeout must be a positive number of ms, got {command_timeout}"
            )
        for value, flag in ((latency, "--latency"), (jitter, "--jitter"), (fault_at, "--fault-at")):
            if not (math.isfinite(value) and value >= 0):
                raise DualArmError(f"{flag} must be a number >= 0, got {value}")
        if fault is not None and fault not in FAULTS:
            raise DualArmError(f"--fault must be one of {FAULTS}, got {fault!r}")
        names = proto.q_names(system)
        joint = fault_joint if fault_joint is not None else names[system.joint_q[0]]
        if joint not in names:
            raise DualArmError(f"--fault-joint {joint!r} is not one of {names}")
        self.fault = fault
        self.fault_at = fault_at
        if fault_for is not None and not (math.isfinite(fault_for) and fault_for >= 0):
            raise DualArmError(f"--fault-for must be a number >= 0 (s), got {fault_for}")
        self.fault_for = fault_for
        self.fault_index = names.index(joint)
        self.fault_size = FAULT_SIZES.get(fault, 0.0) if fault_size is None else fault_size
        self._fault_start: float | None = None  # when the first faulty state left
        self._frozen: tuple | None = None
        self._last_stamp = 0.0
        self._first_applied: float | None = None
        self.latency = latency / 1e3
        self.jitter = jitter / 1e3
        self._rng = np.random.default_rng(seed)
        self._outbox: list[tuple[float, list[bytes]]] = []  # (due, frames): states in flight
        self.period = 1.0 / rate
        # The simulated robot moves in real time, as a real one does: the kinematic one
        # integrates the time since the last tick (a late tick does not lose motion, a burst
        # does not add any), MuJoCo runs the fixed steps that time holds (up to CATCH_UP).
        self._real_time = getattr(sim, "name", "") == "kinematic"
        self._t_tick: float | None = None
        self.timeout = command_timeout / 1e3
        zmq, msgpack = proto.import_transport()
        self._zmq = zmq
        q0 = system.neutral() if initial_q is None else system.check_q(initial_q, "--initial-q")
        sim.reset(q0)
        self.q_names = proto.q_names(system)
        self.v_names = list(system.velocity_names)
        self.v_lo, self.v_hi = system.velocity_limits()
        self.tx = proto.Sender(proto.STATE, self.token, proto.packer(msgpack))
        self.rx = proto.Receiver(
            proto.COMMAND, self.token, WIRE_BUDGET.unpacker(msgpack), {"v_names": self.v_names}
        )
        self.ctx = zmq.Context()
        try:
            self.pub = self._socket(zmq.PUB, bind)
            self.pub.setsockopt(zmq.SNDHWM, 1000)
            self.state_endpoint = self._bind(self.pub, bind, state_port, "--state-port")
            self.sub = self._socket(zmq.SUB, bind)
            self.sub.setsockopt(zmq.SUBSCRIBE, b"")
            self.command_endpoint = self._bind(self.sub, bind, command_port, "--command-port")
            self._in = BudgetedSocket(self.sub, zmq, WIRE_BUDGET, self.rx.drop)
        except BaseException:
            self.ctx.destroy(linger=0)
            raise
        self.command: dict | None = None  # the newest accepted command
        self.command_arrival = -math.inf  # when it was drained (our clock)
        self.v = np.zeros(system.nv)
        self.holding = True
        # accepted: valid commands; applied: ticks that applied one (not holding); holds: times
        # the driver started holding still
        self.counters = {"accepted": 0, "applied": 0, "published": 0, "clipped": 0, "holds": 0}
        self.late_ticks = 0
        self.stopping = False

    def _socket(self, kind, bind):
        zmq = self._zmq
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        WIRE_BUDGET.configure(s, zmq)  # MAXMSGSIZE and RCVHWM, the plant's
        if ":" in bind.strip("[]"):
            s.setsockopt(zmq.IPV6, 1)
        return s

    def _bind(self, sock, host: str, port: int, flag: str) -> str:
        try:
            sock.bind(proto.endpoint(host, port if port else "*"))
        except self._zmq.ZMQError as exc:
            raise DualArmError(f"{flag} {port} on --bind {host}: cannot bind: {exc}") from None
        return sock.getsockopt_string(self._zmq.LAST_ENDPOINT)

    @property
    def dropped(self) -> dict[str, int]:
        return dict(self.rx.dropped)

    def ready_line(self) -> dict:
        return {
            "ready": True,
            "state": self.state_endpoint,
            "command": self.command_endpoint,
            "session": self.tx.session,
            "system": self.system.name,
            "nq": self.system.nq,
            "nv": self.system.nv,
            "rate": 1.0 / self.period,
            "command_timeout_ms": 1e3 * self.timeout,
            "authenticated": self.token is not None,
        }

    def exit_line(self) -> dict:
        return {
            "exit": True,
            "dropped": self.dropped,
            **self.counters,
            "late_ticks": self.late_ticks,
            "q": self.sim.read()[0].tolist(),
        }

    # -- the loop -----------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> None:
        start = deadline = proto.now()
        while not self.stopping:
            self.tick()
            deadline += self.period
            t = proto.now()
            if duration is not None and t - start >= duration:
                break
            if t > deadline:
                self.late_ticks += 1
                if t > deadline + 10 * self.period:
                    deadline = t  # far behind: start the schedule over
                continue
            while self._outbox and self._outbox[0][0] < deadline - SPIN:
                wait = self._outbox[0][0] - proto.now()
                if wait > 0:
                    time.sleep(wait)
                self._flush()
            t = proto.now()
            if deadline - t > SPIN:
                time.sleep(deadline - t - SPIN)
            while proto.now() < deadline:
                pass

    def tick(self) -> None:
        self._drain()
        t = proto.now()
        # A simulation that cannot be trusted (MuJoCo blown up) holds too, and says why.
        hold = (
            self.command is None
            or t - self.command_arrival > self.timeout
            or self.sim.fault is not None
        )
        if hold:
            if not self.holding:
                self.counters["holds"] += 1
            v = np.zeros(self.system.nv)
        else:
            v = np.asarray(self.command["v"])
            self.counters["applied"] += 1
        self.holding = hold
        clipped = np.clip(v, self.v_lo, self.v_hi)
        if not np.array_equal(clipped, v):
            self.counters["clipped"] += 1
        self.sim.send(clipped)
        if self._real_time:
            step = self.period
            if self._t_tick is not None:
                step = min(max(t - self._t_tick, 0.0), 1.0)
            self._t_tick = t
            if step > 0:
                self.sim.advance(step)
        else:
            # Fixed steps, as many as keep the simulation on real time (a tick delayed by a
            # busy machine runs the steps it missed), at most CATCH_UP a tick: beyond that the
            # simulated robot falls behind its commands, and the plant may say so.
            if self._t_tick is None:
                self._t_tick, self._steps = t - self.period, 0
            due = int((t - self._t_tick) / self.period)
            n = min(due - self._steps, CATCH_UP)
            self._steps = max(self._steps + n, due - CATCH_UP)
            for _ in range(n):
                self.sim.advance(self.period)
        q, v_meas, _ = self.sim.read()
        self._publish(q, v_meas)

    def _inject(self, fields: dict) -> None:
        """The state as the --fault wants it told (see
        [the module docstring][dualarm_qp.plants.drivers.fake])."""
        t = fields["stamp"]
        if self._first_applied is None and self.counters["applied"]:
            self._first_applied = t
        if (
            self.fault is None
            or self._first_applied is None
            or t - self._first_applied < self.fault_at
        ):
            self._last_stamp = t
            return
        if self.fault_for is not None and self._fault_start is not None:
            if t - self._fault_start > self.fault_for:
                self._last_stamp = t
                return  # a transient fault: over
        first = self._fault_start is None
        if first:
            self._fault_start = t
            self._frozen = (fields["q"], [0.0] * self.system.nv)
            print(json.dumps({"fault": self.fault, "at": t, "seq": self.tx.seq + 1}), flush=True)
        i, size, q = self.fault_index, self.fault_size, fields["q"]
        if self.fault == "jump":
            q[i] += size
        elif self.fault == "frozen":
            fields["q"], fields["v"] = list(self._frozen[0]), list(self._frozen[1])
        elif self.fault == "drift":
            q[i] += size * (t - self._fault_start)
        elif self.fault == "limits":
            q[i] = float(self.system.position_limits()[1][i]) + size
        elif self.fault == "nan":
            q[i] = math.nan
        elif self.fault == "length":
            del q[-1]
        elif self.fault == "stamp":
            fields["stamp"] = self._last_stamp - size
        elif self.fault == "oversized":
            fields["pad"] = bytes(int(size))

    def _publish(self, q: np.ndarray, v: np.ndarray) -> None:
        c = self.command
        echo = (
            None if c is None else {"session": c["session"], "seq": c["seq"], "stamp": c["stamp"]}
        )
        fields = {
            "stamp": proto.now(),
            "q_names": self.q_names,
            "v_names": self.v_names,
            "q": q.tolist(),
            "v": v.tolist(),
            "echo": echo,
            "hold": self.holding,
            "clipped": self.counters["clipped"],
            "fault": self.sim.fault,
        }
        self._inject(fields)
        frames = self.tx.frames(fields)
        if self.latency or self.jitter:
            due = proto.now() + self.latency + self.jitter * self._rng.random()
            # In order, as a stream delivers: a state never overtakes an earlier one.
            due = max(due, self._outbox[-1][0]) if self._outbox else due
            self._outbox.append((due, frames))
            self._flush()
            return
        self._send(frames)

    def _flush(self) -> None:
        """Send the delayed states that are due."""
        t, box = proto.now(), self._outbox
        n = 0
        while n < len(box) and box[n][0] <= t:
            self._send(box[n][1])
            n += 1
        del box[:n]

    def _send(self, frames: list[bytes]) -> None:
        try:
            self.pub.send_multipart(frames, self._zmq.NOBLOCK)
        except self._zmq.Again:
            return
        self.counters["published"] += 1

    def _drain(self) -> None:
        rx = self.rx
        # Under the wire budget, as the plant's: a flood of commands waits for the next tick
        # (the socket holds its RCVHWM; what comes past it is lost, and the newest win anyway).
        for frames in self._in.drain():
            t = proto.now()
            try:
                msg = rx.parse(frames)
                self._check_echo(proto.parse_echo(msg), t)
                if msg["session"] != rx.session:
                    if rx.session is not None and t - self.command_arrival <= self.timeout:
                        raise Dropped("session", "another controller is commanding the robot")
                    rx.session, rx.seq = msg["session"], msg["seq"]
                else:
                    rx.order(msg)
            except Dropped as exc:
                rx.drop(exc)
                continue
            self.command = msg
            self.command_arrival = t
            self.counters["accepted"] += 1

    def _check_echo(self, echo, t: float) -> None:
        if echo is None:
            raise Dropped("stale", "echoes no state (a plant still waiting for one)")
        session, seq, stamp = echo
        if session != self.tx.session or seq > self.tx.seq:
            raise Dropped("stale", "echoes a state this driver session never published")
        if not t - self.timeout <= stamp <= t:
            raise Dropped("stale", f"echoes a state {1e3 * (t - stamp):.0f} ms old")

    def close(self) -> None:
        self.ctx.destroy(linger=0)
        self.sim.close()


def _parse_q(text: str) -> list[float]:
    text = text.strip()
    try:
        value = json.loads(text) if text.startswith("[") else [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas: {exc}") from None
    return value


def main(argv: list[str] | None = None) -> int:
    from dualarm_qp.plants.registry import make_plant
    from dualarm_qp.preset import DEFAULT_PRESET, load_system
    from dualarm_qp.robot import BASE_TYPES

    p = argparse.ArgumentParser(
        prog="python -m dualarm_qp.plants.drivers.fake",
        description="A simulated robot behind the network protocol (docs/network_protocol.md).",
    )
    p.add_argument("--system", default=DEFAULT_PRESET, help="preset name or path")
    p.add_argument("--base", choices=BASE_TYPES, help="override both bases")
    p.add_argument("--sim", choices=("kinematic", "mujoco"), default="kinematic")
    p.add_argument("--rate", type=float, default=1000.0, help="Hz (default 1000)")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind (default loopback)")
    p.add_argument("--state-port", type=int, default=proto.DEFAULT_STATE_PORT, help="0: free")
    p.add_argument("--command-port", type=int, default=proto.DEFAULT_COMMAND_PORT, help="0: free")
    p.add_argument("--token", help=f"shared secret (default: ${proto.TOKEN_ENV})")
    p.add_argument(
        "--command-timeout", type=float, default=100.0, help="ms without a command: hold still"
    )
    p.add_argument("--initial-q", type=_parse_q, help="start configuration (nq numbers)")
    p.add_argument("--duration", type=float, help="s, then exit (default: until a signal)")
    p.add_argument("--latency", type=float, default=0.0, help="ms each state is held back")
    p.add_argument("--jitter", type=float, default=0.0, help="ms, uniform, on top of --latency")
    p.add_argument("--seed", type=int, default=0, help="of the jitter")
    p.add_argument("--fault", choices=FAULTS, help="lie about the state (see the docstring)")
    p.add_argument("--fault-at", type=float, default=1.0, help="s after the first command")
    p.add_argument("--fault-joint", help="q name the fault concerns (default: the first joint)")
    p.add_argument("--fault-size", type=float, help="rad, rad/s, s or bytes, per --fault")
    p.add_argument("--fault-for", type=float, help="s the fault lasts (default: for good)")
    args = p.parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        p.error(f"--duration must be a positive number of seconds, got {args.duration}")
    try:
        proto.check_port(args.state_port, "--state-port", allow_zero=True)
        proto.check_port(args.command_port, "--command-port", allow_zero=True)
        if args.state_port and args.state_port == args.command_port:
            raise DualArmError(f"--state-port and --command-port must differ: {args.state_port}")
        system = load_system(args.system, base=args.base)
        dt = 1.0 / args.rate if args.rate > 0 else 1.0
        try:
            sim = make_plant(args.sim, system, dt)
        except ImportError as exc:
            raise DualArmError(f"--sim {args.sim} is not available here: {exc}") from None
        driver = FakeDriver(
            system,
            sim,
            bind=args.bind,
            state_port=args.state_port,
            command_port=args.command_port,
            token=args.token,
            rate=args.rate,
            command_timeout=args.command_timeout,
            initial_q=None if args.initial_q is None else np.asarray(args.initial_q, float),
            latency=args.latency,
            jitter=args.jitter,
            seed=args.seed,
            fault=args.fault,
            fault_at=args.fault_at,
            fault_joint=args.fault_joint,
            fault_size=args.fault_size,
            fault_for=args.fault_for,
        )
    except DualArmError as exc:
        p.error(str(exc))

    def stop(signum, frame):
        driver.stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(json.dumps(driver.ready_line()), flush=True)
    try:
        driver.run(args.duration)
    finally:
        print(json.dumps(driver.exit_line()), flush=True)
        driver.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
