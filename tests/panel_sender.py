"""A hostile browser for the panel tests: ``python tests/panel_sender.py URL [TOKEN]``.

Connects to the viewer at URL (presenting TOKEN on its websocket, if given) with
:class:`~dualarm_qp.web.client.ViserClient`, reads one JSON command per line on stdin (JSON's
``NaN`` and ``Infinity`` included), sends it exactly as given (no conversion: a ``true`` stays
a bool, a list of five stays five), and answers ``ok`` on stdout (``error <text>`` if it
could not). Commands:

- ``{"op": "set", "label": str, "value": any}``: a GuiUpdateMessage setting that control's value;
- ``{"op": "update", "label": str, "updates": any}``: a GuiUpdateMessage with these updates;
- ``{"op": "drag", "name": str, "position": any, "wxyz": any}``: a drag start, one update with
  this pose, a drag end;
- ``{"op": "raw", "type": str, "fields": {...}}``: any message;
- ``{"op": "sleep", "seconds": float}``: wait (at most 5 s), so what was sent is served before
  the sender leaves (viser runs no callback for a client that has gone);
- ``{"op": "quit"}``.

It exits at end of input, on quit, or after 60 s whatever happens.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from dualarm_qp.web.client import ViserClient

BOUND = 60.0


def main() -> None:
    threading.Timer(BOUND, lambda: os._exit(3)).start()
    url = sys.argv[1]
    token = sys.argv[2] if len(sys.argv) > 2 else None
    client = ViserClient(url, token=token)
    client.uuid("Reset")  # the panel has arrived
    print("ready", flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd.get("op")
        try:
            if op == "quit":
                break
            if op == "set":
                client.send("GuiUpdateMessage", uuid=client.uuid(cmd["label"]),
                            updates={"value": cmd["value"]})  # fmt: skip
            elif op == "update":
                client.send("GuiUpdateMessage", uuid=client.uuid(cmd["label"]),
                            updates=cmd["updates"])  # fmt: skip
            elif op == "drag":
                name = cmd["name"]
                client.send("TransformControlsDragStartMessage", name=name, owner="")
                client.send("TransformControlsUpdateMessage", name=name,
                            position=cmd["position"], wxyz=cmd["wxyz"], owner="")  # fmt: skip
                client.send("TransformControlsDragEndMessage", name=name, owner="")
            elif op == "sleep":
                time.sleep(min(float(cmd["seconds"]), 5.0))
            elif op == "raw":
                client.send(cmd["type"], **cmd.get("fields", {}))
            else:
                raise ValueError(f"unknown op {op!r}")
            print("ok", flush=True)
        except Exception as exc:
            print(f"error {type(exc).__name__}: {exc}", flush=True)
    client.close()
    os._exit(0)


if __name__ == "__main__":
    main()
