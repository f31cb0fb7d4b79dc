"""Session export: a demonstration as a scenario (a regression test), or as MCAP (to look at).

``dualarm-qp export SESSION [--scenario OUT.toml] [--mcap OUT.mcap] [--rate HZ]``

**Scenario** (:func:`export_scenario`). The targets the recorded controller tracked, tick by
tick (the operator's goals after the speed cap: what the pose tasks pulled toward), become
``waypoints`` segments of the scenario's ``[relative]`` and ``[reference]`` channels: one
segment per stretch of motion (the clamped spline's zero end velocities match a target
coming to rest), knots added where the spline strays from the recorded path by more than
``tolerance`` (m and rad) until it does not, so ``dualarm-qp run OUT.toml`` asks the
controller for the recorded motion again, and its metrics track whether the controller still
follows it. The start configuration, dt, duration, the preset and base, the hierarchy, form,
solver, acceleration limit and gains are carried over; imposed velocities
(``set_joint_velocity``) become ``[[spin]]`` windows, one per constant value. The scenario
format has no words for base goals, a hold (e-stop), safe-stop ticks, a reference task that is
off for part of the run (it then follows the recorded pose instead), the velocity scale or the
collision switch: the file's header says which of these the session used.

**MCAP** (:func:`export_mcap`): one file Foxglove opens, JSON-encoded messages with JSON
schemas. Channels: ``/joint_states`` (q and v with their names, the measured v), ``/status``,
``/relative/target`` and ``/relative/measured`` (``foxglove.PoseInFrame`` in A's end-effector
frame), ``/reference/target`` and ``/reference/measured`` (in the world), ``/tf``
(``foxglove.FrameTransforms``: world -> A's end-effector -> B's tool, the targets, both arm
roots, so the 3D panel draws them), ``/relative/goal`` and ``/reference/goal`` (each goal the
operator set), ``/calls`` (every command), ``/inputs``, ``/events/<kind>`` (latency
statistics, options, notices) and ``/log`` (``foxglove.Log``: status changes and stops).
Per-tick channels go at ``rate`` Hz (0: every tick); calls, inputs and events all go.

Why MCAP and not Rerun's ``.rrd``: MCAP is a published, versioned container specification with
independent readers and writers in several languages (the small pure-Python ``mcap`` package
here), it is what ROS 2 records by default, Foxglove opens it directly, and a file written now
stays readable. Rerun's own documentation does not promise that an ``.rrd`` written by one
version opens in another, and its SDK is a large dependency with a viewer binary inside. A
session itself stays in its own format (:mod:`dualarm_qp.sessions.recording`): exact float64 bits
at a few microseconds a tick, where JSON messages would cost tens.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp import __version__
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.sessions.recording import STOP, Session, Unrecorded, load_session
from dualarm_qp.teleop import options as teleop

_ROT_SPLIT = 2.5  # rad: a segment ends before its rotation vector nears pi (log3's cut)


# -- scenario -------------------------------------------------------------------------------------
@dataclass
class ScenarioExport:
    """What :func:`export_scenario` wrote: the file, its segments and knots per channel, how far
    the scenario's targets are from the recorded ones (m, rad; sampled at every tick from the
    file as loaded), the spin windows and what the format could not say."""

    path: Path
    segments: dict[str, int]
    knots: dict[str, int]
    deviation: dict[str, tuple[float, float]]
    spins: int
    notes: list[str] = field(default_factory=list)


def _poses(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return H[:, :3, 3].copy(), H[:, :3, :3].copy()


def _log3_many(R: np.ndarray) -> np.ndarray:
    return np.array([pin.log3(r) for r in R]) if len(R) else np.zeros((0, 3))


def _measured(system, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The recorded ticks' measured 2T3 and 0T2 (N, 4, 4), from q."""
    kin = system.new_kinematics()
    rel = np.empty((len(q), 4, 4))
    ref = np.empty((len(q), 4, 4))
    for k, qk in enumerate(q):
        system.update(qk, kin)
        rel[k] = kin.H23
        ref[k] = kin.a.H_we
    return rel, ref


