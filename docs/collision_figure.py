"""Draws docs/collision.png and prints the minimum distances of the two drag-through runs.

    python docs/collision_figure.py [--out docs/collision.png]

Each run starts at the preset's neutral pose and sets a relative target that drags one arm
through the other (the same runs as tests/test_collision.py): B's tool 12 cm behind A's flange,
and B moved so that its forearm lands on A's end-effector. Weighted QP, dt = 10 ms, 3 s. The
distance plotted is coal's exact minimum over every checked pair after each tick.
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pinocchio as pin

import dualarm_qp as dq
from dualarm_qp.collision import CollisionConfig, CollisionModel, min_distance
from dualarm_qp.control.limits import (
    BaseVelocityLimit,
    JointPositionLimit,
    JointVelocityLimit,
)
from dualarm_qp.control.limits.collision import CollisionLimit
from dualarm_qp.robot import BASE_TYPES

SCENARIOS = {
    "tool_behind_wrist": "B's tool to 12 cm behind A's flange",
    "ee_into_forearm": "A's end-effector into B's forearm",
}
DT, TICKS = 1e-2, 300


def target(system, scenario: str) -> pin.SE3:
    q = system.neutral()
    T = system.relative_pose(q)
    if scenario == "tool_behind_wrist":
        return pin.SE3(T.rotation, np.array([0.0, 0.0, -0.12]))
    cm = CollisionModel(system)
    cm.place(q)
    forearm = cm.geom_data.oMg[cm.names.index("B.link3")].translation
    kin = system.update(q, system.new_kinematics())
    return pin.SE3(T.rotation, T.translation - kin.R02.T @ (forearm - kin.p02))


def run(system, scenario: str, on: bool) -> tuple[np.ndarray, np.ndarray]:
    limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]
    if on:
        limits.append(CollisionLimit())
    off = {"collision": False} if "collision" in inspect.signature(dq.Controller).parameters else {}
    ctrl = dq.Controller(system, dt=DT, limits=limits, **off)
    ctrl.set_relative_target(target(system, scenario))
    q = system.neutral()
    d, err = [], []
    for _ in range(TICKS):
        q = system.integrate(q, ctrl.step(q), DT)
        d.append(min_distance(system, q)[0])
        err.append(ctrl.last.relative_position_error)
    return np.array(d), np.array(err)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("collision.png"))
    args = ap.parse_args(argv)
    d_s = CollisionConfig().d_s
    t = DT * np.arange(1, TICKS + 1)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    print("minimum distance over the run, mm (avoidance on / off)")
    for ax, (scenario, title) in zip(axes, SCENARIOS.items(), strict=True):
        for base in BASE_TYPES:
            system = dq.load_system(base=base)
            on, _ = run(system, scenario, True)
            off, _ = run(system, scenario, False)
            print(f"  {scenario:18} {base:10} {on.min() * 1e3:7.2f} / {off.min() * 1e3:7.2f}")
            if base == "omni":
                ax.plot(t, on * 1e3, label="avoidance on", color="tab:blue")
                ax.plot(t, off * 1e3, label="avoidance off", color="tab:red")
        ax.axhline(d_s * 1e3, color="k", ls="--", lw=0.8, label=f"d_s = {d_s * 1e3:.0f} mm")
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_title(title + " (omni bases)", fontsize=10)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("minimum distance (mm), coal")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
