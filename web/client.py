"""A minimal programmatic viser client: what a browser sends, without a browser.

It speaks viser's websocket protocol (the one the bundled web client speaks):

- connect with the subprotocol ``viser-v<version>`` (viser rejects other versions);
- client -> server: one msgpack map per message, ``{"type": <message class name>, ...fields}``;
  the first one must be a ``ViewerCameraMessage``, which is when viser registers the client;
- server -> client: frames of ``[u64 msgpack length][u64 zstd length][zstd(msgpack)]`` plus
  8-byte-aligned raw buffers for numpy arrays; the msgpack holds ``{"messages": [...]}``.

It keeps the GUI elements it has been told about (by label) and the scene's node names, so a
test or a soak script can click buttons, set values and drag gizmos by name. Used by the tests,
the timing measurement and the scripted soak.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import msgspec
import zstandard


class ViserClient:
    """Connect to a running viser server at ``url`` (``http://`` or ``ws://``; the viewer's
    printed URL with ``?websocket=`` works too). ``token``: presented as ``?token=`` on the
    websocket URL, as a browser opening the printed URL does."""

    def __init__(
        self,
        url: str,
        timeout: float = 10.0,
        image_size: tuple[int, int] = (800, 600),
        token: str | None = None,
    ):
        import urllib.parse

        import viser
        from websockets.sync.client import connect

        given = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query).get("websocket")
        ws_url = (
            given[0] if given else url.replace("http://", "ws://").replace("https://", "wss://")
        )
        if token is not None:
            base = ws_url.split("?", 1)[0].rstrip("/")
            ws_url = f"{base}/?{urllib.parse.urlencode({'token': token})}"
        self.ws = connect(
            ws_url,
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            open_timeout=timeout,
            compression=None,
        )
        self._lock = threading.Lock()
        self.gui: dict[str, dict[str, Any]] = {}  # uuid -> {"type", "label", "props", "value"}
        self.nodes: dict[str, str] = {}  # scene node name -> message type
        self.messages = 0
        self.camera: dict[str, list[float]] = {}  # this client's camera, as the server set it
        self.closed = False
        self._dec = zstandard.ZstdDecompressor()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()
        self.send_camera((-1.0, -2.5, 1.5), (0.6, 0.0, 0.4), image_size)

    def send_camera(self, position, look_at, image_size=(800, 600), fov: float = 1.0) -> None:
        """Report a camera, as a browser does when its view moves or its canvas is resized."""
        self.send(
            "ViewerCameraMessage",
            wxyz=[1.0, 0.0, 0.0, 0.0],
            position=[float(x) for x in position],
            fov=float(fov),
            near=0.01,
            far=100.0,
            image_height=int(image_size[1]),
            image_width=int(image_size[0]),
            look_at=[float(x) for x in look_at],
            up_direction=[0.0, 0.0, 1.0],
        )

    # -- wire ------------------------------------------------------------------------------
    def send(self, type_: str, **fields) -> None:
        self.ws.send(msgspec.msgpack.encode({"type": type_, **fields}))

    def _receive(self) -> None:
        try:
            for raw in self.ws:
                if isinstance(raw, str):
                    continue
                n_inner = int.from_bytes(raw[0:8], "little")
                n_comp = int.from_bytes(raw[8:16], "little")
                inner = self._dec.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
                payload = msgspec.msgpack.decode(inner)
                with self._lock:
                    for msg in payload.get("messages", ()):
                        self._handle(msg)
        except Exception:
            pass
        finally:
            self.closed = True

    def _handle(self, msg: dict) -> None:
        self.messages += 1
        t = msg.get("type", "")
        if t.startswith("Gui") and "uuid" in msg and isinstance(msg.get("props"), dict):
            props = msg["props"]
            self.gui[msg["uuid"]] = {
                "type": t,
                "label": props.get("label"),
                "props": dict(props),
                "value": msg.get("value"),
            }
        elif t == "GuiUpdateMessage":
            el = self.gui.get(msg["uuid"])
            if el is not None:
                for k, v in msg.get("updates", {}).items():
                    if k == "value":
                        el["value"] = v
                    else:
                        el["props"][k] = v
        elif t == "GuiRemoveMessage":
            self.gui.pop(msg.get("uuid"), None)
        elif t in ("SetCameraPositionMessage", "SetCameraLookAtMessage") and not msg.get("initial"):
            key = "position" if t == "SetCameraPositionMessage" else "look_at"
            self.camera[key] = list(msg[key])
        elif "name" in msg and t.endswith("Message") and "props" in msg:
            self.nodes[msg["name"]] = t

    # -- queries ---------------------------------------------------------------------------
    def wait_for(self, predicate, timeout: float = 10.0, what: str = "condition") -> Any:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                out = predicate(self)
            if out:
                return out
            time.sleep(0.02)
        raise TimeoutError(f"viser client: timed out waiting for {what}")

    def find(self, label: str, type_: str | None = None) -> str | None:
        """The uuid of the GUI element with this label (and message type), if known."""
        for uuid, el in self.gui.items():
            if el["label"] == label and (type_ is None or el["type"] == type_):
                return uuid
        return None

    def uuid(self, label: str, timeout: float = 10.0) -> str:
        return self.wait_for(lambda c: c.find(label), timeout, f"GUI element {label!r}")

    def markdown(self) -> list[str]:
        """The current content of every markdown element."""
        with self._lock:
            return [
                str(el["props"].get("_markdown", ""))
                for el in self.gui.values()
                if el["type"] == "GuiMarkdownMessage"
            ]

    def wait_text(self, fragment: str, timeout: float = 10.0) -> str:
        def check(c):
            for el in c.gui.values():
                if el["type"] == "GuiMarkdownMessage":
                    text = str(el["props"].get("_markdown", ""))
                    if fragment in text:
                        return text
            return None

        return self.wait_for(check, timeout, f"text {fragment!r}")

    # -- actions -------------------------------------------------------------------------------
    def click(self, label: str) -> None:
        self.send("GuiUpdateMessage", uuid=self.uuid(label), updates={"value": True})

    def set_value(self, label: str, value: Any) -> None:
        self.send("GuiUpdateMessage", uuid=self.uuid(label), updates={"value": value})

    def drag_start(self, name: str) -> None:
        self.send("TransformControlsDragStartMessage", name=name, owner="")

    def drag_update(self, name: str, position, wxyz) -> None:
        self.send(
            "TransformControlsUpdateMessage",
            name=name,
            position=[float(x) for x in position],
            wxyz=[float(x) for x in wxyz],
            owner="",
        )

    def drag_end(self, name: str) -> None:
        self.send("TransformControlsDragEndMessage", name=name, owner="")

    def drag(self, name: str, poses, rate_hz: float = 20.0) -> None:
        """A whole drag: start, one update per ``(position, wxyz)`` at ``rate_hz``, end."""
        self.drag_start(name)
        for position, wxyz in poses:
            self.drag_update(name, position, wxyz)
            time.sleep(1.0 / rate_hz)
        self.drag_end(name)

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
        self._thread.join(2.0)
