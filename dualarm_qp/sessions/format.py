"""The session format on disk: what a recorder writes and a reader checks, byte by byte.

[`SessionRecorder`][dualarm_qp.sessions.recorder.SessionRecorder] writes it,
[`load_session`][dualarm_qp.sessions.reader.load_session] reads it; this module holds what both must
agree on, and nothing of either's policy beyond the bounds of a record.

The format (version 2): a directory ::

    session.json          the meta (below), written atomically at the start, again when the
                          first controller is taped (the system's q/v names) and at close()
    chunk-000000.msgpack  one chunk: the ticks of about ``chunk_seconds`` of wall time and
    chunk-000001.msgpack  every call, input and event recorded meanwhile
    ...

Each chunk is one msgpack map followed by a 16-byte trailer: ``DQPC``, the map's length (uint64) and
its CRC32 (uint32), little-endian ([`frame_chunk`][dualarm_qp.sessions.format.frame_chunk],
[`chunk_body`][dualarm_qp.sessions.format.chunk_body]). ``session.json`` carries ``checksum``: the
CRC32 of its content as canonical JSON (sorted keys, no spaces, without ``checksum``; null accepts a
hand edit; [`meta_checksum`][dualarm_qp.sessions.format.meta_checksum]). Version-1 sessions (no
checksums) still load, with a note that nothing was verified.

A chunk's map: ``chunk`` (its index), ``first_tick``, ``n`` (its ticks), ``wall`` (the wall times it
spans), ``status_names`` (the status table: a status's code is its position, and the table only
grows, starting with `STATUSES`), ``ticks`` (the arrays `TICK_ARRAYS`, ``n`` rows each, shapes
[`tick_shape`][dualarm_qp.sessions.format.tick_shape]), ``reasons`` ([tick, reason] of the stop
ticks), ``log`` ([seq, tick, type, name, payload] entries: ``call``, ``input``, ``event``, ``tape``)
and, if the bounds cut anything, ``cut`` (counts by reason).

Per-tick data are float64 (uint8 for codes) arrays, stored as their raw little-endian bytes, and so
are the arguments of the calls (a ``pin.SE3`` as its 4x4 homogeneous matrix;
[`freeze_args`][dualarm_qp.sessions.format.freeze_args]): the bits go to disk as they were, nothing
is printed as text and parsed back, which is what lets a replay reproduce v bit for bit.

Why a directory of chunks, each written whole to a hidden temporary file, ``fsync``'d, and renamed
into place ([`write_atomic`][dualarm_qp.sessions.format.write_atomic]; ``os.replace`` is atomic on
POSIX):

- a crash (``kill -9``, a power cut after the fsync) leaves only whole chunks under their
  final names: the reader needs no recovery scan to find where a torn write ends, and a
  half-written file is a ``.tmp`` it ignores (the checksums are for a disk or a copy that
  changes bits later, not for finding a torn tail);
- the writer may run in a thread of its own and write a chunk piece by piece
  ([`write_chunk`][dualarm_qp.sessions.format.write_chunk]), so the control thread never writes. An
  append-only single file would do the same work per second, but a crash mid-append leaves a torn
  tail to detect and cut, and the file can only be read safely once it is closed;
- msgpack is already a dependency (the network plant's protocol), is compact, and decodes in
  any language; ``session.json`` is plain JSON, for a person or ``jq``.

The cost: a file per chunk (3600 an hour at the default one second).

The bounds of a record ([`bounded_pack`][dualarm_qp.sessions.format.bounded_pack]): an input or
event of more than `MAX_RECORD_BYTES` (64 KiB) packed, or one msgpack cannot encode (nested deeper
than its limit, an int beyond 64 bits), keeps its top-level fields that fit and a ``<cut: ...>``
marker ([`Unrecorded`][dualarm_qp.sessions.format.Unrecorded]) for each that does not.

The meta, given by the recorder's caller: ``preset`` (a name or a preset path), ``base``
(None: the preset's own), ``dt`` (s), ``controller``
([`to_dict`][dualarm_qp.teleop.options.TeleopOptions.to_dict]), ``plant`` (``{"name",
"options"}``), ``q0`` (the configuration the session starts from), ``source`` (``"teleop"``,
``"web"``, a script's name); `REQUIRED_META` must be there. Added by the recorder:
``format``, ``version``, ``started`` (wall time, s since the epoch), ``package_version``,
``chunk_seconds``, and from the taped controller ``position_names``, ``velocity_names``; at
close ``closed``, ``ended``, ``ticks``, ``chunks``, ``bytes``, ``cut`` (and ``error`` if the
recording stopped on a failure).

Tick indices. Every entry (call, input, event, tape) carries the number of steps taken before
it: an entry with tick ``k`` happened before step ``k``, and row ``k`` of the tick arrays is
that step's state. A replay applies tick ``k``'s entries in their order (``seq``), then steps.
"""

from __future__ import annotations

import json
import os
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pinocchio as pin

