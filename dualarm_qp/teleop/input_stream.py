"""Teleoperation input from any 6-DoF device over ZeroMQ: the stream, its checks, and who
moves what.

Three pieces, each usable alone:

- :class:`InputServer`: the sockets and the checks. Devices (a SpaceMouse adapter, a VR or
  ROS bridge, :class:`~dualarm_qp.teleop.input_client.InputClient`) send ``input`` messages; the
  server drops every message that is malformed, unauthenticated, duplicated or out of order
  (counted by reason in :attr:`InputServer.dropped`, never applied) and hands back the rest
  as :class:`InputMessage`.
- :class:`InputArbiter`: pure logic, no sockets. Per target it decides who has control, anchors
  a device to the target's goal on engage (no jump), holds the goal when the deadman is
  released or the stream goes stale, integrates twists, rate-limits, and calls the
  controller's setters (``set_relative_target``, ``set_reference_target``, ``set_base_goal``)
  on whatever object it is given (the controller, or a recording proxy with the same methods).
- :class:`LatencyStats`: ring buffers of the per-stage latencies, p50/p99 on demand.

The wire format, field by field, with units and frames, is in ``docs/devices.md``. It reuses
:mod:`dualarm_qp.transport.protocol`: two frames ``[payload, mac]``, the payload a msgpack map
with ``type`` ``"input"``, ``version``, ``session``, ``seq`` and ``stamp``, the MAC an
HMAC-SHA256 under the shared token (empty without a token, which only loopback allows).

Sockets. The server **binds a SUB socket**, devices **connect PUB sockets**. The teleop process
is the fixed point that devices come and go around (several at once: one per hand), so it is
the one that binds, and a SUB socket fair-queues any number of connected publishers. PUB
rather than PUSH or request/reply because a device must never block or queue on a teleop
process that is not there: a PUB with no subscriber drops what it sends, so when the teleop
loop (re)starts nothing stale is waiting to be replayed into the robot. Every message carries
the device's whole state (pose or twist, clutch, deadman), not events, so a message lost
before the connection is up (ZeroMQ's slow joiner) or dropped costs one sample, never a missed
"engage" or "release". The socket and every poll are under the input stream's
:class:`~dualarm_qp.transport.budget.MessageBudget` (a small ``RCVHWM`` and ``MAXMSGSIZE``, a
count and a time budget per poll and a drain cap per tick, the frame count and size, the MAC
before any decoding, the decoder's length and depth limits), so a flood of anything cannot
stall a tick or grow memory. A SUB socket attaches (and so subscribes to) a newly connected
publisher only when it is next used: a server that nobody polls hears nothing, which the
teleop loop, polling every tick, never is.

Frames (see the docs for the full table): the relative target is B's tool {3} in A's
end-effector {2}; its parent frame is {2}. The reference target is A's end-effector {2} in the
world; its parent frame is the world. A base target is the planar pose ``(x, y, yaw)`` of that
robot's base in the world. ``frame="parent"`` (the default) reads a device's pose increments
and twists in the target's parent axes, ``frame="target"`` in the target's own axes.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import re
import select
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.errors import BindError, DualArmError
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.budget import INPUT_BUDGET, BudgetedSocket, MessageBudget
from dualarm_qp.transport.protocol import Dropped

INPUT = "input"  # the message type
DEFAULT_INPUT_PORT = 5562  # after the network plant's 5560 (state) and 5561 (command)
TARGETS = ("relative", "reference", "base_a", "base_b")
POSE_TARGETS = ("relative", "reference")
BASE_TARGETS = ("base_a", "base_b")
FRAMES = ("parent", "target")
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
MAX_DEVICE_NAME = 64
# Device ids are echoed into terminals, logs and the viewer's panel (Markdown): ASCII letters,
# digits and a few separators only, so no escape sequence or markup can ride on one.
DEVICE_ID = re.compile(rf"[A-Za-z0-9][A-Za-z0-9_.:@/+-]{{0,{MAX_DEVICE_NAME - 1}}}")
# The fields an input message may carry; anything else is dropped at parse (counted in
# InputServer.unknown_fields), so nothing unbounded reaches the arbiter or a recorder.
KNOWN_FIELDS = frozenset(
    ("type", "version", "session", "seq", "stamp", "device", "target", "clutch", "deadman",
     "frame", "pose", "twist")
)  # fmt: skip
DEFAULT_MAX_AGE = 1.0  # s: the age window on the sender's stamp, on by default
MAX_AGE_RANGE = (0.01, 60.0)  # s: what --max-age / max_age accept
# s: what the library's stale accepts (tests and offline drivers tick slowly) and what the
# --stale flag accepts (a longer lost-input hold is no hold for an operator)
STALE_RANGE = (0.005, 60.0)
STALE_FLAG_RANGE = (0.005, 5.0)
TAKEOVER = 0.5  # s: the longest silence before another session may take a device id over
QUAT_TOLERANCE = 1e-2  # |1 - |q|| a quaternion may have (float32 bridges), normalised after
MAX_POSE_DISTANCE = 100.0  # m: a device position farther than this is a glitch, not a hand


def _clock() -> float:
    return time.monotonic()


# -- messages ---------------------------------------------------------------------------------
@dataclass
class InputMessage:
    """One accepted input message.

    ``pose`` is ``[x, y, z, qx, qy, qz, qw]`` (m; unit quaternion, normalised here) for the
    relative and reference targets and ``[x, y, yaw]`` (m, m, rad) for a base; ``twist`` is
    ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s) or, for a base, ``[vx, vy, wyaw]``. Exactly one
    of them is set. ``stamp`` is the sender's ``time.time()``; ``received`` the server's
    monotonic clock when it drained the message and ``received_wall`` its ``time.time()`` then.
    ``raw`` is the message as accepted: the known fields only, checked and normalised (what a
    recorder stores); ``unknown``: how many other fields the sender put in (dropped).
    """

    device: str
    target: str
    session: int
    seq: int
    stamp: float
    clutch: bool
    deadman: bool
    frame: str = "parent"
    pose: tuple[float, ...] | None = None
    twist: tuple[float, ...] | None = None
    received: float = 0.0
    received_wall: float = 0.0
    raw: dict = field(default_factory=dict, repr=False)
    unknown: int = 0

    @property
    def mode(self) -> str:
        """``"pose"`` or ``"twist"``: which of the two the message carries."""
        return "pose" if self.pose is not None else "twist"


def parse_input(msg: dict, targets: Iterable[str] = TARGETS) -> InputMessage:
    """The :class:`InputMessage` of a decoded ``input`` map whose common fields (type, version,
    session, seq, stamp) are already checked; raises :class:`Dropped` naming the field. Only
    the known fields (:data:`KNOWN_FIELDS`) are kept; the others are counted and dropped."""
    device = msg.get("device")
    if type(device) is not str or not 0 < len(device) <= MAX_DEVICE_NAME:
        raise Dropped("schema", f"'device' must be a string of 1 to {MAX_DEVICE_NAME} characters")
    if DEVICE_ID.fullmatch(device) is None:
        # repr() and a cut: the detail is printed, and must not carry the escapes either
        raise Dropped(
            "device",
            f"'device' {device[:16]!a}: only ASCII letters, digits and . _ : @ / + - "
            f"(a letter or digit first)",
        )
    target = msg.get("target")
    if target not in TARGETS:
        raise Dropped("schema", f"'target' must be one of {TARGETS}, got {target!r}")
    if target not in targets:
        raise Dropped("target", f"'target' {target!r}: this system has only {tuple(targets)}")
    for key in ("clutch", "deadman"):
        if type(msg.get(key)) is not bool:
            raise Dropped("schema", f"'{key}' must be true or false, got {msg.get(key)!r}")
    frame = msg.get("frame", "parent")
    if frame is None:
        frame = "parent"
    if frame not in FRAMES:
        raise Dropped("schema", f"'frame' must be one of {FRAMES}, got {frame!r}")
    has_pose = msg.get("pose") is not None
    has_twist = msg.get("twist") is not None
    if has_pose == has_twist:
        raise Dropped("schema", "exactly one of 'pose' and 'twist' must be given")
    base = target in BASE_TARGETS
    pose = twist = None
    if has_pose:
        pose = proto._numbers(msg, "pose", 3 if base else 7)
        if not base:
            qn = math.sqrt(sum(x * x for x in pose[3:]))
            if abs(qn - 1.0) > QUAT_TOLERANCE:
                raise Dropped(
                    "schema", f"'pose' quaternion (qx, qy, qz, qw) has norm {qn:.4g}, not 1"
                )
            pose[3:] = [x / qn for x in pose[3:]]
        if math.hypot(*pose[: 2 if base else 3]) > MAX_POSE_DISTANCE:
            raise Dropped("schema", f"'pose' position is more than {MAX_POSE_DISTANCE:g} m out")
        pose = tuple(pose)
    else:
        twist = tuple(proto._numbers(msg, "twist", 3 if base else 6))
    clean = {
        "type": INPUT,
        "version": msg["version"],
        "session": msg["session"],
        "seq": msg["seq"],
        "stamp": float(msg["stamp"]),
        "device": device,
        "target": target,
        "clutch": msg["clutch"],
        "deadman": msg["deadman"],
        "frame": frame,
    }
    if pose is not None:
        clean["pose"] = list(pose)
    else:
        clean["twist"] = list(twist)
    unknown = sum(1 for k in msg if k not in KNOWN_FIELDS)
    return InputMessage(
        device=device,
        target=target,
        session=msg["session"],
        seq=msg["seq"],
        stamp=float(msg["stamp"]),
        clutch=msg["clutch"],
        deadman=msg["deadman"],
        frame=frame,
        pose=pose,
        twist=twist,
        raw=clean,
        unknown=unknown,
    )


def available_targets(system) -> tuple[str, ...]:
    """The targets ``system`` has: the two pose targets, and a base target per mobile base
    (one robot with two arms has one base, ``base_a``)."""
    out = list(POSE_TARGETS)
    if system.robot_a.base.nq:
        out.append("base_a")
    if system.robot_b.base.nq and not system.one_robot:
        out.append("base_b")
    return tuple(out)


def speed_limits(system, targets, linear: float, angular: float) -> dict[str, tuple[float, float]]:
    """The caps on the devices' twists, per target: ``(linear, angular)`` (m/s, rad/s; the
    pose targets' rate limit) for the pose targets, each base's own velocity limits for its
    target, for the ``targets`` ``system`` has."""
    out = {t: (float(linear), float(angular)) for t in POSE_TARGETS if t in targets}
    for name, (base, _, _) in zip(("base_a", "base_b"), system.bases, strict=False):
        if name in targets:
            out[name] = (base.max_linear, base.max_angular)
    return out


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
    """Binds the input stream's SUB socket and checks what arrives (see the module docstring).

    Args:
        host: address to bind; loopback by default. Any other needs ``token``: anyone who can
            reach the port could otherwise move the robot.
        port: TCP port (0: a free one, see :attr:`port`).
        token: the shared secret (default: the ``DUALARM_QP_TOKEN`` environment variable, else
            none, loopback only).
        stale: s without a message after which :meth:`devices` calls a device stale; in
            :data:`STALE_RANGE`.
        targets: the targets to accept (:func:`available_targets` of the system); a message for
            another is dropped (``target``).
        max_age: s, the age window: drop a message whose sender stamp (``time.time()``) is more
            than this before (or after) the server's wall clock on arrival (``stale``), so a
            capture replayed later, into this process or a restarted one, is refused. Default
            :data:`DEFAULT_MAX_AGE`; in :data:`MAX_AGE_RANGE`; None turns it off. It compares
            two machines' wall clocks: keep them synchronised (NTP) well within it.
        max_devices: devices tracked at once; a new one beyond that is dropped (``devices``)
            unless a tracked one has been silent for a minute.
        max_per_poll: messages one :meth:`poll` takes at most, dropped ones included (default:
            the budget's).
        budget: the :class:`~dualarm_qp.transport.budget.MessageBudget` of the socket and of
            every poll (default :data:`~dualarm_qp.transport.budget.INPUT_BUDGET`).
        takeover: s of silence after which another session may take a device id over
            (default: the smaller of ``stale`` and :data:`TAKEOVER`).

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
        self._rx = proto.Receiver(INPUT, self.token, budget.unpacker(msgpack), {})
        self.dropped = dict.fromkeys(INPUT_DROP_REASONS, 0)
        self.last_drop: Dropped | None = None
        self.accepted = 0
        self.unknown_fields = 0  # accepted messages that came with unknown fields (dropped)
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
        """Messages dropped since construction, by reason (:data:`INPUT_DROP_REASONS`)."""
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
        deadline), then return the accepted ones: each is stamped when it arrived, not when
        the tick starts, so the transport and the wait for the tick are measured apart. Past
        ``until``, one non-blocking :meth:`poll`. Draining costs at most the budget's
        ``wait_seconds`` per call: under a flood the rest of the wait is a sleep, so the loop's
        thread stays a sleeper the scheduler wakes on time, and the receive queue (``RCVHWM``)
        pushes back on the flooders."""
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
        :class:`InputMessage`, or None after counting why it was dropped."""
        try:
            msg = parse_input(self._rx.parse(frames), self.targets)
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