def _segments(
    p: np.ndarray, R: np.ndarray, origin: tuple[np.ndarray, np.ndarray], dt: float, tol: float
) -> tuple[list[dict], np.ndarray, float, float]:
    """Waypoints segments reproducing the path ``(p, R)`` (one pose per tick) from ``origin``.

    Returns the segments (start, end, points, rotations, times), the channel's offset, and
    the largest position and rotation deviation of the segments from the path at the ticks."""
    from dualarm_qp.control.trajectory import Waypoints

    n = len(p)
    step = np.r_[
        False,
        (np.abs(np.diff(p, axis=0)).max(axis=1) > 1e-12)
        | (np.abs(np.diff(R, axis=0)).reshape(n - 1, 9).max(axis=1) > 1e-12),
    ]
    moving = np.flatnonzero(step)
    # Runs of motion, merged across pauses shorter than 50 ms (a drag's jitter).
    gap = max(1, round(0.05 / dt))
    runs: list[list[int]] = []
    for k in moving:
        if runs and k - runs[-1][1] <= gap:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    # Tick 0's target may differ from the scenario's origin (the measured pose at q0): the
    # channel's offset takes the translation there exactly; a rotation difference is the first
    # segment's, from the origin at t = 0 to the path by the next knot.
    offset = p[0] - origin[0]
    anchor_p, anchor_R = origin[0] + offset, origin[1].copy()
    if n > 1 and np.abs(R[0] - anchor_R).max() > 1e-12:
        if runs and runs[0][0] <= gap:
            runs[0][0] = 0
        else:
            runs.insert(0, [0, 1])
    out: list[dict] = []
    worst_p = worst_r = 0.0
    for a, b in runs:
        s = max(a - 1, 0)
        b = max(b, s + 1)
        if b >= n:
            continue
        start = s
        while start < b:
            seg, end, dp, dr = _fit(p, R, anchor_p, anchor_R, start, b, dt, tol, Waypoints)
            out.append(seg)
            worst_p, worst_r = max(worst_p, dp), max(worst_r, dr)
            # The next segment starts where this one froze, exactly as the scenario composes.
            d, r = seg["points"][-1], seg["rotations"][-1]
            anchor_p = anchor_p + d
            anchor_R = pin.exp3(r) @ anchor_R
            start = end
    return out, offset, worst_p, worst_r


def _fit(p, R, anchor_p, anchor_R, s, b, dt, tol, Waypoints):
    """One waypoints segment over ticks ``[s, e]`` (e <= b), knots refined to ``tol``."""
    ticks = np.arange(s, b + 1)
    d_all = p[ticks] - anchor_p
    r_all = _log3_many(R[ticks] @ anchor_R.T)
    ang = np.linalg.norm(r_all, axis=1)
    over = np.flatnonzero(ang > _ROT_SPLIT)
    if over.size:  # end before the rotation vector nears pi
        cut = max(int(over[0]) - 1, 1)
        ticks, d_all, r_all = ticks[: cut + 1], d_all[: cut + 1], r_all[: cut + 1]
    e = int(ticks[-1])
    m = len(ticks)
    h = max(1, round(0.1 / dt))  # a knot every 0.1 s to begin with
    knots = sorted(set(range(0, m, h)) | {m - 1})
    times = ticks * dt
    while True:
        idx = np.array(knots[1:])
        seg = Waypoints(
            float(s * dt),
            float(e * dt),
            points=d_all[idx],
            rotations=r_all[idx],
            times=times[idx],
        )
        x = seg._spline(times)  # the very spline the scenario will sample
        dp = np.linalg.norm(x[:, :3] - d_all, axis=1)
        dr = np.array(
            [np.linalg.norm(pin.log3(pin.exp3(x[i, 3:]).T @ pin.exp3(r_all[i]))) for i in range(m)]
        )
        bad = np.flatnonzero((dp > tol) | (dr > tol))
        if not bad.size:
            break
        # In each knot interval that strays, the worst tick becomes a knot.
        new = set()
        score = np.maximum(dp, dr)
        for lo, hi in itertools.pairwise(knots):
            inside = bad[(bad > lo) & (bad < hi)]
            if inside.size:
                new.add(int(inside[np.argmax(score[inside])]))
        if not new:
            break  # every tick of the straying stretch is a knot: exact at the ticks
        knots = sorted(set(knots) | new)
    seg_out = {
        "start": float(s * dt),
        "end": float(e * dt),
        "points": d_all[idx],
        "rotations": r_all[idx],
        "times": times[idx],
    }
    tidy = _tidy(seg_out, times, d_all, r_all, tol, Waypoints)
    if tidy is not None:
        seg_out, dp, dr = tidy
    return seg_out, e, float(dp.max()), float(dr.max())


# Digits a scenario file keeps: 1e-9 m and rad (a nanometre; the controller's rows cannot tell
# finer apart at dt = 1 ms) and 1e-9 s (times are multiples of dt). Below that, a recorded
# float is noise: 17 significant digits, rotation vectors of 1e-17.
_DIGITS = 9


