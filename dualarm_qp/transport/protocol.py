"""The wire protocol between [`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant] and a robot
driver.

Shared by the plant and the drivers
([`dualarm_qp.plants.drivers.fake`][dualarm_qp.plants.drivers.fake]); the full description, field by
field, is ``docs/network_protocol.md``. In brief: ZeroMQ PUB/SUB, the driver binds both sockets (it
moves the robot, so it is the server), each message two frames ``[payload, mac]``: ``payload`` a
msgpack map, ``mac`` its HMAC-SHA256 under the shared token (an empty frame when there is no token,
which only loopback allows). [`Receiver`][dualarm_qp.transport.protocol.Receiver] checks every
message and sorts what it drops by reason; nothing dropped is ever applied.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import os
import secrets
import time
from typing import Any

from dualarm_qp.errors import DualArmError

VERSION = 1
STATE = "state"
COMMAND = "command"
DEFAULT_STATE_PORT = 5560
DEFAULT_COMMAND_PORT = 5561
TOKEN_ENV = "DUALARM_QP_TOKEN"  # a token from the environment stays out of `ps` and files
MAC_SIZE = 32
# Every reason a receiver drops a message, in the order the checks run.
DROP_REASONS = (
    "frames",  # not exactly two frames
    "size",  # a frame over the receiver's message budget (dualarm_qp.transport.budget)
    "auth",  # MAC missing, wrong (wrong token, altered payload) or present when none is expected
    "decode",  # not msgpack, or not a map, or a length over the decoder's limits
    "depth",  # nested deeper than the decoder's limit
    "type",  # not the message type this socket carries
    "version",  # another protocol version
    "schema",  # a field missing, of the wrong type or length
    "names",  # q/v names other than the system's, in its order
    "nonfinite",  # NaN or inf
    "session",  # another sender session than the one in charge (see the plant and driver)
    "duplicate",  # seq equal to the last accepted one
    "out_of_order",  # seq below the last accepted one
    "stale",  # driver only: a command that echoes no recent state of this driver session
)


def q_names(system) -> list[str]:
    """A name per q entry
    ([`DualArmSystem.position_names`][dualarm_qp.system.DualArmSystem.position_names]): bases as
    ``<prefix>.x``, ``.y``, ``.yaw`` (m, m, rad, world), joints as in ``system.velocity_names``."""
    return system.position_names


def yaw_entries(system) -> list[int]:
    """The q indices of base yaws (angles compared modulo 2 pi)."""
    return [qs.start + 2 for base, qs, _ in system.bases if base.nq]


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1); a wildcard
    (``*``, ``0.0.0.0``) or any other name is not."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def endpoint(host: str, port: int | str) -> str:
    """The ZeroMQ TCP endpoint of ``host:port`` (IPv6 addresses bracketed)."""
    h = host.strip("[]")
    if ":" in h:
        h = f"[{h}]"
    return f"tcp://{h}:{port}"


def resolve_token(token: object, what: str) -> bytes | None:
    """The token as bytes (``None``: the environment's `TOKEN_ENV`, else no token)."""
    if token is None:
        token = os.environ.get(TOKEN_ENV) or None
        if token is None:
            return None
    if not isinstance(token, str) or not token:
        raise DualArmError(f"{what} must be a non-empty string, got {token!r}")
    return token.encode()


def require_token_off_loopback(host: str, token: bytes | None, what: str, flag: str) -> None:
    """Refuse a non-loopback ``host`` without a token: anyone on that network could command
    (or impersonate) the robot."""
    if token is None and not is_loopback(host):
        raise DualArmError(
            f"{what} {host!r} is not a loopback address: a robot reachable over a network "
            f"needs a shared token ({flag}, or the {TOKEN_ENV} environment variable)"
        )


def check_port(value: object, what: str, allow_zero: bool = False) -> int:
    lo = 0 if allow_zero else 1
    if type(value) is not int or not lo <= value <= 65535:
        raise DualArmError(f"{what} must be an integer port in [{lo}, 65535], got {value!r}")
    return value


def new_session() -> int:
    """A random id for one sender's run, so a receiver can tell a restarted peer (and a replay
    of an old run) from the one it talks to."""
    return secrets.randbits(62)


def now() -> float:
    """The stamp clock: this host's monotonic clock, s. Stamps are compared only with the
    clock that made them (echoes come back to their sender)."""
    return time.monotonic()


class Sender:
    """Packs and signs one stream of messages (``type``, ``version``, ``session``, ``seq``)."""

    def __init__(self, kind: str, token: bytes | None, packb, version: int = VERSION):
        self.kind = kind
        self.token = token
        self.version = version  # a stream may run its own version (the input stream's is 2)
        self.session = new_session()
        self.seq = -1
        self._packb = packb

    def frames(self, fields: dict[str, Any]) -> list[bytes]:
        self.seq += 1
        msg = {"type": self.kind, "version": self.version, "session": self.session, "seq": self.seq}
        msg.update(fields)
        payload = self._packb(msg)
        return [payload, sign(self.token, payload)]


def sign(token: bytes | None, payload: bytes) -> bytes:
    return hmac.new(token, payload, hashlib.sha256).digest() if token is not None else b""


class Dropped(Exception):
    """Why a message was not accepted: one of `DROP_REASONS`, and a detail."""

    def __init__(self, reason: str, detail: str = "", kind: str | None = None):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        # What the content says of the sender's robot (``length``, ``nonfinite``: a state that
        # would be implausible), and the session that sent it (once the map is readable), so a
        # plant can tell its own driver's broken state from noise.
        self.kind = kind
        self.session: int | None = None


def _is_int(x: object) -> bool:
    return type(x) is int  # bool is an int too, and is no seq


def _is_number(x: object) -> bool:
    return type(x) is float or type(x) is int


def _numbers(msg: dict, key: str, size: int) -> list[float]:
    xs = msg.get(key)
    if type(xs) is not list or len(xs) != size:
        n = len(xs) if type(xs) is list else type(xs).__name__
        kind = "length" if type(xs) is list else None
        raise Dropped("schema", f"'{key}' must be a list of {size} numbers, got {n}", kind)
    for x in xs:
        if not _is_number(x):
            raise Dropped("schema", f"'{key}' holds a {type(x).__name__}")
    # NaN and inf propagate into the sum, so a finite sum means finite entries (a sum that
    # overflows from finite entries falls through to the entry-wise check).
    if not math.isfinite(sum(xs)) and not all(map(math.isfinite, xs)):
        raise Dropped("nonfinite", f"'{key}' has NaN or inf", "nonfinite")
    return [float(x) for x in xs]


def _stamp(msg: dict, key: str = "stamp") -> float:
    s = msg.get(key)
    if not _is_number(s):
        raise Dropped("schema", f"'{key}' must be a number (s), got {type(s).__name__}")
    if not math.isfinite(s):
        raise Dropped("nonfinite", f"'{key}' is {s}", "nonfinite")
    return float(s)


def parse_echo(msg: dict) -> tuple[int, int, float] | None:
    """``echo``: ``{"session", "seq", "stamp"}`` of the peer's message this one answers, or nil."""
    e = msg.get("echo", None)
    if e is None:
        return None
    if type(e) is not dict or not _is_int(e.get("session")) or not _is_int(e.get("seq")):
        raise Dropped("schema", "'echo' must be nil or a map of session, seq (ints) and stamp")
    return e["session"], e["seq"], _stamp(e)


class Receiver:
    """Checks the messages of one stream and counts what it drops (`dropped`).

    ``parse(frames)`` returns the checked map (``q``/``v`` as float lists) or raises
    [`Dropped`][dualarm_qp.transport.protocol.Dropped];
    [`order`][dualarm_qp.transport.protocol.Receiver.order] then applies the session and seq rules
    of the caller.
    """

    def __init__(
        self,
        kind: str,
        token: bytes | None,
        unpackb,
        names: dict[str, list[str]],
        versions: tuple[int, ...] = (VERSION,),
    ):
        self.kind = kind
        self.token = token
        self.versions = tuple(versions)  # the protocol versions this stream accepts
        self._unpackb = unpackb
        self.names = names  # {"q_names": [...], "v_names": [...]}: what the fields must hold
        self.sizes = {"q_names": "q", "v_names": "v"}
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.session: int | None = None  # the sender in charge
        self.seq = -1  # its last accepted seq
        self.last_drop: Dropped | None = None

    def drop(self, exc: Dropped) -> None:
        self.dropped[exc.reason] += 1
        self.last_drop = exc

    def parse(self, frames: list[bytes]) -> dict:
        if len(frames) != 2:
            raise Dropped("frames", f"{len(frames)} frames, expected 2 (payload, mac)")
        payload, mac = frames
        if self.token is None:
            if mac:
                raise Dropped("auth", "signed message, but this side has no token")
        elif len(mac) != MAC_SIZE or not hmac.compare_digest(mac, sign(self.token, payload)):
            raise Dropped("auth", "missing or wrong HMAC-SHA256 (wrong token?)")
        try:
            msg = self._unpackb(payload)
        except Dropped:  # the decoder's own limits (depth): its reason stands
            raise
        except Exception as exc:  # msgpack raises several types on garbage
            raise Dropped("decode", f"not msgpack: {type(exc).__name__}") from None
        if type(msg) is not dict:
            raise Dropped("decode", f"a msgpack {type(msg).__name__}, expected a map")
        if msg.get("type") != self.kind:
            raise Dropped("type", f"type {msg.get('type')!r}, expected {self.kind!r}")
        version = msg.get("version")
        if not _is_int(version) or version not in self.versions:
            want = " or ".join(map(str, self.versions))
            raise Dropped("version", f"version {version!r}, expected {want}")
        if not _is_int(msg.get("session")) or not _is_int(msg.get("seq")) or msg["seq"] < 0:
            raise Dropped("schema", "'session' and 'seq' must be integers, seq >= 0")
        try:
            _stamp(msg)
            for key, want in self.names.items():
                got = msg.get(key)
                if type(got) is not list or not all(type(n) is str for n in got):
                    raise Dropped("schema", f"'{key}' must be a list of strings")
                if got != want:
                    raise Dropped("names", names_mismatch(key, got, want))
                field = self.sizes[key]
                msg[field] = _numbers(msg, field, len(want))
        except Dropped as exc:
            exc.session = msg["session"]
            raise
        return msg

    def order(self, msg: dict) -> None:
        """Accept ``msg``'s seq in the current session, or raise (duplicate, out of order)."""
        seq = msg["seq"]
        if seq == self.seq:
            raise Dropped("duplicate", f"seq {seq} again")
        if seq < self.seq:
            raise Dropped("out_of_order", f"seq {seq} after {self.seq}")
        self.seq = seq


def names_mismatch(key: str, got: list[str], want: list[str]) -> str:
    """What differs between the peer's names and ours, first difference named."""
    where = next((i for i, (g, w) in enumerate(zip(got, want, strict=False)) if g != w), None)
    parts = [f"'{key}': the peer sends {len(got)} names, this system has {len(want)}"]
    if where is not None:
        parts.append(f"entry {where} is {got[where]!r} there and {want[where]!r} here")
    missing = [n for n in want if n not in got]
    extra = [n for n in got if n not in want]
    if missing:
        parts.append(f"missing there: {missing[:6]}")
    if extra:
        parts.append(f"unknown here: {extra[:6]}")
    return "; ".join(parts)


def import_transport():
    """``(zmq, msgpack)``, or a clear error naming the extra that installs them."""
    try:
        import msgpack
        import zmq
    except ImportError as exc:
        raise DualArmError(
            f"the network plant and drivers need pyzmq and msgpack ({exc}): "
            f"pip install pyzmq msgpack"
        ) from None
    return zmq, msgpack


def packer(msgpack):
    return lambda msg: msgpack.packb(msg, use_bin_type=True)


def unpacker(msgpack):
    # Bounds on what one message may declare, so garbage cannot make us allocate much.
    limits = dict(
        raw=False,
        strict_map_key=True,
        max_str_len=1 << 12,
        max_bin_len=1 << 12,
        max_array_len=1 << 12,
        max_map_len=64,
        max_ext_len=0,
    )
    return lambda payload: msgpack.unpackb(payload, **limits)
