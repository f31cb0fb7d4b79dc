"""One message budget for every ZeroMQ receiver that takes frames from a peer it does not
control (the input stream's SUB socket, the network plant's state SUB socket).

A receiver that trusts its peers to be small, few and quick to decode can be stalled or made to
allocate without bound by one that is not: a flood of 1 MB slow-to-decode payloads once stopped the
1 kHz teleop loop for seconds, and wrong-MAC megabyte messages queued up to a gigabyte.
[`MessageBudget`][dualarm_qp.transport.budget.MessageBudget] closes that class at four depths,
cheapest first:

1. the socket: ``ZMQ_MAXMSGSIZE`` (`MessageBudget.transport_bytes`: ZeroMQ disconnects
   a peer that announces a bigger frame, before reading it) and a small ``ZMQ_RCVHWM``
   (`MessageBudget.hwm` messages queued at most; beyond it the transport pushes back and
   the sender's PUB drops), so what can wait in memory is bounded by ``hwm * transport_bytes``;
2. the drain: [`BudgetedSocket.drain`][dualarm_qp.transport.budget.BudgetedSocket.drain] takes at
   most `MessageBudget.max_per_poll` messages and stops at a deadline (`MessageBudget.poll_seconds`,
   or the caller's), so a flood costs a poll bounded time whatever it holds;
3. the frames: a message with another number of frames than `MessageBudget.frames`, or
   a frame bigger than `MessageBudget.max_bytes`, is dropped (``frames``, ``size``)
   without being looked at further; the caller's MAC check comes next, still before any
   unpacking (see `dualarm_qp.transport.protocol.Receiver.parse`);
4. the decoder: [`MessageBudget.unpacker`][dualarm_qp.transport.budget.MessageBudget.unpacker]
   bounds every string, binary, array and map length and the nesting depth (``depth``), so what
   survives the MAC is small and flat.

Every such receiver drains through [`BudgetedSocket`][dualarm_qp.transport.budget.BudgetedSocket]:
the input stream's server, the fake driver, and the network plant, whose per-tick drain passes its
own time budget (half a tick) on the clock of its own thread's CPU time (``clock``: a process
descheduled mid-drain has spent nothing, and must not fall behind the stream for it).
`BudgetedSocket.cut` counts the drains that stopped at the budget with messages still queued.

Each drop is counted by its reason by the receiver that owns the socket (the reasons
``frames``, ``size`` and ``depth`` are in `BUDGET_REASONS`), never applied.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from dualarm_qp.errors import DualArmError
from dualarm_qp.transport.protocol import Dropped

BUDGET_REASONS = ("frames", "size", "depth")


@dataclass(frozen=True)
class MessageBudget:
    """The limits one receiver applies (see [the module docstring][dualarm_qp.transport.budget]);
    all sizes in bytes.

    ``max_bytes``: the largest frame inspected (a bigger one is dropped, ``size``);
    ``transport_bytes``: ``ZMQ_MAXMSGSIZE``, the largest frame ZeroMQ accepts at all (a peer
    sending more is disconnected by ZeroMQ and reconnects; nothing reaches the receiver);
    ``frames``: the frame count of a valid message; ``hwm``: ``ZMQ_RCVHWM``;
    ``max_per_poll`` and ``poll_seconds``: what one drain takes at most (messages, s);
    ``wait_seconds``: what draining may cost in one wait for a tick's deadline (s; the input
    stream's [`wait`][dualarm_qp.teleop.input_server.InputServer.wait]), the rest of it a sleep;
    ``max_str_len`` ... ``max_depth``: the decoder's limits (a map holding a list is depth 2).
    """

    max_bytes: int
    transport_bytes: int
    frames: int = 2
    hwm: int = 64
    max_per_poll: int = 256
    poll_seconds: float = 3e-4
    wait_seconds: float = 4e-4
    max_str_len: int = 256
    max_bin_len: int = 64
    max_array_len: int = 64
    max_map_len: int = 32
    max_depth: int = 4

    def __post_init__(self) -> None:
        for name in (
            "max_bytes", "transport_bytes", "frames", "hwm", "max_per_poll", "max_str_len",
            "max_bin_len", "max_array_len", "max_map_len", "max_depth",
        ):  # fmt: skip
            value = getattr(self, name)
            if type(value) is not int or value < 1:
                raise DualArmError(f"MessageBudget '{name}' must be a positive integer: {value!r}")
        if self.transport_bytes < self.max_bytes:
            raise DualArmError("MessageBudget 'transport_bytes' must be at least 'max_bytes'")
        for name in ("poll_seconds", "wait_seconds"):
            value = getattr(self, name)
            if not (isinstance(value, float) and 0.0 < value <= 1.0):
                raise DualArmError(f"MessageBudget '{name}' must be in (0, 1] s: {value!r}")

    def configure(self, sock, zmq) -> None:
        """Set the socket's transport limits (before it binds or connects)."""
        sock.setsockopt(zmq.MAXMSGSIZE, self.transport_bytes)
        sock.setsockopt(zmq.RCVHWM, self.hwm)

    def unpacker(self, msgpack) -> Callable[[bytes], Any]:
        """``unpackb`` under the decoder's limits: raises
        [`Dropped`][dualarm_qp.transport.protocol.Dropped] (``depth``) for nesting deeper than
        `max_depth`, and msgpack's own errors (the caller's ``decode``) for a length over a limit or
        garbage. The frame is at most `max_bytes` (checked on receipt), which is the decoder's
        buffer bound."""
        limits = dict(
            raw=False,
            strict_map_key=True,
            max_str_len=self.max_str_len,
            max_bin_len=self.max_bin_len,
            max_array_len=self.max_array_len,
            max_map_len=self.max_map_len,
            max_ext_len=0,
        )
        depth = self.max_depth
        unpackb = msgpack.unpackb

        def unpack(payload: bytes) -> Any:
            obj = unpackb(payload, **limits)
            check_depth(obj, depth)
            return obj

        return unpack


