"""The one gate between a browser's messages and anything that can move the robot.

viser applies what a browser sends before any callback of ours runs, and it casts on the way:
a slider's value goes through ``float()`` (``true`` becomes 1.0), a checkbox's through
``bool()`` (``None``, ``0`` and ``""`` become False), and a gizmo's pose is stored as sent
(``[1e300, 0, 0]`` included). A check inside a callback sees only the cast value, too late. So
`PanelGuard` sits in front of viser's own dispatch (it wraps the websocket server's
``_handle_incoming_message``, the one entry every client message goes through) and looks at
the raw message:

- **who sent it**: with a token (off loopback), a client that did not present it on its
  websocket (``?token=`` in the websocket URL, or an ``Authorization: Bearer`` header) may
  only report its camera; anything else from it is refused and counted (`refused`);
- **what it sets**: every panel control and gizmo is registered with a check. A value of the
  wrong type (a bool where a number goes, a number where a bool goes, ``None``), not finite,
  out of range, not one of a dropdown's options, a pose of the wrong shape, not a unit
  quaternion or outside the workspace (`workspace_bounds`), an id nobody registered, a
  property other than ``value``, or a control that is disabled or hidden (a browser shows it
  greyed out or not at all) is dropped before viser sees it: never applied, counted by
  control and reason (`counts`), logged once per burst, and the sender's widget is put
  back to the last good value (the server's, which the drop left untouched).

A browser that floods (`REFUSE_LIMIT` messages without the token, or
`DROP_LIMIT` bad values within a second) is disconnected: each of its messages costs
viser's event loop, which also carries the other browsers' Hold button.

Everything here runs on viser's event loop, in the order the messages arrived, and costs a
few microseconds per message.
"""

from __future__ import annotations

import collections
import hmac
import logging
import math
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger("dualarm_qp.web")

LOG_PERIOD = 2.0  # s: at most one log line per kind of drop this often (the rest are counted)
QUAT_TOLERANCE = 1e-3  # | |q| - 1 | a browser's unit quaternion stays within (three.js: ~1e-7)
FLOOR_HALF = 6.0  # m: half the side of the floor the scene draws (its grid), round FLOOR_CENTRE
FLOOR_CENTRE = (0.6, 0.0)
BASE_Z = 0.5  # m: how far a planar base gizmo may sit off the floor
PASSIVE = frozenset({"ViewerCameraMessage", "GetRenderResponseMessage"})  # nothing moves
TOKEN_PARAM = "token"
# A browser without the token that sends this many messages other than its camera, or one with
# it that sends this many bad values within a second, is disconnected: every message costs
# viser's event loop (decode, dispatch) before the gate sees it, and that loop also serves the
# other browsers' Hold button. A real browser sends no bad values, and 20-60 drags a second.
REFUSE_LIMIT = 20
DROP_LIMIT = 50  # bad values per second
RAW_CHECKED = frozenset({"TransformControlsUpdateMessage"})  # checked as sent, not as decoded


@dataclass(frozen=True)
class Bounds:
    """Where a plausible gizmo pose lies, in metres (see `workspace_bounds`)."""

    relative: float  # |p| of 2T3* (B's tool in A's end-effector frame)
    world_xy: tuple[float, float, float]  # (centre x, centre y, half side) of the world square
    world_z: tuple[float, float]  # (lowest, highest) z of A's end-effector in the world
    base_xy: tuple[float, float, float]  # the square a base's goal lies in
    base_z: float  # |z| of a base gizmo


def arm_reach(robot) -> float:
    """An upper bound (m) of how far ``robot``'s end effector gets from its base frame: the
    mount's offset plus every joint's offset from its parent and the end-effector frame's
    offset from its joint (the chain stretched straight)."""
    model = robot.model
    links = sum(float(np.linalg.norm(model.jointPlacements[j].translation))
                for j in range(1, model.njoints))  # fmt: skip
    ee = float(np.linalg.norm(model.frames[robot.ee_id].placement.translation))
    return float(np.linalg.norm(robot.mount.translation)) + links + ee


