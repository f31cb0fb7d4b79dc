"""Session recording: "record once, replay anywhere".

A loop that drives the teleoperation controller (``dualarm-qp teleop``, the viewer's control
process, a script) records a session with
[`SessionRecorder`][dualarm_qp.sessions.recorder.SessionRecorder]::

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

What it writes, and why a directory of checksummed chunks:
[`dualarm_qp.sessions.format`][dualarm_qp.sessions.format] (the meta the caller gives is described
there too). [`load_session`][dualarm_qp.sessions.reader.load_session] reads a session back,
[`dualarm_qp.sessions.replay`][dualarm_qp.sessions.replay] re-runs it against any plant, and
[`dualarm_qp.tools.export`][dualarm_qp.tools.export] turns it into a scenario or an MCAP file.

The control thread never writes:
[`SessionRecorder.tick`][dualarm_qp.sessions.recorder.SessionRecorder.tick] copies a few vectors
into preallocated arrays (a few microseconds), and once per chunk hands the arrays to a writer
thread, which packs, writes and fsyncs them
([`write_chunk`][dualarm_qp.sessions.format.write_chunk],
[`write_atomic`][dualarm_qp.sessions.format.write_atomic]). A crash loses at most the chunk in
memory: less than ``chunk_seconds`` of wall time, plus the tick in progress and the few milliseconds
the writer thread takes to put the previous chunk on disk. ``chunk_seconds`` trades the file count
(one a second at the default) against what a crash may lose.

Bounds (what the recorder accepts, so a hostile or broken input cannot fill the disk or the memory,
nor raise into the control loop): an input or event over ``max_record_bytes`` (64 KiB) packed, or
one msgpack cannot encode, is recorded with its top-level fields that fit and a ``<cut: ...>``
marker for each that does not ([`bounded_pack`][dualarm_qp.sessions.format.bounded_pack]); once a
chunk's log holds ``max_chunk_bytes`` (4 MiB per second of ``chunk_seconds``), further inputs and
events of that chunk are dropped (calls are always kept: a replay needs them). Each is counted
(`SessionRecorder.cut`, per chunk under ``cut``, in total in the meta at close). More than
`MAX_PENDING_CHUNKS` chunks waiting for the writer (a disk far too slow) stop the recording. Any
failure (a full disk, an error inside the recorder) stops the recording at once:
`SessionRecorder.error` says why, ``report`` (stderr by default) prints it, what was written stays
readable, the loop goes on, and
[`SessionRecorder.close`][dualarm_qp.sessions.recorder.SessionRecorder.close] writes the meta
(``error``, the ticks and chunks on disk) and then raises.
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
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pinocchio as pin

from dualarm_qp import __version__
from dualarm_qp.errors import DualArmError
from dualarm_qp.sessions.format import (
    EXT_NESTED,
    FORMAT,
    MAX_KEY_CHARS,
    MAX_RECORD_BYTES,
    META_FILE,
    REQUIRED_META,
    STATUSES,
    STEP,
    STOP,
    TICK_ARRAYS,
    VERSION,
    bounded_pack,
    freeze_args,
    jsonable,
    meta_checksum,
    new_packer,
    pack,
    write_atomic,
    write_chunk,
)

CHUNK_LOG_BYTES_PER_S = 4 * 1024 * 1024  # a chunk's log per second of chunk_seconds
MAX_PENDING_CHUNKS = 16  # chunks waiting for the writer before the recording stops


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


# -- the tape -------------------------------------------------------------------------------------
def controller_options(ctrl) -> dict[str, Any]:
    """The [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] a controller built by
    [`build_controller`][dualarm_qp.teleop.options.build_controller] has now, read from it
    (``velocity_scale`` from its joint-velocity limit's box; None where it cannot be read)."""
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
    """A controller that records every command given to it
    ([`SessionRecorder.tape`][dualarm_qp.sessions.recorder.SessionRecorder.tape]).

    Every attribute is the controller's own (read and set through this object); the methods in
    `TAPED`, ``step`` and ``stop`` also record the call,
    after the controller took it (a rejected command, which changes nothing, is not recorded).
    ``controller``: the one taped.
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

    def set_gripper(self, arm: str, value: float) -> None:
        """The controller\'s ``set_gripper``, recorded."""
        self._ctrl.set_gripper(arm, value)
        self._rec._call("set_gripper", (arm, value))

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

    ARRAYS = TICK_ARRAYS  # the attributes above, in the order a chunk holds them

    def grow(self) -> None:
        for name in self.ARRAYS:
            a = getattr(self, name)
            b = np.empty((2 * a.shape[0], *a.shape[1:]), a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name)[: self.n] for name in self.ARRAYS}


