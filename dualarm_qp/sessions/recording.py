"""Session recording: "record once, replay anywhere".

A loop that drives the teleoperation controller (``dualarm-qp teleop``, the viewer's control
process, a script) records a session with :class:`SessionRecorder`::

    rec = SessionRecorder("runs/session-1", meta)
    ctrl = rec.tape(teleop.build_controller(system, dt, options))
    while running:
        rec.input(msg, received=now)           # an operator input, as decoded
        ctrl.set_relative_target(T23, twist)   # every command: recorded, with its tick
        q, v_meas, t = plant.read()
        v = ctrl.step(q)                       # or ctrl.stop(q, reason)
        plant.send(v); plant.advance(dt)
        rec.tick(t, q, v, v_meas)              # the tick's state and the controller's status
    rec.close()

:func:`load_session` reads it back (:class:`Session`); :mod:`dualarm_qp.sessions.replay` re-runs it
against any plant, :mod:`dualarm_qp.sessions.export` turns it into a scenario or an MCAP file.

The format (version 2): a directory ::

    session.json          the meta (below), written atomically at the start, again when the
                          first controller is taped (the system's q/v names) and at close()
    chunk-000000.msgpack  one chunk: the ticks of about ``chunk_seconds`` of wall time and
    chunk-000001.msgpack  every call, input and event recorded meanwhile
    ...

Each chunk is one msgpack map followed by a 16-byte trailer: ``DQPC``, the map's length
(uint64) and its CRC32 (uint32), little-endian. ``session.json`` carries ``checksum``: the
CRC32 of its content as canonical JSON (sorted keys, no spaces, without ``checksum``; null
accepts a hand edit). :func:`load_session` verifies both and names a file that fails; version-1
sessions (no checksums) still load, with a note that nothing was verified.

Per-tick data are float64 (uint8 for codes) arrays, stored as their raw little-endian bytes,
and so are the arguments of the calls (a ``pin.SE3`` as its 4x4 homogeneous matrix): the bits
go to disk as they were, nothing is printed as text and parsed back, which is what lets a
replay reproduce v bit for bit.

Why a directory of chunks, each written whole to a hidden temporary file, ``fsync``'d, and
renamed into place (``os.replace``, atomic on POSIX):

- a crash (``kill -9``, a power cut after the fsync) leaves only whole chunks under their
  final names: the reader needs no recovery scan to find where a torn write ends, and a
  half-written file is a ``.tmp`` it ignores (the checksums are for a disk or a copy that
  changes bits later, not for finding a torn tail). At most the chunk in
  memory is lost: less than ``chunk_seconds`` of wall time, plus the tick in progress and the
  few milliseconds the writer thread takes to put the previous chunk on disk;
- the control thread never writes: :meth:`SessionRecorder.tick` copies a few vectors into
  preallocated arrays (a few microseconds), and once per chunk hands the arrays to a writer
  thread, which packs, writes and fsyncs them. An append-only single file would do the same
  work per second, but a crash mid-append leaves a torn tail to detect and cut, and the file
  can only be read safely once it is closed;
- msgpack is already a dependency (the network plant's protocol), is compact, and decodes in
  any language; ``session.json`` is plain JSON, for a person or ``jq``.

The cost: a file per chunk (3600 an hour at the default one second). ``chunk_seconds`` trades
that against what a crash may lose.

Bounds (what the recorder accepts, so a hostile or broken input cannot fill the disk or the
memory, nor raise into the control loop): an input or event of more than
``max_record_bytes`` (64 KiB) packed, or one msgpack cannot encode (nested deeper than its
limit, an int beyond 64 bits), is recorded with its top-level fields that fit and a
``<cut: ...>`` marker (:class:`Unrecorded`) for each that does not; once a chunk's log holds
``max_chunk_bytes`` (4 MiB per second of ``chunk_seconds``), further inputs and events of that
chunk are dropped (calls are always kept: a replay needs them). Each is counted
(:attr:`SessionRecorder.cut`, per chunk under ``cut``, in total in the meta at close). More
than ``MAX_PENDING_CHUNKS`` chunks waiting for the writer (a disk far too slow) stop the
recording. Any failure (a full disk, an error inside the recorder) stops the recording at
once: :attr:`SessionRecorder.error` says why, ``report`` (stderr by default) prints it, what
was written stays readable, the loop goes on, and :meth:`SessionRecorder.close` writes the
meta (``error``, the ticks and chunks on disk) and then raises.

The meta, given by the caller: ``preset`` (a name or a preset path), ``base`` (None: the
preset's own), ``dt`` (s), ``controller`` (:meth:`TeleopOptions.to_dict`), ``plant``
(``{"name", "options"}``), ``q0`` (the configuration the session starts from), ``source``
(``"teleop"``, ``"web"``, a script's name). Added: ``format``, ``version``, ``started`` (wall
time, s since the epoch), ``package_version``, ``chunk_seconds``, and from the taped
controller ``position_names``, ``velocity_names``; at close ``closed``, ``ended``, ``ticks``,
``chunks``.

Tick indices. Every entry (call, input, event) carries the number of steps taken before it:
an entry with tick ``k`` happened before step ``k``, and row ``k`` of the tick arrays is that
step's state. A replay applies tick ``k``'s entries in their order (``seq``), then steps.
"""

from __future__ import annotations

import functools
import json
import math
import os
import queue
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pinocchio as pin

from dualarm_qp import __version__
from dualarm_qp.errors import ConfigError, DualArmError

FORMAT = "dualarm-qp session"
VERSION = 2  # 2: per-chunk CRC32 trailers and the meta's checksum; 1 (none) still loads
META_FILE = "session.json"
CHUNK_GLOB = "chunk-*.msgpack"
# The controller methods a tape records; each one's arguments in the order of its signature.
TAPED = (
    "set_relative_target",
    "jump_relative_target",
    "set_reference_target",
    "set_joint_velocity",
    "set_base_goal",
    "hold",
    "reset",
)
STEP, STOP = 0, 1  # kind of a tick: step(q) or stop(q, reason)
KINDS = ("step", "stop")
# Statuses get a code each, in the order first seen; these first, so most sessions share them.
_STATUSES = ("ok", "task_unmet", "solver_failed", "solver_timeout", "hold", "idle", "plant_fault")
_REQUIRED_META = ("preset", "dt", "controller", "q0")

# msgpack extension types. ndarray: a 2-byte header length, a msgpack [dtype, shape] header,
# the raw C-order bytes. SE3: the 4x4 homogeneous matrix, 128 bytes of little-endian float64.
# UNRECORDED: the repr of a value that has no exact encoding (a replay skips that call).
# NESTED: a value packed when it was recorded (an input's message), unpacked on load.
EXT_NDARRAY, EXT_SE3, EXT_UNRECORDED, EXT_NESTED = 1, 2, 3, 4

# A chunk's trailer: magic, the map's length (uint64), its CRC32 (uint32); little-endian.
TRAILER_MAGIC = b"DQPC"
TRAILER_SIZE = 16
MAX_RECORD_BYTES = 64 * 1024  # an input or event, packed: more is cut (marker, counted)
CHUNK_LOG_BYTES_PER_S = 4 * 1024 * 1024  # a chunk's log per second of chunk_seconds
MAX_PENDING_CHUNKS = 16  # chunks waiting for the writer before the recording stops
_MAX_KEYS = 64  # top-level fields of a cut record that may keep their values
_MAX_KEY_CHARS = 64


