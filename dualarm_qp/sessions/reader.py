"""Session reading: a recorded session directory as arrays and entries, every byte checked.

[`load_session`][dualarm_qp.sessions.reader.load_session] reads a directory that
[`SessionRecorder`][dualarm_qp.sessions.recorder.SessionRecorder] wrote (its format:
[`dualarm_qp.sessions.format`][dualarm_qp.sessions.format]) into a
[`Session`][dualarm_qp.sessions.reader.Session]: the per-tick arrays concatenated across chunks, and
the log's entries as [`Call`][dualarm_qp.sessions.reader.Call],
[`Input`][dualarm_qp.sessions.reader.Input], [`Event`][dualarm_qp.sessions.reader.Event] and
[`Tape`][dualarm_qp.sessions.reader.Tape] in the order they were recorded::

    s = load_session("runs/session-1")
    print(s.describe())              # what was recorded, and what a crash left out
    s.q[k], s.v[k], s.status[k]      # step k's state
    for e in s.entries(): ...        # calls, inputs, events, tapes, by seq

Checked on the way in (each failure a [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file
and key): ``session.json`` (size, syntax, depth, the required keys, ``dt``, ``q0`` against the
recorded names, the checksum of version 2), every chunk's CRC32 trailer
([`chunk_body`][dualarm_qp.sessions.format.chunk_body]), that the chunks are numbered without a gap
and follow each other tick by tick, every array's shape, the status codes and every log
entry. A session the recorder did not close (a crash) loads what its whole chunks hold and
says so in `Session.notes`; version-1 sessions (no checksums) load with a note that
nothing was verified.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.sessions.format import (
    CHUNK_GLOB,
    FORMAT,
    META_FILE,
    REQUIRED_META,
    STATUSES,
    TICK_ARRAYS,
    VERSION,
    chunk_body,
    meta_checksum,
    thaw_args,
    tick_shape,
    unpack,
)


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
    """A recorded session, as [`load_session`][dualarm_qp.sessions.reader.load_session] read it.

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

    def recorded_system(self):
        """The [`DualArmSystem`][dualarm_qp.system.DualArmSystem] the session was recorded on (its
        preset and base, as the meta says), checked against the meta: a
        [`ConfigError`][dualarm_qp.errors.ConfigError] naming the key of ``session.json`` that does
        not fit it (``preset``, the layout of q and v, ``q0``)."""
        from dualarm_qp.preset import load_system

        meta = self.meta
        preset = meta.get("preset_path") or meta["preset"]
        try:
            system = load_system(preset, base=meta.get("base"))
        except DualArmError as exc:
            raise ConfigError(self.meta_file, "preset", f"cannot load {preset!r}: {exc}") from None
        for key, names in (
            ("position_names", system.position_names),
            ("velocity_names", system.velocity_names),
        ):
            if list(names) != list(meta.get(key, names)):
                raise ConfigError(
                    self.meta_file,
                    key,
                    f"the preset {preset!r} (base {meta.get('base')}) has another layout than "
                    "recorded",
                )
        if len(meta["q0"]) != system.nq:
            raise ConfigError(
                self.meta_file,
                "q0",
                f"has {len(meta['q0'])} entries, the preset {preset!r} has {system.nq} positions",
            )
        return system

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

    Every chunk is read and (version 2) its CRC32 verified. A missing or malformed ``session.json``
    (its checksum too), a corrupt chunk, or chunks that do not fit together raise
    [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file and key. One exception: in a
    session that was not closed (a crash), an unreadable *last* chunk is skipped and said in
    ``notes``. ``skip_corrupt``: instead of raising for a corrupt chunk, load the chunks before it
    and skip it and every later one (their ticks cannot be placed without it), saying so in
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
    for key in REQUIRED_META:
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
    columns: dict[str, list[np.ndarray]] = {name: [] for name in TICK_ARRAYS}
    status_names: list[str] = list(STATUSES)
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
        for name in TICK_ARRAYS:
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
                    calls.append(Call(seq, tick, name, thaw_args(*payload)))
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
            + " records (dualarm_qp.sessions.recorder: Bounds)"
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
        arrays = {name: np.zeros((0, *tick_shape(name, nq, nv))) for name in TICK_ARRAYS}
    if not isinstance(arrays, dict):
        raise ConfigError(f, "ticks", "expected a map of arrays")
    for name in TICK_ARRAYS:
        a = arrays.get(name)
        want = (n, *tick_shape(name, nq, nv))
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
