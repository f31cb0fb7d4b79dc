"""Session export as a scenario: a demonstration becomes a regression test.

``dualarm-qp export SESSION --scenario OUT.toml [--tolerance TOL]``
(the command: [`dualarm_qp.tools.export`][dualarm_qp.tools.export])

[`export_scenario`][dualarm_qp.sessions.export_scenario.export_scenario]: the targets the recorded
controller tracked, tick by tick (the operator's goals after the speed cap: what the pose tasks
pulled toward), become ``waypoints`` segments of the scenario's ``[relative]`` and ``[reference]``
channels: one segment per stretch of motion (the clamped spline's zero end velocities match a target
coming to rest), knots added where the spline strays from the recorded path by more than
``tolerance`` (m and rad) until it does not, so ``dualarm-qp run OUT.toml`` asks the controller for
the recorded motion again, and its metrics track whether the controller still follows it. The start
configuration, dt, duration, the preset and base, the hierarchy, form, solver, acceleration limit
and gains are carried over; imposed velocities (``set_joint_velocity``) become ``[[spin]]`` windows,
one per constant value. The scenario format has no words for base goals, a hold (e-stop), safe-stop
ticks, a reference task that is off for part of the run (it then follows the recorded pose instead),
the velocity scale or the collision switch: the file's header says which of these the session used.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp import __version__
from dualarm_qp.errors import DualArmError
from dualarm_qp.sessions.format import STOP
from dualarm_qp.sessions.reader import Session, load_session
from dualarm_qp.teleop import options as teleop

_ROT_SPLIT = 2.5  # rad: a segment ends before its rotation vector nears pi (log3's cut)


@dataclass
class ScenarioExport:
    """What [`export_scenario`][dualarm_qp.sessions.export_scenario.export_scenario] wrote: the
    file, its segments and knots per channel, how far the scenario's targets are from the recorded
    ones (m, rad; sampled at every tick from the file as loaded), the spin windows and what the
    format could not say."""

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
    """The segment rounded to `_DIGITS` and without the knots that repeat both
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


def export_scenario(
    session: Session | str | os.PathLike, path: str | os.PathLike, tolerance: float = 1e-4
) -> ScenarioExport:
    """Write ``session`` as a scenario TOML at ``path`` (see
    [the module docstring][dualarm_qp.sessions.export_scenario]); the file is loaded back and its
    targets compared with the recorded ones at every tick."""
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
    system = session.recorded_system()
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
