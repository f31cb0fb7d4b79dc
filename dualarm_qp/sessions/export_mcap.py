"""Session export as MCAP: a session to look at, in Foxglove.

``dualarm-qp export SESSION --mcap OUT.mcap [--rate HZ]``
(the command: [`dualarm_qp.tools.export`][dualarm_qp.tools.export])

[`export_mcap`][dualarm_qp.sessions.export_mcap.export_mcap] writes one file Foxglove opens,
JSON-encoded messages with JSON schemas. Channels: ``/joint_states`` (q and v with their names, the
measured v), ``/status``, ``/relative/target`` and ``/relative/measured`` (``foxglove.PoseInFrame``
in A's end-effector frame), ``/reference/target`` and ``/reference/measured`` (in the world),
``/tf`` (``foxglove.FrameTransforms``: world -> A's end-effector -> B's tool, the targets, both arm
roots, so the 3D panel draws them), ``/relative/goal`` and ``/reference/goal`` (each goal the
operator set), ``/calls`` (every command), ``/inputs``, ``/events/<kind>`` (latency statistics,
options, notices) and ``/log`` (``foxglove.Log``: status changes and stops). Per-tick channels go at
``rate`` Hz (0: every tick); calls, inputs and events all go.

Why MCAP and not Rerun's ``.rrd``: MCAP is a published, versioned container specification with
independent readers and writers in several languages (the small pure-Python ``mcap`` package here),
it is what ROS 2 records by default, Foxglove opens it directly, and a file written now stays
readable. Rerun's own documentation does not promise that an ``.rrd`` written by one version opens
in another, and its SDK is a large dependency with a viewer binary inside. A session itself stays in
its own format ([`dualarm_qp.sessions.format`][dualarm_qp.sessions.format]): exact float64 bits at a
few microseconds a tick, where JSON messages would cost tens.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp import __version__
from dualarm_qp.errors import DualArmError
from dualarm_qp.sessions.format import STOP, Unrecorded
from dualarm_qp.sessions.reader import Call, Event, Input, Session, Tape, load_session

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_VEC3 = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyz"},
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyzw"},
}
_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}
SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {
                "type": "object",
                "properties": {"position": _VEC3, "orientation": _QUAT},
            },
        },
    },
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
    },
    "dualarm_qp.JointState": {
        "title": "dualarm_qp.JointState",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tick": {"type": "integer"},
            "position_names": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}},
            "velocity_names": {"type": "array", "items": {"type": "string"}},
            "velocity": {"type": "array", "items": {"type": "number"}},
            "velocity_measured": {"type": "array", "items": {"type": ["number", "null"]}},
        },
    },
    "dualarm_qp.Status": {
        "title": "dualarm_qp.Status",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tick": {"type": "integer"},
            "status": {"type": "string"},
            "command": {"type": "string", "enum": ["step", "stop"]},
            "reason": {"type": ["string", "null"]},
            "solve_time_ms": {"type": "number"},
            "tick_time_ms": {"type": "number"},
        },
    },
    "dualarm_qp.Call": {
        "title": "dualarm_qp.Call",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tick": {"type": "integer"},
            "name": {"type": "string"},
            "args": {"type": "array"},
        },
    },
    "dualarm_qp.Input": {
        "title": "dualarm_qp.Input",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tick": {"type": "integer"},
            "received": {"type": ["number", "null"]},
            "msg": {"type": "object"},
        },
    },
    "dualarm_qp.Event": {
        "title": "dualarm_qp.Event",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tick": {"type": "integer"},
            "kind": {"type": "string"},
            "fields": {"type": "object"},
        },
    },
}
LOG_INFO, LOG_WARNING = 2, 3


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


MAX_JSON_DEPTH = 64  # a recorded value nested deeper becomes a marker string in the MCAP


def _json_value(x: Any, depth: int = 0) -> Any:
    """A recorded value as JSON: SE3 as translation, rotation matrix and quaternion; arrays as
    lists; NaN and infinities as null; below `MAX_JSON_DEPTH` levels a marker (an input
    may carry anything, and neither this nor ``json.dumps`` may recurse without bound)."""
    if depth >= MAX_JSON_DEPTH and isinstance(x, dict | list | tuple):
        return f"<cut: nested deeper than {MAX_JSON_DEPTH} levels>"
    if isinstance(x, pin.SE3):
        return {
            "translation": _json_value(x.translation),
            "rotation": _json_value(x.rotation),
            "quaternion_xyzw": _json_value(pin.Quaternion(x.rotation).coeffs()),
        }
    if isinstance(x, np.ndarray | np.generic):
        if x.ndim > MAX_JSON_DEPTH - depth:
            return f"<cut: an array of {x.ndim} dimensions>"
        return _json_value(x.tolist(), depth)
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, int) and not isinstance(x, bool) and abs(x) >= 1 << 64:
        return str(x)  # JSON readers lose such ints; a recorded one is data, not a number
    if isinstance(x, dict):
        return {str(k): _json_value(v, depth + 1) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_value(v, depth + 1) for v in x]
    if isinstance(x, bytes):
        return x.hex()
    if isinstance(x, Unrecorded):
        return {"unrecorded": x.repr}
    return x


def _pose_json(H: np.ndarray) -> dict:
    q = pin.Quaternion(np.ascontiguousarray(H[:3, :3])).coeffs()
    p = H[:3, 3]
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def _transform(stamp: dict, parent: str, child: str, H: np.ndarray) -> dict:
    pose = _pose_json(H)
    return {
        "timestamp": stamp,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": pose["position"],
        "rotation": pose["orientation"],
    }


@dataclass
class McapExport:
    """What [`export_mcap`][dualarm_qp.sessions.export_mcap.export_mcap] wrote: messages per topic,
    and the ticks the per-tick channels carry (every ``stride``-th and the last)."""

    path: Path
    counts: dict[str, int]
    ticks: list[int]
    start_ns: int


def export_mcap(
    session: Session | str | os.PathLike, path: str | os.PathLike, rate: float = 100.0
) -> McapExport:
    """Write ``session`` as an MCAP file at ``path`` (see
    [the module docstring][dualarm_qp.sessions.export_mcap]). Message log times: the session's start
    (wall clock) plus each tick's plant time since the first."""
    try:
        from mcap.writer import Writer
    except ImportError:  # pragma: no cover - the record extra
        raise DualArmError(
            "MCAP export needs the mcap package: pip install 'dualarm-qp[record]'"
        ) from None

    if not (isinstance(rate, int | float) and 0 <= rate < math.inf):
        raise DualArmError(f"argument '--rate' must be >= 0 (0: every tick), got {rate!r}")
    if not isinstance(session, Session):
        session = load_session(session)
    meta = session.meta
    n, dt = session.ticks, session.dt
    system = session.recorded_system()
    stride = 1 if rate == 0 else max(1, round(1.0 / (rate * dt)))
    ticks = sorted(set(range(0, n, stride)) | ({n - 1} if n else set()))
    start_ns = round(float(meta.get("started", 0.0)) * 1e9)
    t0 = float(session.t[0]) if n else 0.0

    def ns_of(tick: int) -> int:
        if n == 0:
            return start_ns
        if tick >= n:  # after the last step: a tick later
            return start_ns + round((float(session.t[-1]) - t0 + dt) * 1e9)
        return start_ns + round((float(session.t[tick]) - t0) * 1e9)

    path = Path(path)
    try:
        f = open(path, "wb")
    except OSError as exc:
        raise DualArmError(f"argument '--mcap': cannot write {path}: {exc.strerror}") from None
    counts: dict[str, int] = {}
    with f:
        w = Writer(f)
        w.start(profile="", library=f"dualarm-qp {__version__}")
        schema_ids = {
            name: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(s).encode())
            for name, s in SCHEMAS.items()
        }
        channels: dict[str, int] = {}

        def emit(topic: str, schema: str, tick: int, msg: dict) -> None:
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", schema_ids[schema])
            ns = ns_of(tick)
            if msg.get("timestamp", 0) is None:
                msg["timestamp"] = _stamp(ns)
            seq = counts.get(topic, 0)
            data = json.dumps(msg, allow_nan=False).encode()
            w.add_message(channels[topic], log_time=ns, data=data, publish_time=ns, sequence=seq)
            counts[topic] = seq + 1

        w.add_metadata("session", {"meta": json.dumps(meta, default=_json_value)})
        kin = system.new_kinematics()
        pn, vn = session.position_names, session.velocity_names
        # Everything in log-time order: a tick's calls, inputs and events come before its step.
        entries = session.entries()
        e = 0
        last_status = None
        tick_set = set(ticks)

        def drain(upto: int) -> None:
            nonlocal e
            while e < len(entries) and entries[e].tick <= upto:
                _entry(emit, entries[e], session)
                e += 1

        for k in range(n):
            drain(k)
            status = str(session.status[k])
            stamp = _stamp(ns_of(k))
            if status != last_status or session.kind[k] == STOP:
                stop = session.kind[k] == STOP
                text = f"tick {k}: {status}" + (f" ({session.reasons.get(k)})" if stop else "")
                level = LOG_INFO if status in ("ok", "idle") else LOG_WARNING
                msg = {
                    "timestamp": stamp,
                    "level": level,
                    "message": text,
                    "name": "controller",
                    "file": "",
                    "line": 0,
                }
                emit("/log", "foxglove.Log", k, msg)
                last_status = status
            if k not in tick_set:
                continue
            vm = session.v_measured[k]
            emit(
                "/joint_states",
                "dualarm_qp.JointState",
                k,
                {
                    "timestamp": stamp,
                    "tick": k,
                    "position_names": pn,
                    "position": session.q[k].tolist(),
                    "velocity_names": vn,
                    "velocity": session.v[k].tolist(),
                    "velocity_measured": _json_value(vm),
                },
            )
            emit(
                "/status",
                "dualarm_qp.Status",
                k,
                {
                    "timestamp": stamp,
                    "tick": k,
                    "status": status,
                    "command": "stop" if session.kind[k] == STOP else "step",
                    "reason": session.reasons.get(k),
                    "solve_time_ms": float(session.solve_time[k]) * 1e3,
                    "tick_time_ms": float(session.tick_time[k]) * 1e3,
                },
            )
            system.update(session.q[k], kin)
            H23, H02 = kin.H23, kin.a.H_we
            tfs = [
                _transform(stamp, "world", "A/ee", H02),
                _transform(stamp, "A/ee", "B/tool", H23),
                _transform(stamp, "world", "A/root", _H(kin.a.R_w1, kin.a.p_w1)),
                _transform(stamp, "world", "B/root", _H(kin.b.R_w1, kin.b.p_w1)),
            ]
            for topic, frame, measured, target, child in (
                ("/relative", "A/ee", H23, session.relative_target[k], "B/tool_target"),
                ("/reference", "world", H02, session.reference_target[k], "A/ee_target"),
            ):
                emit(
                    f"{topic}/measured",
                    "foxglove.PoseInFrame",
                    k,
                    {"timestamp": stamp, "frame_id": frame, "pose": _pose_json(measured)},
                )
                if np.isfinite(target).all():
                    emit(
                        f"{topic}/target",
                        "foxglove.PoseInFrame",
                        k,
                        {"timestamp": stamp, "frame_id": frame, "pose": _pose_json(target)},
                    )
                    tfs.append(_transform(stamp, frame, child, target))
            emit("/tf", "foxglove.FrameTransforms", k, {"transforms": tfs})
        drain(n)  # what came after the last step
        w.finish()
    return McapExport(path=path, counts=counts, ticks=ticks, start_ns=start_ns)


