"""The input stream's server: the socket, the checks, the device sessions, and the latency.

- [`InputServer`][dualarm_qp.teleop.input_server.InputServer]: the sockets and the checks. Devices
  send ``input`` messages ([`dualarm_qp.teleop.messages`][dualarm_qp.teleop.messages]); the server
  drops every message that is malformed, unauthenticated, duplicated or out of order (counted by
  reason in `InputServer.dropped`, never applied) and hands back the rest as
  [`InputMessage`][dualarm_qp.teleop.messages.InputMessage], for the arbiter
  ([`dualarm_qp.teleop.arbiter`][dualarm_qp.teleop.arbiter]) to turn into goals.
- [`LatencyStats`][dualarm_qp.teleop.input_server.LatencyStats]: ring buffers of the per-stage
  latencies, p50/p99 on demand.

Sockets. The server **binds a SUB socket**, devices **connect PUB sockets**. The teleop process is
the fixed point that devices come and go around (several at once: one per hand), so it is the one
that binds, and a SUB socket fair-queues any number of connected publishers. PUB rather than PUSH or
request/reply because a device must never block or queue on a teleop process that is not there: a
PUB with no subscriber drops what it sends, so when the teleop loop (re)starts nothing stale is
waiting to be replayed into the robot. Every message carries the device's whole state (pose or
twist, clutch, deadman), not events, so a message lost before the connection is up (ZeroMQ's slow
joiner) or dropped costs one sample, never a missed "engage" or "release". The socket and every poll
are under the input stream's [`MessageBudget`][dualarm_qp.transport.budget.MessageBudget] (a small
``RCVHWM`` and ``MAXMSGSIZE``, a count and a time budget per poll and a drain cap per tick, the
frame count and size, the MAC before any decoding, the decoder's length and depth limits), so a
flood of anything cannot stall a tick or grow memory. A SUB socket attaches (and so subscribes to) a
newly connected publisher only when it is next used: a server that nobody polls hears nothing, which
the teleop loop, polling every tick, never is.
"""

from __future__ import annotations

import dataclasses
import errno
import select
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from dualarm_qp.errors import BindError, DualArmError
from dualarm_qp.teleop.messages import (
    DEFAULT_INPUT_PORT,
    INPUT,
    INPUT_VERSIONS,
    STALE_RANGE,
    TARGETS,
    InputMessage,
    check_range,
    parse_input,
)
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import INPUT_BUDGET, BudgetedSocket, MessageBudget
from dualarm_qp.transport.protocol import Dropped

# What the server drops, in the order its checks run.
INPUT_DROP_REASONS = (
    "frames",  # not exactly two frames
    "size",  # a frame over the message budget's max_bytes
    "auth",  # MAC missing or wrong, or present when the server has no token
    "decode",  # not msgpack, not a map, or a string/array/map longer than the budget allows
    "depth",  # nested deeper than the budget allows
    "type",  # not an "input" message
    "version",  # another protocol version
    "device",  # a device id that is not 1 to 64 of the characters DEVICE_ID allows
    "schema",  # a field missing, of the wrong type or length, a non-unit quaternion
    "nonfinite",  # NaN or inf
    "target",  # a target this system does not have (base_b on fixed bases...)
    "session",  # another session of a device id whose current session is live (see takeover)
    "duplicate",  # seq equal to the device's last accepted one (in that session)
    "out_of_order",  # seq below it
    "stale",  # its sender's stamp more than max_age from the server's wall clock
    "devices",  # more devices at once than max_devices
)
DEFAULT_MAX_AGE = 1.0  # s: the age window on the sender's stamp, on by default
MAX_AGE_RANGE = (0.01, 60.0)  # s: what --max-age / max_age accept
TAKEOVER = 0.5  # s: the longest silence before another session may take a device id over


def _clock() -> float:
    return time.monotonic()


