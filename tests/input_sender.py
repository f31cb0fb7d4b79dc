"""A device process for the input-stream tests: ``python tests/input_sender.py PORT [TOKEN]``.

Reads one JSON command per line on stdin and answers ``ok <seq>`` (or ``error <text>``) on
stdout once it has sent. All devices share one PUB socket connected to 127.0.0.1:PORT, so what
it sends arrives in the order sent. Commands:

- ``{"op": "pose"|"twist", "device", "target", "values", "clutch", "deadman", "frame"}``: an
  honest message through :class:`~dualarm_qp.teleop.input_client.InputClient` (one per device);
- ``{"op": "restart", "device"}``: that device's next messages come from a new session;
- ``{"op": "resend", "device", "back": k}``: send again the k-th last message of that device
  (1: the last one), byte for byte: a duplicate or an out-of-order message;
- ``{"op": "raw", "frames": [hex, ...]}``: frames as given;
- ``{"op": "signed", "map": {...}, "token": str or null}``: a map packed and signed with that
  token (null: an empty MAC frame);
- ``{"op": "stream", ..."seconds", "rate"}``: a pose/twist command repeated at ``rate`` Hz for
  ``seconds`` (in the background; the answer comes at once).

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


def main() -> None:
    threading.Timer(BOUND, lambda: os._exit(3)).start()
    port = int(sys.argv[1])
    token = sys.argv[2] if len(sys.argv) > 2 else None
    ctx = zmq.Context()
    sock = connect_socket(ctx, "127.0.0.1", port)
    lock = threading.Lock()
    clients: dict[str, InputClient] = {}
    history: dict[str, list[list[bytes]]] = {}

    def client(name: str) -> InputClient:
        if name not in clients:
            clients[name] = InputClient(token=token, device=name, socket=sock)
        return clients[name]

    def honest(cmd: dict) -> int:
        c = client(cmd["device"])
        send = c.pose if cmd["op"] == "pose" else c.twist
        kw = {k: cmd[k] for k in ("clutch", "deadman", "frame") if k in cmd}
        with lock:
            seq = send(cmd["target"], cmd["values"], **kw)
            history.setdefault(cmd["device"], []).append(c.last_frames)
        return seq

    def stream(cmd: dict) -> None:
        period = 1.0 / cmd.get("rate", 100.0)
        end = time.monotonic() + cmd["seconds"]
        inner = dict(cmd, op=cmd["kind"])
        while time.monotonic() < end:
            honest(inner)
            time.sleep(period)

    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd["op"]
        try:
            if op in ("pose", "twist"):
                seq = honest(cmd)
            elif op == "restart":
                clients.pop(cmd["device"], None)
                seq = client(cmd["device"]).session
            elif op == "resend":
                with lock:
                    frames = history[cmd["device"]][-cmd["back"]]
                    sock.send_multipart(frames)
                seq = -1
            elif op == "raw":
                with lock:
                    sock.send_multipart([bytes.fromhex(f) for f in cmd["frames"]])
                seq = -1
            elif op == "signed":
                payload = msgpack.packb(cmd["map"], use_bin_type=True)
                key = cmd.get("token")
                mac = hmac.new(key.encode(), payload, hashlib.sha256).digest() if key else b""
                with lock:
                    sock.send_multipart([payload, mac])
                seq = -1
            elif op == "stream":
                threading.Thread(target=stream, args=(cmd,), daemon=True).start()
                seq = -1
            elif op == "quit":
                break
            else:
                raise ValueError(f"unknown op {op!r}")
        except Exception as exc:
            print(f"error {type(exc).__name__}: {exc}", flush=True)
            continue
        print(f"ok {seq}", flush=True)
    ctx.destroy(linger=0)
    os._exit(0)


if __name__ == "__main__":
    main()