# -- encoding -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Unrecorded:
    """A value that could not be encoded exactly (its ``repr``, for the record)."""

    repr: str


def _default(obj: Any) -> msgpack.ExtType:
    """msgpack's hook for what it does not know: arrays, SE3, numpy scalars, the rest as repr."""
    if isinstance(obj, np.ndarray | np.generic):
        arr = np.asarray(obj)
        if arr.dtype.hasobject:
            return obj.tolist() if isinstance(obj, np.ndarray) else obj.item()
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        head = msgpack.packb([arr.dtype.str, list(arr.shape)])
        body = np.ascontiguousarray(arr).tobytes()
        return msgpack.ExtType(EXT_NDARRAY, len(head).to_bytes(2, "little") + head + body)
    if isinstance(obj, pin.SE3):
        return msgpack.ExtType(EXT_SE3, np.ascontiguousarray(obj.homogeneous, "<f8").tobytes())
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    if isinstance(obj, Unrecorded):
        return msgpack.ExtType(EXT_UNRECORDED, obj.repr.encode())
    return msgpack.ExtType(EXT_UNRECORDED, repr(obj).encode())


def _ext_hook(code: int, data: bytes) -> Any:
    if code == EXT_NDARRAY:
        n = int.from_bytes(data[:2], "little")
        dtype, shape = msgpack.unpackb(data[2 : 2 + n])
        arr = np.frombuffer(data, dtype=np.dtype(dtype), offset=2 + n).reshape(shape)
        arr = arr.copy()  # writable, and not a view of the whole chunk's bytes
        return arr[()] if arr.ndim == 0 else arr
    if code == EXT_SE3:
        return pin.SE3(np.frombuffer(data, "<f8").reshape(4, 4).copy())
    if code == EXT_UNRECORDED:
        return Unrecorded(data.decode(errors="replace"))
    if code == EXT_NESTED:
        return unpack(data)
    return msgpack.ExtType(code, data)


def pack(obj: Any) -> bytes:
    """``obj`` as msgpack with this format's extension types (exact float64 bits)."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """The inverse of :func:`pack`."""
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)


def _jsonable(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, tuple | set):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _write_atomic(path: Path, data, fsync: bool) -> int:
    """Write ``data`` (bytes, or a function that writes to the open file) to a hidden
    temporary file beside ``path``, then rename it into place. Returns the bytes written."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb", buffering=0) as f:
            if callable(data):
                data(f)
            else:
                f.write(data)
            if fsync:
                os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except BaseException:
        # A full disk: the partial file would hold on to the space the meta still needs.
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    if fsync:  # the rename itself, for a power cut (a kill -9 needs only the page cache)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return size


class _Crc32File:
    """A file's ``write`` that also keeps the CRC32 and the length of what went through it."""

    __slots__ = ("_f", "crc", "size")

    def __init__(self, f):
        self._f, self.crc, self.size = f, 0, 0

    def write(self, b) -> None:
        self.crc = zlib.crc32(b, self.crc)
        self.size += len(b) if isinstance(b, bytes) else memoryview(b).nbytes
        self._f.write(b)

    def trailer(self) -> bytes:
        return TRAILER_MAGIC + self.size.to_bytes(8, "little") + self.crc.to_bytes(4, "little")


def chunk_body(path: Path, data: bytes) -> bytes:
    """The msgpack map of a version-2 chunk file's bytes ``data``, its trailer verified; a
    :class:`ConfigError` naming ``path`` if the trailer is missing or the CRC32 differs."""
    if len(data) < TRAILER_SIZE or data[-TRAILER_SIZE:-12] != TRAILER_MAGIC:
        raise ConfigError(path, None, "corrupt chunk: no checksum trailer (truncated or damaged)")
    size = int.from_bytes(data[-12:-4], "little")
    stored = int.from_bytes(data[-4:], "little")
    if size != len(data) - TRAILER_SIZE:
        raise ConfigError(
            path,
            None,
            f"corrupt chunk: the trailer says {size} bytes, the file holds "
            f"{len(data) - TRAILER_SIZE} before it",
        )
    body = memoryview(data)[:size]
    crc = zlib.crc32(body)
    if crc != stored:
        raise ConfigError(
            path, None, f"corrupt chunk: CRC32 {crc:08x}, the trailer says {stored:08x}"
        )
    return bytes(body)


def frame_chunk(body: bytes) -> bytes:
    """A chunk map's bytes ``body`` with its trailer: a chunk file's content (for tools and
    tests that write one; the recorder streams the same)."""
    crc = zlib.crc32(body)
    return body + TRAILER_MAGIC + len(body).to_bytes(8, "little") + crc.to_bytes(4, "little")


def meta_checksum(meta: dict) -> int:
    """The CRC32 of ``meta`` (without its ``checksum``) as canonical JSON: what a version-2
    ``session.json`` stores under ``checksum``."""
    rest = {k: v for k, v in meta.items() if k != "checksum"}
    text = json.dumps(rest, sort_keys=True, separators=(",", ":"), default=_jsonable)
    return zlib.crc32(text.encode())


def _marker(why: str) -> Unrecorded:
    return Unrecorded(f"<cut: {why}>")


def _bounded(fields: dict, cap: int) -> tuple[bytes, str | None]:
    """``fields`` packed, and None; or, if that is over ``cap`` bytes or cannot be packed, the
    top-level fields that fit with a marker for each of the others, and why it was cut."""
    try:
        data = pack(fields)
    except Exception as exc:  # nested beyond msgpack's limit, an int over 64 bits, ...
        why = f"unencodable ({type(exc).__name__}: {str(exc)[:80]})"
    else:
        if len(data) <= cap:
            return data, None
        why = f"{len(data)} bytes, over the {cap}-byte cap per record"
    kept: dict = {}
    room = max(0, cap - 8192)  # the keys' and markers' own bytes (at most ~8 KiB)
    for i, (key, value) in enumerate(fields.items()):
        if i == _MAX_KEYS:
            kept["..."] = _marker(f"{len(fields) - i} more fields")
            break
        if not (type(key) is int or (type(key) is str and len(key) <= _MAX_KEY_CHARS)):
            key = repr(key)[:_MAX_KEY_CHARS]
        try:
            b = pack(value)
        except Exception as exc:
            kept[key] = _marker(f"unencodable ({type(exc).__name__})")
            continue
        if len(b) > room:
            kept[key] = _marker(f"{len(b)} bytes")
            continue
        room -= len(b)
        kept[key] = msgpack.ExtType(EXT_NESTED, b)
    return pack(kept), why


_LOG_BATCH = 128  # log entries packed per write: ~0.1 ms of the writer holding the GIL