def _tidy(seg, times, d_all, r_all, tol, Waypoints):
    """The segment rounded to :data:`_DIGITS` and without the knots that repeat both
    neighbours (a pause), if the spline through what is left still meets ``tol`` at every
    tick; the rounded segment with every knot if only that does; None if neither does.
    Returns (segment, position deviations, rotation deviations)."""
    pts = np.round(seg["points"], _DIGITS) + 0.0  # + 0.0: no "-0.0" in the file
    rots = np.round(seg["rotations"], _DIGITS) + 0.0
    tms = np.round(seg["times"], _DIGITS)
    start, end = round(seg["start"], _DIGITS), round(seg["end"], _DIGITS)
    same = np.r_[False, (np.abs(np.diff(pts, axis=0)).max(axis=1) == 0)
                 & (np.abs(np.diff(rots, axis=0)).max(axis=1) == 0)]  # fmt: skip
    n = len(pts)
    repeated = np.array([0 < i < n - 1 and same[i] and same[i + 1] for i in range(n)])
    for keep in (~repeated, np.ones(n, dtype=bool)):
        try:
            cand = Waypoints(start, end, points=pts[keep], rotations=rots[keep], times=tms[keep])
        except DualArmError:
            continue
        x = cand._spline(times)
        dp = np.linalg.norm(x[:, :3] - d_all, axis=1)
        dr = np.array(
            [
                np.linalg.norm(pin.log3(pin.exp3(x[i, 3:]).T @ pin.exp3(r_all[i])))
                for i in range(len(times))
            ]
        )
        if dp.max() <= tol and dr.max() <= tol:
            out = dict(start=start, end=end, points=pts[keep], rotations=rots[keep])
            out["times"] = tms[keep]
            return out, dp, dr
    return None