def check_range(value: object, what: str, bounds: tuple[float, float]) -> float:
    """``value`` as a float if it is a number of seconds within ``bounds`` (inclusive), else
    a :class:`DualArmError` naming ``what`` (an argument or a flag) and the range."""
    lo, hi = bounds
    if (
        not isinstance(value, (int, float))
        or isinstance(value, bool)
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise DualArmError(f"{what} must be a number of seconds in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def _positive(value: object, name: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
        raise DualArmError(f"argument '{name}' must be a positive number of seconds, got {value!r}")
    if not math.isfinite(value):
        raise DualArmError(f"argument '{name}' must be finite, got {value!r}")
    return float(value)


# -- latency ----------------------------------------------------------------------------------
STAGES = ("transport", "wait", "tick", "total")
STAGE_DOC = {
    "transport": "sender stamp -> received (the two hosts' wall clocks)",
    "wait": "received -> the start of the tick whose controller first uses it",
    "tick": "that tick's start -> its command sent to the plant",
    "total": "sender stamp -> the command sent",
}


class LatencyStats:
    """Per-stage latency samples (s) in ring buffers of ``size``: :meth:`add` is O(1) (one
    store), percentiles are computed only when asked (:meth:`summary`, once a second). The
    percentiles of a full ring cost about 0.1 ms per 1000 samples and stage, inside the loop
    that asks: the default keeps the last 2000 (20 s of a 100 Hz device)."""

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


# -- geometry of the targets ------------------------------------------------------------------
def se3_from7(p: Iterable[float]) -> pin.SE3:
    """``[x, y, z, qx, qy, qz, qw]`` -> SE3 (the quaternion normalised)."""
    x, y, z, qx, qy, qz, qw = p
    q = pin.Quaternion(qw, qx, qy, qz)
    q.normalize()
    return pin.SE3(q.matrix(), np.array([x, y, z], dtype=float))


def se3_to7(T: pin.SE3) -> list[float]:
    """SE3 -> ``[x, y, z, qx, qy, qz, qw]``."""
    q = pin.Quaternion(T.rotation)
    return [*map(float, T.translation), float(q.x), float(q.y), float(q.z), float(q.w)]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _rot2(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


def compose_pose(goal0: pin.SE3, dev0: pin.SE3, dev: pin.SE3, frame: str) -> pin.SE3:
    """The goal after the device moved from ``dev0`` (at the anchor, when the goal was
    ``goal0``) to ``dev``. ``"parent"``: the device's fixed frame is taken as the parent's axes,
    so its displacement ``p - p0`` and rotation ``R R0^T`` are applied in them;
    ``"target"``: the device's motion in its own frame at the anchor, ``dev0^-1 dev``, is
    applied in the goal's own frame."""
    if frame == "target":
        return goal0 * (dev0.actInv(dev))
    R = dev.rotation @ dev0.rotation.T @ goal0.rotation
    return pin.SE3(R, goal0.translation + (dev.translation - dev0.translation))


def compose_base(goal0: np.ndarray, dev0: np.ndarray, dev: np.ndarray, frame: str) -> np.ndarray:
    """The planar goal ``(x, y, yaw)`` after a base device moved from ``dev0`` to ``dev``; the
    frames as in :func:`compose_pose` (``"target"``: the displacement in the device's frame at
    the anchor, applied in the goal's frame)."""
    dyaw = _wrap(dev[2] - dev0[2])
    dx, dy = dev[0] - dev0[0], dev[1] - dev0[1]
    if frame == "target":
        dx, dy = _rot2(-dev0[2], dx, dy)
        dx, dy = _rot2(goal0[2], dx, dy)
    return np.array([goal0[0] + dx, goal0[1] + dy, _wrap(goal0[2] + dyaw)])


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x * (limit / n) if n > limit else x


# -- the arbiter ------------------------------------------------------------------------------
@dataclass
class TargetStatus:
    """Who has a target and what it does now.

    ``state``: ``"idle"`` (no one has it), ``"following"`` (a device moves it), ``"hold"`` (its
    goal holds still; ``reason`` says why: disengaged, deadman released, stale input) or
    ``"external"`` (another source, e.g. the browser gizmo, drives it: the arbiter does not
    touch it). ``age``: s since the owner's last message for it (None: no message yet).
    """

    target: str
    owner: str | None
    state: str
    reason: str
    mode: str | None = None
    age: float | None = None

    def short(self) -> str:
        """A few words for a status line."""
        who = self.owner or "-"
        mode = f" {self.mode}" if self.mode and self.state == "following" else ""
        why = f" ({self.reason})" if self.reason and self.state != "following" else ""
        return f"{self.target}: {who} {self.state}{mode}{why}"


class _Target:
    def __init__(self, name: str, pose: bool):
        self.name = name
        self.is_pose = pose
        self.owner: str | None = None
        self.external = False  # owned by a source outside the stream (the gizmo)
        self.following = False
        self.mode: str | None = None
        self.frame = "parent"
        self.hold_reason = "no input yet"
        self.goal0: Any = None  # the target's goal at the anchor
        self.dev0: Any = None  # the device's pose at the anchor
        self.goal: Any = None  # twist mode / base: the goal as integrated or composed
        self.twist: np.ndarray | None = None  # parent axes, rate-limited
        self.interp = GoalInterpolator() if pose else None
        self.last: InputMessage | None = None  # the owner's newest message for it
        self.pending: list[InputMessage] = []  # the owner's messages since the last tick
        self.dirty = False  # base pose mode: a new goal to hand over
        self.release = False  # a hold to hand over (the twist dropped)
        self.ignored = 0  # messages from devices that do not have it


class InputArbiter:
    """Turns accepted input messages into goals for the controller (see the module docstring).

    Args:
        controller: the object whose ``set_relative_target(T, twist)``,
            ``set_reference_target(T, twist)`` and ``set_base_goal(i, goal)`` are called (the
            controller, or a recording proxy of it).
        goal_of: ``goal_of(target)`` -> the target's current goal: a ``pin.SE3`` for the pose
            targets ({2}T{3} for ``relative``, world T{2} for ``reference``), ``(x, y, yaw)``
            for a base. Read at every engage, so a device anchors to where the target is,
            whoever moved it last (:func:`controller_goals` reads it off a controller).
        dt: the control period (s): twist mode moves a goal by ``twist * dt`` per tick.
        stale: s without a message from a target's owner after which the goal holds.
        speed_limits: per target ``(linear m/s, angular rad/s)``: twists are clipped to it, so
            a goal never runs away from the rate-limited target (poses go through a
            :class:`GoalInterpolator` and the controller's own ``max_speed``).
        targets: the targets this system has (:func:`available_targets`).

    Rules, per target: the last source to engage has it (a device by raising its clutch, the
    viewer's gizmo by :meth:`take`); only the owner's messages move it. On every transition
    into following (engage, deadman pressed, a stream back from stale, a change of mode or
    frame) the device is anchored: its pose then is mapped to the target's goal then, and only
    the motion since is applied, so engaging never jumps. The goal holds still (and
    :meth:`status` says why) while the owner is disengaged, its deadman released or its stream
    silent for ``stale`` s.

    Not thread-safe: call :meth:`offer`, :meth:`update` and :meth:`take` from the loop's thread.
    """

    def __init__(
        self,
        controller,
        goal_of: Callable[[str], Any],
        dt: float,
        stale: float = 0.2,
        speed_limits: dict[str, tuple[float, float]] | None = None,
        targets: Iterable[str] = TARGETS,
    ):
        self.controller = controller
        self.goal_of = goal_of
        self.dt = _positive(dt, "dt")
        self.stale = check_range(stale, "argument 'stale'", STALE_RANGE)
        self.targets = {t: _Target(t, t in POSE_TARGETS) for t in targets}
        unknown = [t for t in self.targets if t not in TARGETS]
        if unknown:
            raise DualArmError(f"argument 'targets': unknown {unknown}; known: {TARGETS}")
        self.speed_limits = {t: (math.inf, math.inf) for t in self.targets}
        for t, lim in (speed_limits or {}).items():
            if t not in self.targets:
                raise DualArmError(f"argument 'speed_limits': unknown target {t!r}")
            lin, ang = lim
            if not (lin > 0 and ang > 0):
                raise DualArmError(f"argument 'speed_limits': {t!r} needs two positive speeds")
            self.speed_limits[t] = (float(lin), float(ang))
        # (device, target) -> (session, clutch, received) of its last message
        self._clutch: dict[tuple[str, str], tuple[int, bool, float]] = {}
        self.superseded = 0  # owner messages a newer one replaced before any tick used them
        self.unused = 0  # owner messages that moved nothing (holding, disengaged)
        self.errors = 0  # setter calls the controller refused
        self.last_error = ""
        self.clock: Callable[[], float] = _clock

    # -- sources ------------------------------------------------------------------------------
    def take(self, target: str, source: str = "gizmo") -> None:
        """``source`` (not a device of the stream: the browser's gizmo when a drag starts)
        takes ``target``: from now on the arbiter leaves it alone, until a device engages."""
        t = self._target(target)
        self._stop(t)
        t.owner, t.external = source, True
        t.release = False  # the new owner commands it now: no hold to hand over
        t.hold_reason = f"{source} has it"

    def owner(self, target: str) -> str | None:
        """Who has ``target`` (a device id, a :meth:`take` source, or None)."""
        return self._target(target).owner

    def _target(self, target: str) -> _Target:
        t = self.targets.get(target)
        if t is None:
            raise DualArmError(f"argument 'target' must be one of {tuple(self.targets)}")
        return t

    # -- messages -----------------------------------------------------------------------------
    def offer(self, msg: InputMessage) -> None:
        """An accepted message (from :meth:`InputServer.poll`), in arrival order."""
        t = self.targets.get(msg.target)
        if t is None:
            return  # the server was told other targets; nothing to do with it here
        key = (msg.device, msg.target)
        prev = self._clutch.get(key)
        # A rising clutch edge, per device and target; a restarted device (new session) starts
        # with its clutch released, so its first engaged message is an engage.
        engage = msg.clutch and (prev is None or prev[0] != msg.session or not prev[1])
        if prev is None and len(self._clutch) >= 4096:
            # Bounded over a long run of devices coming and going: forget the ones silent for
            # a minute (one back after that is treated as a new device).
            old = msg.received - 60.0
            self._clutch = {k: v for k, v in self._clutch.items() if v[2] > old}
        self._clutch[key] = (msg.session, msg.clutch, msg.received)
        if engage and t.owner != msg.device:
            if t.following:  # from another device: its goal holds unless this one moves it
                self._hold(t, msg.received, f"taken by {msg.device}")
            self._stop(t)
            t.owner, t.external = msg.device, False
        if t.owner != msg.device:
            t.ignored += 1
            return
        t.last = msg
        want = msg.clutch and msg.deadman
        now = msg.received
        # An engage edge anchors again even while following: a restarted device's poses may
        # come from another origin (a VR tracker that re-centred).
        if want and (engage or not t.following or t.mode != msg.mode or t.frame != msg.frame):
            self._anchor(t, msg)
        elif not want:
            if t.following:
                self._hold(t, now, "disengaged" if not msg.clutch else "deadman released")
            else:
                t.hold_reason = "disengaged" if not msg.clutch else "deadman released"
            self.unused += 1
            return
        if len(t.pending) >= 64:  # bounded: a tick that never comes must not grow it
            del t.pending[0]
            self.superseded += 1
        t.pending.append(msg)
        if msg.pose is not None:
            if t.is_pose:
                goal = compose_pose(t.goal0, t.dev0, se3_from7(msg.pose), msg.frame)
                t.interp.push(goal, now)
            else:
                t.goal = compose_base(t.goal0, t.dev0, np.array(msg.pose), msg.frame)
                t.dirty = True
        else:
            t.twist = self._clip_twist(t, np.array(msg.twist))

    def _anchor(self, t: _Target, msg: InputMessage) -> None:
        """Start following: the device's pose now maps to the target's goal now."""
        goal = self.goal_of(t.name)
        t.goal0 = pin.SE3(goal) if t.is_pose else np.array(goal, dtype=float)
        t.goal = pin.SE3(t.goal0) if t.is_pose else t.goal0.copy()
        t.mode, t.frame = msg.mode, msg.frame
        t.following, t.release, t.dirty = True, False, False
        t.twist = None
        if msg.pose is not None:
            t.dev0 = se3_from7(msg.pose) if t.is_pose else np.array(msg.pose)
        if t.is_pose:
            t.interp.reset(t.goal0)

    def _clip_twist(self, t: _Target, tw: np.ndarray) -> np.ndarray:
        """The message's twist (in its own frame's axes) clipped to the target's speed limits
        (norms, so the frame does not matter)."""
        lin, ang = self.speed_limits[t.name]
        if t.is_pose:
            return np.concatenate([_clip_norm(tw[:3], lin), _clip_norm(tw[3:], ang)])
        return np.array([*_clip_norm(tw[:2], lin), max(-ang, min(ang, tw[2]))])

    def _hold(self, t: _Target, now: float, reason: str) -> None:
        """Stop following: freeze the goal where the output is now, and hand that over once."""
        if t.is_pose and t.mode == "pose":
            T, _ = t.interp.sample(now)
            if T is not None:
                t.goal = T
            t.interp.reset(t.goal)
        t.following = False
        t.twist = None
        t.release = True
        t.hold_reason = reason
        self.unused += len(t.pending)
        t.pending.clear()

    def _stop(self, t: _Target) -> None:
        """Forget the current owner's following state (a new owner takes over)."""
        t.following = False
        t.twist = None
        t.pending.clear()
        t.dirty = False
        if t.interp is not None:
            t.interp.reset(None)

    # -- the tick -----------------------------------------------------------------------------
    def update(self, now: float | None = None) -> list[InputMessage]:
        """Once per tick, before the controller's step: hold the targets whose owner went
        stale, move the others, and call the controller's setters. Returns the messages whose
        derived goal reaches the controller in this tick (the newest per target), for the
        latency stages; a setter the controller refuses is counted in :attr:`errors`, and the
        target holds."""
        now = self.clock() if now is None else now
        used: list[InputMessage] = []
        for t in self.targets.values():
            if t.following and now - t.last.received > self.stale:
                age = now - t.last.received
                self._hold(t, now, f"stale: nothing from {t.owner} for {age:.2f} s")
            try:
                if t.following:
                    if self._follow(t, now) and t.pending:
                        used.append(t.pending[-1])
                        self.superseded += len(t.pending) - 1
                    t.pending.clear()
                elif t.release:
                    t.release = False
                    self._set(t, t.goal, None)
            except DualArmError as exc:
                self.errors += 1
                self.last_error = f"{t.name}: {exc}"
                self._stop(t)
                t.hold_reason = f"the controller refused a goal: {exc}"
        return used

    def _follow(self, t: _Target, now: float) -> bool:
        """One tick of following; True if a goal went to the controller."""
        if t.mode == "twist":
            tw = t.twist
            if tw is None:
                return False
            dt = self.dt
            g = t.goal
            if t.is_pose:
                if t.frame == "target":  # the goal's own axes, as they are this tick
                    R = g.rotation
                    tw = np.concatenate([R @ tw[:3], R @ tw[3:]])
                R = pin.exp3(tw[3:] * dt) @ g.rotation
                t.goal = pin.SE3(R, g.translation + tw[:3] * dt)
                self._set(t, t.goal, tw)  # the feed-forward: [d/dt p; w] in the parent axes
            else:
                vx, vy = (tw[0], tw[1]) if t.frame == "parent" else _rot2(g[2], tw[0], tw[1])
                t.goal = np.array([g[0] + vx * dt, g[1] + vy * dt, _wrap(g[2] + tw[2] * dt)])
                self._set(t, t.goal, None)
            return True
        if not t.is_pose:
            if not t.dirty:
                return False
            t.dirty = False
            self._set(t, t.goal, None)
            return True
        interp = t.interp
        if not interp.pending:
            return False
        T, twist = interp.sample(now)
        t.goal = T
        self._set(t, T, twist)
        if twist is None:
            interp.finish()  # arrived: nothing more to hand over until a new sample
        return True

    def _set(self, t: _Target, goal, twist) -> None:
        c = self.controller
        if t.name == "relative":
            c.set_relative_target(goal, twist)
        elif t.name == "reference":
            c.set_reference_target(goal, twist)
        else:
            c.set_base_goal(0 if t.name == "base_a" else 1, np.asarray(goal, dtype=float))

    # -- status -------------------------------------------------------------------------------
    def status(self, now: float | None = None) -> dict[str, TargetStatus]:
        """Per target: owner, state and why (see :class:`TargetStatus`)."""
        now = self.clock() if now is None else now
        out = {}
        for name, t in self.targets.items():
            age = None if t.last is None or t.external else now - t.last.received
            if t.owner is None:
                state, reason = "idle", "no one has engaged it"
            elif t.external:
                state, reason = "external", t.hold_reason
            elif t.following:
                state, reason = "following", ""
                if age is not None and age > self.stale:  # between the message and the tick
                    state, reason = "hold", f"stale: nothing from {t.owner} for {age:.2f} s"
            else:
                state, reason = "hold", t.hold_reason
                if age is not None and age > self.stale and "stale" not in reason:
                    reason = f"{reason}; stale: nothing from {t.owner} for {age:.2f} s"
            out[name] = TargetStatus(name, t.owner, state, reason, t.mode, age)
        return out

    def counters(self) -> dict[str, Any]:
        """Messages that moved nothing, were superseded, or came from a device without
        control (per target); setter calls refused."""
        return {
            "superseded": self.superseded,
            "unused": self.unused,
            "ignored": {n: t.ignored for n, t in self.targets.items()},
            "errors": self.errors,
        }


def controller_goals(ctrl, system, read_q: Callable[[], np.ndarray]) -> Callable[[str], Any]:
    """``goal_of`` for :class:`InputArbiter` from a
    :class:`~dualarm_qp.control.controller.Controller`:
    the pose tasks' goals (the measured pose while a task has none yet, before its first tick)
    and the base task's goals (the measured base pose while none is set). ``read_q`` gives the
    measured configuration."""
    from dualarm_qp.teleop.options import base_task

    def goal_of(target: str):
        if target == "relative":
            g = ctrl.relative_task.target.goal if ctrl.relative_task is not None else None
            return g if g is not None else system.relative_pose(read_q())
        if target == "reference":
            task = ctrl.reference_task
            g = task.target.goal if task is not None and task.active else None
            return g if g is not None else system.reference_pose(read_q())
        i = 0 if target == "base_a" else 1
        task = base_task(ctrl)
        g = task.goals[i] if task is not None else None
        if g is not None:
            return np.array(g, dtype=float)
        base, qs, _ = system.bases[i]
        return np.array(base.xy_yaw(read_q()[qs]))

    return goal_of