def check_depth(obj: Any, max_depth: int) -> None:
    """Raise [`Dropped`][dualarm_qp.transport.protocol.Dropped] (``depth``) if ``obj`` nests
    lists/maps deeper than ``max_depth`` (a scalar is depth 0, ``{"a": [1]}`` depth 2). Iterative: a
    hostile depth cannot exhaust the stack, and the walk stops at the first container too deep."""
    if type(obj) is not dict and type(obj) is not list:
        return
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > max_depth:
            raise Dropped("depth", f"nested more than {max_depth} deep")
        children = o.values() if type(o) is dict else o
        for c in children:
            if type(c) is dict or type(c) is list:
                stack.append((c, d + 1))


class BudgetedSocket:
    """A receiving ZeroMQ socket drained under a
    [`MessageBudget`][dualarm_qp.transport.budget.MessageBudget].

    ``on_drop(Dropped)`` is called for each message the budget itself drops (``frames``, ``size``);
    [`drain`][dualarm_qp.transport.budget.BudgetedSocket.drain] yields the rest as lists of frames
    (bytes) for the caller's checks. ``clock`` is the clock of the drain's deadlines (s; the
    monotonic clock unless the caller's budget is in another, e.g. ``time.thread_time``). `cut`
    counts the drains that stopped at their budget (messages or time) while a message was still
    queued.
    """

    def __init__(
        self,
        sock,
        zmq,
        budget: MessageBudget,
        on_drop: Callable[[Dropped], None],
        clock: Callable[[], float] = time.monotonic,
    ):
        self.sock = sock
        self.budget = budget
        self.on_drop = on_drop
        self.clock = clock
        self.cut = 0
        self._zmq = zmq
        self._skipping = False  # inside an over-long multipart message, its rest is discarded

    def drain(
        self, until: float | None = None, seconds: float | None = None
    ) -> Iterator[list[bytes]]:
        """The messages waiting, without blocking: at most ``max_per_poll`` of them (dropped
        ones included) and none started after ``until`` or ``seconds`` (default
        ``poll_seconds``) from now on `clock`, whichever is sooner. The time the caller
        spends on each message yielded counts against the deadline."""
        b = self.budget
        end = self.clock() + (b.poll_seconds if seconds is None else seconds)
        if until is not None and until < end:
            end = until
        zmq, sock, clock = self._zmq, self.sock, self.clock
        noblock, rcvmore = zmq.NOBLOCK, zmq.RCVMORE
        for _ in range(b.max_per_poll):
            if self._skipping and not self._skip(end):
                self._count_cut()
                return
            try:
                first = sock.recv(noblock)
            except zmq.Again:
                return
            frames = [first]
            too_many = False
            while sock.getsockopt(rcvmore):
                if len(frames) >= b.frames:
                    too_many = True
                    break
                frames.append(sock.recv(noblock))
            if too_many:
                self.on_drop(Dropped("frames", f"more than {b.frames} frames"))
                self._skipping = True
                if not self._skip(end):
                    self._count_cut()
                    return
            elif len(frames) != b.frames:
                self.on_drop(Dropped("frames", f"{len(frames)} frames, expected {b.frames}"))
            elif any(len(f) > b.max_bytes for f in frames):
                n = max(len(f) for f in frames)
                self.on_drop(Dropped("size", f"a {n}-byte frame, more than {b.max_bytes}"))
            else:
                yield frames
            if clock() >= end:
                self._count_cut()
                return
        self._count_cut()

    def _count_cut(self) -> None:
        """A drain stopped at its budget: a cut if a message (or a part of one) still waits."""
        zmq = self._zmq
        if self._skipping or self.sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            self.cut += 1

    def _skip(self, end: float) -> bool:
        """Discard the rest of an over-long multipart message; False if the deadline came
        first (the rest is discarded on the next drain)."""
        zmq, sock = self._zmq, self.sock
        while sock.getsockopt(zmq.RCVMORE):
            sock.recv(zmq.NOBLOCK)
            if self.clock() >= end:
                return False
        self._skipping = False
        return True


# The input stream's budget: an input message is about 200 bytes (a pose, a few flags).
INPUT_BUDGET = MessageBudget(max_bytes=2048, transport_bytes=16384)
# The network plant's protocol (states to the plant, commands to a driver): a state of a few
# hundred joints, names included, is a few tens of kB (300 joints pack to about 20 kB); the
# names lists are the long arrays. Latest wins on both streams, so a queue of 64 holds only old
# states, and a drain of 128 cannot hold a 1 kHz loop up for long.
WIRE_BUDGET = MessageBudget(
    max_bytes=1 << 16,
    transport_bytes=1 << 16,  # ZeroMQ disconnects past it; the plant reconnects
    hwm=64,
    max_per_poll=128,
    poll_seconds=1e-3,
    max_str_len=4096,
    max_bin_len=4096,
    max_array_len=4096,
    max_map_len=64,
)