# -- the server -------------------------------------------------------------------------------
class _Device:
    __slots__ = ("accepted", "last", "retired", "seq", "session")

    def __init__(self, session: int):
        self.session = session
        self.seq = -1
        # Its earlier sessions' last seqs (the newest 8): one that comes back resumes after
        # them, so a replay of what it sent before is still out of order.
        self.retired: dict[int, int] = {}
        self.last = 0.0
        self.accepted = 0


class InputServer:
    """Binds the input stream's SUB socket and checks what arrives (see
    [the module docstring][dualarm_qp.teleop.input_server]).

    Args:
        host: address to bind; loopback by default. Any other needs ``token``: anyone who can
            reach the port could otherwise move the robot.
        port: TCP port (0: a free one, see
            [`port`][dualarm_qp.teleop.input_server.InputServer.port]).
        token: the shared secret (default: the ``DUALARM_QP_TOKEN`` environment variable, else
            none, loopback only).
        stale: s without a message after which
            [`devices`][dualarm_qp.teleop.input_server.InputServer.devices] calls a device stale; in
            `STALE_RANGE`.
        targets: the targets to accept
            ([`available_targets`][dualarm_qp.teleop.arbiter.available_targets] of the system); a
            message for another is dropped (``target``).
        max_age: s, the age window: drop a message whose sender stamp (``time.time()``) is more
            than this before (or after) the server's wall clock on arrival (``stale``), so a
            capture replayed later, into this process or a restarted one, is refused. Default
            `DEFAULT_MAX_AGE`; in `MAX_AGE_RANGE`; None turns it off. It compares
            two machines' wall clocks: keep them synchronised (NTP) well within it.
        max_devices: devices tracked at once; a new one beyond that is dropped (``devices``)
            unless a tracked one has been silent for a minute.
        max_per_poll: messages one [`poll`][dualarm_qp.teleop.input_server.InputServer.poll] takes
            at most, dropped ones included (default: the budget's).
        budget: the [`MessageBudget`][dualarm_qp.transport.budget.MessageBudget] of the socket and
            of every poll (default `INPUT_BUDGET`).
        takeover: s of silence after which another session may take a device id over
            (default: the smaller of ``stale`` and `TAKEOVER`).
        grippers: the pose targets whose arm has a gripper
            (`dualarm_qp.teleop.messages.GRIPPER_ARM`; None: both); a message's
            valid ``gripper`` for another is left out and counted in ``ignored_grippers``.

    Versions: 1 and 2 (`INPUT_VERSIONS`; 2 adds ``gripper``), per message.

    Sessions: a device id belongs to one session at a time. A message of another session is
    dropped (``session``) while the current one is live (a message accepted within
    ``takeover`` s); once it has been silent that long, the new session takes the id over (a
    restarted device: its first messages, within ``takeover`` of its last old one, are
    dropped). So a single forged or replayed message under a new session cannot lock a live
    device out; a session that comes back resumes after its last accepted seq, so a replay of
    what it sent before stays out of order.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_INPUT_PORT,
        token: str | None = None,
        stale: float = 0.2,
        targets: Iterable[str] = TARGETS,
        max_age: float | None = DEFAULT_MAX_AGE,
        max_devices: int = 64,
        max_per_poll: int | None = None,
        budget: MessageBudget = INPUT_BUDGET,
        takeover: float | None = None,
        grippers: Iterable[str] | None = None,
    ):
        if not isinstance(host, str) or not host.strip("[] "):
            raise DualArmError(f"argument 'host' must be an address, got {host!r}")
        proto.check_port(port, "argument 'port'", allow_zero=True)
        self.token = proto.resolve_token(token, "argument 'token'")
        proto.require_token_off_loopback(host, self.token, "argument 'host'", "argument 'token'")
        check_range(stale, "argument 'stale'", STALE_RANGE)
        if max_age is not None:
            check_range(max_age, "argument 'max_age'", MAX_AGE_RANGE)
        if takeover is None:
            takeover = min(float(stale), TAKEOVER)
        self.takeover = check_range(takeover, "argument 'takeover'", STALE_RANGE)
        if not isinstance(budget, MessageBudget):
            raise DualArmError(f"argument 'budget' must be a MessageBudget, got {budget!r}")
        if max_per_poll is not None:
            if type(max_per_poll) is not int or max_per_poll < 1:
                raise DualArmError(
                    f"argument 'max_per_poll' must be a positive integer, got {max_per_poll!r}"
                )
            budget = dataclasses.replace(budget, max_per_poll=max_per_poll)
        if type(max_devices) is not int or max_devices < 1:
            raise DualArmError(
                f"argument 'max_devices' must be a positive integer, got {max_devices!r}"
            )
        self.targets = tuple(targets)
        bad = [t for t in self.targets if t not in TARGETS]
        if bad:
            raise DualArmError(f"argument 'targets': unknown {bad}; known: {TARGETS}")
        self.host = host
        self.stale = float(stale)
        self.max_age = None if max_age is None else float(max_age)
        self.max_devices = max_devices
        self.budget = budget
        self.max_per_poll = budget.max_per_poll
        zmq, msgpack = proto.import_transport()
        self._zmq = zmq
        # The common checks (frames, MAC, msgpack, type, version, session/seq, stamp) are the
        # network protocol's, the MAC before any decoding, the decoding under the budget's
        # limits; the input fields and the per-device order are checked here.
        self._rx = proto.Receiver(
            INPUT, self.token, budget.unpacker(msgpack), {}, versions=INPUT_VERSIONS
        )
        self.dropped = dict.fromkeys(INPUT_DROP_REASONS, 0)
        self.last_drop: Dropped | None = None
        self.accepted = 0
        self.unknown_fields = 0  # accepted messages that came with unknown fields (dropped)
        self.grippers = None if grippers is None else tuple(grippers)
        # accepted messages whose gripper was left out: their target's arm has no gripper
        self.ignored_grippers = 0
        self._devices: dict[str, _Device] = {}
        self._ctx = zmq.Context()
        try:
            s = self._sock = self._ctx.socket(zmq.SUB)
            s.setsockopt(zmq.LINGER, 0)
            budget.configure(s, zmq)
            if ":" in host.strip("[]"):
                s.setsockopt(zmq.IPV6, 1)
            s.setsockopt(zmq.SUBSCRIBE, b"")
            try:
                s.bind(proto.endpoint(host, port if port else "*"))
            except zmq.ZMQError as exc:
                hint = ""
                if exc.errno == errno.EADDRINUSE:
                    # The usual holder is the other front end: web and teleop both default here.
                    hint = (
                        " (a running 'dualarm-qp web' or 'dualarm-qp teleop' may hold it: both "
                        "open the input stream there; port 0 picks a free one)"
                    )
                raise BindError(
                    f"argument 'port': cannot bind {host}:{port} for the input stream: {exc}{hint}",
                    host,
                    port,
                ) from None
            self.endpoint = s.getsockopt_string(zmq.LAST_ENDPOINT)
            self._fd = s.getsockopt(zmq.FD)
            self._in = BudgetedSocket(s, zmq, budget, self._drop)
        except BaseException:
            self._ctx.destroy(linger=0)
            raise
        self._closed = False

    @property
    def port(self) -> int:
        """The bound TCP port (the free one chosen for port 0)."""
        return int(self.endpoint.rsplit(":", 1)[1])

    def drop_counts(self) -> dict[str, int]:
        """Messages dropped since construction, by reason (`INPUT_DROP_REASONS`)."""
        return dict(self.dropped)

    def _drop(self, exc: Dropped) -> None:
        self.dropped[exc.reason] += 1
        self.last_drop = exc

    def poll(self, now: float | None = None, until: float | None = None) -> list[InputMessage]:
        """Drain what has arrived, without blocking, under the budget (at most
        ``max_per_poll`` messages, dropped ones included, and for at most the budget's
        ``poll_seconds``, or until the monotonic time ``until`` if sooner), and return the
        accepted ones in arrival order. Each is stamped with the monotonic clock when drained,
        or with ``now`` if given."""
        if self._closed:
            raise DualArmError("InputServer: poll() after close()")
        out: list[InputMessage] = []
        for frames in self._in.drain(until):
            msg = self.accept(frames, _clock() if now is None else now, time.time())
            if msg is not None:
                out.append(msg)
        return out

    def wait(self, until: float) -> list[InputMessage]:
        """Drain messages as they arrive until the monotonic time ``until`` (the next tick's
        deadline), then return the accepted ones: each is stamped when it arrived, not when the tick
        starts, so the transport and the wait for the tick are measured apart. Past ``until``, one
        non-blocking [`poll`][dualarm_qp.teleop.input_server.InputServer.poll]. Draining costs at
        most the budget's ``wait_seconds`` per call: under a flood the rest of the wait is a sleep,
        so the loop's thread stays a sleeper the scheduler wakes on time, and the receive queue
        (``RCVHWM``) pushes back on the flooders."""
        zmq = self._zmq
        spend = self.budget.wait_seconds
        t = _clock()
        out = self.poll()
        busy = _clock() - t
        while len(out) < self.max_per_poll:
            t = _clock()
            left = until - t
            if left <= 0:
                break
            if busy >= spend:
                time.sleep(left)
                break
            # ZeroMQ's FD signals edges, not levels: sleep on it only once EVENTS says nothing
            # is waiting (a select with a float timeout: zmq's own poll has whole ms only).
            if not self._sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:
                select.select([self._fd], [], [], left)
                t = _clock()
            out += self.poll(until=min(until, t + spend - busy))
            busy += _clock() - t
        return out

    def accept(self, frames: list[bytes], now: float, now_wall: float) -> InputMessage | None:
        """Check one message's frames (received at monotonic ``now``, wall ``now_wall``): the
        [`InputMessage`][dualarm_qp.teleop.messages.InputMessage], or None after counting why it was
        dropped."""
        try:
            msg = parse_input(self._rx.parse(frames), self.targets, self.grippers)
            if self.max_age is not None and abs(now_wall - msg.stamp) > self.max_age:
                age = now_wall - msg.stamp
                when = f"sent {age:.3f} s ago" if age > 0 else f"stamped {-age:.3f} s ahead"
                raise Dropped("stale", f"{when}: outside the age window of {self.max_age:g} s")
            self._order(msg, now)
        except Dropped as exc:
            self._drop(exc)
            return None
        msg.received, msg.received_wall = now, now_wall
        self.accepted += 1
        if msg.unknown:
            self.unknown_fields += 1
        if msg.gripper_ignored:
            self.ignored_grippers += 1
        return msg

    def _order(self, msg: InputMessage, now: float) -> None:
        """Each device's seq order within its session; a new session is a restarted device."""
        d = self._devices.get(msg.device)
        if d is None:
            if len(self._devices) >= self.max_devices:
                quiet = [k for k, v in self._devices.items() if now - v.last > 60.0]
                if not quiet:
                    raise Dropped("devices", f"already {self.max_devices} devices streaming")
                for k in quiet:
                    del self._devices[k]
            d = self._devices[msg.device] = _Device(msg.session)
        last = d.seq
        if msg.session != d.session:
            if now - d.last <= self.takeover:
                raise Dropped(
                    "session",
                    f"device {msg.device!r}: another session while its current one is live "
                    f"(a new session takes over after {self.takeover:g} s of silence)",
                )
            last = d.retired.get(msg.session, -1)  # a session back resumes after its own seq
        if msg.seq == last:
            raise Dropped("duplicate", f"device {msg.device!r}: seq {msg.seq} again")
        if msg.seq < last:
            raise Dropped("out_of_order", f"device {msg.device!r}: seq {msg.seq} after {last}")
        if msg.session != d.session:  # only an accepted message switches the session
            d.retired.pop(d.session, None)
            d.retired[d.session] = d.seq
            d.retired.pop(msg.session, None)
            if len(d.retired) > 8:
                del d.retired[next(iter(d.retired))]
            d.session = msg.session
        d.seq = msg.seq
        d.last = now
        d.accepted += 1

    def devices(self, now: float | None = None) -> dict[str, dict[str, Any]]:
        """Per device: its session, last seq, messages accepted, s since the last, stale."""
        now = _clock() if now is None else now
        return {
            name: {
                "session": d.session,
                "seq": d.seq,
                "accepted": d.accepted,
                "age": now - d.last,
                "stale": now - d.last > self.stale,
            }
            for name, d in self._devices.items()
        }

    def close(self) -> None:
        """Close the socket (pending messages are dropped)."""
        if not self._closed:
            self._closed = True
            self._ctx.destroy(linger=0)

    def __enter__(self) -> InputServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- latency ----------------------------------------------------------------------------------
