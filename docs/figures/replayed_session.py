"""The figure docs/replayed_session.png: a scripted operator session on dual_ur5_omni,
recorded through the recorder's contract, replayed on the kinematic plant and on MuJoCo.

    python docs/figures/replayed_session.py [--out DIR] [--png docs/replayed_session.png]

The operator (12 s at 500 Hz): drags B's tool around a 6 cm circle in A's end-effector frame
and A's end-effector 0.6 m along the world y axis (gizmo samples at 20 Hz through the
GoalInterpolator, as the viewer does), sends base B to a goal, changes the gains, holds
(e-stop) for half a second and spins A's joint six. Prints the measured figures the docs
quote (replay differences, session size).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

os.environ.setdefault("DUALARM_TICK_BUDGET", "none")  # offline: no deadline, as replay runs

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.preset import load_system
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.recorder import SessionRecorder
from dualarm_qp.sessions.replay import replay
from dualarm_qp.teleop import options as teleop
from dualarm_qp.tools.replay import replay_plot

DT = 0.002
SECONDS = 12.0


def record(directory: Path) -> None:
    system = load_system("dual_ur5_omni")
    opts = teleop.TeleopOptions()
    q0 = system.neutral()
    meta = {
        "preset": "dual_ur5_omni",
        "base": None,
        "dt": DT,
        "controller": opts.to_dict(),
        "plant": {"name": "kinematic", "options": {}},
        "q0": q0.tolist(),
        "source": "docs/figures/replayed_session.py",
    }
    rec = SessionRecorder(directory, meta)
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    plant = KinematicPlant(system)
    plant.reset(q0)
    T23_0, T02_0 = system.relative_pose(q0), system.reference_pose(q0)
    rel, ref = GoalInterpolator(), GoalInterpolator()
    ticks_s: list[float] = []
    for k in range(round(SECONDS / DT)):
        now = k * DT
        q, v_meas, t = plant.read()
        if k % 25 == 0:  # the gizmo's 20 Hz
            if 0.5 <= now <= 4.5:
                a = 2.0 * math.pi * (now - 0.5) / 4.0
                off = np.array([0.06 * (math.cos(a) - 1.0), 0.06 * math.sin(a), 0.0])
                T = T23_0 * pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.4 * math.sin(a)])), off)
                rel.push(T, now)
                pose = pin.SE3ToXYZQUAT(T).tolist()
                rec.input({"source": "gizmo", "target": "relative", "pose": pose}, received=now)
            if 1.0 <= now <= 6.0:
                s = 0.5 - 0.5 * math.cos(math.pi * (now - 1.0) / 5.0)
                T = pin.SE3(T02_0.rotation, T02_0.translation + np.array([0.0, 0.6 * s, 0.0]))
                ref.push(T, now)
                pose = pin.SE3ToXYZQUAT(T).tolist()
                rec.input({"source": "gizmo", "target": "reference", "pose": pose}, received=now)
        for interp, setter in ((rel, ctrl.set_relative_target), (ref, ctrl.set_reference_target)):
            T, tw = interp.sample(now)
            if T is not None and (interp.ramping or interp.pending):
                setter(T, tw)
                interp.pending = False
        if k == round(6.5 / DT):
            T = system.reference_pose(q)
            ctrl.set_base_goal(1, [float(q[9]) + 0.3, float(q[10]), float(q[11]) + 0.3])
        if k == round(10.0 / DT):
            ctrl.set_base_goal(1, None)
        if k == round(7.0 / DT):
            opts = teleop.TeleopOptions(**{**opts.to_dict(), "rel_gain": 15.0})
            rec.event("options", **opts.to_dict())
            teleop.apply_options(ctrl, opts)
        if k == round(8.0 / DT):
            ctrl.hold(True)
        if k == round(8.5 / DT):
            ctrl.hold(False)
        if k == round(9.0 / DT):
            ctrl.set_joint_velocity("A.joint6", 1.0)
        if k == round(10.0 / DT) + 1:
            ctrl.set_joint_velocity("A.joint6", None)
        v = ctrl.step(q)
        ticks_s.append(ctrl.last.tick_time)
        plant.send(v)
        plant.advance(DT)
        rec.tick(t, q, v, v_meas)
        if len(ticks_s) == round(1.0 / DT):  # the loops' once-a-second latency statistics
            ms = np.array(ticks_s) * 1e3
            rec.event("latency", p50_ms=float(np.median(ms)), p99_ms=float(np.percentile(ms, 99)))
            ticks_s.clear()
    rec.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="session folder (default: a temporary one)")
    here = Path(__file__).resolve().parents[1]
    ap.add_argument("--png", default=str(here / "replayed_session.png"), help="the figure")
    a = ap.parse_args()
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="replayed-session-")) / "s"
    t0 = time.perf_counter()
    record(out)
    print(f"recorded {out} in {time.perf_counter() - t0:.1f} s")
    s = load_session(out)
    print(s.describe())
    print(f"  {s.bytes / s.ticks:.0f} bytes per tick")
    kin = replay(s)
    print(kin.report())
    results = {"replay, kinematic plant": kin}
    try:
        import mujoco  # noqa: F401

        muj = replay(s, plant="mujoco")
        print(muj.report())
        results["replay, MuJoCo plant"] = muj
    except ImportError:
        print("mujoco is not installed: no MuJoCo replay")
    replay_plot(
        s,
        results,
        a.png,
        title="a recorded operator session (dual_ur5_omni, 500 Hz), replayed",
        velocities=["A.joint2", "B.vx", "A.joint6"],
    )
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