def _toml_float(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise DualArmError(f"export: a non-finite number {x} cannot go into a scenario")
    return repr(x)


def _toml_list(xs) -> str:
    return "[" + ", ".join(_toml_float(x) for x in xs) + "]"


def _toml_str(s: str) -> str:
    return json.dumps(str(s))  # a JSON string is a TOML basic string


def _channel_toml(name: str, segments: list[dict], offset: np.ndarray) -> list[str]:
    lines = [f"[{name}]", f"offset = {_toml_list(offset)}"]
    for seg in segments:
        lines += [
            f"[[{name}.segments]]",
            'type = "waypoints"',
            f"start = {_toml_float(seg['start'])}",
            f"end = {_toml_float(seg['end'])}",
            "points = [" + ", ".join(_toml_list(x) for x in seg["points"]) + "]",
            "rotations = [" + ", ".join(_toml_list(x) for x in seg["rotations"]) + "]",
            f"times = {_toml_list(seg['times'])}",
        ]
    return lines


def _spins(session: Session, n: int) -> list[tuple[str, float, float, float]]:
    """(velocity name, rad/s, start, end) of every imposed velocity, one per constant value."""
    names = session.velocity_names
    dt = session.dt
    open_: dict[str, tuple[float, int]] = {}
    out = []
    for c in session.calls:
        if c.name != "set_joint_velocity" or c.tick >= n:
            continue
        index, value = c.args
        name = index if isinstance(index, str) else names[int(index)]
        prev = open_.pop(name, None)
        if prev is not None and prev[1] < c.tick:
            out.append((name, prev[0], prev[1] * dt, c.tick * dt))
        if value is not None:
            open_[name] = (float(value), c.tick)
    for name, (value, k) in open_.items():
        if k < n:
            out.append((name, value, k * dt, n * dt))
    return sorted(out, key=lambda x: (x[2], x[0]))


def _recorded_system(session: Session):
    """The session's preset and base as recorded, or a :class:`ConfigError` naming the meta's
    key that does not fit it (the preset, the layout of q and v, ``q0``)."""
    from dualarm_qp.preset import load_system

    meta = session.meta
    preset = meta.get("preset_path") or meta["preset"]
    try:
        system = load_system(preset, base=meta.get("base"))
    except DualArmError as exc:
        raise ConfigError(session.meta_file, "preset", f"cannot load {preset!r}: {exc}") from None
    for key, names in (
        ("position_names", system.position_names),
        ("velocity_names", system.velocity_names),
    ):
        if list(names) != list(meta.get(key, names)):
            raise ConfigError(
                session.meta_file,
                key,
                f"the preset {preset!r} (base {meta.get('base')}) has another layout than recorded",
            )
    if len(meta["q0"]) != system.nq:
        raise ConfigError(
            session.meta_file,
            "q0",
            f"has {len(meta['q0'])} entries, the preset {preset!r} has {system.nq} positions",
        )
    return system


def export_scenario(
    session: Session | str | os.PathLike, path: str | os.PathLike, tolerance: float = 1e-4
) -> ScenarioExport:
    """Write ``session`` as a scenario TOML at ``path`` (see the module docstring); the file is
    loaded back and its targets compared with the recorded ones at every tick."""
    from dualarm_qp.tools.scenario import load_scenario

    if not (isinstance(tolerance, int | float) and 0 < tolerance < math.inf):
        raise DualArmError(f"argument 'tolerance' must be > 0, got {tolerance!r}")
    if not isinstance(session, Session):
        session = load_session(session)
    n = session.ticks
    if n < 2:
        raise DualArmError(f"{session.path}: {n} ticks recorded; a scenario needs at least 2")
    meta = session.meta
    dt = session.dt
    preset = meta.get("preset_path") or meta["preset"]
    system = _recorded_system(session)
    opts = teleop.TeleopOptions.from_dict(meta["controller"], what=f"{session.meta_file}")
    for g in (opts.rel_gain, opts.ref_gain):
        if g * dt >= 2.0:
            raise DualArmError(f"export: gain {g} * dt {dt} >= 2 is not a stable scenario")
    q0 = np.asarray(meta["q0"], dtype=float)
    lo, hi = system.position_limits()
    if np.any(q0 < lo) or np.any(q0 > hi):
        raise DualArmError(f"{session.meta_file}: key 'q0' is outside the joint limits")
    meas_rel, meas_ref = _measured(system, session.q)
    notes: list[str] = []

    channels = {}
    origins = {"relative": system.relative_pose(q0), "reference": system.reference_pose(q0)}
    for name, target, meas in (
        ("relative", session.relative_target, meas_rel),
        ("reference", session.reference_target, meas_ref),
    ):
        have = np.isfinite(target).all(axis=(1, 2))
        if name == "reference" and not have.any():
            notes.append("no reference task in the session: no [reference] channel")
            continue
        H = meas[:, :3, :].copy()
        H[have] = target[have]
        if not have.all():
            notes.append(
                f"{name}: {int((~have).sum())} ticks without a tracked target follow the "
                "recorded pose instead"
            )
        p, R = _poses(H)
        o = origins[name]
        segs, offset, _, _ = _segments(p, R, (o.translation, o.rotation), dt, tolerance)
        channels[name] = (segs, offset)

    spins = _spins(session, n)
    goal_calls = sum(c.name == "set_base_goal" and c.args[1] is not None for c in session.calls)
    holds = sum(c.name == "hold" and bool(c.args[0]) for c in session.calls)
    stops = int((session.kind == STOP).sum())
    if goal_calls:
        notes.append(f"{goal_calls} base goals: not in the scenario format; the QP moves the bases")
    if holds:
        notes.append(f"{holds} holds (e-stop): not in the scenario format; the targets go on")
    if stops:
        notes.append(f"{stops} safe-stop ticks (plant faults): not in the scenario format")
    changes = [e.tick for e in session.events if e.kind == "options"]
    changes += [tp.tick for tp in session.tapes[1:]]
    if changes:
        notes.append(
            f"the controller's options changed at ticks {sorted(set(changes))}: the scenario "
            "uses the session's first options throughout"
        )
    if not opts.collision:
        notes.append("collision avoidance was off: a scenario's controller always avoids")
    if opts.velocity_scale != 1.0:
        notes.append(f"velocity_scale {opts.velocity_scale}: scenarios use the full limits")

    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(meta.get("started", 0)))
    head = [
        f"# Exported by dualarm-qp {__version__} from the session {session.path}",
        f"# ({n} ticks recorded {when}, source {meta.get('source')}): the targets the recorded",
        "# controller tracked, as waypoints.",
    ]
    head += [f"# note: {x}" for x in notes]
    lines = [
        *head,
        f"name = {_toml_str(session.path.name)}",
        f"description = {_toml_str('recorded session ' + session.path.name + ', exported')}",
        f"system = {_toml_str(str(Path(preset).resolve()) if Path(preset).is_file() else preset)}",
    ]
    if meta.get("base"):
        lines.append(f"base = {_toml_str(meta['base'])}")
    lines += [
        f"dt = {_toml_float(dt)}",
        f"duration = {_toml_float(round(n * dt, _DIGITS))}",
        "",
        "[initial]",
        f"q = {_toml_list(q0)}",
        "",
        "[controller]",
        f"hierarchy = {_toml_str(opts.hierarchy)}",
        f"solver = {_toml_str(opts.solver)}",
        f"form = {_toml_str(opts.form)}",
        f"acceleration_limit = {'true' if opts.acceleration_limit else 'false'}",
        "[controller.relative]",
        f"gain = {_toml_float(opts.rel_gain)}",
        "[controller.reference]",
        f"gain = {_toml_float(opts.ref_gain)}",
        "",
    ]
    for name, (segs, offset) in channels.items():
        lines += _channel_toml(name, segs, offset)
        lines.append("")
    for vname, value, a, b in spins:
        lines += [
            "[[spin]]",
            f"joint = {_toml_str(vname)}",
            f"rev_s = {_toml_float(value / (2.0 * math.pi))}",
            f"start = {_toml_float(a)}",
            f"end = {_toml_float(b)}",
            "",
        ]
    path = Path(path)
    try:
        path.write_text("\n".join(lines))
    except OSError as exc:
        raise DualArmError(f"argument '--scenario': cannot write {path}: {exc.strerror}") from None

    # Read it back: what `dualarm-qp run` will sample, against the recorded targets.
    sc = load_scenario(path)
    _, rel, ref = sc.start_configuration()
    deviation = {}
    for name, traj in (("relative", rel), ("reference", ref)):
        if traj is None or name not in channels:
            continue
        want = session.relative_target if name == "relative" else session.reference_target
        meas = meas_rel if name == "relative" else meas_ref
        have = np.isfinite(want).all(axis=(1, 2))
        worst_p = worst_r = 0.0
        for k in range(n):
            T, _ = traj.sample(k * dt)
            W = want[k] if have[k] else meas[k, :3]
            worst_p = max(worst_p, float(np.linalg.norm(T.translation - W[:, 3])))
            worst_r = max(worst_r, float(np.linalg.norm(pin.log3(W[:, :3].T @ T.rotation))))
        deviation[name] = (worst_p, worst_r)
    return ScenarioExport(
        path=path,
        segments={k: len(v[0]) for k, v in channels.items()},
        knots={k: sum(len(s["times"]) for s in v[0]) for k, v in channels.items()},
        deviation=deviation,
        spins=len(spins),
        notes=notes,
    )