STAGES = ("transport", "wait", "tick", "total")
STAGE_DOC = {
    "transport": "sender stamp -> received (the two hosts' wall clocks)",
    "wait": "received -> the start of the tick whose controller first uses it",
    "tick": "that tick's start -> its command sent to the plant",
    "total": "sender stamp -> the command sent",
}


class LatencyStats:
    """Per-stage latency samples (s) in ring buffers of ``size``:
    [`add`][dualarm_qp.teleop.input_server.LatencyStats.add] is O(1) (one store), percentiles are
    computed only when asked ([`summary`][dualarm_qp.teleop.input_server.LatencyStats.summary], once
    a second). The percentiles of a full ring cost about 0.1 ms per 1000 samples and stage, inside
    the loop that asks: the default keeps the last 2000 (20 s of a 100 Hz device)."""

    def __init__(self, size: int = 2000, stages: Iterable[str] = STAGES):
        if type(size) is not int or size < 1:
            raise DualArmError(f"argument 'size' must be a positive integer, got {size!r}")
        self.size = size
        self._buf = {s: np.zeros(size) for s in stages}
        self._n = dict.fromkeys(self._buf, 0)

    @property
    def stages(self) -> tuple[str, ...]:
        """The stage names, in the order they happen."""
        return tuple(self._buf)

    def add(self, stage: str, seconds: float) -> None:
        """One sample of ``stage`` (s), into its ring (the oldest is overwritten)."""
        n = self._n[stage]
        self._buf[stage][n % self.size] = seconds
        self._n[stage] = n + 1

    def count(self, stage: str) -> int:
        """Samples added to ``stage`` since construction (the buffer keeps the last ``size``)."""
        return self._n[stage]

    def samples(self, stage: str) -> np.ndarray:
        """The samples kept for ``stage`` (s), in no particular order."""
        n = self._n[stage]
        return self._buf[stage][: min(n, self.size)].copy()

    def percentiles(self, stage: str, qs: Iterable[float] = (50, 99)) -> list[float] | None:
        """Percentiles of the kept samples (s), or None without samples."""
        x = self._buf[stage][: min(self._n[stage], self.size)]
        if not x.size:
            return None
        return [float(v) for v in np.percentile(x, list(qs))]

    def summary(self) -> dict[str, dict[str, float | int]]:
        """``{stage: {"n", "p50_ms", "p99_ms", "max_ms"}}`` (no percentiles without samples)."""
        out: dict[str, dict[str, float | int]] = {}
        for stage in self._buf:
            x = self._buf[stage][: min(self._n[stage], self.size)]
            row: dict[str, float | int] = {"n": self._n[stage]}
            if x.size:
                p50, p99 = np.percentile(x, [50, 99])
                row.update(p50_ms=1e3 * p50, p99_ms=1e3 * p99, max_ms=1e3 * float(x.max()))
            out[stage] = row
        return out