def _write_chunk(f, chunk: dict, packer: msgpack.Packer) -> None:
    """``chunk`` as one msgpack map, written in small pieces.

    The control loop shares the GIL with the writer thread, and a C call (msgpack packing a
    whole chunk: ~6 ms for a second at 1 kHz) holds it throughout. Written piece by piece,
    each array's bytes straight from its buffer and the log in batches, the writer holds the
    GIL for a fraction of a millisecond at a time and lets it go at every ``write``.
    """
    f.write(packer.pack_map_header(len(chunk)))
    for key, value in chunk.items():
        f.write(packer.pack(key))
        if key == "ticks":
            f.write(packer.pack_map_header(len(value)))
            for name, arr in value.items():
                f.write(packer.pack(name))
                head = msgpack.packb([arr.dtype.str, list(arr.shape)])
                size = 2 + len(head) + arr.nbytes
                # ext 32: 0xc9, the data's length (big-endian uint32), the type.
                f.write(b"\xc9" + size.to_bytes(4, "big") + bytes([EXT_NDARRAY]))
                f.write(len(head).to_bytes(2, "little") + head)
                if arr.nbytes:
                    f.write(memoryview(np.ascontiguousarray(arr)).cast("B"))
        elif key == "log":
            f.write(packer.pack_array_header(len(value)))
            for i in range(0, len(value), _LOG_BATCH):
                f.write(b"".join(packer.pack(e) for e in value[i : i + _LOG_BATCH]))
        else:
            f.write(packer.pack(value))


def _write_verified(f, chunk: dict, packer: msgpack.Packer) -> None:
    """``chunk`` (:func:`_write_chunk`) and its CRC32 trailer."""
    w = _Crc32File(f)
    _write_chunk(w, chunk, packer)
    f.write(w.trailer())


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


# The kinds of a call's frozen arguments: a pose, a float64 vector, a packed value, as is.
_K_SE3, _K_VEC, _K_PACKED, _K_PLAIN = "s", "a", "x", "v"


def _freeze(args: tuple) -> tuple[list, str]:
    """A command's arguments as msgpack-ready values and a kind letter each."""
    out, kinds = [], []
    for a in args:
        if a is None or type(a) in (float, int, bool, str):
            out.append(a)
            kinds.append(_K_PLAIN)
        elif isinstance(a, pin.SE3):
            # C order; the machine's float64 (every platform this runs on is little-endian)
            out.append(a.homogeneous.tobytes())
            kinds.append(_K_SE3)
        elif type(a) is np.ndarray and a.dtype == np.float64 and a.ndim == 1:
            out.append(a.tobytes())
            kinds.append(_K_VEC)
        else:  # lists, numpy scalars, anything else: packed whole, exactly
            try:
                b = pack(a)
            except Exception as exc:  # too deep, too big an int: a replay skips the call
                b = pack(_marker(f"unencodable ({type(exc).__name__})"))
            if len(b) > MAX_RECORD_BYTES:
                b = pack(_marker(f"{len(b)} bytes, over the {MAX_RECORD_BYTES}-byte cap"))
            out.append(b)
            kinds.append(_K_PACKED)
    return out, "".join(kinds)


def _thaw(frozen: list, kinds: str) -> list:
    """The inverse of :func:`_freeze`."""
    out = []
    for a, k in zip(frozen, kinds, strict=True):
        if k == _K_SE3:
            out.append(pin.SE3(np.frombuffer(a, np.float64).reshape(4, 4).copy()))
        elif k == _K_VEC:
            out.append(np.frombuffer(a, np.float64).copy())
        elif k == _K_PACKED:
            out.append(unpack(a))
        elif k == _K_PLAIN:
            out.append(a)
        else:
            raise ValueError(f"unknown argument kind {k!r}")
    return out


# -- the tape -------------------------------------------------------------------------------------
def controller_options(ctrl) -> dict[str, Any]:
    """The :class:`~dualarm_qp.teleop.options.TeleopOptions` a controller built by
    :func:`~dualarm_qp.teleop.options.build_controller` has now, read from it (``velocity_scale``
    from its joint-velocity limit's box; None where it cannot be read)."""
    from dualarm_qp.control.limits import JointVelocityLimit

    rel, ref = ctrl.relative_task, ctrl.reference_task
    out: dict[str, Any] = {
        "hierarchy": ctrl.hierarchy,
        "form": rel.form if rel is not None else "exact",
        "solver": ctrl._solver_arg if isinstance(ctrl._solver_arg, str) else None,
        "acceleration_limit": ctrl.acceleration is not None,
        "collision": ctrl.collision is not None,
    }
    if rel is not None:
        out["rel_gain"] = rel.gain
    if ref is not None:
        out["ref_gain"] = ref.gain
    speed = (rel or ref).target.max_speed if (rel or ref) is not None else None
    if speed is not None:
        out["max_lin_speed"], out["max_ang_speed"] = float(speed[0]), float(speed[1])
    lim = next((x for x in ctrl.limits if isinstance(x, JointVelocityLimit)), None)
    box = getattr(lim, "_nominal_box", None)
    if box is not None:
        nominal = box[1]
        i = np.flatnonzero(np.isfinite(nominal) & (nominal != 0))
        if i.size:
            out["velocity_scale"] = float(lim.hi[i[0]] / nominal[i[0]])
    return out


class TapedController:
    """A controller that records every command given to it (:meth:`SessionRecorder.tape`).

    Every attribute is the controller's own (read and set through this object); the methods in
    :data:`TAPED`, ``step`` and ``stop`` also record the call, after the controller took it (a
    rejected command, which changes nothing, is not recorded). ``controller``: the one taped.
    """

    __slots__ = ("_ctrl", "_rec")

    def __init__(self, ctrl, recorder: SessionRecorder):
        object.__setattr__(self, "_ctrl", ctrl)
        object.__setattr__(self, "_rec", recorder)

    @property
    def controller(self):
        """The controller this tape records."""
        return self._ctrl

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctrl, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._ctrl, name, value)

    def __repr__(self) -> str:
        return f"TapedController({self._ctrl!r})"

    def set_relative_target(self, T23: pin.SE3, twist=None) -> None:
        """The controller\'s ``set_relative_target``, recorded."""
        self._ctrl.set_relative_target(T23, twist)
        self._rec._call("set_relative_target", (T23, twist))

    def jump_relative_target(self, T23: pin.SE3) -> None:
        """The controller\'s ``jump_relative_target``, recorded."""
        self._ctrl.jump_relative_target(T23)
        self._rec._call("jump_relative_target", (T23,))

    def set_reference_target(self, T02: pin.SE3 | None, twist=None) -> None:
        """The controller\'s ``set_reference_target``, recorded."""
        self._ctrl.set_reference_target(T02, twist)
        self._rec._call("set_reference_target", (T02, twist))

    def set_joint_velocity(self, index: int | str, value: float | None) -> None:
        """The controller\'s ``set_joint_velocity``, recorded."""
        self._ctrl.set_joint_velocity(index, value)
        self._rec._call("set_joint_velocity", (index, value))

    def set_base_goal(self, robot: int, goal) -> None:
        """The controller\'s ``set_base_goal``, recorded."""
        self._ctrl.set_base_goal(robot, goal)
        self._rec._call("set_base_goal", (robot, goal))

    def hold(self, on: bool = True) -> None:
        """The controller\'s ``hold``, recorded."""
        self._ctrl.hold(on)
        self._rec._call("hold", (on,))

    def reset(self) -> None:
        """The controller\'s ``reset``, recorded."""
        self._ctrl.reset()
        self._rec._call("reset", ())

    def step(self, q: np.ndarray) -> np.ndarray:
        """The controller\'s ``step``; the tick\'s kind is recorded."""
        v = self._ctrl.step(q)
        self._rec._stepped(self._ctrl, STEP, None)
        return v

    def stop(self, q: np.ndarray, reason: str) -> np.ndarray:
        """The controller\'s ``stop``; the tick\'s kind is recorded."""
        v = self._ctrl.stop(q, reason)
        self._rec._stepped(self._ctrl, STOP, str(reason))
        return v