class SessionRecorder:
    """Records a session into ``directory`` as it runs (see
    [the module docstring][dualarm_qp.sessions.recorder]).

    Args:
        directory: created if missing; it must not already hold a session.
        meta: the session's description
            ([`dualarm_qp.sessions.format`][dualarm_qp.sessions.format]); ``preset``, ``dt``,
            ``controller`` and ``q0`` are required, and it must be JSON-serialisable.
        chunk_seconds: wall time between chunk writes, the most a crash may lose.
        fsync: fsync every chunk and the directory (a power cut then loses at most a chunk
            too; a killed process loses nothing written, with or without).
        clock: the clock of the chunk timer (default ``time.monotonic``).
        max_record_bytes: the most an input or event may take packed; more is cut (module
            docstring) and counted in `cut`.
        max_chunk_bytes: the most a chunk's log may hold before its further inputs and
            events are dropped and counted (default: 4 MiB per second of ``chunk_seconds``).
        report: called with one line when the recording stops on a failure (default: print
            to stderr), from the thread that saw it.

    Not thread-safe for the tape and [`tick`][dualarm_qp.sessions.recorder.SessionRecorder.tick]
    (the control loop's own thread), but
    [`input`][dualarm_qp.sessions.recorder.SessionRecorder.input] and
    [`event`][dualarm_qp.sessions.recorder.SessionRecorder.event] may come from other threads.
    Nothing but a misuse of the contract (a tick without a step, ...) raises from a method the loop
    calls: a failure (a full disk, a value the recorder cannot handle) stops the recording at once,
    says so through ``report``, sets `error` and
    [`state`][dualarm_qp.sessions.recorder.SessionRecorder.state], and the loop goes on;
    [`close`][dualarm_qp.sessions.recorder.SessionRecorder.close] then writes the meta and raises
    it.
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
        for key in REQUIRED_META:
            if key not in meta:
                raise DualArmError(f"argument 'meta': key {key!r} missing (needs {REQUIRED_META})")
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
        self._status_codes = {s: i for i, s in enumerate(STATUSES)}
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
        """``ctrl`` wrapped so that every command to it is recorded
        ([`TapedController`][dualarm_qp.sessions.recorder.TapedController]).

        Tape every controller the loop builds: a replay rebuilds the controller where a new one was
        taped, with ``options`` (a [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] or its
        dict; default: read from the controller,
        [`controller_options`][dualarm_qp.sessions.recorder.controller_options]).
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
            body, why = bounded_pack(msg, self.max_record_bytes)
            payload = {"msg": msgpack.ExtType(EXT_NESTED, body), "received": float(received)}
            if why is not None:
                payload["cut"] = why
            self._append("input", "", pack(payload), why)
        except Exception as exc:  # never into the loop: the recording stops, saying why
            self._fail(f"recording an input: {type(exc).__name__}: {exc}")

    def event(self, kind: str, **fields: Any) -> None:
        """Something that happened: ``"options"`` (the
        [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] dict as fields,
        ``event("options", **opts.to_dict())``: a replay applies it here), ``"latency"``
        statistics, a plant reading, a ``"notice"``."""
        if not isinstance(kind, str) or not kind:
            raise DualArmError(f"argument 'kind' must be a non-empty string, got {kind!r}")
        if self.error is not None or self._closed:
            return
        try:
            body, why = bounded_pack(fields, self.max_record_bytes)
            self._append("event", kind[:MAX_KEY_CHARS], body, why)
        except Exception as exc:
            self._fail(f"recording an event {kind[:MAX_KEY_CHARS]!r}: {type(exc).__name__}: {exc}")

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
        """Write what is left, wait for the writer, and mark the session closed. Idempotent; raises
        [`DualArmError`][dualarm_qp.errors.DualArmError] if the recording stopped on a failure
        (after writing the meta with ``error`` and what is on disk, if the disk still takes it)."""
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
        """``"recording"``, ``"stopped"`` (a failure: `error`) or ``"closed"``."""
        if self.error is not None:
            return "stopped"
        return "closed" if self._closed else "recording"

    def summary(self) -> dict[str, Any]:
        """The recording's state as plain data: ``state``, ``error``, the ticks, chunks and
        bytes on disk, and what the bounds cut (`cut`, ``bytes``)."""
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
            frozen, kinds = freeze_args(args)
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
        packer = new_packer()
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
                write = functools.partial(write_chunk, chunk=chunk, packer=packer)
                size = write_atomic(path, write, self.fsync)
                self.write_seconds.append(time.perf_counter() - t0)
                self.bytes_written += size
                self.chunks_written += 1
                self.ticks_written = chunk["first_tick"] + chunk["n"]
                del chunk
                if rows is not None and self._spare.empty():
                    self._spare.put(rows)  # written: the control thread may fill it again
            except Exception as exc:  # a full disk, a removed folder: stop recording, say why
                packer = new_packer()
                write_failed = True
                why = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
                self._fail(f"cannot write {path}: {type(exc).__name__}: {why}")

    def _write_meta(self) -> None:
        path = self.directory / META_FILE
        try:
            self.meta["checksum"] = meta_checksum(self.meta)
            text = json.dumps(self.meta, indent=2, default=jsonable, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise DualArmError(f"argument 'meta' is not JSON-serialisable: {exc}") from None
        try:
            write_atomic(path, (text + "\n").encode(), self.fsync)
        except OSError as exc:
            raise DualArmError(f"{path}: cannot write: {exc.strerror}") from None