def _H(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, p
    return H


def _entry(emit, e, session: Session) -> None:
    """One call, input, event or tape as MCAP messages."""
    tick = e.tick
    n = session.ticks
    stamp_tick = min(tick, n) if n else 0
    if isinstance(e, Call):
        emit(
            "/calls",
            "dualarm_qp.Call",
            stamp_tick,
            {"timestamp": None, "tick": tick, "name": e.name, "args": _json_value(e.args)},
        )
        if e.name in ("set_relative_target", "set_reference_target") and isinstance(
            e.args[0], pin.SE3
        ):
            topic = "/relative/goal" if e.name == "set_relative_target" else "/reference/goal"
            frame = "A/ee" if e.name == "set_relative_target" else "world"
            emit(
                topic,
                "foxglove.PoseInFrame",
                stamp_tick,
                {"timestamp": None, "frame_id": frame, "pose": _pose_json(e.args[0].homogeneous)},
            )
    elif isinstance(e, Input):
        emit(
            "/inputs",
            "dualarm_qp.Input",
            stamp_tick,
            {
                "timestamp": None,
                "tick": tick,
                "received": _json_value(e.received),
                "msg": _json_value(e.msg),
            },
        )
    elif isinstance(e, Event):
        emit(
            f"/events/{e.kind}",
            "dualarm_qp.Event",
            stamp_tick,
            {"timestamp": None, "tick": tick, "kind": e.kind, "fields": _json_value(e.fields)},
        )
    elif isinstance(e, Tape):
        emit(
            "/events/controller",
            "dualarm_qp.Event",
            stamp_tick,
            {"timestamp": None, "tick": tick, "kind": "controller", "fields": e.options},
        )