# -- the recorder ---------------------------------------------------------------------------------
class _Rows:
    """Preallocated per-tick arrays for one chunk; doubled when full."""

    def __init__(self, capacity: int, nq: int, nv: int):
        self.n = 0
        self.t = np.empty(capacity)
        self.wall = np.empty(capacity)
        self.q = np.empty((capacity, nq))
        self.v = np.empty((capacity, nv))
        self.v_measured = np.empty((capacity, nv))
        self.status = np.empty(capacity, np.uint8)
        self.kind = np.empty(capacity, np.uint8)
        self.solve_time = np.empty(capacity)
        self.tick_time = np.empty(capacity)
        # The pose tasks' tracked targets (what the rows pulled toward this tick): the top
        # three rows of the 4x4, NaN while a task has no target or is off.
        self.relative_target = np.empty((capacity, 3, 4))
        self.reference_target = np.empty((capacity, 3, 4))

    ARRAYS = (
        "t",
        "wall",
        "q",
        "v",
        "v_measured",
        "status",
        "kind",
        "solve_time",
        "tick_time",
        "relative_target",
        "reference_target",
    )

    def grow(self) -> None:
        for name in self.ARRAYS:
            a = getattr(self, name)
            b = np.empty((2 * a.shape[0], *a.shape[1:]), a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name)[: self.n] for name in self.ARRAYS}