# -- MCAP -----------------------------------------------------------------------------------------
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
    lists; NaN and infinities as null; below :data:`MAX_JSON_DEPTH` levels a marker (an input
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
    """What :func:`export_mcap` wrote: messages per topic, and the ticks the per-tick channels
    carry (every ``stride``-th and the last)."""

    path: Path
    counts: dict[str, int]
    ticks: list[int]
    start_ns: int


def export_mcap(
    session: Session | str | os.PathLike, path: str | os.PathLike, rate: float = 100.0
) -> McapExport:
    """Write ``session`` as an MCAP file at ``path`` (see the module docstring). Message log
    times: the session's start (wall clock) plus each tick's plant time since the first."""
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
    system = _recorded_system(session)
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
    from dualarm_qp.sessions.recording import Call, Event, Input, Tape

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


def main(args) -> int:
    """``dualarm-qp export`` (see the module docstring)."""
    if not args.scenario and not args.mcap:
        raise DualArmError("export: nothing to write; give --scenario OUT.toml and/or --mcap OUT")
    session = load_session(args.session, skip_corrupt=args.skip_corrupt)
    print(session.describe())
    if args.scenario:
        out = export_scenario(session, args.scenario, tolerance=args.tolerance)
        segs = ", ".join(
            f"{k}: {v} segments, {out.knots[k]} knots" for k, v in out.segments.items()
        )
        dev = ", ".join(
            f"{k} {p * 1e3:.3g} mm / {r:.2g} rad" for k, (p, r) in out.deviation.items()
        )
        print(f"wrote {out.path} ({segs}; {out.spins} spins); largest target deviation: {dev}")
        for note in out.notes:
            print(f"  note: {note}")
    if args.mcap:
        mc = export_mcap(session, args.mcap, rate=args.rate)
        total = sum(mc.counts.values())
        print(
            f"wrote {mc.path}: {total} messages on {len(mc.counts)} topics "
            f"({len(mc.ticks)} ticks of the per-tick channels)"
        )
    return 0
