"""Shared memory between the viewer and the control process: two structs behind seqlocks.

Each `SharedBlock` is one fixed layout of numpy arrays in one
``multiprocessing.shared_memory`` segment, with exactly **one writer process**:

- the *state* block (`STATE_FIELDS`): written by the control process every tick;
- the *command* block (`COMMAND_FIELDS`): written by the viewer when the GUI changes.

Consistency is a seqlock. The writer makes the sequence number odd, writes, and makes it even
again. A reader copies the whole block into a private mirror and keeps the copy only if the
sequence number was even and unchanged around the copy; otherwise it retries. Neither side ever
blocks on the other: a reader that keeps losing the race gives up and keeps its last good copy,
so a viewer stuck in its GIL can never stall a tick. (CPython has no memory fences; on x86-64
stores become visible in program order, which is what the seqlock needs.)

Poses travel as 7 floats ``[x, y, z, qw, qx, qy, qz]``; strings as NUL-padded UTF-8 bytes.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from multiprocessing import shared_memory

import numpy as np
import pinocchio as pin

NMAX = 40  # capacity for q and v: two 7-DoF arms on 3-DoF bases need 20
RING = 4096  # ticks kept in the timing rings (about 4 s at 1 kHz)
TEXT = 256  # bytes per message string

STATUS_CODES = (
    "idle",
    "ok",
    "task_unmet",
    "solver_failed",
    "solver_timeout",
    "hold",
    "error",
    "plant_fault",
    "collision_breach",
    "deadline_hold",
)
HIERARCHIES = ("weighted", "strict")
FORMS = ("exact", "paper", "no_wrench")
FORM_LABELS = ("exact", "paper (eq. 13)", "no Psi (JR0)")
SOLVERS = ("daqp", "proxsuite", "osqp")
BASE_CHOICES = ("preset", "omni", "diff_drive", "fixed")  # the GUI's base-type dropdown
BASE_KINDS = ("fixed", "omni", "diff_drive")  # what a robot's base is (state.base_kind)
# The gizmos a browser drags, in the order of the drag_* arrays, and what the panel calls them.
DRAG_KEYS = ("rel", "ref", "base0", "base1")
DRAG_LABELS = ("the relative target", "A's world target", "base A's target", "base B's target")

Field = tuple[str, str, tuple[int, ...]]

STATE_FIELDS: list[Field] = [
    ("heartbeat", "f8", ()),  # time.monotonic() of the last write
    ("pid", "i8", ()),
    ("sched", "u1", (64,)),  # the scheduling the control process got, e.g. "SCHED_FIFO 10"
    ("ready", "i8", ()),  # 1 once the first tick ran
    ("generation", "i8", ()),  # +1 on every rebuild of the system/controller
    ("tick", "i8", ()),
    ("sim_time", "f8", ()),
    ("rate_hz", "f8", ()),  # ticks counted over the last second
    ("rate_target", "f8", ()),
    ("overruns", "i8", ()),  # ticks that started more than one period late
    ("plant", "u1", (TEXT,)),  # the plant's describe(): where the commands go
    ("plant_rate", "f8", ()),  # Hz, how often the plant updates its state
    ("saturations", "i8", ()),  # joint-ticks at a torque limit since the plant's reset
    ("plant_fault", "u1", (TEXT,)),  # why the plant cannot be trusted now ("" if it can)
    ("nq", "i8", ()),
    ("nv", "i8", ()),
    ("base_kind", "i8", (2,)),  # index into BASE_KINDS, robots A and B
    ("q", "f8", (NMAX,)),
    ("v", "f8", (NMAX,)),
    ("v_limit", "f8", (NMAX,)),  # the velocity bound in force (scaled), per component
    ("active", "u1", (NMAX,)),  # component held at a bound by a limit
    ("status", "i8", ()),  # index into STATUS_CODES
    ("message", "u1", (TEXT,)),
    ("notice", "u1", (TEXT,)),  # last event worth telling the user (bad input, clamp, ...)
    ("notice_id", "i8", ()),
    ("error", "u1", (TEXT,)),  # last exception text, if any
    ("failures", "i8", ()),
    ("stops_window", "i8", ()),  # safe stops in the last second (dualarm_qp.control.tick_status)
    ("stops_total", "i8", ()),  # safe stops since the control process started
    ("timeouts_total", "i8", ()),  # of which solver_timeout (a missed tick deadline)
    ("stop_kind", "i8", ()),  # index into STATUS_CODES: the commonest stop of that second
    ("rel_pos_err", "f8", ()),
    ("rel_rot_err", "f8", ()),
    ("ref_pos_err", "f8", ()),
    ("ref_rot_err", "f8", ()),
    ("solve_time", "f8", ()),
    ("tick_time", "f8", ()),
    ("min_distance", "f8", ()),  # m, closest collision pair the controller saw (inf: none)
    ("collision_rows", "i8", ()),  # collision rows in the last QP (-1: no collision limit)
    ("vel_ratio", "f8", ()),  # max_i |v_i| / limit_i
    ("vel_ratio_index", "i8", ()),
    ("ee_a", "f8", (7,)),  # A's end-effector {2} in the world
    ("ee_b", "f8", (7,)),  # B's tool {3} in the world
    ("rel_pose", "f8", (7,)),  # measured 2T3
    ("rel_goal", "f8", (7,)),  # the goal the controller was given (after clamping)
    ("rel_goal_version", "i8", ()),  # +1 whenever the control process moved the goal itself
    ("rel_tracked", "f8", (7,)),  # the rate-limited target the task tracks
    ("ref_goal", "f8", (7,)),
    ("ref_goal_version", "i8", ()),
    ("ref_enabled", "i8", ()),
    ("base_pose", "f8", (2, 3)),  # (x, y, yaw) of each base in the world
    ("base_goal", "f8", (2, 3)),
    ("base_cmd", "i8", (2,)),
    ("hold", "i8", ()),
    ("stale", "i8", ()),  # 1 while the input of a drag under way is lost: holding the target
    ("stale_mask", "i8", ()),  # which drags (bit i: DRAG_KEYS[i]) have lost their input
    ("unreachable", "i8", ()),  # relative target out of reach for a while
    ("clamped", "i8", ()),  # +1 each time an unreachable goal was pulled back
    ("spin", "f8", ()),  # rev/s imposed on A's joint six
    # Grippers A and B (dualarm_qp.gripper), 0 open .. 1 closed, NaN for an arm without one:
    # the controller's command, and the value the plant measures (the controller's own moving
    # value where the plant measures none).
    ("gripper_command", "f8", (2,)),
    ("gripper_value", "f8", (2,)),
    ("scenario_index", "i8", ()),  # -1: none
    ("scenario_playing", "i8", ()),
    ("scenario_time", "f8", ()),
    ("scenario_duration", "f8", ()),
    ("scenario_done", "i8", ()),
    ("settings_version", "i8", ()),  # last command settings_version applied
    ("recording", "i8", ()),  # 1 while a session is being recorded
    ("io_text", "u1", (4 * TEXT,)),  # the panel's lines on device streams and recording
    ("ring_index", "i8", ()),  # number of entries ever written to the rings
    ("period_ring", "f8", (RING,)),  # s, start-to-start
    ("solve_ring", "f8", (RING,)),  # s
    ("tick_ring", "f8", (RING,)),  # s, the controller step
]

COMMAND_FIELDS: list[Field] = [
    ("quit", "i8", ()),
    ("rel_goal", "f8", (7,)),  # 2T3* from the relative gizmo
    ("rel_version", "i8", ()),
    ("ref_goal", "f8", (7,)),  # 0T2* from the reference gizmo
    ("ref_version", "i8", ()),
    # Per gizmo (DRAG_KEYS): 1 while a drag is under way; time.monotonic() of the last sign of
    # life of the browser that drags it (a message from it, or its answer to a websocket ping);
    # a counter, +1 when that browser disconnected mid-drag.
    ("drag", "i8", (4,)),
    ("drag_alive", "f8", (4,)),
    ("drag_lost", "i8", (4,)),
    ("ref_enabled", "i8", ()),
    ("base_goal", "f8", (2, 3)),  # (x, y, yaw) per base
    ("base_version", "i8", ()),
    ("base_cmd", "i8", (2,)),  # 1: the base follows its gizmo; 0: left to the QP
    ("hold", "i8", ()),
    ("reset", "i8", ()),  # counter: +1 requests a reset
    ("spin", "f8", ()),  # rev/s on A's joint six
    # The panel's gripper commands (A, B), 0 open .. 1 closed; applied when that arm's
    # gripper_version changes (a counter, so the same value sent twice is applied twice).
    ("gripper", "f8", (2,)),
    ("gripper_version", "i8", (2,)),
    # Settings: applied when settings_version changes.
    ("settings_version", "i8", ()),
    ("hierarchy", "i8", ()),
    ("form", "i8", ()),
    ("solver", "i8", ()),
    ("base", "i8", ()),  # index into BASE_CHOICES
    ("rel_gain", "f8", ()),
    ("ref_gain", "f8", ()),
    ("max_lin_speed", "f8", ()),
    ("max_ang_speed", "f8", ()),
    ("velocity_scale", "f8", ()),
    ("acceleration_limit", "i8", ()),
    ("collision", "i8", ()),  # collision avoidance on (if the controller has it)
    ("stale_timeout", "f8", ()),
    # Scenario playback.
    ("scenario_index", "i8", ()),
    ("scenario_play", "i8", ()),  # 1 play, 0 pause
    ("scenario_restart", "i8", ()),  # counter
    ("bad_input", "i8", ()),  # counter of GUI values the viewer rejected (for the log)
    ("record", "i8", ()),  # counter: +1 starts a recording, or stops the one under way
]


class Layout:
    """Byte offsets of named numpy fields, each aligned to 8 bytes, after an 8-byte seqno."""

    def __init__(self, fields: list[Field]):
        self.fields = fields
        self.offsets: dict[str, tuple[int, np.dtype, tuple[int, ...]]] = {}
        off = 8
        for name, dtype, shape in fields:
            dt = np.dtype(dtype)
            self.offsets[name] = (off, dt, shape)
            nbytes = dt.itemsize * int(np.prod(shape, dtype=int))
            off += (nbytes + 7) // 8 * 8
        self.size = off

    def views(self, buf) -> dict[str, np.ndarray]:
        out = {}
        for name, (off, dt, shape) in self.offsets.items():
            n = int(np.prod(shape, dtype=int))
            out[name] = np.frombuffer(buf, dtype=dt, count=n, offset=off).reshape(shape)
        return out


class Fields:
    """Attribute access to a block's arrays: ``f.q`` is the array, ``f.tick[()]`` the scalar."""

    def __init__(self, views: dict[str, np.ndarray]):
        self.__dict__.update(views)


