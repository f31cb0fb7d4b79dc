"""The sending side of the input stream: what device adapters and bridges use. It speaks the
wire format of [`dualarm_qp.teleop.messages`][dualarm_qp.teleop.messages] to the server of
[`dualarm_qp.teleop.input_server`][dualarm_qp.teleop.input_server].

::

    from dualarm_qp.teleop.input_client import InputClient

    with InputClient(device="vr-left") as dev:          # 127.0.0.1:5562, no token
        dev.pose("relative", [0.1, 0, 0.3, 0, 0, 0, 1])  # engaged, deadman held
        dev.twist("reference", [0.05, 0, 0, 0, 0, 0.2])
        dev.release("relative")                          # clutch off: the target holds

Each client is one device: one session (random, new per client object, so a restarted
adapter is a new session the server takes over from seq 0 once the old one has been silent
for half a second) and one sequence. The socket is a PUB
that *connects* to the server's SUB: it never blocks, and drops what it sends while no server
listens (including the first messages, until ZeroMQ has connected: send a stream, not a single
message). Several clients may share one socket (``socket=``), e.g. a bridge for two hands.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

from dualarm_qp.errors import DualArmError
from dualarm_qp.gripper import check_value
from dualarm_qp.teleop.messages import (
    BASE_TARGETS,
    DEFAULT_INPUT_PORT,
    DEVICE_ID,
    FRAMES,
    GRIPPER_ARM,
    INPUT,
    INPUT_VERSION,
    MAX_DEVICE_NAME,
    TARGETS,
    se3_to7,
)
from dualarm_qp.transport import protocol as proto


class InputClient:
    """One device's sender (see [the module docstring][dualarm_qp.teleop.input_client]).

    Args:
        host: the teleop process's address (default loopback; any other needs ``token``).
        port: its input port (default 5562).
        token: the shared secret (default: the ``DUALARM_QP_TOKEN`` environment variable, else
            none, loopback only).
        device: this device's id, 1 to 64 ASCII letters, digits and ``_ . : @ / + -`` (a letter
            or digit first; `DEVICE_ID`, what the server
            accepts): status lines name it, and ownership and sequence order are per device.
        socket: a connected ZeroMQ PUB socket to share (not closed by
            [`close`][dualarm_qp.teleop.input_client.InputClient.close]).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_INPUT_PORT,
        token: str | None = None,
        device: str = "client",
        socket=None,
    ):
        if type(device) is not str or DEVICE_ID.fullmatch(device) is None:
            raise DualArmError(
                f"argument 'device' must be 1 to {MAX_DEVICE_NAME} ASCII letters, digits and "
                f"_ . : @ / + - (a letter or digit first), got {device!r}"
            )
        self.device = device
        self.token = proto.resolve_token(token, "argument 'token'")
        zmq, msgpack = proto.import_transport()
        self._zmq = zmq
        self._tx = proto.Sender(INPUT, self.token, proto.packer(msgpack), INPUT_VERSION)
        self.last_frames: list[bytes] | None = None  # the last message sent, as framed
        self.sent = 0
        self.send_failures = 0
        if socket is not None:
            self._ctx, self.socket, self._owned = None, socket, False
            self.endpoint = None
            return
        if not isinstance(host, str) or not host.strip("[] "):
            raise DualArmError(f"argument 'host' must be an address, got {host!r}")
        proto.check_port(port, "argument 'port'")
        proto.require_token_off_loopback(host, self.token, "argument 'host'", "argument 'token'")
        self.endpoint = proto.endpoint(host, port)
        self._ctx = zmq.Context()
        self._owned = True
        try:
            self.socket = connect_socket(self._ctx, host, port)
        except BaseException:
            self._ctx.destroy(linger=0)
            raise

    @property
    def session(self) -> int:
        """This client's random session id (a new one is a restarted device)."""
        return self._tx.session

    @property
    def seq(self) -> int:
        """The seq of the last message sent (-1: none yet)."""
        return self._tx.seq

    def pose(
        self,
        target: str,
        pose,
        clutch: bool = True,
        deadman: bool = True,
        frame: str = "parent",
        gripper: float | None = None,
    ) -> int:
        """Send the device's pose for ``target``: ``[x, y, z, qx, qy, qz, qw]`` (m, unit
        quaternion) or a ``pin.SE3`` for ``relative``/``reference``, ``[x, y, yaw]`` (m, m,
        rad) for a base. The device's own fixed frame; only its motion since the engage
        counts. ``gripper``: 0 open .. 1 closed for the gripper of the target's arm (B's for
        ``relative``, A's for ``reference``; None: not sent). Returns the message's seq."""
        if target in TARGETS and target not in BASE_TARGETS and hasattr(pose, "rotation"):
            pose = se3_to7(pose)
        size = 3 if target in BASE_TARGETS else 7
        values = _vector("pose", pose, size)
        return self._send(target, "pose", values, clutch, deadman, frame, gripper)

    def twist(
        self,
        target: str,
        twist,
        clutch: bool = True,
        deadman: bool = True,
        frame: str = "parent",
        gripper: float | None = None,
    ) -> int:
        """Send a velocity for ``target``: ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s) for
        ``relative``/``reference``, ``[vx, vy, wyaw]`` for a base, in the target's parent axes
        (``frame="parent"``) or its own (``"target"``). ``gripper`` as in
        [`pose`][dualarm_qp.teleop.input_client.InputClient.pose]. Returns the message's seq."""
        size = 3 if target in BASE_TARGETS else 6
        values = _vector("twist", twist, size)
        return self._send(target, "twist", values, clutch, deadman, frame, gripper)

    def release(self, target: str, frame: str = "parent") -> int:
        """Clutch off for ``target`` (a zero twist, disengaged): its goal holds."""
        zero = [0.0] * (3 if target in BASE_TARGETS else 6)
        return self._send(target, "twist", zero, False, False, frame)

    def _send(self, target, key, values, clutch, deadman, frame, gripper=None) -> int:
        if target not in TARGETS:
            raise DualArmError(f"argument 'target' must be one of {TARGETS}, got {target!r}")
        if gripper is not None:
            if target not in GRIPPER_ARM:
                raise DualArmError(
                    f"argument 'gripper': only for the pose targets {tuple(GRIPPER_ARM)}, "
                    f"not {target!r}"
                )
            gripper = check_value(gripper, "gripper")
        if frame not in FRAMES:
            raise DualArmError(f"argument 'frame' must be one of {FRAMES}, got {frame!r}")
        for name, flag in (("clutch", clutch), ("deadman", deadman)):
            if not isinstance(flag, bool):
                raise DualArmError(f"argument '{name}' must be True or False, got {flag!r}")
        fields = {
            "stamp": time.time(),
            "device": self.device,
            "target": target,
            key: values,
            "frame": frame,
            "clutch": clutch,
            "deadman": deadman,
        }
        if gripper is not None:
            fields["gripper"] = gripper
        self.send_frames(self._tx.frames(fields))
        return self._tx.seq

    def send_frames(self, frames: list[bytes]) -> bool:
        """Send already framed bytes (what `last_frames` holds); False if the socket's
        queue was full (the message is then dropped, as a PUB does)."""
        try:
            self.socket.send_multipart(frames, self._zmq.NOBLOCK)
        except self._zmq.Again:
            self.send_failures += 1
            return False
        self.last_frames = frames
        self.sent += 1
        return True

    def close(self) -> None:
        """Close the socket, giving what is queued (a device's last message is its release) up to
        [`CLOSE_LINGER_MS`][dualarm_qp.teleop.input_client.CLOSE_LINGER_MS] to leave; then it is
        dropped."""
        if self._owned and self._ctx is not None:
            self._ctx.destroy(linger=CLOSE_LINGER_MS)
            self._ctx = None

    def __enter__(self) -> InputClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


