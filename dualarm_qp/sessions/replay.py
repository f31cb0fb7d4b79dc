"""Session replay: re-run a recorded session's commands against any plant, base or options
(the ``dualarm-qp replay`` command and its figure are in
[`dualarm_qp.tools.replay`][dualarm_qp.tools.replay]).

[`replay`][dualarm_qp.sessions.replay.replay] rebuilds the teleoperation controller the session
recorded ([`build_controller`][dualarm_qp.teleop.options.build_controller] with the session's
``controller`` options), puts the plant at the session's ``q0``, and for each recorded tick applies
that tick's calls in their recorded order, then ``step(q)`` or ``stop(q, reason)`` as recorded, with
q read from the replay's own plant. Where the loop built a new controller (a taped controller), the
replay builds one too; an ``"options"`` event is applied where it was recorded
([`apply_options`][dualarm_qp.teleop.options.apply_options], or a new controller if it changes a
structural option). With the kinematic plant and the same options the replay reproduces every
recorded velocity bit for bit (tested to 1e-9, measured exactly 0).

Replays run without a tick deadline (``tick_budget = None``), as offline playback does, so
that a slow machine does not change the answer; a tick the recording reports as
``solver_timeout`` or ``deadline_hold`` (the deadline ran out live) is replayed as a timeout
too (its budget set to nothing), which takes the controller's own hold or safe-stop path, warm
starts dropped, as it did.

Another base (``--base fixed`` for a session recorded on omni bases) changes the layout of q
and v: ``q0`` and the velocities are matched by name, ``set_joint_velocity`` by the velocity's
name; a call the new system cannot take (a base goal on fixed bases) is skipped and counted.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.sessions.format import STOP, TAPED, Unrecorded
from dualarm_qp.sessions.reader import Call, Event, Session, Tape, load_session
from dualarm_qp.teleop import options as teleop

# A replay that ran on a session recorded on a real robot would move that robot again: unless
# asked for by name, a network session replays on the kinematic plant.
_NEVER_BY_DEFAULT = ("network",)


@dataclass
class ReplayResult:
    """What a replay did, tick by tick, and how it compares with the recording.

    ``t``, ``q``, ``v``, ``v_measured``, ``status``: the replay's own, one row per recorded
    tick; ``relative_error`` / ``reference_error``: |p - p*| (m) against the target each
    pose task tracked in the replay (NaN without one). ``dv`` / ``dq``: per tick, the largest
    |replay - recorded| over the velocities / positions both systems have.
    """

    session: Session
    plant: str
    plant_options: dict
    preset: str
    base: str | None
    options: dict  # the controller options the replay started with (overrides included)
    overrides: dict
    velocity_names: list[str]
    position_names: list[str]
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    v_measured: np.ndarray
    status: np.ndarray
    relative_error: np.ndarray
    reference_error: np.ndarray
    dv: np.ndarray
    dq: np.ndarray
    dv_by_name: dict[str, float]
    status_mismatches: int
    mismatch_examples: list[tuple[int, str, str]]
    skipped: dict[str, int]
    forced_timeouts: int
    controllers: int  # controllers built (1 + the rebuilds)
    plant_fault: str | None
    seconds: float  # wall time of the replay
    notes: list[str] = field(default_factory=list)

    @property
    def ticks(self) -> int:
        """Ticks replayed."""
        return len(self.t)

    @property
    def max_dv(self) -> float:
        """max over ticks and components of |v_replay - v_recorded|."""
        return float(self.dv.max()) if self.dv.size else 0.0

    @property
    def max_dq(self) -> float:
        """max over ticks and components of |q_replay - q_recorded|."""
        return float(self.dq.max()) if self.dq.size else 0.0

    def summary(self) -> dict[str, Any]:
        """The result as a JSON-serialisable dict (``--json``)."""
        worst = max(self.dv_by_name.items(), key=lambda kv: kv[1], default=(None, 0.0))
        return {
            "session": str(self.session.path),
            "ticks": self.ticks,
            "recorded_ticks": self.session.ticks,
            "duration_s": self.ticks * self.session.dt,
            "plant": self.plant,
            "plant_options": self.plant_options,
            "preset": self.preset,
            "base": self.base,
            "options": self.options,
            "overrides": self.overrides,
            "max_abs_dv": self.max_dv,
            "max_abs_dq": self.max_dq,
            "bit_identical_v": bool(self.ticks and self.max_dv == 0.0),
            "worst_velocity": worst[0],
            "dv_by_name": self.dv_by_name,
            "status_mismatches": self.status_mismatches,
            "mismatch_examples": [list(x) for x in self.mismatch_examples],
            "skipped_calls": self.skipped,
            "forced_timeouts": self.forced_timeouts,
            "controllers_built": self.controllers,
            "plant_fault": self.plant_fault,
            "replay_seconds": self.seconds,
            "notes": self.notes,
        }

    def report(self) -> str:
        """A few lines for the terminal."""
        s = self.summary()
        base = self.base or "as recorded"
        over = ", ".join(f"{k}={v!r}" for k, v in self.overrides.items()) or "none"
        same = "bit-identical" if s["bit_identical_v"] else f"worst {s['worst_velocity']}"
        lines = [
            f"replayed {self.ticks} of {self.session.ticks} ticks on the {self.plant} plant "
            f"(preset {self.preset}, base {base}; option overrides: {over}) in "
            f"{self.seconds:.2f} s",
            f"  max |v_replay - v_recorded| = {self.max_dv:.3e} ({same}) over "
            f"{len(self.dv_by_name)} velocities",
            f"  max |q_replay - q_recorded| = {self.max_dq:.3e}",
            f"  status mismatches: {self.status_mismatches} of {self.ticks} ticks"
            + (
                " (first: "
                + ", ".join(f"tick {k}: {a} -> {b}" for k, a, b in self.mismatch_examples[:3])
                + ")"
                if self.mismatch_examples
                else ""
            ),
            f"  controllers built: {self.controllers}; timeouts replayed as recorded: "
            f"{self.forced_timeouts}",
        ]
        if self.skipped:
            lines.append(f"  skipped calls: {sum(self.skipped.values())}")
            lines += [f"    {n} x {why}" for why, n in sorted(self.skipped.items())]
        if self.plant_fault:
            lines.append(f"  the plant faulted: {self.plant_fault}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["rel_gain=10", "hierarchy=strict"]`` -> ``{"rel_gain": 10, "hierarchy": "strict"}``:
    TOML values, or the text itself when it is not one (``strict`` needs no quotes)."""
    from dualarm_qp.config_file import TOMLDecodeError, toml_value

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise DualArmError(f"argument --set: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = toml_value(value.strip(), f"argument --set {key}")
        except TOMLDecodeError:
            out[key] = value.strip()
    return out


def _options(base: dict, overrides: dict, what: str) -> teleop.TeleopOptions:
    merged = {**base, **overrides}
    return teleop.TeleopOptions.from_dict(merged, what=what)


def _event_options(ev: Event) -> dict:
    """An ``"options"`` event's options: its fields, or its one ``options`` field."""
    f = ev.fields
    if set(f) == {"options"} and isinstance(f["options"], dict):
        return dict(f["options"])
    return dict(f)


def _system(session: Session, base: str | None):
    from dualarm_qp.preset import load_system

    m = session.meta
    preset = m.get("preset_path") or m["preset"]
    try:
        return load_system(preset, base=base if base is not None else m.get("base"))
    except DualArmError as exc:
        raise ConfigError(session.meta_file, "preset", f"cannot load {preset!r}: {exc}") from None


def replay(
    session: Session | str | os.PathLike,
    plant: str | None = None,
    plant_options: dict | None = None,
    base: str | None = None,
    overrides: dict | None = None,
    replay_timeouts: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> ReplayResult:
    """Re-run ``session`` (a [`Session`][dualarm_qp.sessions.reader.Session] or its path), see
    [the module docstring][dualarm_qp.sessions.replay].

    Args:
        plant: a plant name (`PLANTS`); default the recorded
            one (but a session recorded on the network plant replays on the kinematic one).
        plant_options: merged over the recorded plant's options if it is the same plant,
            else the new plant's options.
        base: replay with this base type for both robots (default the recorded one).
        overrides: [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] keys to change,
            applied over the recorded options and over every ``"options"`` event.
        replay_timeouts: replay the recorded ``solver_timeout`` ticks as timeouts.
        progress: ``progress(tick, ticks)`` every 500 ticks.
    """
    from dualarm_qp.plants.registry import make_plant

    if not isinstance(session, Session):
        session = load_session(session)
    meta = session.meta
    overrides = dict(overrides or {})
    notes: list[str] = []
    known = dict(meta["controller"])
    try:
        teleop.TeleopOptions.from_dict(known, what=f"{session.meta_file}: controller")
    except DualArmError as exc:
        raise ConfigError(session.meta_file, "controller", str(exc)) from None
    opts = _options(known, overrides, "argument '--set'")  # a bad override fails before running
    system = _system(session, base)
    dt = session.dt

    recorded_plant = meta.get("plant") or {"name": "kinematic", "options": {}}
    rec_name = recorded_plant.get("name", "kinematic")
    if plant is None:
        plant = rec_name
        if plant in _NEVER_BY_DEFAULT:
            plant = "kinematic"
            notes.append(
                f"recorded on the {rec_name} plant: replayed on the kinematic one "
                f"(--plant {rec_name} to send it to the robot again)"
            )
    if plant == rec_name:
        popts = {**(recorded_plant.get("options") or {}), **(plant_options or {})}
    else:
        popts = dict(plant_options or {})
    try:
        the_plant = make_plant(plant, system, dt, **popts)
    except TypeError as exc:  # an option the plant does not take
        raise DualArmError(f"argument --plant-option: {exc}") from None

    # Layouts: the recorded names against this system's.
    rec_vn, rec_qn = session.velocity_names, session.position_names
    vn, qn = list(system.velocity_names), list(system.position_names)
    same_layout = rec_vn == vn and rec_qn == qn
    if not same_layout:
        notes.append("another layout of q and v than recorded: matched by name")
    q0_rec = np.asarray(meta["q0"], dtype=float)
    if same_layout:
        q0 = q0_rec.copy()
    else:
        q0 = system.neutral()
        for i, name in enumerate(qn):
            if name in rec_qn:
                q0[i] = q0_rec[rec_qn.index(name)]
    v_pairs = [(vn.index(n), i) for i, n in enumerate(rec_vn) if n in vn]
    q_pairs = [(qn.index(n), i) for i, n in enumerate(rec_qn) if n in qn]

    # Entries per tick, in recorded order; inputs and other events change nothing.
    by_tick: dict[int, list] = {}
    for e in session.entries():
        if isinstance(e, Call | Tape) or (isinstance(e, Event) and e.kind == "options"):
            by_tick.setdefault(e.tick, []).append(e)

    n = session.ticks
    nv, nq = system.nv, system.nq
    out_t = np.zeros(n)
    out_q = np.zeros((n, nq))
    out_v = np.zeros((n, nv))
    out_vm = np.full((n, nv), math.nan)
    out_status = np.empty(n, dtype=object)
    rel_err = np.full(n, math.nan)
    ref_err = np.full(n, math.nan)
    skipped: Counter = Counter()
    forced = 0
    built = 0
    fault = None
    ctrl = None

    def build(options: teleop.TeleopOptions):
        nonlocal built
        c = teleop.build_controller(system, dt, options)
        c.tick_budget = None  # see the module docstring
        built += 1
        return c

    def apply_call(c, call: Call) -> None:
        if any(isinstance(a, Unrecorded) for a in call.args):
            skipped[f"{call.name}: an argument was not recordable"] += 1
            return
        if call.name not in TAPED:
            skipped[f"{call.name}: not a taped command"] += 1
            return
        args = list(call.args)
        if call.name == "set_joint_velocity" and not same_layout and isinstance(args[0], int):
            name = rec_vn[args[0]] if 0 <= args[0] < len(rec_vn) else None
            if name not in vn:
                skipped[f"set_joint_velocity: velocity {name!r} not in this system"] += 1
                return
            args[0] = vn.index(name)
        try:
            getattr(c, call.name)(*args)
        except DualArmError as exc:
            skipped[f"{call.name}: {exc}"] += 1

    wall0 = time.perf_counter()
    try:
        the_plant.reset(q0)
        ctrl = build(opts)  # for a session with no tape (there always is one before a step)
        first_tape = True
        for k in range(n):
            entries = by_tick.get(k, ())
            for j, e in enumerate(entries):
                if isinstance(e, Tape):
                    upd = dict(e.options)
                    if e.derived and "velocity_scale" in upd and "velocity_scale" in known:
                        # Read back from a scaled box: the recorded value, unless it differs
                        # by more than the division's rounding.
                        if abs(upd["velocity_scale"] - known["velocity_scale"]) < 1e-12:
                            upd["velocity_scale"] = known["velocity_scale"]
                    known.update({k2: v2 for k2, v2 in upd.items() if v2 is not None})
                    # An options event of the same tick after this tape, before any call:
                    # the loop recorded the options of the controller it just built.
                    for later in entries[j + 1 :]:
                        if isinstance(later, Event):
                            known.update(_event_options(later))
                        else:
                            break
                    new = _options(known, overrides, f"{session.meta_file}: options at tick {k}")
                    if not (first_tape and new == opts):
                        ctrl = build(new)
                    opts, first_tape = new, False
                elif isinstance(e, Event):
                    known.update(_event_options(e))
                    new = _options(known, overrides, f"{session.meta_file}: options at tick {k}")
                    if any(isinstance(x, Tape) for x in entries[j + 1 :]):
                        pass  # the loop tapes its new controller next: built there
                    elif new.structural() != opts.structural():
                        ctrl = build(new)
                        notes.append(
                            f"tick {k}: a structural option changed without a new controller "
                            "taped; replay built one"
                        )
                    else:
                        teleop.apply_options(ctrl, new)
                    opts = new
                else:
                    apply_call(ctrl, e)
            q, vm, t = the_plant.read()
            if session.kind[k] == STOP:
                v = ctrl.stop(q, session.reasons.get(k, "recorded stop"))
            elif the_plant.fault is not None:
                fault = fault or the_plant.fault
                v = ctrl.stop(q, the_plant.fault)
            elif replay_timeouts and session.status[k] in ("solver_timeout", "deadline_hold"):
                ctrl.tick_budget = 1e-12  # no time for any solve: the recorded safe stop
                try:
                    v = ctrl.step(q)
                finally:
                    ctrl.tick_budget = None
                forced += 1
            else:
                v = ctrl.step(q)
            info, kin = ctrl.last, ctrl.kin
            out_t[k] = t
            out_q[k] = q
            out_v[k] = v
            out_vm[k] = vm
            out_status[k] = info.status
            for task, pose, err in (
                (ctrl.relative_task, kin.H23, rel_err),
                (ctrl.reference_task, kin.a.H_we, ref_err),
            ):
                if task is not None and task.active and task.target.has_current:
                    err[k] = np.linalg.norm(pose[:3, 3] - task.target.cur_H[:3, 3])
            the_plant.send(v)
            the_plant.send_gripper(info.gripper_command)  # as the teleop loop does
            the_plant.advance(dt)
            if progress is not None and (k % 500 == 0 or k == n - 1):
                progress(k + 1, n)
    finally:
        the_plant.close()
    seconds = time.perf_counter() - wall0

    if v_pairs:
        new_i, rec_i = map(list, zip(*v_pairs, strict=True))
        dv_all = np.abs(out_v[:, new_i] - session.v[:, rec_i])
        dv = dv_all.max(axis=1) if n else np.zeros(0)
        dv_by_name = {vn[i]: float(dv_all[:, c].max()) if n else 0.0 for c, i in enumerate(new_i)}
    else:
        dv, dv_by_name = np.zeros(n), {}
    if q_pairs:
        new_i, rec_i = map(list, zip(*q_pairs, strict=True))
        dq = np.abs(out_q[:, new_i] - session.q[:, rec_i]).max(axis=1) if n else np.zeros(0)
    else:
        dq = np.zeros(n)
    status = out_status.astype(str) if n else np.zeros(0, dtype=str)
    bad = np.flatnonzero(status != session.status) if n else np.zeros(0, int)
    examples = [(int(k), str(session.status[k]), str(status[k])) for k in bad[:10]]
    return ReplayResult(
        session=session,
        plant=plant,
        plant_options=popts,
        preset=str(meta["preset"]),
        base=base,
        options=teleop.TeleopOptions.from_dict({**meta["controller"], **overrides}).to_dict(),
        overrides=overrides,
        velocity_names=vn,
        position_names=qn,
        t=out_t,
        q=out_q,
        v=out_v,
        v_measured=out_vm,
        status=status,
        relative_error=rel_err,
        reference_error=ref_err,
        dv=dv,
        dq=dq,
        dv_by_name=dv_by_name,
        status_mismatches=len(bad),
        mismatch_examples=examples,
        skipped=dict(skipped),
        forced_timeouts=forced,
        controllers=built,
        plant_fault=fault,
        seconds=seconds,
        notes=notes,
    )


def recorded_errors(session: Session, system=None) -> tuple[np.ndarray, np.ndarray]:
    """The recorded ticks' |2p3 - 2p3*| and |0p2 - 0p2*| (m) against the targets the recorded
    controller tracked (NaN where it had none), from the recorded q."""
    if system is None:
        system = _system(session, None)
    kin = system.new_kinematics()
    n = session.ticks
    rel, ref = np.full(n, math.nan), np.full(n, math.nan)
    for k in range(n):
        system.update(session.q[k], kin)
        rel[k] = np.linalg.norm(kin.H23[:3, 3] - session.relative_target[k, :, 3])
        ref[k] = np.linalg.norm(kin.a.H_we[:3, 3] - session.reference_target[k, :, 3])
    return rel, ref