class Mirror:
    """A private copy of a block's contents, with the same field views."""

    def __init__(self, layout: Layout):
        self.raw = np.zeros(layout.size, dtype=np.uint8)
        self.scratch = np.zeros(layout.size, dtype=np.uint8)
        self.f = Fields(layout.views(self.raw))
        self.seq = 0

    def text(self, name: str) -> str:
        return get_text(getattr(self.f, name))

    def value(self, name: str) -> float | int:
        return getattr(self.f, name)[()].item()


class SharedBlock:
    """One seqlock-protected layout in one shared-memory segment (one writer process)."""

    def __init__(self, layout: Layout, shm: shared_memory.SharedMemory, owner: bool):
        self.layout = layout
        self.shm = shm
        self.owner = owner
        self.raw = np.frombuffer(shm.buf, dtype=np.uint8, count=layout.size)
        self._seq = np.frombuffer(shm.buf, dtype=np.uint64, count=1, offset=0)
        self.f = Fields(layout.views(shm.buf))

    @classmethod
    def create(cls, layout: Layout) -> SharedBlock:
        shm = shared_memory.SharedMemory(create=True, size=layout.size)
        np.frombuffer(shm.buf, dtype=np.uint8, count=layout.size)[:] = 0
        return cls(layout, shm, owner=True)

    @classmethod
    def attach(cls, layout: Layout, name: str) -> SharedBlock:
        return cls(layout, shared_memory.SharedMemory(name=name), owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def seq(self) -> int:
        return int(self._seq[0])

    @contextlib.contextmanager
    def write(self) -> Iterator[Fields]:
        """Write under the seqlock. One writer process; guard threads with your own lock."""
        self._seq[0] += 1  # odd: a write is under way
        try:
            yield self.f
        finally:
            self._seq[0] += 1  # even again: consistent

    def read_into(self, mirror: Mirror, retries: int = 20, pause: float = 0.0) -> bool:
        """Copy a consistent snapshot into ``mirror``; False (mirror unchanged) if every try
        raced a write. ``pause`` seconds of sleep between tries (0: spin, for the hot loop)."""
        seq = self._seq
        tmp = mirror.scratch
        for _ in range(retries):
            s1 = int(seq[0])
            if not s1 & 1:
                np.copyto(tmp, self.raw)
                if int(seq[0]) == s1:
                    np.copyto(mirror.raw, tmp)
                    mirror.seq = s1
                    return True
            if pause:
                time.sleep(pause)
        return False

    def close(self) -> None:
        # Drop our numpy views first: SharedMemory.close() refuses while buffers are exported.
        self.f = None
        self.raw = self._seq = None
        try:
            self.shm.close()
        except BufferError:
            pass
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


STATE_LAYOUT = Layout(STATE_FIELDS)
COMMAND_LAYOUT = Layout(COMMAND_FIELDS)


def set_text(arr: np.ndarray, text: str) -> None:
    b = text.encode("utf-8", "replace")[: arr.size - 1]
    arr[: len(b)] = np.frombuffer(b, dtype=np.uint8)
    arr[len(b) :] = 0


def get_text(arr: np.ndarray) -> str:
    b = arr.tobytes()
    return b.split(b"\0", 1)[0].decode("utf-8", "replace")


def pose_to7(T: pin.SE3, out: np.ndarray | None = None) -> np.ndarray:
    """``[x, y, z, qw, qx, qy, qz]`` of an SE3."""
    out = np.empty(7) if out is None else out
    out[:3] = T.translation
    q = pin.Quaternion(T.rotation)
    out[3], out[4], out[5], out[6] = q.w, q.x, q.y, q.z
    return out


def pose_from7(x: np.ndarray) -> pin.SE3:
    """The SE3 of ``[x, y, z, qw, qx, qy, qz]``; the quaternion is normalised."""
    q = pin.Quaternion(float(x[3]), float(x[4]), float(x[5]), float(x[6]))
    q.normalize()
    return pin.SE3(q.matrix(), np.array(x[:3], dtype=float))


def valid_pose7(x) -> bool:
    """Finite position and a quaternion that is finite and not (near) zero."""
    a = np.asarray(x, dtype=float)
    return a.shape == (7,) and bool(np.all(np.isfinite(a))) and float(np.linalg.norm(a[3:])) > 1e-6