def workspace_bounds(system) -> Bounds:
    """The plausible poses for this system's gizmos.

    Bases drive on the floor the scene draws (a square 12 m a side); A's end effector lies
    within its arm's reach of it; the relative target lies within the floor's diagonal plus
    both arms' reach (two mobile bases may stand anywhere on the floor). A pose beyond these
    is no drag a user could make on screen, whatever the controller would do with it.
    """
    ra, rb = arm_reach(system.robot_a), arm_reach(system.robot_b)
    cx, cy = FLOOR_CENTRE
    half = FLOOR_HALF
    for r in (system.robot_a, system.robot_b):  # a preset may place a base near the edge
        x, y, _ = r.base.placement
        half = max(half, abs(x - cx) + 1.0, abs(y - cy) + 1.0)
    return Bounds(
        relative=2.0 * math.sqrt(2.0) * half + ra + rb,
        world_xy=(cx, cy, half + ra),
        world_z=(-ra, ra),
        base_xy=(cx, cy, half),
        base_z=BASE_Z,
    )


# -- checks: each returns None (accepted) or the reason it is not ----------------------------
def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def number_check(lo: float, hi: float) -> Callable[[Any], str | None]:
    """A finite number (not a bool) in [lo, hi]."""

    def check(x: Any) -> str | None:
        if not _is_number(x):
            return f"not a number ({type(x).__name__})"
        if not math.isfinite(x):
            return "not finite"
        if not lo <= x <= hi:
            return f"outside [{lo:g}, {hi:g}]"
        return None

    return check


def bool_check(x: Any) -> str | None:
    """A real bool (``true``/``false``), not 0, 1, None or a string."""
    return None if isinstance(x, bool) else f"not a bool ({type(x).__name__})"


def choice_check(options) -> Callable[[Any], str | None]:
    """One of ``options`` (strings), exactly."""
    allowed = tuple(options)

    def check(x: Any) -> str | None:
        if not isinstance(x, str):
            return f"not a string ({type(x).__name__})"
        return None if x in allowed else "not an option"

    return check


def button_check(x: Any) -> str | None:
    """A click is ``true``; anything else is not one."""
    return None if x is True else f"not a click ({type(x).__name__})"


def _vector(x: Any, n: int) -> tuple[np.ndarray | None, str | None]:
    if not isinstance(x, (list, tuple)) or len(x) != n:
        return None, f"not {n} numbers"
    if not all(_is_number(c) for c in x):
        return None, "not numbers"
    a = np.array(x, dtype=float)
    if not np.all(np.isfinite(a)):
        return None, "not finite"
    return a, None


def pose_check(kind: str, bounds: Bounds) -> Callable[[Any, Any], str | None]:
    """A gizmo pose: 3 finite numbers, a unit quaternion, within ``bounds`` for ``kind``
    ("relative", "world" or "base")."""

    def check(position: Any, wxyz: Any) -> str | None:
        p, why = _vector(position, 3)
        if why:
            return f"position {why}"
        q, why = _vector(wxyz, 4)
        if why:
            return f"quaternion {why}"
        if abs(float(np.linalg.norm(q)) - 1.0) > QUAT_TOLERANCE:
            return "not a unit quaternion"
        if kind == "relative":  # (the max first: a norm of 1e300 overflows)
            r = bounds.relative
            inside = float(np.abs(p).max()) <= r and float(np.linalg.norm(p)) <= r
        else:
            cx, cy, half = bounds.base_xy if kind == "base" else bounds.world_xy
            lo, hi = (-bounds.base_z, bounds.base_z) if kind == "base" else bounds.world_z
            inside = abs(p[0] - cx) <= half and abs(p[1] - cy) <= half and lo <= p[2] <= hi
        return None if inside else "outside the workspace"

    return check


@dataclass
class _Control:
    label: str
    check: Callable[..., str | None]
    handle: Any
    pose: bool = False


def token_of_request(request) -> str | None:
    """The token a websocket handshake presented: ``?token=`` in its URL, else an
    ``Authorization: Bearer`` header; None if neither."""
    if request is None:
        return None
    query = urllib.parse.urlsplit(getattr(request, "path", "") or "").query
    values = urllib.parse.parse_qs(query).get(TOKEN_PARAM)
    if values:
        return values[0]
    headers = getattr(request, "headers", None)
    auth = headers.get("Authorization", "") if headers is not None else ""
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    return None