CLOSE_LINGER_MS = 250
"""How long [`InputClient.close`][dualarm_qp.teleop.input_client.InputClient.close] waits for queued
messages to leave (bounded: a device that quits must not hang on a server that is gone)."""


def connect_socket(ctx, host: str, port: int):
    """A PUB socket connected to the input server at ``host:port``: a short send queue
    (latest wins: queued samples would only arrive late) and no linger at close."""
    import zmq

    s = ctx.socket(zmq.PUB)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.SNDHWM, 100)
    if ":" in host.strip("[]"):
        s.setsockopt(zmq.IPV6, 1)
    try:
        s.connect(proto.endpoint(host, port))
    except zmq.ZMQError as exc:
        s.close(linger=0)
        raise DualArmError(f"argument 'host': cannot connect to {host}:{port}: {exc}") from None
    return s


def _vector(name: str, x, size: int) -> list[float]:
    """``x`` as ``size`` finite floats, or an error naming ``name``."""
    if isinstance(x, (str, bytes)) or (not isinstance(x, Sequence) and not hasattr(x, "tolist")):
        raise DualArmError(f"argument '{name}' must be {size} numbers, got {type(x).__name__}")
    xs = x.tolist() if hasattr(x, "tolist") else list(x)
    if len(xs) != size:
        raise DualArmError(f"argument '{name}' must be {size} numbers, got {len(xs)}")
    try:
        out = [float(v) for v in xs]
    except (TypeError, ValueError):
        raise DualArmError(f"argument '{name}' must be {size} numbers, got {xs!r}") from None
    if not all(map(math.isfinite, out)):
        raise DualArmError(f"argument '{name}' has NaN or inf: {out}")
    return out
