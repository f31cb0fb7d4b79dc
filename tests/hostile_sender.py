"""A hostile device process for tests/teleop/test_hostile_inputs.py and benchmarks/input_flood.py:
``python tests/hostile_sender.py PORT [TOKEN]``.

Reads one JSON command per line on stdin and answers ``ok <json>`` (or ``error <text>``) once
it is done. Every message goes to 127.0.0.1:PORT. Commands:

- ``{"op": "honest", "device", "target", "values", "clutch", "deadman"}``: an honest pose
  message through :class:`~dualarm_qp.teleop.input_client.InputClient` (signed with TOKEN); its
  frames are kept per device (``capture``);
- ``{"op": "stream", ...honest..., "seconds", "rate"}``: that, repeated in the background;
- ``{"op": "capture", "device"}``: answers the device's sent messages, as lists of hex frames;
- ``{"op": "raw", "messages": [[hex, ...], ...]}``: those messages, as given (a replay);
- ``{"op": "send", "kind", "count"}``: ``count`` messages of a hostile kind (:data:`KINDS`);
- ``{"op": "flood", "kinds", "seconds"}``: the kinds round-robin, each from its own PUB socket
  (a kind that gets its connection dropped does not silence the others), as fast as this
  process sends, for ``seconds``; answers the count sent per kind.

It exits at end of input, on ``{"op": "quit"}``, or after 120 s whatever happens.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import sys
import threading
import time

import msgpack
import zmq

from dualarm_qp.teleop.input_client import InputClient, connect_socket

BOUND = 120.0
MB = 1 << 20
SESSION = 4242

# What each kind is (all would move the robot if applied: clutch and deadman down, a pose):
KINDS = {
    "small": "16 bytes of garbage, no MAC",
    "oversized": "a signed input map just under 1 MiB (over MAXMSGSIZE: disconnected)",
    "large": "an 8 kB input map, correctly signed (over the budget's max_bytes: size)",
    "slow": "1 MB of nested msgpack arrays, signed (the issue's slow-to-decode payload)",
    "slow_small": "2 kB: an array of 2000 nils, signed (over max_array_len: decode)",
    "deep": "a valid input map with an extra field nested 1000 deep, signed (depth)",
    "mac": "a valid input map signed with another token (auth)",
    "mac_big": "a 1 MB map signed with another token",
    "frames3": "three frames (frames)",
    "frames1": "one frame (frames)",
    "device_ansi": "device id with ANSI escapes, signed (device)",
    "device_md": "device id with Markdown, signed (device)",
    "device_long": "a 65-character device id, signed (schema)",
    "extra": "a valid, released input with a flat unknown 200-byte field (accepted, stripped)",
}


def _map(seq: int, **fields) -> dict:
    msg = {
        "type": "input",
        "version": 1,
        "session": SESSION,
        "seq": seq,
        "stamp": time.time(),
        "device": "evil",
        "target": "relative",
        "pose": [3.3, -2.0, 1.5, 0.5, 0.5, 0.5, 0.5],
        "clutch": True,
        "deadman": True,
    }
    msg.update(fields)
    return msg


def _sign(token: str | None, payload: bytes) -> bytes:
    return hmac.new(token.encode(), payload, hashlib.sha256).digest() if token else b""


def build(kind: str, seq: int, token: str | None) -> list[bytes]:
    """One message of ``kind`` (its frames)."""
    pack = lambda m: msgpack.packb(m, use_bin_type=True)  # noqa: E731

    def signed(payload: bytes, key: str | None = token) -> list[bytes]:
        return [payload, _sign(key, payload)]

    if kind == "small":
        return [os.urandom(16), b""]
    if kind == "oversized":
        return signed(pack(_map(seq, pad="x" * (MB - 1024))))
    if kind == "large":
        return signed(pack(_map(seq, pad="x" * 8192)))
    if kind == "slow":
        # 1 MB of [[0, 0, ...], ...]: ~1M objects to build, each array under 65536 entries
        inner = b"\xdc" + (16000).to_bytes(2, "big") + b"\x00" * 16000
        return signed(b"\xdc" + (64).to_bytes(2, "big") + inner * 64)
    if kind == "slow_small":
        return signed(b"\xdc" + (2000).to_bytes(2, "big") + b"\xc0" * 2000)
    if kind == "deep":
        head = pack(_map(seq, pad=None))  # the map with a placeholder nil at the end
        assert head.endswith(b"\xc0")
        return signed(head[:-1] + b"\x91" * 1000 + b"\xc0")
    if kind == "mac":
        return signed(pack(_map(seq)), key="someone-else")
    if kind == "mac_big":
        return signed(pack(_map(seq, pad="x" * (MB - 1024))), key="someone-else")
    if kind == "frames3":
        return [*signed(pack(_map(seq))), b"extra"]
    if kind == "frames1":
        return [pack(_map(seq))]
    if kind == "device_ansi":
        return signed(pack(_map(seq, device="\x1b[31mred\x1b[0m\x07")))
    if kind == "device_md":
        return signed(pack(_map(seq, device="**bold**[link](http://x)")))
    if kind == "device_long":
        return signed(pack(_map(seq, device="d" * 65)))
    if kind == "extra":
        m = _map(seq, device="extra", clutch=False, deadman=False, note="n" * 200)
        return signed(pack(m))
    raise ValueError(f"unknown kind {kind!r}")


def main() -> None:
    threading.Timer(BOUND, lambda: os._exit(3)).start()
    port = int(sys.argv[1])
    token = sys.argv[2] if len(sys.argv) > 2 else None
    ctx = zmq.Context()
    sock = connect_socket(ctx, "127.0.0.1", port)
    lock = threading.Lock()
    clients: dict[str, InputClient] = {}
    history: dict[str, list[list[bytes]]] = {}
    seq = [0]

    def honest(cmd: dict) -> int:
        name = cmd["device"]
        if name not in clients:
            clients[name] = InputClient(token=token, device=name, socket=sock)
        c = clients[name]
        with lock:
            n = c.pose(
                cmd["target"],
                cmd["values"],
                clutch=cmd.get("clutch", True),
                deadman=cmd.get("deadman", True),
            )
            history.setdefault(name, []).append(c.last_frames)
        return n

    def stream(cmd: dict) -> None:
        period = 1.0 / cmd.get("rate", 100.0)
        end = time.monotonic() + cmd["seconds"]
        while time.monotonic() < end:
            honest(cmd)
            time.sleep(period)

    def next_seq() -> int:
        seq[0] += 1
        return seq[0]

    def flood(kinds: list[str], seconds: float) -> dict[str, int]:
        socks = [connect_socket(ctx, "127.0.0.1", port) for _ in kinds]
        time.sleep(0.3)  # connected (a PUB drops what it sends before)
        msgs = [build(k, next_seq(), token) for k in kinds]
        sent = dict.fromkeys(kinds, 0)
        end = time.monotonic() + seconds
        try:
            while time.monotonic() < end:
                for k, s, m in zip(kinds, socks, msgs, strict=True):
                    try:
                        s.send_multipart(m, zmq.NOBLOCK)
                        sent[k] += 1
                    except zmq.Again:
                        pass
        finally:
            for s in socks:
                s.close(linger=0)
        return sent

    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd["op"]
        try:
            if op == "honest":
                out = honest(cmd)
            elif op == "stream":
                threading.Thread(target=stream, args=(cmd,), daemon=True).start()
                out = None
            elif op == "capture":
                out = [[f.hex() for f in m] for m in history.get(cmd["device"], [])]
            elif op == "raw":
                with lock:
                    for m in cmd["messages"]:
                        sock.send_multipart([bytes.fromhex(f) for f in m])
                out = len(cmd["messages"])
            elif op == "send":
                with lock:
                    for _ in range(cmd.get("count", 1)):
                        sock.send_multipart(build(cmd["kind"], next_seq(), token))
                out = cmd.get("count", 1)
            elif op == "flood":
                out = flood(cmd["kinds"], cmd["seconds"])
            elif op == "quit":
                break
            else:
                raise ValueError(f"unknown op {op!r}")
        except Exception as exc:
            print(f"error {type(exc).__name__}: {exc}", flush=True)
            continue
        print(f"ok {json.dumps(out)}", flush=True)
    ctx.destroy(linger=0)
    os._exit(0)


if __name__ == "__main__":
    main()
