"""The input stream's wire format: one ``input`` message, its checks, and the names it uses.

A device (a SpaceMouse adapter, a VR or ROS bridge,
[`InputClient`][dualarm_qp.teleop.input_client.InputClient]) sends ``input`` messages; the server
([`dualarm_qp.teleop.input_server`][dualarm_qp.teleop.input_server]) runs the common checks of the
network protocol and then [`parse_input`][dualarm_qp.teleop.messages.parse_input], which turns the
decoded map into an [`InputMessage`][dualarm_qp.teleop.messages.InputMessage] or raises
[`Dropped`][dualarm_qp.transport.protocol.Dropped] naming the field. Nothing here opens a socket:
this module is what a sender and a receiver of the stream agree on.

The wire format, field by field, with units and frames, is in ``docs/devices.md``. It reuses
[`dualarm_qp.transport.protocol`][dualarm_qp.transport.protocol]: two frames ``[payload, mac]``, the
payload a msgpack map with ``type`` ``"input"``, ``version``, ``session``, ``seq`` and ``stamp``,
the MAC an HMAC-SHA256 under the shared token (empty without a token, which only loopback allows).
Every message carries the device's whole state (pose or twist, clutch, deadman), not events, so a
message lost or dropped costs one sample, never a missed "engage" or "release".

Frames (see the docs for the full table): the relative target is B's tool {3} in A's
end-effector {2}; its parent frame is {2}. The reference target is A's end-effector {2} in the
world; its parent frame is the world. A base target is the planar pose ``(x, y, yaw)`` of that
robot's base in the world. ``frame="parent"`` (the default) reads a device's pose increments
and twists in the target's parent axes, ``frame="target"`` in the target's own axes.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import DualArmError
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.protocol import Dropped

INPUT = "input"  # the message type
# The input stream's protocol versions: 2 adds the optional `gripper` field; 1 (no gripper) is
# still accepted, and a `gripper` in a version-1 message is an unknown field (dropped, counted).
INPUT_VERSION = 2
INPUT_VERSIONS = (1, 2)
# Which arm's gripper a pose target's message drives: the relative target moves B's tool {3},
# so its device holds B's gripper; the reference target moves A's end-effector {2}, so A's.
GRIPPER_ARM = {"relative": "b", "reference": "a"}
DEFAULT_INPUT_PORT = 5562  # after the network plant's 5560 (state) and 5561 (command)
TARGETS = ("relative", "reference", "base_a", "base_b")
POSE_TARGETS = ("relative", "reference")
BASE_TARGETS = ("base_a", "base_b")
FRAMES = ("parent", "target")
MAX_DEVICE_NAME = 64
# Device ids are echoed into terminals, logs and the viewer's panel (Markdown): ASCII letters,
# digits and a few separators only, so no escape sequence or markup can ride on one.
DEVICE_ID = re.compile(rf"[A-Za-z0-9][A-Za-z0-9_.:@/+-]{{0,{MAX_DEVICE_NAME - 1}}}")
# The fields an input message may carry; anything else is dropped at parse (counted in
# InputServer.unknown_fields), so nothing unbounded reaches the arbiter or a recorder.
KNOWN_FIELDS = frozenset(
    ("type", "version", "session", "seq", "stamp", "device", "target", "clutch", "deadman",
     "frame", "pose", "twist", "gripper")
)  # fmt: skip
# s: what the library's stale accepts (tests and offline drivers tick slowly) and what the
# --stale flag accepts (a longer lost-input hold is no hold for an operator)
STALE_RANGE = (0.005, 60.0)
STALE_FLAG_RANGE = (0.005, 5.0)
QUAT_TOLERANCE = 1e-2  # |1 - |q|| a quaternion may have (float32 bridges), normalised after
MAX_POSE_DISTANCE = 100.0  # m: a device position farther than this is a glitch, not a hand


# -- messages ---------------------------------------------------------------------------------
@dataclass
class InputMessage:
    """One accepted input message.

    ``pose`` is ``[x, y, z, qx, qy, qz, qw]`` (m; unit quaternion, normalised here) for the
    relative and reference targets and ``[x, y, yaw]`` (m, m, rad) for a base; ``twist`` is
    ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s) or, for a base, ``[vx, vy, wyaw]``. Exactly one
    of them is set. ``gripper``: the command (0 open .. 1 closed) for the gripper of the arm the
    target drives (`GRIPPER_ARM`), or None (the message says nothing about it; also when the
    arm has none: ``gripper_ignored`` is then True). ``stamp`` is the sender's ``time.time()``;
    ``received`` the server's monotonic clock when it drained the message and ``received_wall``
    its ``time.time()`` then.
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
    gripper: float | None = None
    gripper_ignored: bool = False
    received: float = 0.0
    received_wall: float = 0.0
    raw: dict = field(default_factory=dict, repr=False)
    unknown: int = 0

    @property
    def mode(self) -> str:
        """``"pose"`` or ``"twist"``: which of the two the message carries."""
        return "pose" if self.pose is not None else "twist"


def parse_input(
    msg: dict, targets: Iterable[str] = TARGETS, grippers: Iterable[str] | None = None
) -> InputMessage:
    """The [`InputMessage`][dualarm_qp.teleop.messages.InputMessage] of a decoded ``input`` map
    whose common fields (type, version, session, seq, stamp) are already checked; raises
    [`Dropped`][dualarm_qp.transport.protocol.Dropped] naming the field. Only the known fields
    (`KNOWN_FIELDS`) are kept; the others are counted and dropped.

    ``grippers``: the pose targets whose arm (`GRIPPER_ARM`) has a gripper (None: both). A
    valid ``gripper`` for a target without one is left out of the message, which is otherwise
    accepted (``gripper_ignored``), so that a device that always sends it still moves the arm;
    a bad one (not a number or null, NaN, outside [0, 1], on a base target) drops the
    message."""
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
    gripper, gripper_ignored = None, False
    if "gripper" in msg and msg["version"] < 2:
        unknown += 1  # version 1 has no gripper: an unknown field, never applied
    elif msg.get("gripper") is not None:
        gripper = _gripper(msg["gripper"], target)
        if grippers is not None and target not in grippers:
            gripper, gripper_ignored = None, True
        else:
            clean["gripper"] = gripper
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
        gripper=gripper,
        gripper_ignored=gripper_ignored,
        raw=clean,
        unknown=unknown,
    )


def _gripper(value: object, target: str) -> float:
    """A message's ``gripper``: a finite number in [0, 1] on a pose target, or Dropped."""
    if target not in GRIPPER_ARM:
        raise Dropped("schema", f"'gripper' is for the pose targets {POSE_TARGETS}, not {target!r}")
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise Dropped("schema", f"'gripper' must be a number in [0, 1] or null, not a "
                      f"{type(value).__name__}")  # fmt: skip
    if not math.isfinite(value):
        raise Dropped("nonfinite", f"'gripper' is {value}", "nonfinite")
    if not 0.0 <= value <= 1.0:
        raise Dropped("schema", f"'gripper' must be in [0, 1] (0 open .. 1 closed), got {value:g}")
    return float(value)


def check_range(value: object, what: str, bounds: tuple[float, float]) -> float:
    """``value`` as a float if it is a number of seconds within ``bounds`` (inclusive), else a
    [`DualArmError`][dualarm_qp.errors.DualArmError] naming ``what`` (an argument or a flag) and the
    range."""
    lo, hi = bounds
    if (
        not isinstance(value, (int, float))
        or isinstance(value, bool)
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise DualArmError(f"{what} must be a number of seconds in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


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
