"""A real robot's driver as the plant, over ZeroMQ and msgpack.

The driver process moves the robot, so it is the server: it binds a PUB socket that publishes the
robot's state (at its own rate, e.g. 1 kHz) and a SUB socket for velocity commands.
[`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant] connects to both. PUB/SUB rather than
request/reply because neither side may ever block on the other: a controller must keep ticking (and
stop safely) when the driver dies, and a driver must keep holding the robot when the controller
dies; both streams are "latest value wins", so a lost message costs one tick, never a retry. The
message schema, the sockets and the counters are in ``docs/network_protocol.md``; the checks are in
[`dualarm_qp.transport.protocol`][dualarm_qp.transport.protocol].

Safety rules this side enforces:

- A token (HMAC-SHA256 of every payload; never sent) is required for any host that is not
  loopback. Messages that fail any check (frames, MAC, msgpack, type, version, schema, names,
  NaN/inf, driver session, duplicate or out-of-order seq) are dropped and counted in
  [`NetworkPlant.dropped`][dualarm_qp.plants.network.NetworkPlant.dropped], never applied.
- Plausibility ([`StateCheck`][dualarm_qp.plants.state_check.StateCheck]): a state of the driver's
  session that is broken (wrong length, NaN), goes back in time, is far past a joint limit, jumps
  further than the velocity limits allow, or moves otherwise than commanded (a frozen encoder,
  drift) sets `fault` naming the kind, is never applied, and no later state is until
  [`reset`][dualarm_qp.plants.network.NetworkPlant.reset] (counted in
  [`NetworkPlant.implausible`][dualarm_qp.plants.network.NetworkPlant.implausible]).
- Bounded receive: messages over 64 KiB disconnect their sender (counted in
  `NetworkPlant.disconnects`), the socket queues at most 64 states, and one drain takes
  at most 128 messages or half a tick of CPU time.
- Watchdog: no valid state for ``watchdog`` ms sets `fault` to
a
  message that says for how long, the limit and what was dropped meanwhile; the loop then commands
  the controller's safe stop. The fault latches until
  [`NetworkPlant.reset`][dualarm_qp.plants.network.NetworkPlant.reset]: a driver that went quiet may
  have been e-stopped, pushed or restarted while the controller was blind, and the targets moved on
  meanwhile, so resuming on the next good state would jump. A fresh reset re-checks that the robot
  is where the caller thinks.
- The driver in turn applies a command only if it echoes one of its own states younger than its
  command timeout, and holds the robot still (zero velocity) when commands stop coming (see
  [`dualarm_qp.plants.drivers.fake`][dualarm_qp.plants.drivers.fake]): a command computed from an
  old state, or a replayed one, never moves the robot.

``reset(q)`` does not move the robot: a real driver does not teleport one, so neither does the
fake one (it starts where ``--initial-q`` puts it). Reset connects, waits (at most
``connect_timeout`` s) until the driver publishes a state that echoes one of this plant's own
zero commands (which proves both directions work and that the state is live, not a replay),
and then checks that the measured configuration is within ``reset_tolerance`` of ``q``, with a
clear error naming the entries that are not.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import time

import numpy as np

from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.plant import Plant
from dualarm_qp.plants.state_check import StateCheck
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import WIRE_BUDGET, BudgetedSocket
from dualarm_qp.transport.protocol import Dropped

SPIN = 2e-4  # s: sleep until this close to a deadline, then spin (sleep overshoots ~60 us)
RATE_WINDOW = 0.5  # s over which rate_hz counts the valid states
RESET_SEND_PERIOD = 0.005  # s between the zero commands reset sends while it waits
# One drain takes at most this share of the tick in CPU time (and at least DRAIN_MIN_TIME s),
# and at most WIRE_BUDGET.max_per_poll messages; the rest wait for the next tick (drain_cut).
DRAIN_SHARE = 0.5
DRAIN_MIN_TIME = 1e-3
RECONNECT_MS = 10  # after a lost connection (a driver restarting), try again this soon


def _is_real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _positive(value: object, option: str, unit: str) -> float:
    if not _is_real(value) or not math.isfinite(value) or value <= 0:
        raise DualArmError(
            f"NetworkPlant option '{option}' must be a positive number ({unit}), got {value!r}"
        )
    return float(value)


class NetworkPlant(Plant):
    """A robot behind a driver process that speaks ``docs/network_protocol.md``.

    Options (constructor keywords, or a scenario's ``[plant_options]``):

    - ``host``: the driver's address (default ``127.0.0.1``); anything but loopback needs
      ``token``;
    - ``state_port`` (default 5560) and ``command_port`` (default 5561): where the driver
      publishes states and listens for commands;
    - ``token``: the shared secret (default: the ``DUALARM_QP_TOKEN`` environment variable,
      else none);
    - ``watchdog``: ms without a valid state before `fault` is set (default 100);
    - ``connect_timeout``: s that [`reset`][dualarm_qp.plants.network.NetworkPlant.reset] waits for
      the driver (default 5);
    - ``reset_tolerance``: rad or m, how far the measured configuration may be from the one
      [`reset`][dualarm_qp.plants.network.NetworkPlant.reset] asks for, per entry (default 0.05);
    - ``latency_samples``: length of the round-trip ring buffer (default 10000);
    - the plausibility of the states ([`StateCheck`][dualarm_qp.plants.state_check.StateCheck],
      where the rules and the defaults' reasons are): ``jump_margin`` (s, default 0.02),
      ``limit_margin`` (rad or m, 0.1), ``motion_window`` (s, 0.2), ``motion_tolerance`` (rad or m,
      0.01), ``motion_relative`` (0.5).

    Every state passes the wire protocol's checks, then the plausibility layer: a state of the
    driver's session with q or v of the wrong length, NaN or inf, a stamp earlier than the previous
    one, a joint far outside its limits, a jump larger than the velocity limits allow, or motion
    inconsistent with the commands sent (a frozen encoder, drift) sets `fault`
    (``implausible state (<kind>: ...)``) and is never applied: `read` keeps returning the last
    plausible state until [`reset`][dualarm_qp.plants.network.NetworkPlant.reset].
    [`implausible`][dualarm_qp.plants.network.NetworkPlant.implausible] counts them by kind.

    ``read()`` returns the newest valid state: ``q`` (base x, y in m and yaw in rad in the
    world; joints in rad or m), ``v`` measured by the driver (base twist in the base frame,
    the system's velocity layout; joints in rad/s or m/s) and ``t``, the driver's stamp of it
    in s since the state reset accepted. `saturations` counts the commands the driver
    clipped at its velocity limits since reset.
    """

    name = "network"

    def __init__(
        self,
        system,
        host: str = "127.0.0.1",
        state_port: int = proto.DEFAULT_STATE_PORT,
        command_port: int = proto.DEFAULT_COMMAND_PORT,
        token: str | None = None,
        watchdog: float = 100.0,
        connect_timeout: float = 5.0,
        reset_tolerance: float = 0.05,
        latency_samples: int = 10000,
        jump_margin: float = 0.02,
        limit_margin: float = 0.1,
        motion_window: float = 0.2,
        motion_tolerance: float = 0.01,
        motion_relative: float = 0.5,
    ):
        super().__init__(system)
        if not isinstance(host, str) or not host.strip("[] "):
            raise DualArmError(f"NetworkPlant option 'host' must be an address, got {host!r}")
        self.host = host
        proto.check_port(state_port, "NetworkPlant option 'state_port'")
        proto.check_port(command_port, "NetworkPlant option 'command_port'")
        if state_port == command_port:
            raise DualArmError(
                f"NetworkPlant options 'state_port' and 'command_port' must differ, both are "
                f"{state_port}"
            )
        self._token = proto.resolve_token(token, "NetworkPlant option 'token'")
        proto.require_token_off_loopback(
            host, self._token, "NetworkPlant option 'host'", "option 'token'"
        )
        self.watchdog = _positive(watchdog, "watchdog", "ms") / 1e3  # s
        self.connect_timeout = _positive(connect_timeout, "connect_timeout", "s")
        tol = reset_tolerance
        if not _is_real(tol) or not math.isfinite(tol) or tol < 0:
            raise DualArmError(
                f"NetworkPlant option 'reset_tolerance' must be a number >= 0 (rad or m), "
                f"got {tol!r}"
            )
        self.reset_tolerance = float(tol)
        if not isinstance(latency_samples, numbers.Integral) or latency_samples < 1:
            raise DualArmError(
                f"NetworkPlant option 'latency_samples' must be a positive integer, "
                f"got {latency_samples!r}"
            )
        self.check = StateCheck(
            system,
            jump_margin=jump_margin,
            limit_margin=limit_margin,
            window=motion_window,
            motion_tolerance=motion_tolerance,
            motion_relative=motion_relative,
        )
        zmq, msgpack = proto.import_transport()
        from zmq.utils.monitor import recv_monitor_message

        self._zmq = zmq
        self._recv_event = recv_monitor_message
        self.q_names = proto.q_names(system)
        self.v_names = list(system.velocity_names)
        self._yaw = proto.yaw_entries(system)
        self._tx = proto.Sender(proto.COMMAND, self._token, proto.packer(msgpack))
        self._rx = proto.Receiver(
            proto.STATE,
            self._token,
            WIRE_BUDGET.unpacker(msgpack),
            {"q_names": self.q_names, "v_names": self.v_names},
        )
        self.state_endpoint = proto.endpoint(host, state_port)
        self.command_endpoint = proto.endpoint(host, command_port)
        self._ctx = zmq.Context()
        try:
            self._sub = self._socket(zmq.SUB)
            self._sub.setsockopt(zmq.SUBSCRIBE, b"")
            self._sub.setsockopt(zmq.RECONNECT_IVL, RECONNECT_MS)
            # ZeroMQ drops a connection that sends a message over WIRE_BUDGET.transport_bytes
            # without a word; the monitor lets the plant count it (disconnects) and say so.
            self._mon = self._sub.get_monitor_socket(zmq.EVENT_DISCONNECTED)
            self._sub.connect(self.state_endpoint)
            # CPU time of this thread, not the wall clock: a process descheduled mid-drain (a
            # busy machine) has spent nothing, and must not fall behind the stream for it.
            self._in = BudgetedSocket(
                self._sub, zmq, WIRE_BUDGET, self._rx.drop, clock=time.thread_time
            )
            self._pub = self._socket(zmq.PUB)
            # Commands are latest-wins: a queue of old ones would only arrive late.
            self._pub.setsockopt(zmq.SNDHWM, 16)
            self._pub.connect(self.command_endpoint)
        except zmq.ZMQError as exc:
            self._ctx.destroy(linger=0)
            raise DualArmError(
                f"NetworkPlant option 'host': cannot connect to {host!r}: {exc}"
            ) from None
        self._closed = False
        # The state stream
        self._latest: dict | None = None  # newest accepted state message
        self._read_msg: dict | None = None  # the one read() handed out (what commands echo)
        self._q = np.zeros(system.nq)
        self._v = np.zeros(system.nv)
        self._t0 = 0.0
        self._last_valid = 0.0  # local monotonic time the newest valid state was drained
        self._clipped0 = 0
        self._dropped_at_valid = dict(self._rx.dropped)
        self.received = 0  # valid states accepted, since construction
        self._untrusted = False  # an implausible state came: apply none until reset()
        self._q_latest = np.zeros(system.nq)  # _latest's q, as an array
        self._latest_sent: float | None = None
        self._latest_arrival = 0.0
        self.disconnects = 0  # the state connection dropped (e.g. an oversized message)
        self._disconnects_at_valid = 0
        # Timing
        self._deadline = 0.0
        self.late_ticks = 0  # advance() found its deadline already past
        self.schedule_restarts = 0  # ... by more than 10 periods: the schedule started over
        self.send_failures = 0  # commands the socket refused (its queue full)
        # Round trip: command sent -> the first state that echoes it, drained here (s)
        self._lat = np.zeros(int(latency_samples))
        self._lat_n = 0
        self._echoed = -1  # highest command seq a state has echoed
        # The state rate: valid states per second over windows of RATE_WINDOW s (local clock)
        self._rate = 0.0
        self._rate_mark = (0.0, 0)

    def _socket(self, kind):
        zmq = self._zmq
        s = self._ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        # MAXMSGSIZE and RCVHWM: latest wins, so a deep queue would only hold old states and
        # let a burst stall a drain; ZeroMQ drops what comes past it.
        WIRE_BUDGET.configure(s, zmq)
        if ":" in self.host.strip("[]"):
            s.setsockopt(zmq.IPV6, 1)
        return s

    # -- counters -----------------------------------------------------------------------------
    @property
    def dropped(self) -> dict[str, int]:
        """States dropped since construction, by reason (`DROP_REASONS`); none of them was
        applied."""
        return dict(self._rx.dropped)

    def latencies(self) -> np.ndarray:
        """The recorded round trips (s), oldest first: a command sent -> the first state that
        echoes it drained by this plant (so it includes the driver's wait for its next tick
        and this loop's wait for its next deadline)."""
        n, buf = self._lat_n, self._lat
        if n <= len(buf):
            return buf[:n].copy()
        i = n % len(buf)
        return np.concatenate([buf[i:], buf[:i]])

    def stats(self) -> dict:
        """Counters and round-trip percentiles (ms) for reports."""
        lat = self.latencies() * 1e3
        out = {
            "received": self.received,
            "dropped": self.dropped,
            "late_ticks": self.late_ticks,
            "schedule_restarts": self.schedule_restarts,
            "send_failures": self.send_failures,
            "implausible": self.implausible,
            "disconnects": self.disconnects,
            "drain_cut": self.drain_cut,
            "round_trips": int(lat.size),
            "rate_hz": self._rate,
        }
        if lat.size:
            out["round_trip_ms"] = {
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max()),
            }
        return out

    @property
    def drain_cut(self) -> int:
        """Drains that stopped at their budget (messages or CPU time) with states still
        queued, since construction; those states wait for the next tick."""
        return self._in.cut

    @property
    def implausible(self) -> dict[str, int]:
        """States found implausible since construction, by kind (`IMPLAUSIBLE`); none was applied,
        and each faulted the plant."""
        return dict(self.check.rejected)

    @property
    def rate_hz(self) -> float:
        """Valid states received per second, over the last completed half second (0 until
        then): the driver's state rate as this side sees it."""
        return self._rate

    def describe(self) -> str:
        return f"network (states from {self.state_endpoint}, commands to {self.command_endpoint})"

    # -- the plant interface ------------------------------------------------------------------
    def reset(self, q: np.ndarray) -> None:
        """Wait for the live driver (see [the module docstring][dualarm_qp.plants.network]) and
        check the robot is at ``q`` within ``reset_tolerance``; does not move it. Clears a latched
        fault."""
        q = self.system.check_q(q)
        self._require_open()
        rx, tx = self._rx, self._tx
        self.fault = None
        self._untrusted = False
        rx.session, rx.seq = None, -1
        first = tx.seq + 1  # the driver must echo a command of this reset, not an older one
        seen = 0
        candidate: dict | None = None
        t_end = proto.now() + self.connect_timeout
        next_send = 0.0
        locked = None
        while locked is None:
            t = proto.now()
            if t >= t_end:
                raise self._reset_failure(seen, candidate)
            if t >= next_send:
                # Zero velocity: harmless, and what the driver must echo back.
                self._send(np.zeros(self.system.nv), candidate)
                next_send = t + RESET_SEND_PERIOD
            if not self._sub.poll(max(1, round(1e3 * min(RESET_SEND_PERIOD, t_end - t)))):
                continue
            for frames in self._in.drain():
                seen += 1
                try:
                    msg = rx.parse(frames)
                    echo = proto.parse_echo(msg)
                    self._clipped(msg)
                except Dropped as exc:
                    rx.drop(exc)
                    if exc.reason == "names":  # authenticated: a driver of another system
                        raise DualArmError(
                            f"NetworkPlant: the driver at {self.state_endpoint} serves another "
                            f"system than {self.system.name!r} ({exc.detail}); refusing it"
                        ) from None
                    continue
                candidate = msg
                if echo is not None and echo[0] == tx.session and echo[1] >= first:
                    locked = msg
                    break
        rx.session, rx.seq = locked["session"], locked["seq"]
        self._last_valid = proto.now()
        self._rate, self._rate_mark = 0.0, (self._last_valid, self.received + 1)
        self._accept(locked, proto.parse_echo(locked), self._last_valid)
        self._t0 = float(locked["stamp"])
        self._clipped0 = self._clipped(locked)
        self.saturations = 0
        q_meas = np.array(locked["q"])
        reason = self.check.start(q_meas, self._t0, proto.now())
        if reason is not None:
            raise DualArmError(
                f"NetworkPlant.reset: the driver at {self.state_endpoint} reports an "
                f"implausible state ({reason})"
            )
        self._check_near(q_meas, q)
        self._read_msg = None
        self._deadline = proto.now()

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        msg = self._latest
        if msg is None:
            raise DualArmError("NetworkPlant: read() before reset(): no state yet")
        if msg is not self._read_msg:
            self._q[:] = msg["q"]
            self._v[:] = msg["v"]
            self._read_msg = msg
            self.saturations = self._clipped(msg) - self._clipped0
        return self._q.copy(), self._v.copy(), float(msg["stamp"]) - self._t0

    def send(self, v: np.ndarray) -> None:
        v = self.system.check_v(v, "v")
        self._require_open()
        self._send(v, self._read_msg if self._read_msg is not None else self._latest)

    def advance(self, dt: float) -> None:
        """Wait for this tick's absolute deadline (``t_reset + k dt``; if more than 10 periods
        behind, the schedule starts over from now), then take every state that arrived,
        keeping the newest valid one, and run the watchdog."""
        if not _is_real(dt) or not math.isfinite(dt) or dt <= 0:
            raise DualArmError(f"argument 'dt' must be a positive number of seconds, got {dt!r}")
        self._require_open()
        self._deadline += dt
        t = proto.now()
        if t > self._deadline:
            self.late_ticks += 1
            if t > self._deadline + 10 * dt:
                self.schedule_restarts += 1
                self._deadline = t
        else:
            if self._deadline - t > SPIN:
                time.sleep(self._deadline - t - SPIN)
            while proto.now() < self._deadline:
                pass
        self._drain(dt)
        self._watch()
        latest = self._latest
        if self.fault is None and latest is not None:
            if latest.get("hold"):
                self.check.restart()  # the driver held the robot: not what was commanded
            else:
                reason = self.check.motion(
                    self._q_latest, proto.now(), self._latest_sent, self._latest_arrival
                )
                if reason is not None:
                    self._implausible(reason)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._ctx.destroy(linger=0)

    def __del__(self):
        # A caller whose reset() raised may never call close() (Scenario._run_variant resets
        # outside its try): do not leave the context's I/O thread and sockets behind.
        if getattr(self, "_closed", True) is False:
            self.close()

    # -- internals ----------------------------------------------------------------------------
    def _require_open(self) -> None:
        if self._closed:
            raise DualArmError("NetworkPlant: used after close()")

    def _send(self, v: np.ndarray, state: dict | None) -> None:
        echo = None
        if state is not None:
            echo = {"session": state["session"], "seq": state["seq"], "stamp": state["stamp"]}
        t = proto.now()
        fields = {"stamp": t, "v_names": self.v_names, "v": v.tolist(), "echo": echo}
        try:
            self._pub.send_multipart(self._tx.frames(fields), self._zmq.NOBLOCK)
        except self._zmq.Again:
            self.send_failures += 1
            return
        self.check.command(v, t)

    def _clipped(self, msg: dict) -> int:
        """The optional fields: checked here, ``clipped`` returned."""
        c = msg.get("clipped", 0)
        if type(c) is not int or c < 0:
            raise Dropped("schema", "'clipped' must be an integer >= 0")
        if type(msg.get("hold", False)) is not bool:
            raise Dropped("schema", "'hold' must be a boolean")
        fault = msg.get("fault")
        if fault is not None and type(fault) is not str:
            raise Dropped("schema", "'fault' must be nil or a string")
        return c

    def _drain(self, dt: float) -> None:
        """Every state that arrived, within the wire budget (at most ``max_per_poll`` messages)
        and DRAIN_SHARE of the tick in this thread's CPU time: a flood waits for the next tick
        rather than stall this one."""
        rx = self._rx
        batch: list[tuple[dict, object, float]] = []  # valid states, oldest first
        try:
            for frames in self._in.drain(seconds=max(DRAIN_MIN_TIME, DRAIN_SHARE * dt)):
                try:
                    msg = rx.parse(frames)
                    if msg["session"] != rx.session:
                        raise Dropped(
                            "session",
                            "a driver session other than the one reset accepted (driver "
                            "restarted?)",
                        )
                    echo = proto.parse_echo(msg)
                    self._clipped(msg)
                    rx.order(msg)
                except Dropped as exc:
                    rx.drop(exc)
                    # An authenticated state of this driver session that the wire checks
                    # refused for its content (wrong length, NaN): the driver's own word that
                    # its state is broken, not noise to wait out.
                    mine = rx.session is not None and exc.session == rx.session
                    if exc.kind is not None and mine and not self._untrusted:
                        self._take(batch)
                        batch.clear()
                        if not self._untrusted:
                            self._implausible(self.check.reject(exc.kind, f"{exc.detail}, dropped"))
                    continue
                batch.append((msg, echo, proto.now()))
        finally:
            self._take(batch)
            # After the states: those queued before a drop are taken first, so the drop is
            # "meanwhile" for the watchdog only if nothing valid came after it
            self._count_disconnects()

    def _take(self, batch: list) -> None:
        """Check a drain's valid states as one batch; apply the newest plausible one."""
        if not batch:
            return
        trusted = not self._untrusted
        n, reason = len(batch), None
        if trusted:
            Q = np.array([m["q"] for m, _, _ in batch])
            stamps = np.array([float(m["stamp"]) for m, _, _ in batch])
            n, reason = self.check.states(Q, stamps)
            if reason is not None:
                self._implausible(reason)
        for k, (msg, echo, arrival) in enumerate(batch):
            if k == n and reason is not None:
                continue  # the implausible state: neither applied nor counted as received
            # Only the newest plausible state is applied; those after an implausible one are
            # received (the link is alive) but not applied, nor are any once untrusted.
            self._accept(msg, echo, arrival, apply=trusted and k == n - 1)

    def _implausible(self, reason: str) -> None:
        """Fault on an implausible state (latched) and apply no state until reset()."""
        self._untrusted = True
        if self.fault is None:
            self.fault = (
                f"implausible state from the driver ({reason}); not applied: the robot is "
                f"stopped on the last plausible state"
            )

    def _count_disconnects(self) -> None:
        zmq, n = self._zmq, 0
        for _ in range(16):  # bounded: a few events a tick at most
            try:
                self._recv_event(self._mon, zmq.NOBLOCK)
            except zmq.Again:
                break
            n += 1
        if not n:
            return
        self.disconnects += n
        # libzmq does not reconnect after a protocol error (a message over MAXMSGSIZE ends
        # the session for good), so one oversized message would blind the plant until the
        # process restarts: connect again (at most once a tick), and a driver that keeps
        # sending them only keeps the watchdog's clock running.
        with contextlib.suppress(zmq.ZMQError):
            self._sub.disconnect(self.state_endpoint)
        with contextlib.suppress(zmq.ZMQError):
            self._sub.connect(self.state_endpoint)

    def _accept(self, msg: dict, echo, arrival: float, apply: bool = True) -> None:
        if apply:
            self._latest = msg
            self._q_latest = np.array(msg["q"])
            # The newest of our commands this state reflects: when it was sent, and when the
            # state came (the motion check's alignment of commands and measurements).
            mine = echo is not None and echo[0] == self._tx.session
            self._latest_sent = echo[2] if mine else None
            self._latest_arrival = arrival
        if msg.get("fault") is not None and self.fault is None:
            self.fault = f"the driver reports a fault: {msg['fault']}"
        self._last_valid = arrival
        self.received += 1
        t_mark, n_mark = self._rate_mark
        if arrival - t_mark >= RATE_WINDOW:
            self._rate = (self.received - n_mark) / (arrival - t_mark)
            self._rate_mark = (arrival, self.received)
        if self._dropped_at_valid != self._rx.dropped:
            self._dropped_at_valid = dict(self._rx.dropped)
        self._disconnects_at_valid = self.disconnects
        if echo is not None and echo[0] == self._tx.session and echo[1] > self._echoed:
            self._echoed = echo[1]
            self._lat[self._lat_n % len(self._lat)] = arrival - echo[2]
            self._lat_n += 1

    def _watch(self) -> None:
        if self.fault is not None:
            return  # latched until reset()
        silent = proto.now() - self._last_valid
        if silent <= self.watchdog:
            return
        since = {
            k: n - self._dropped_at_valid[k]
            for k, n in self._rx.dropped.items()
            if n > self._dropped_at_valid[k]
        }
        dropped = f"; dropped meanwhile: {since}" if since else "; nothing received meanwhile"
        cut = self.disconnects - self._disconnects_at_valid
        if cut:
            dropped += (
                f"; the connection dropped {cut} times meanwhile (ZeroMQ drops a sender of a "
                f"message over {WIRE_BUDGET.transport_bytes} bytes)"
            )
        self.fault = (
            f"no valid state from the driver at {self.state_endpoint} for "
            # Rounded up: a silence past the limit never reads as the limit itself
            f"{math.ceil(1e3 * silent)} ms (watchdog {1e3 * self.watchdog:.0f} ms){dropped}"
        )

    def _check_near(self, q_meas: np.ndarray, q: np.ndarray) -> None:
        d = q_meas - q
        for i in self._yaw:
            d[i] = math.remainder(d[i], 2 * math.pi)
        bad = np.flatnonzero(np.abs(d) > self.reset_tolerance)
        if not bad.size:
            return
        worst = bad[np.argsort(-np.abs(d[bad]))][:4]
        where = ", ".join(
            f"{self.q_names[i]} is {q_meas[i]:.4f} there, {q[i]:.4f} asked" for i in worst
        )
        raise DualArmError(
            f"NetworkPlant.reset: the robot is not at the requested configuration "
            f"(tolerance {self.reset_tolerance} rad or m, {bad.size} entries off): {where}. "
            f"The plant does not move a real robot there: move it first (the fake driver "
            f"starts at --initial-q), or start from its measured configuration"
        )

    def _reset_failure(self, seen: int, candidate: dict | None) -> DualArmError:
        wait = f"within {self.connect_timeout:g} s"
        if seen == 0:
            return DualArmError(
                f"NetworkPlant.reset: no message from a driver at {self.state_endpoint} {wait}: "
                f"is it running, on these ports?"
            )
        drops = {k: n for k, n in self._rx.dropped.items() if n}
        if candidate is None:
            hint = " (the tokens differ?)" if drops.get("auth") else ""
            return DualArmError(
                f"NetworkPlant.reset: {seen} messages from {self.state_endpoint} {wait}, none "
                f"valid{hint}: dropped {drops}; last: {self._rx.last_drop}"
            )
        return DualArmError(
            f"NetworkPlant.reset: the driver at {self.state_endpoint} publishes states but "
            f"applied none of this plant's commands (sent to {self.command_endpoint}) {wait}: "
            f"it drops commands it cannot authenticate, for other joints, or while another "
            f"controller commands it; see its counters"
        )