from dualarm_qp.errors import ConfigError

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
    "set_gripper",
    "hold",
    "reset",
)
STEP, STOP = 0, 1  # kind of a tick: step(q) or stop(q, reason)
KINDS = ("step", "stop")
# Statuses get a code each, in the order first seen; these first, so most sessions share them.
STATUSES = ("ok", "task_unmet", "solver_failed", "solver_timeout", "hold", "idle", "plant_fault")
REQUIRED_META = ("preset", "dt", "controller", "q0")

# msgpack extension types. ndarray: a 2-byte header length, a msgpack [dtype, shape] header,
# the raw C-order bytes. SE3: the 4x4 homogeneous matrix, 128 bytes of little-endian float64.
# UNRECORDED: the repr of a value that has no exact encoding (a replay skips that call).
# NESTED: a value packed when it was recorded (an input's message), unpacked on load.
EXT_NDARRAY, EXT_SE3, EXT_UNRECORDED, EXT_NESTED = 1, 2, 3, 4

# A chunk's trailer: magic, the map's length (uint64), its CRC32 (uint32); little-endian.
TRAILER_MAGIC = b"DQPC"
TRAILER_SIZE = 16
MAX_RECORD_BYTES = 64 * 1024  # an input or event, packed: more is cut (marker, counted)
_MAX_KEYS = 64  # top-level fields of a cut record that may keep their values
MAX_KEY_CHARS = 64  # a cut record's keys, and an event's kind, are cut to this many characters

# A chunk's per-tick arrays (``n`` rows each). The pose tasks' tracked targets (what the rows
# pulled toward that tick) are the top three rows of the 4x4, NaN while a task has no target
# or is off; ``status`` and ``kind`` are uint8 codes, the rest float64.
TICK_ARRAYS = (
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
    """The inverse of [`pack`][dualarm_qp.sessions.format.pack]."""
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)


def tick_shape(name: str, nq: int, nv: int) -> tuple:
    """The shape of one row of the tick array ``name`` (`TICK_ARRAYS`) for a system of
    ``nq`` positions and ``nv`` velocities: ``()`` for the scalars."""
    return {
        "q": (nq,),
        "v": (nv,),
        "v_measured": (nv,),
        "relative_target": (3, 4),
        "reference_target": (3, 4),
    }.get(name, ())


def new_packer() -> msgpack.Packer:
    """A msgpack packer with this format's extension types (a writer keeps one and reuses it)."""
    return msgpack.Packer(default=_default, use_bin_type=True)


def jsonable(x: Any) -> Any:
    """``json.dumps``'s ``default`` for the meta: arrays and tuples as lists."""
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, tuple | set):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_atomic(path: Path, data: bytes | Callable[[Any], None], fsync: bool) -> int:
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
    [`ConfigError`][dualarm_qp.errors.ConfigError] naming ``path`` if the trailer is missing or the
    CRC32 differs."""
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
    text = json.dumps(rest, sort_keys=True, separators=(",", ":"), default=jsonable)
    return zlib.crc32(text.encode())


def _marker(why: str) -> Unrecorded:
    return Unrecorded(f"<cut: {why}>")


def bounded_pack(fields: dict, cap: int) -> tuple[bytes, str | None]:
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
        if not (type(key) is int or (type(key) is str and len(key) <= MAX_KEY_CHARS)):
            key = repr(key)[:MAX_KEY_CHARS]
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


def _write_map(f, chunk: dict, packer: msgpack.Packer) -> None:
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


def write_chunk(f: Any, chunk: dict, packer: msgpack.Packer) -> None:
    """``chunk`` written to the file ``f`` as one msgpack map, in small pieces (the writer thread
    lets the control thread have the GIL at every ``write``), then its CRC32 trailer: a chunk file's
    content, as [`frame_chunk`][dualarm_qp.sessions.format.frame_chunk] makes it in one piece."""
    w = _Crc32File(f)
    _write_map(w, chunk, packer)
    f.write(w.trailer())


# The kinds of a call's frozen arguments: a pose, a float64 vector, a packed value, as is.
_K_SE3, _K_VEC, _K_PACKED, _K_PLAIN = "s", "a", "x", "v"


def _plain(a: Any) -> bool:
    # An int msgpack can encode, a string within the cap: anything else goes the packed way,
    # to a marker, so that the writer thread never meets a value it cannot pack.
    if type(a) is int:
        return -(1 << 63) <= a < 1 << 64
    return type(a) is str and len(a) <= MAX_RECORD_BYTES // 4


def freeze_args(args: tuple) -> tuple[list, str]:
    """A command's arguments as msgpack-ready values and a kind letter each (a log's ``call``
    payload): a pose as its 4x4's bytes, a float64 vector as its bytes, None and scalars as
    they are, anything else packed whole (or a marker, if it cannot be or is over
    `MAX_RECORD_BYTES`)."""
    out, kinds = [], []
    for a in args:
        if a is None or type(a) in (float, bool) or _plain(a):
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


def thaw_args(frozen: list, kinds: str) -> list:
    """The inverse of [`freeze_args`][dualarm_qp.sessions.format.freeze_args]."""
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