class PanelGuard:
    """Validates (and, with ``token``, authenticates) every message a browser sends before
    viser applies it. ``on_drop(label, reason)`` is called for each dropped value."""

    def __init__(
        self,
        server,
        token: str | None = None,
        on_drop: Callable[[str, str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.server = server
        self.token = token
        self.on_drop = on_drop
        self.clock = clock
        self._lock = threading.Lock()
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self.refused: collections.Counter[str] = collections.Counter()
        self._gui: dict[str, _Control] = {}
        self._gizmos: dict[str, _Control] = {}
        self._authorized: dict[int, bool] = {}
        self._last_log: dict[str, float] = {}
        self._quiet: collections.Counter[str] = collections.Counter()
        self._refused_by: collections.Counter[int] = collections.Counter()
        self._drops_by: dict[int, collections.deque] = {}
        self.disconnected = 0  # browsers cut off for flooding
        self._cut: set[int] = set()
        self.after_cut = 0  # messages of disconnected browsers, dropped unchecked
        ws = getattr(server, "_websock_server", None)
        inner = getattr(ws, "_handle_incoming_message", None)
        live = getattr(ws, "_live_connections", None)
        if ws is None or inner is None or not isinstance(live, dict):
            # Without the entry point nothing could be checked before viser applies it.
            raise RuntimeError(
                "this viser has no websocket dispatch to guard (viser 1.1 has one): refusing "
                "to serve a panel whose values could not be validated"
            )
        self._ws = ws
        self._inner = inner
        ws._handle_incoming_message = self._gate  # looked up per message, on the instance
        _decode_softly(getattr(ws, "_message_class", None))

    # -- registration ----------------------------------------------------------------------
    def number(self, handle, label: str, lo: float, hi: float) -> None:
        """A slider or number input: finite, not a bool, in [lo, hi]."""
        self._gui[handle._impl.uuid] = _Control(label, number_check(lo, hi), handle)

    def boolean(self, handle, label: str) -> None:
        """A checkbox: a real bool."""
        self._gui[handle._impl.uuid] = _Control(label, bool_check, handle)

    def choice(self, handle, label: str, options) -> None:
        """A dropdown: one of ``options``."""
        self._gui[handle._impl.uuid] = _Control(label, choice_check(options), handle)

    def button(self, handle, label: str) -> None:
        """A button: a click is ``true``."""
        self._gui[handle._impl.uuid] = _Control(label, button_check, handle)

    def gizmo(self, handle, label: str, kind: str, bounds: Bounds) -> None:
        """A transform control whose pose is checked by `pose_check`."""
        self._gizmos[handle._impl.name] = _Control(
            label, pose_check(kind, bounds), handle, pose=True
        )

    # -- state ---------------------------------------------------------------------------------
    def snapshot(self) -> tuple[dict[tuple[str, str], int], dict[str, int]]:
        """Copies of (`counts`, `refused`)."""
        with self._lock:
            return dict(self.counts), dict(self.refused)

    @property
    def dropped(self) -> int:
        """Values dropped so far (all controls, all reasons)."""
        with self._lock:
            return sum(self.counts.values())

    def authorized(self, client_id: int) -> bool:
        """Whether ``client_id`` may move anything (always, without a token)."""
        if self.token is None:
            return True
        ok = self._authorized.get(client_id)
        if ok is None:
            conn = self._ws._live_connections.get(client_id)
            given = token_of_request(getattr(conn, "request", None))
            ok = given is not None and hmac.compare_digest(given.encode(), self.token.encode())
            if len(self._authorized) > 1000:  # ids are never reused: forget the gone ones
                live = self._ws._live_connections
                self._authorized = {k: v for k, v in self._authorized.items() if k in live}
            self._authorized[client_id] = ok
        return ok

    # -- the gate ------------------------------------------------------------------------------
    async def _gate(self, client_id, message) -> None:
        if client_id in self._cut:
            # Cut off: its backlog (sent before the close reached it) is dropped at the least
            # cost, without a check, a log line or a revert.
            with self._lock:
                self.after_cut += 1
            return
        kind = type(message).__name__
        if isinstance(message, Undecodable):
            kind = "undecodable message"
        if kind not in PASSIVE and not self.authorized(client_id):
            with self._lock:
                self.refused[kind] += 1
            self._refused_by[client_id] += 1
            if self._refused_by[client_id] >= REFUSE_LIMIT:
                self._disconnect(client_id, f"{REFUSE_LIMIT} messages without the token")
            self._log(
                "refused",
                f"refused a {kind} from a browser without the token (client {client_id})",
            )
            return
        try:
            why = self._check(kind, message)
        except Exception as exc:  # e.g. a list for an id (unhashable): malformed, not a crash
            why = ("a message", f"malformed ({type(exc).__name__})")
        if why is not None:
            label, reason = why
            with self._lock:
                self.counts[(label, reason)] += 1
            recent = self._drops_by.setdefault(client_id, collections.deque())
            now = self.clock()
            recent.append(now)
            while recent and now - recent[0] > 1.0:
                recent.popleft()
            if len(recent) >= DROP_LIMIT:
                self._disconnect(client_id, f"{DROP_LIMIT} bad values within a second")
            self._log(
                "dropped",
                f"ignored bad GUI value for {label}: {reason} ({_short(message)}); "
                "not applied, the control put back",
            )
            self._revert(message)
            if self.on_drop is not None:
                try:
                    self.on_drop(label, reason)
                except Exception:  # counting must never stop the dispatch
                    log.exception("counting a dropped value failed")
            return
        await self._inner(client_id, message)

    def _check(self, kind: str, message) -> tuple[str, str] | None:
        if isinstance(message, Undecodable):
            return ("a message", f"undecodable ({message.error})")
        if kind == "GuiUpdateMessage":
            ctl = self._gui.get(message.uuid)
            if ctl is None:
                return ("an unknown control", "unknown id")
            updates = message.updates
            if not isinstance(updates, dict) or set(updates) != {"value"}:
                keys = sorted(map(str, updates)) if isinstance(updates, dict) else updates
                return (ctl.label, f"sets {keys!r}, not its value")
            why = ctl.check(updates["value"]) or _inert(ctl.handle)
            return (ctl.label, why) if why else None
        if kind in ("GuiButtonHoldMessage", "GuiFormSubmitMessage", "GuiFormDirtyMessage"):
            ctl = self._gui.get(getattr(message, "uuid", None))
            if ctl is None or ctl.check is not button_check:
                return ("an unknown control", "unknown id")
            why = _inert(ctl.handle)
            return (ctl.label, why) if why else None
        if kind == "TransformControlsUpdateMessage":
            ctl = self._gizmos.get(message.name)
            if ctl is None:
                return ("an unknown gizmo", "unknown id")
            sent = getattr(message, "_sent", None)
            if isinstance(sent, dict):
                why = ctl.check(sent.get("position"), sent.get("wxyz"))
            else:
                why = ctl.check(message.position, message.wxyz)
            why = why or _inert(ctl.handle)
            return (ctl.label, why) if why else None
        if kind in ("TransformControlsDragStartMessage", "TransformControlsDragEndMessage"):
            ctl = self._gizmos.get(message.name)
            if ctl is None:
                return ("an unknown gizmo", "unknown id")
            # An end always passes: a drag whose gizmo was hidden meanwhile must still end.
            why = _inert(ctl.handle) if kind == "TransformControlsDragStartMessage" else None
            return (ctl.label, why) if why else None
        if kind in ("FileTransferStartUpload", "FileTransferPart", "SceneNodeDragMessage"):
            return ("an unknown control", "unknown id")  # the panel has none of these
        return None

    def _disconnect(self, client_id, why: str) -> None:
        """Close a flooding browser's websocket (its queued messages are still checked)."""
        import asyncio

        conn = self._ws._live_connections.get(client_id)
        if conn is None or client_id in self._cut:
            return
        self._cut.add(client_id)
        with self._lock:
            self.disconnected += 1
        log.warning("disconnected browser %s: %s", client_id, why)
        asyncio.get_running_loop().create_task(conn.close(1008, why))
        if len(self._drops_by) > 1000 or len(self._refused_by) > 1000:  # forget the gone ones
            live = self._ws._live_connections
            self._drops_by = {k: v for k, v in self._drops_by.items() if k in live}
            self._refused_by = collections.Counter(
                {k: v for k, v in self._refused_by.items() if k in live}
            )
            self._cut = {k for k in self._cut if k in live}  # (ids are never reused)

    def _revert(self, message) -> None:
        """Put the sender's widget back: send the server's value (the last good one)."""
        from viser import _messages

        try:
            if isinstance(message, _messages.GuiUpdateMessage):
                ctl = self._gui.get(message.uuid)
                if ctl is not None and ctl.check is not button_check:
                    value = ctl.handle.value
                    msg = _messages.GuiUpdateMessage(ctl.handle._impl.uuid, {"value": value})
                    self._ws.queue_message(msg)
            elif isinstance(message, _messages.TransformControlsUpdateMessage):
                ctl = self._gizmos.get(message.name)
                if ctl is not None:
                    h = ctl.handle
                    scene = self.server.scene
                    scene._queue_scene_message(
                        _messages.SetPositionMessage(h._impl.name, tuple(map(float, h.position)))
                    )
                    scene._queue_scene_message(
                        _messages.SetOrientationMessage(h._impl.name, tuple(map(float, h.wxyz)))
                    )
        except Exception:  # a revert that fails leaves a stale widget, never a moved robot
            log.exception("putting a control back failed")

    def _log(self, key: str, text: str) -> None:
        """One line per burst: the first drop logs, the next ones within LOG_PERIOD are
        counted and summed into the next line."""
        now = self.clock()
        last = self._last_log.get(key)
        if last is not None and now - last < LOG_PERIOD:
            self._quiet[key] += 1
            return
        more = self._quiet.pop(key, 0)
        self._last_log[key] = now
        log.warning("%s%s", text, f" (and {more} more since the last line)" if more else "")

    def summary(self) -> str:
        """One Markdown line for the panel: what was dropped and refused, by control and
        reason (empty while nothing was)."""
        from dualarm_qp.web.markdown import escape

        counts, refused = self.snapshot()
        if not counts and not refused:
            return ""
        cut = self.disconnected
        parts = []
        if counts:
            top = sorted(counts.items(), key=lambda kv: -kv[1])
            shown = ", ".join(f"{escape(lab)}: {escape(why)} ×{n}" for (lab, why), n in top[:4])
            if len(top) > 4:
                shown += f" (+{len(top) - 4} more)"
            parts.append(f"**⚠ Panel values dropped** {sum(counts.values())} ({shown})")
        if refused:
            n = sum(refused.values())
            parts.append(f"**⚠ Refused** {n} messages from browsers without the token")
        if cut:
            parts.append(f"{cut} flooding browsers disconnected")
        return " · ".join(parts)


class Undecodable:
    """What a message viser could not decode becomes (a missing field, ``None`` for a pose,
    an unknown type): the gate counts and drops it. Without this, viser's receive loop would
    raise and close that browser's connection with a traceback in the log, per message."""

    def __init__(self, error: BaseException):
        self.error = type(error).__name__

    def __repr__(self) -> str:
        return f"Undecodable({self.error})"


def _decode_softly(message_class) -> None:
    """Make ``message_class.deserialize`` return an `Undecodable` instead of raising
    (once per class; viser's receive loop calls it for every message of every client)."""
    if message_class is None or getattr(message_class.deserialize, "_dualarm_soft", False):
        return
    strict = message_class.deserialize  # bound to the class

    def deserialize(cls, raw: bytes):
        try:
            message = strict(raw)
            if type(message).__name__ in RAW_CHECKED:
                # viser casts a pose to floats as it decodes (a true becomes 1.0): keep what
                # was sent, for the gate to check.
                import msgspec

                message._sent = msgspec.msgpack.decode(raw)
            return message
        except Exception as exc:  # anything a hostile payload can make the decoder raise
            return Undecodable(exc)

    deserialize._dualarm_soft = True
    message_class.deserialize = classmethod(deserialize)


def _inert(handle) -> str | None:
    """Why a control cannot be operated now (a browser shows it greyed out or not at all)."""
    if getattr(handle, "disabled", False):
        return "disabled"
    if getattr(handle, "visible", True) is False:
        return "hidden"
    return None


def _short(message) -> str:
    """A bounded repr of what a message tried to set (for the log line)."""
    if isinstance(message, Undecodable):
        return repr(message)
    fields = {k: v for k, v in vars(message).items() if k not in ("owner", "_sent")}
    text = repr(fields)
    return text if len(text) <= 160 else text[:157] + "..."


def url_with_token(url: str, token: str | None) -> str:
    """The URL a user opens: with a token, the page's ``?websocket=`` parameter (viser's own:
    which websocket to connect to) names this server's websocket with ``?token=`` on it, so
    the browser presents the token on connecting."""
    if token is None:
        return url
    ws = url.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
    inner = f"{ws}/?{urllib.parse.urlencode({TOKEN_PARAM: token})}"
    return f"{url}/?{urllib.parse.urlencode({'websocket': inner})}"


__all__ = [
    "Bounds",
    "PanelGuard",
    "Undecodable",
    "arm_reach",
    "bool_check",
    "button_check",
    "choice_check",
    "number_check",
    "pose_check",
    "token_of_request",
    "url_with_token",
    "workspace_bounds",
]