class SessionRecorder:
    """Records a session into ``directory`` as it runs (see the module docstring).

    Args:
        directory: created if missing; it must not already hold a session.
        meta: the session's description (module docstring); ``preset``, ``dt``,
            ``controller`` and ``q0`` are required, and it must be JSON-serialisable.
        chunk_seconds: wall time between chunk writes, the most a crash may lose.
        fsync: fsync every chunk and the directory (a power cut then loses at most a chunk
            too; a killed process loses nothing written, with or without).
        clock: the clock of the chunk timer (default ``time.monotonic``).
        max_record_bytes: the most an input or event may take packed; more is cut (module
            docstring) and counted in :attr:`cut`.
        max_chunk_bytes: the most a chunk's log may hold before its further inputs and
            events are dropped and counted (default: 4 MiB per second of ``chunk_seconds``).
        report: called with one line when the recording stops on a failure (default: print
            to stderr), from the thread that saw it.

    Not thread-safe for the tape and :meth:`tick` (the control loop's own thread), but
    :meth:`input` and :meth:`event` may come from other threads. Nothing but a misuse of the
    contract (a tick without a step, ...) raises from a method the loop calls: a failure (a
    full disk, a value the recorder cannot handle) stops the recording at once, says so
    through ``report``, sets :attr:`error` and :attr:`state`, and the loop goes on;
    :meth:`close` then writes the meta and raises it.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        meta: dict[str, Any],
        chunk_seconds: float = 1.0,
        fsync: bool = True,
        clock=time.monotonic,
        max_record_bytes: int = MAX_RECORD_BYTES,
        max_chunk_bytes: int | None = None,
        report=None,
    ):
        if not (isinstance(chunk_seconds, int | float) and 0 < chunk_seconds < math.inf):
            raise DualArmError(f"argument 'chunk_seconds' must be > 0, got {chunk_seconds!r}")
        if not isinstance(meta, dict):
            raise DualArmError(f"argument 'meta' must be a dict, got {type(meta).__name__}")
        if max_chunk_bytes is None:
            max_chunk_bytes = int(CHUNK_LOG_BYTES_PER_S * max(1.0, chunk_seconds))
        for name, value in (
            ("max_record_bytes", max_record_bytes),
            ("max_chunk_bytes", max_chunk_bytes),
        ):
            if type(value) is not int or value < 1024:
                raise DualArmError(f"argument {name!r} must be an int >= 1024, got {value!r}")
        for key in _REQUIRED_META:
            if key not in meta:
                raise DualArmError(f"argument 'meta': key {key!r} missing (needs {_REQUIRED_META})")
        dt = meta["dt"]
        if not (isinstance(dt, int | float) and 0 < dt < math.inf):
            raise DualArmError(f"argument 'meta': key 'dt' must be a positive number, got {dt!r}")
        if not isinstance(meta["controller"], dict):
            raise DualArmError("argument 'meta': key 'controller' must be a dict (to_dict())")
        self.directory = Path(directory)
        if (self.directory / META_FILE).exists():
            raise DualArmError(
                f"argument 'directory': {self.directory} already holds a session "
                f"({META_FILE}); choose a new directory"
            )
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DualArmError(
                f"argument 'directory': cannot create {self.directory}: {exc.strerror}"
            ) from None
        self.chunk_seconds = float(chunk_seconds)
        self.fsync = bool(fsync)
        self._clock = clock
        self.meta: dict[str, Any] = dict(meta)
        self.meta.setdefault("base", None)
        self.meta.setdefault("plant", {"name": "kinematic", "options": {}})
        self.meta.setdefault("source", "unknown")
        preset = self.meta["preset"]
        if isinstance(preset, os.PathLike) or (isinstance(preset, str) and Path(preset).is_file()):
            # A preset file: its absolute path too, so the session replays from anywhere.
            self.meta["preset"] = str(preset)
            self.meta["preset_path"] = str(Path(preset).resolve())
        self.meta["q0"] = np.asarray(meta["q0"], dtype=float).tolist()
        self.meta.update(
            format=FORMAT,
            version=VERSION,
            started=time.time(),
            package_version=__version__,
            chunk_seconds=self.chunk_seconds,
            closed=False,
        )
        self._write_meta()  # fails now, naming the key, if the meta is not JSON

        self._lock = threading.Lock()
        self._seq = 0
        self._log: list[list] = []  # [seq, tick, type, name, payload]
        self._reasons: list[list] = []  # [tick, reason] of the stop ticks
        self._steps = 0  # step/stop calls through a tape
        self._pending: tuple | None = None  # (controller, kind, reason) of the untallied step
        self._status_codes = {s: i for i, s in enumerate(_STATUSES)}
        self._rows: _Rows | None = None
        self._capacity = max(64, int(1.25 * self.chunk_seconds / float(dt)))
        self._first_tick = 0
        self._chunks = 0
        self._chunk_t0 = clock()
        self._chunk_wall0 = time.time()
        self._taped = 0
        self._closed = False
        self.error: str | None = None  # why recording stopped, if it did
        self.max_record_bytes = max_record_bytes
        self.max_chunk_bytes = max_chunk_bytes
        self._report = report if report is not None else _stderr
        # What the bounds cut or dropped, by reason: "oversized" and "unencodable" records
        # (kept with markers), "chunk_full" (dropped); and the bytes not recorded.
        self.cut: dict[str, int] = {"oversized": 0, "unencodable": 0, "chunk_full": 0}
        self.cut_bytes = 0
        self._chunk_cut: dict[str, int] = {}
        self._log_bytes = 0  # in the chunk in memory
        self.chunks_written = 0
        self.ticks_written = 0
        self.bytes_written = 0
        self.write_seconds: list[float] = []  # the writer thread's time per chunk
        self._queue: queue.Queue = queue.Queue()
        self._spare: queue.Queue = queue.Queue()  # a chunk's arrays, packed, for reuse
        self._writer = threading.Thread(target=self._write_loop, name="session-writer", daemon=True)
        self._writer.start()

    # -- what the loop calls ---------------------------------------------------------------------
    def tape(self, ctrl, options: dict | None = None) -> TapedController:
        """``ctrl`` wrapped so that every command to it is recorded (:class:`TapedController`).

        Tape every controller the loop builds: a replay rebuilds the controller where a new one
        was taped, with ``options`` (a :class:`~dualarm_qp.teleop.options.TeleopOptions` or its
        dict; default: read from the controller, :func:`controller_options`).
        """
        if isinstance(ctrl, TapedController):
            ctrl = ctrl.controller
        system = ctrl.system
        if self._rows is None:
            self.meta["position_names"] = list(system.position_names)
            self.meta["velocity_names"] = list(system.velocity_names)
            if len(self.meta["q0"]) != system.nq:
                raise DualArmError(
                    f"argument 'meta': key 'q0' has {len(self.meta['q0'])} entries, the "
                    f"controller's system {system.nq}"
                )
            self._nq, self._nv = system.nq, system.nv
            self._rows = _Rows(self._capacity, system.nq, system.nv)
            self._write_meta()
            # The first chunk's second starts with the loop, not with the controller's build.
            self._chunk_t0, self._chunk_wall0 = self._clock(), time.time()
        elif (system.nq, system.nv) != (self._nq, self._nv):
            raise DualArmError("tape(): a session records one system; this controller's differs")
        if options is not None and hasattr(options, "to_dict"):
            options = options.to_dict()
        derived = options is None
        payload = {"options": controller_options(ctrl) if derived else dict(options)}
        payload["derived"] = derived
        self._append("tape", "", pack(payload), None, keep=True)  # a replay needs it
        self._taped += 1
        return TapedController(ctrl, self)

    def input(self, msg: dict, received: float) -> None:
        """An operator input (a decoded message map) that arrived at ``received`` (s, the
        loop's clock). Frozen now: the caller may reuse ``msg``."""
        if not isinstance(msg, dict):
            raise DualArmError(f"argument 'msg' must be a dict, got {type(msg).__name__}")
        if self.error is not None or self._closed:
            return
        try:
            body, why = _bounded(msg, self.max_record_bytes)
            payload = {"msg": msgpack.ExtType(EXT_NESTED, body), "received": float(received)}
            if why is not None:
                payload["cut"] = why
            self._append("input", "", pack(payload), why)
        except Exception as exc:  # never into the loop: the recording stops, saying why
            self._fail(f"recording an input: {type(exc).__name__}: {exc}")

    def event(self, kind: str, **fields: Any) -> None:
        """Something that happened: ``"options"`` (the :class:`TeleopOptions` dict as fields,
        ``event("options", **opts.to_dict())``: a replay applies it here), ``"latency"``
        statistics, a plant reading, a ``"notice"``."""
        if not isinstance(kind, str) or not kind:
            raise DualArmError(f"argument 'kind' must be a non-empty string, got {kind!r}")
        if self.error is not None or self._closed:
            return
        try:
            body, why = _bounded(fields, self.max_record_bytes)
            self._append("event", kind[:_MAX_KEY_CHARS], body, why)
        except Exception as exc:
            self._fail(f"recording an event {kind[:_MAX_KEY_CHARS]!r}: {type(exc).__name__}: {exc}")

    def tick(
        self,
        t: float,
        q: np.ndarray,
        v: np.ndarray,
        v_measured: np.ndarray | None = None,
    ) -> None:
        """The tick just commanded: plant time ``t``, the ``q`` the controller stepped from, the
        command ``v`` and the plant's measured velocity (None if it has none); the taped
        controller's status and solve time. Call once after each ``step``/``stop``."""
        pending = self._pending
        if pending is None:
            if self._taped == 0:
                raise DualArmError("tick(): tape the controller first (ctrl = rec.tape(ctrl))")
            raise DualArmError(
                "tick(): no step since the last tick; call ctrl.step(q) or ctrl.stop(q, "
                "reason) on the taped controller, then tick() once"
            )
        if self.error is not None or self._closed:
            self._pending = None
            return
        self._pending = None
        try:
            self._row(pending, t, q, v, v_measured)
        except Exception as exc:  # a q of another length, ...: stop recording, not the loop
            self._fail(f"recording tick {self.ticks}: {type(exc).__name__}: {exc}")

    def _row(self, pending, t, q, v, v_measured) -> None:
        ctrl, kind, reason = pending
        rows = self._rows
        k = rows.n
        if k == rows.t.shape[0]:
            rows.grow()
        rows.t[k] = t
        rows.wall[k] = time.time()
        rows.q[k] = q
        rows.v[k] = v
        if v_measured is None:
            rows.v_measured[k] = math.nan
        else:
            rows.v_measured[k] = v_measured
        info = ctrl.last
        code = self._status_codes.get(info.status)
        if code is None:
            code = self._status_codes[info.status] = len(self._status_codes)
        rows.status[k] = code
        rows.kind[k] = kind
        rows.solve_time[k] = info.solve_time
        rows.tick_time[k] = info.tick_time
        for task, out in (
            (ctrl.relative_task, rows.relative_target),
            (ctrl.reference_task, rows.reference_target),
        ):
            if task is not None and task.active and task.target.has_current:
                out[k] = task.target.cur_H[:3]
            else:
                out[k] = math.nan
        rows.n = k + 1
        if reason is not None:
            with self._lock:
                self._reasons.append([self._first_tick + k, reason])
        if self._clock() - self._chunk_t0 >= self.chunk_seconds:
            self._flush()

    def close(self) -> None:
        """Write what is left, wait for the writer, and mark the session closed. Idempotent;
        raises :class:`DualArmError` if the recording stopped on a failure (after writing the
        meta with ``error`` and what is on disk, if the disk still takes it)."""
        if self._closed:
            if self.error is not None:
                raise DualArmError(f"session recording failed: {self.error}")
            return
        if self.error is None:
            try:
                self._flush()
            except Exception as exc:
                self._fail(f"the last chunk: {type(exc).__name__}: {exc}")
        self._closed = True
        self._queue.put(None)
        self._writer.join()
        self.meta.update(
            closed=True,
            ended=time.time(),
            ticks=self.ticks_written,
            chunks=self.chunks_written,
            bytes=self.bytes_written,
            cut={**self.cut, "bytes": self.cut_bytes},
        )
        if self.error is not None:
            self.meta["error"] = self.error
            try:
                self._write_meta()
            except DualArmError:
                pass  # the disk that failed may refuse this too; the chunks on it still load
            raise DualArmError(f"session recording failed: {self.error}")
        self._write_meta()

    @property
    def state(self) -> str:
        """``"recording"``, ``"stopped"`` (a failure: :attr:`error`) or ``"closed"``."""
        if self.error is not None:
            return "stopped"
        return "closed" if self._closed else "recording"

    def summary(self) -> dict[str, Any]:
        """The recording's state as plain data: ``state``, ``error``, the ticks, chunks and
        bytes on disk, and what the bounds cut (:attr:`cut`, ``bytes``)."""
        return {
            "directory": str(self.directory),
            "state": self.state,
            "error": self.error,
            "ticks": self.ticks,
            "ticks_written": self.ticks_written,
            "chunks_written": self.chunks_written,
            "bytes_written": self.bytes_written,
            "cut": {**self.cut, "bytes": self.cut_bytes},
        }

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def ticks(self) -> int:
        """Ticks recorded so far (written or in memory)."""
        return self._first_tick + (self._rows.n if self._rows is not None else 0)

    # -- internals --------------------------------------------------------------------------------
    def _count(self, reason: str, nbytes: int) -> None:
        # Under the lock: inputs and events may come from other threads.
        self.cut[reason] = self.cut.get(reason, 0) + 1
        self._chunk_cut[reason] = self._chunk_cut.get(reason, 0) + 1
        self.cut_bytes += nbytes

    def _append(self, typ: str, name: str, data: bytes, why: str | None, keep=False) -> None:
        """An entry's packed payload ``data`` (cut, if ``why``), within the chunk's byte
        budget unless ``keep``."""
        if self.error is not None or self._closed:
            return  # recording stopped: keep nothing, so memory does not grow
        with self._lock:
            if not keep and self._log_bytes + len(data) > self.max_chunk_bytes:
                self._count("chunk_full", len(data))
                return
            if why is not None:
                self._count("unencodable" if why.startswith("unencodable") else "oversized", 0)
            self._log_bytes += len(data)
            self._log.append([self._seq, self._steps, typ, name, msgpack.ExtType(EXT_NESTED, data)])
            self._seq += 1

    def _fail(self, why: str) -> None:
        """Stop recording (once) and say why, at once; never raises."""
        with self._lock:
            if self.error is not None:
                return
            self.error = why
            self._log, self._reasons = [], []  # what is in memory is not written: free it
        try:
            self._report(
                f"recording stopped: {why}; the loop goes on; the {self.chunks_written} "
                f"chunks ({self.ticks_written} ticks) in {self.directory} stay readable"
            )
        except Exception:
            pass

    def _call(self, name: str, args: tuple) -> None:
        # Frozen now, as bytes (the caller may reuse its arrays), in the control thread at a
        # few hundred ns an argument, so that the writer thread packs only bytes and never
        # holds the GIL long: a pose as its 4x4 matrix, a float64 vector as its raw bytes.
        if self.error is not None or self._closed:
            return
        try:
            frozen, kinds = _freeze(args)
            # Kept whatever the chunk's budget (a replay needs every call), and not counted
            # in it: a call's arguments are few and capped, and one comes per command.
            with self._lock:
                self._log.append([self._seq, self._steps, "call", name, [frozen, kinds]])
                self._seq += 1
        except Exception as exc:
            self._fail(f"recording a call to {name}: {type(exc).__name__}: {exc}")

    def _stepped(self, ctrl, kind: int, reason: str | None) -> None:
        if self._pending is not None:
            raise DualArmError(
                "a second step without tick(): call rec.tick(t, q, v, v_measured) after "
                "every step/stop"
            )
        self._pending = (ctrl, kind, reason)
        self._steps += 1

    def _flush(self) -> None:
        """Hand the chunk in memory to the writer thread and start a new one."""
        rows = self._rows
        with self._lock:
            log, self._log = self._log, []
            reasons, self._reasons = self._reasons, []
            cut, self._chunk_cut = self._chunk_cut, {}
            self._log_bytes = 0
        n = rows.n if rows is not None else 0
        now, wall = self._clock(), time.time()
        if n == 0 and not log:
            self._chunk_t0 = now
            return
        chunk = {
            "chunk": self._chunks,
            "first_tick": self._first_tick,
            "n": n,
            "wall": [self._chunk_wall0, wall],
            "status_names": list(self._status_codes),
            "ticks": rows.arrays() if rows is not None else {},
            "reasons": reasons,
            "log": log,
        }
        if cut:
            chunk["cut"] = cut
        if self._queue.qsize() >= MAX_PENDING_CHUNKS:
            self._fail(
                f"{MAX_PENDING_CHUNKS} chunks are waiting for the writer (the disk is too "
                "slow for this session)"
            )
            return
        self._queue.put((self._chunks, chunk, rows))
        self._chunks += 1
        self._first_tick += n
        if rows is not None:
            # The arrays go to the writer as they are; the next chunk gets the ones the writer
            # is done with (allocating ~1 MB here would cost the tick a few hundred us).
            self._capacity = max(self._capacity, n)
            try:
                spare = self._spare.get_nowait()
            except queue.Empty:
                spare = None
            if spare is None or spare.t.shape[0] < self._capacity:
                spare = _Rows(self._capacity, self._nq, self._nv)
            spare.n = 0
            self._rows = spare
        self._chunk_t0, self._chunk_wall0 = now, wall

    def _write_loop(self) -> None:
        packer = msgpack.Packer(default=_default, use_bin_type=True)
        write_failed = False  # (a failure in the control thread: the chunks queued are whole)
        while True:
            item = self._queue.get()
            if item is None:
                return
            index, chunk, rows = item
            path = self.directory / f"chunk-{index:06d}.msgpack"
            if write_failed:
                continue  # chunks after one not written would not load: write none

            try:
                t0 = time.perf_counter()
                write = functools.partial(_write_verified, chunk=chunk, packer=packer)
                size = _write_atomic(path, write, self.fsync)
                self.write_seconds.append(time.perf_counter() - t0)
                self.bytes_written += size
                self.chunks_written += 1
                self.ticks_written = chunk["first_tick"] + chunk["n"]
                del chunk
                if rows is not None and self._spare.empty():
                    self._spare.put(rows)  # written: the control thread may fill it again
            except Exception as exc:  # a full disk, a removed folder: stop recording, say why
                packer = msgpack.Packer(default=_default, use_bin_type=True)
                write_failed = True
                why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
                self._fail(f"cannot write {path}: {type(exc).__name__}: {why}")

    def _write_meta(self) -> None:
        path = self.directory / META_FILE
        try:
            self.meta["checksum"] = meta_checksum(self.meta)
            text = json.dumps(self.meta, indent=2, default=_jsonable, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise DualArmError(f"argument 'meta' is not JSON-serialisable: {exc}") from None
        try:
            _write_atomic(path, (text + "\n").encode(), self.fsync)
        except OSError as exc:
            raise DualArmError(f"{path}: cannot write: {exc.strerror}") from None


# -- reading ----------------------------------------------------------------------------------
@dataclass
class Call:
    """A command to the controller, before step ``tick``."""

    seq: int
    tick: int
    name: str
    args: list


@dataclass
class Input:
    """An operator input as recorded, before step ``tick``; ``cut``: why the recorder cut it
    (its bounds; the fields it could not keep hold ``<cut: ...>`` markers), else None."""

    seq: int
    tick: int
    received: float
    msg: dict
    cut: str | None = None


@dataclass
class Event:
    """Something the loop recorded before step ``tick``: its ``kind`` and ``fields``."""

    seq: int
    tick: int
    kind: str
    fields: dict


@dataclass
class Tape:
    """A controller taped before step ``tick`` (the loop built it): its options."""

    seq: int
    tick: int
    options: dict
    derived: bool


@dataclass
class Session:
    """A recorded session, as :func:`load_session` read it.

    Per tick (row k: step k): ``t`` (plant time), ``wall`` (s since the epoch), ``q``, ``v``,
    ``v_measured`` (NaN where the plant had none), ``status`` (str), ``kind`` (``STEP`` or
    ``STOP``), ``solve_time``, ``tick_time``, ``relative_target`` / ``reference_target``
    (the tracked targets' top 3x4 rows, NaN while none). ``reasons``: {tick: stop reason}.
    ``calls``, ``inputs``, ``events``, ``tapes``: in order. ``notes``: what was not read.
    """

    path: Path
    meta: dict
    t: np.ndarray
    wall: np.ndarray
    q: np.ndarray
    v: np.ndarray
    v_measured: np.ndarray
    status: np.ndarray
    kind: np.ndarray
    solve_time: np.ndarray
    tick_time: np.ndarray
    relative_target: np.ndarray
    reference_target: np.ndarray
    reasons: dict[int, str]
    calls: list[Call]
    inputs: list[Input]
    events: list[Event]
    tapes: list[Tape]
    chunks: int
    bytes: int
    notes: list[str] = field(default_factory=list)
    cut: dict[str, int] = field(default_factory=dict)  # what the recorder's bounds cut

    @property
    def ticks(self) -> int:
        """Ticks read (the rows of the tick arrays)."""
        return len(self.t)

    @property
    def dt(self) -> float:
        """The recorded control period (s)."""
        return float(self.meta["dt"])

    @property
    def closed(self) -> bool:
        """True if the recorder was closed (not a crash)."""
        return bool(self.meta.get("closed"))

    @property
    def position_names(self) -> list[str]:
        """A name per q entry, as recorded."""
        return list(self.meta.get("position_names", []))

    @property
    def velocity_names(self) -> list[str]:
        """A name per v entry, as recorded."""
        return list(self.meta.get("velocity_names", []))

    @property
    def meta_file(self) -> Path:
        """The session's ``session.json``."""
        return self.path / META_FILE

    def entries(self) -> list:
        """Calls, inputs, events and tapes merged in the order they were recorded."""
        return sorted([*self.calls, *self.inputs, *self.events, *self.tapes], key=lambda e: e.seq)

    def describe(self) -> str:
        """A few lines: what was recorded, and what a crash left out."""
        m = self.meta
        base = f", base {m.get('base')}" if m.get("base") else ""
        lines = [
            f"session {self.path}: {self.ticks} ticks ({self.ticks * self.dt:.3f} s at dt "
            f"{self.dt:g} s) in {self.chunks} chunks, {self.bytes / 1e6:.2f} MB; preset "
            f"{m.get('preset')}{base}, plant {m.get('plant', {}).get('name')}, source "
            f"{m.get('source')}",
            f"  {len(self.calls)} calls, {len(self.inputs)} inputs, {len(self.events)} events, "
            f"{len(self.tapes)} controllers taped; "
            + ("closed" if self.closed else "NOT closed (the recorder stopped without close())"),
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _chunk_index(path: Path) -> int | None:
    stem = path.name[len("chunk-") : -len(".msgpack")]
    return int(stem) if stem.isdigit() else None


def load_session(path: str | os.PathLike, skip_corrupt: bool = False) -> Session:
    """Read a session directory (or its ``session.json``).

    Every chunk is read and (version 2) its CRC32 verified. A missing or malformed
    ``session.json`` (its checksum too), a corrupt chunk, or chunks that do not fit together
    raise :class:`ConfigError` naming the file and key. One exception: in a session that was
    not closed (a crash), an unreadable *last* chunk is skipped and said in ``notes``.
    ``skip_corrupt``: instead of raising for a corrupt chunk, load the chunks before it and
    skip it and every later one (their ticks cannot be placed without it), saying so in
    ``notes``.
    """
    p = Path(path)
    if p.name == META_FILE and p.is_file():
        p = p.parent
    if not p.exists():
        raise ConfigError(p, None, "no such session directory")
    if not p.is_dir():
        raise ConfigError(p, None, f"not a session directory (a folder holding {META_FILE})")
    meta_file = p / META_FILE
    if not meta_file.is_file():
        raise ConfigError(meta_file, None, "missing: not a session directory")
    from dualarm_qp.config_file import load_json

    meta = load_json(meta_file, "session file")  # size, UTF-8, syntax, depth, integers
    if not isinstance(meta, dict):
        raise ConfigError(meta_file, None, "expected a JSON object")
    if meta.get("format") != FORMAT:
        raise ConfigError(meta_file, "format", f"expected {FORMAT!r}, got {meta.get('format')!r}")
    version = meta.get("version")
    if type(version) is not int or not 1 <= version <= VERSION:
        raise ConfigError(
            meta_file, "version", f"expected a version 1..{VERSION} (this reader), got {version!r}"
        )
    for key in _REQUIRED_META:
        if key not in meta:
            raise ConfigError(meta_file, key, "missing")
    dt = meta["dt"]
    if not (isinstance(dt, int | float) and not isinstance(dt, bool) and 0 < dt < math.inf):
        raise ConfigError(meta_file, "dt", f"expected a positive number, got {dt!r}")
    if not isinstance(meta["controller"], dict):
        raise ConfigError(meta_file, "controller", "expected an object (TeleopOptions)")
    q0 = meta["q0"]
    if not isinstance(q0, list) or not all(isinstance(x, int | float) for x in q0):
        raise ConfigError(meta_file, "q0", "expected a list of numbers")
    for key in ("position_names", "velocity_names"):
        names = meta.get(key, [])
        if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
            raise ConfigError(meta_file, key, "expected a list of names")
    if "position_names" in meta and len(q0) != len(meta["position_names"]):
        raise ConfigError(
            meta_file,
            "q0",
            f"has {len(q0)} entries, but the session records {len(meta['position_names'])} "
            "positions (position_names)",
        )
    nq = len(meta.get("position_names", q0))
    nv = len(meta.get("velocity_names", []))

    notes: list[str] = []
    if version >= 2:
        stored = meta.get("checksum", "missing")
        if stored is None:
            notes.append(f"{META_FILE}: checksum cleared (edited by hand?): not verified")
        elif stored == "missing":
            raise ConfigError(meta_file, "checksum", "missing (a version-2 session has one)")
        elif stored != meta_checksum(meta):
            raise ConfigError(
                meta_file,
                "checksum",
                f"the content's CRC32 is {meta_checksum(meta)}, the file says {stored!r}: "
                "corrupted (or edited by hand: to accept an edit, set 'checksum' to null)",
            )
    else:
        notes.append(f"format version {version}: no checksums, chunks not verified")
    files: dict[int, Path] = {}
    for f in p.glob(CHUNK_GLOB):
        i = _chunk_index(f)
        if i is not None:
            files[i] = f
    temps = sorted(x.name for x in p.glob(".chunk-*.tmp"))
    if temps:
        notes.append(f"a chunk was being written when the recorder stopped: {temps} (skipped)")
    if files and sorted(files) != list(range(len(files))):
        gap = next(i for i in range(len(files)) if i not in files)
        raise ConfigError(p / f"chunk-{gap:06d}.msgpack", None, "missing, but later chunks exist")
    columns: dict[str, list[np.ndarray]] = {name: [] for name in _Rows.ARRAYS}
    status_names: list[str] = list(_STATUSES)
    reasons: dict[int, str] = {}
    calls, inputs, events, tapes = [], [], [], []
    cut: dict[str, int] = {}
    ticks = 0
    total = 0
    read = 0
    for i in range(len(files)):
        f = files[i]
        last = i == len(files) - 1
        try:
            try:
                data = f.read_bytes()
                body = chunk_body(f, data) if version >= 2 else data
                chunk = unpack(body)
            except ConfigError:
                raise
            except Exception as exc:
                raise ConfigError(f, None, f"corrupt chunk ({type(exc).__name__}: {exc})") from None
            n, names, arrays = _check_chunk(f, chunk, ticks, nq, nv)
        except ConfigError as exc:
            if last and not meta.get("closed"):
                notes.append(f"last chunk {f.name} unreadable, skipped (a crash?): {exc}")
                break
            if skip_corrupt:
                later = len(files) - i - 1
                notes.append(
                    f"{f.name} is corrupt, skipped with the {later} chunks after it (ticks from "
                    f"{ticks} on not loaded): {exc}"
                )
                break
            raise
        total += len(data)
        read += 1
        # Status codes are positions in the chunk's table, which only grows.
        if names[: len(status_names)] != status_names[: len(names)]:
            raise ConfigError(f, "status_names", "do not extend the previous chunks' table")
        if len(names) > len(status_names):
            status_names = names
        for name in _Rows.ARRAYS:
            columns[name].append(arrays[name])
        ticks += n
        for tick, reason in chunk.get("reasons", []):
            reasons[int(tick)] = str(reason)
        chunk_cut = chunk.get("cut", {})
        if isinstance(chunk_cut, dict):
            for reason, count in chunk_cut.items():
                if isinstance(count, int):
                    cut[str(reason)] = cut.get(str(reason), 0) + count
        for entry in chunk["log"]:
            try:
                seq, tick, typ, name, payload = entry
                if typ == "call":
                    calls.append(Call(seq, tick, name, _thaw(*payload)))
                elif typ == "input":
                    inputs.append(
                        Input(seq, tick, payload["received"], payload["msg"], payload.get("cut"))
                    )
                elif typ == "event":
                    events.append(Event(seq, tick, name, dict(payload)))
                elif typ == "tape":
                    tapes.append(Tape(seq, tick, dict(payload["options"]), payload["derived"]))
                else:
                    raise ValueError(f"unknown entry type {typ!r}")
            except (ValueError, TypeError, KeyError) as exc:
                raise ConfigError(f, "log", f"malformed entry {entry!r}: {exc}") from None
    if meta.get("error"):
        notes.append(f"the recording stopped early: {meta['error']}")
    if any(cut.values()):
        notes.append(
            "the recorder's bounds cut "
            + ", ".join(f"{n} {reason}" for reason, n in cut.items() if n)
            + " records (module docstring: Bounds)"
        )
    if not meta.get("closed"):
        notes.append(
            f"the session was not closed (the recorder stopped without close(), e.g. a crash): "
            f"{ticks} ticks in {read} whole chunks are readable"
        )
    elif read != meta.get("chunks", read) or ticks != meta.get("ticks", ticks):
        notes.append(
            f"closed with {meta.get('ticks')} ticks in {meta.get('chunks')} chunks, but "
            f"{ticks} ticks in {read} chunks are readable"
        )

    def cat(name: str, shape: tuple, dtype=float) -> np.ndarray:
        parts = columns[name]
        return np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)

    status_table = np.array(status_names)
    codes = cat("status", (), np.uint8)
    return Session(
        path=p,
        meta=meta,
        t=cat("t", ()),
        wall=cat("wall", ()),
        q=cat("q", (nq,)),
        v=cat("v", (nv,)),
        v_measured=cat("v_measured", (nv,)),
        status=status_table[codes] if codes.size else np.zeros(0, dtype=str),
        kind=cat("kind", (), np.uint8),
        solve_time=cat("solve_time", ()),
        tick_time=cat("tick_time", ()),
        relative_target=cat("relative_target", (3, 4)),
        reference_target=cat("reference_target", (3, 4)),
        reasons=reasons,
        calls=calls,
        inputs=inputs,
        events=events,
        tapes=tapes,
        chunks=read,
        bytes=total + meta_file.stat().st_size,
        notes=notes,
        cut=cut,
    )


def _check_chunk(f: Path, chunk: Any, ticks: int, nq: int, nv: int):
    """``(n, status_names, arrays)`` of a decoded chunk, or a ConfigError naming the key."""
    if not isinstance(chunk, dict):
        raise ConfigError(f, None, f"expected a msgpack map, got {type(chunk).__name__}")
    for key in ("first_tick", "n", "status_names", "ticks", "log"):
        if key not in chunk:
            raise ConfigError(f, key, "missing")
    n = chunk["n"]
    if chunk["first_tick"] != ticks:
        raise ConfigError(
            f, "first_tick", f"expected {ticks} (the ticks before it), got {chunk['first_tick']}"
        )
    arrays = chunk["ticks"]
    if n == 0 and not arrays:
        arrays = {name: np.zeros((0, *_shape(name, nq, nv))) for name in _Rows.ARRAYS}
    if not isinstance(arrays, dict):
        raise ConfigError(f, "ticks", "expected a map of arrays")
    for name in _Rows.ARRAYS:
        a = arrays.get(name)
        want = (n, *_shape(name, nq, nv))
        if not isinstance(a, np.ndarray) or a.shape != want:
            got = a.shape if isinstance(a, np.ndarray) else type(a).__name__
            raise ConfigError(f, f"ticks.{name}", f"expected an array of shape {want}, got {got}")
    names = chunk["status_names"]
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise ConfigError(f, "status_names", "expected a list of strings")
    if n and int(arrays["status"].max()) >= len(names):
        raise ConfigError(f, "ticks.status", "a status code outside status_names")
    if not isinstance(chunk["log"], list):
        raise ConfigError(f, "log", "expected a list")
    return n, names, arrays


def _shape(name: str, nq: int, nv: int) -> tuple:
    return {
        "q": (nq,),
        "v": (nv,),
        "v_measured": (nv,),
        "relative_target": (3, 4),
        "reference_target": (3, 4),
    }.get(name, ())
