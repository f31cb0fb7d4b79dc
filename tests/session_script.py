"""A scripted operator session through the recorder's contract (dualarm_qp.sessions.recorder),
shared by the tests under tests/sessions/ (recorder, reader, replay, export).

The loop is the one the teleop loop and the viewer's control process run: read the plant,
give the taped controller this tick's commands, step (or stop), send, advance, ``tick()``.
The "operator": a gizmo drag of the relative target (samples at 20 Hz through the
GoalInterpolator, recorded as inputs), a reference line, a base goal, two imposed velocities
(by name and by index), a hold, a plant-fault stop, an options change, and a structural
change (a new controller, taped).

Run as a script it records into a folder and prints ``tick wall chunks`` after every tick
(the kill test reads that): ``python tests/session_script.py DIR [--ticks N] [--pace S]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

os.environ.setdefault("DUALARM_TICK_BUDGET", "none")

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.preset import load_system
from dualarm_qp.sessions.recorder import SessionRecorder
from dualarm_qp.teleop import options as teleop

DT = 0.01


def record(
    directory: Path,
    base: str | None = None,
    ticks: int = 300,
    chunk_seconds: float = 0.5,
    rebuild: bool = True,
    timeout_tick: int | None = None,
    pace: float | None = None,
    echo=None,
    close: bool = True,
    preset: str = "dual_ur5_omni",
    sim_clock: bool = False,
    tape_first: bool = True,
) -> dict:
    """Record the scripted session into ``directory``; returns what the script passed to the
    controller (``"calls"``: (name, args) in order) for exactness checks. ``sim_clock``: the
    chunk timer runs on the session's time (so a test knows how many chunks to expect).
    ``tape_first``: at the structural change, tape the new controller before recording the
    options event (else after: a loop may do either)."""
    now_box = [0.0]
    system = load_system(preset, base=base)
    opts = teleop.TeleopOptions()
    q0 = system.neutral()
    meta = {
        "preset": preset,
        "base": base,
        "dt": DT,
        "controller": opts.to_dict(),
        "plant": {"name": "kinematic", "options": {}},
        "q0": q0.tolist(),
        "source": "test",
    }
    clock = (lambda: now_box[0]) if sim_clock else time.monotonic
    rec = SessionRecorder(directory, meta, chunk_seconds=chunk_seconds, clock=clock)
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    plant = KinematicPlant(system)
    plant.reset(q0)
    T23_0 = system.relative_pose(q0)
    T02_0 = system.reference_pose(q0)
    drag = GoalInterpolator()
    names = system.velocity_names
    mobile = teleop.base_task(ctrl) is not None
    passed: list[tuple[str, tuple]] = []

    def call(name: str, *args) -> None:
        getattr(ctrl, name)(*args)
        passed.append((name, args))

    for k in range(ticks):
        now = k * DT
        q, v_meas, t = plant.read()
        ks = k % 300  # the script repeats every 3 s (the kill test runs longer)
        if ks % 5 == 0 and ks <= 150:  # a gizmo drag at 20 Hz: a 4 cm circle in {2}
            a = 2.0 * math.pi * ks / 150
            off = np.array([0.04 * (math.cos(a) - 1.0), 0.04 * math.sin(a), -0.02 * ks / 150])
            T = T23_0 * pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.3 * ks / 150])), off)
            drag.push(T, now)
            pose = pin.SE3ToXYZQUAT(T).tolist()
            rec.input({"source": "gizmo", "target": "relative", "pose": pose}, received=now)
        T, tw = drag.sample(now)
        if T is not None and ks <= 160:
            call("set_relative_target", T, tw)
        if 40 <= ks <= 140:  # the reference: 10 cm along world y, with its twist
            s = (ks - 40) / 100
            T = pin.SE3(T02_0.rotation, T02_0.translation + np.array([0.0, 0.1 * s, 0.0]))
            call("set_reference_target", T, np.array([0.0, 0.1, 0.0, 0.0, 0.0, 0.0]))
        if ks == 141:
            call("set_reference_target", None)
        if mobile and ks == 20:
            call("set_base_goal", 0, [0.15, -0.05, 0.2])
        if mobile and ks == 200:
            call("set_base_goal", 0, None)
        if ks == 90:
            call("set_joint_velocity", "A.joint6", 1.5)
        if ks == 110:
            call("set_joint_velocity", names.index("B.joint6"), -0.75)
        if ks == 130:
            call("set_joint_velocity", "A.joint6", None)
            call("set_joint_velocity", names.index("B.joint6"), None)
        if ks == 170:
            call("hold", True)
        if ks == 180:
            call("hold", False)
        if ks == 220:  # the operator changes the gains and the speed cap
            opts = teleop.TeleopOptions(
                **{**opts.to_dict(), "rel_gain": 15.0, "max_lin_speed": 0.3, "velocity_scale": 0.8}
            )
            rec.event("options", **opts.to_dict())
            teleop.apply_options(ctrl, opts)
        if rebuild and ks == 240:  # a structural change: a new controller, taped
            opts = teleop.TeleopOptions(**{**opts.to_dict(), "hierarchy": "strict"})
            if not tape_first:
                rec.event("options", **opts.to_dict())
            ctrl = rec.tape(teleop.build_controller(system, DT, opts))
            if tape_first:
                rec.event("options", **opts.to_dict())
            call("set_relative_target", T23_0 * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.03])))
        if k % 100 == 0:
            rec.event("latency", p50_ms=0.12, p99_ms=0.4, samples=np.array([0.1, 0.2]))
        if timeout_tick is not None and k == timeout_tick:
            ctrl.tick_budget = 1e-12  # as if the deadline ran out live
        if ks == 250:
            v = ctrl.stop(q, "scripted plant fault")
        else:
            v = ctrl.step(q)
        if timeout_tick is not None and k == timeout_tick:
            ctrl.tick_budget = None
        plant.send(v)
        plant.advance(DT)
        now_box[0] = (k + 1) * DT
        rec.tick(t, q, v, v_meas)
        if echo is not None:
            echo(f"{k} {time.time():.6f} {rec._chunks}")
        if pace is not None:
            time.sleep(pace)
    if close:
        rec.close()
    return {"calls": passed, "recorder": rec, "system": system}


def main() -> int:
    ap = argparse.ArgumentParser(description="record the scripted session")
    ap.add_argument("directory")
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--pace", type=float, default=None, help="sleep this long after each tick")
    ap.add_argument("--chunk-seconds", type=float, default=1.0)
    a = ap.parse_args()

    def echo(line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    record(Path(a.directory), ticks=a.ticks, chunk_seconds=a.chunk_seconds, pace=a.pace, echo=echo)
    return 0


if __name__ == "__main__":
    sys.exit(main())
