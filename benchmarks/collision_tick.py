"""Weighted-mode tick time with collision rows: 0, 5 and 20 active pairs, against no collision.

    python benchmarks/collision_tick.py [--ticks N] [--preset NAME] [--base omni]

The robot holds the preset's neutral pose under a relative target 5 cm away (so the relative
task has work to do), and the influence distance ``d_i`` is set between the N-th and (N+1)-th
smallest pair distance there, so exactly N pairs get a row. The QP always carries
``max_pairs = 20`` collision rows (unused ones trivial). Every configuration runs in the same
process, and is timed two ways, each over ``--ticks`` ticks:

- ``rounds``: in rounds of 300 ticks per controller, the controllers taking turns round by
  round, as ``dualarm-qp bench`` runs its rows (a control loop runs one controller, tick
  after tick);
- ``per tick``: the controllers taking turns tick by tick, so every tick starts with the
  other four controllers' data in the caches (a pessimistic, cold-cache figure).

Medians of ``ctrl.last.tick_time`` and of the collision limit's own share (broad phase,
distances, rows), in the rounds protocol.
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import time

import numpy as np
import pinocchio as pin

import dualarm_qp as dq
from dualarm_qp.collision import CollisionConfig, CollisionModel
from dualarm_qp.control.limits import BaseVelocityLimit, JointPositionLimit, JointVelocityLimit
from dualarm_qp.control.limits.collision import CollisionLimit

COUNTS = (0, 5, 20)


def d_i_for(system, q: np.ndarray, n: int, d_s: float) -> float:
    """An influence distance that puts exactly n pairs within reach at q."""
    cm = CollisionModel(system, CollisionConfig(d_s=d_s, d_i=10.0))
    cm.place(q)
    d = np.sort([cm.exact(k) for k in range(len(cm.pairs))])
    if n == 0:
        return max(d_s + 1e-3, 0.5 * (d_s + d[0]))
    return 0.5 * (d[n - 1] + d[n])


def controllers(system, q):
    base = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]
    off = {"collision": False} if "collision" in inspect.signature(dq.Controller).parameters else {}
    out = {"no collision": dq.Controller(system, dt=1e-3, limits=list(base), **off)}
    d_s = CollisionConfig().d_s
    for n in COUNTS:
        lim = CollisionLimit(d_s=d_s, d_i=d_i_for(system, q, n, d_s), max_pairs=20)
        out[f"{n} pairs"] = dq.Controller(system, dt=1e-3, limits=[*base, lim])
    return out


def _timed(f, out: list[float]):
    def wrapper(*args):
        t0 = time.perf_counter()
        f(*args)
        out.append(time.perf_counter() - t0)

    return wrapper


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--preset", default="dual_ur5_omni")
    ap.add_argument("--base", default="omni")
    args = ap.parse_args(argv)
    system = dq.load_system(args.preset, base=args.base)
    q = system.neutral()
    T = system.relative_pose(q)
    target = pin.SE3(T.rotation, T.translation + np.array([0.05, 0.0, 0.0]))
    ctrls = controllers(system, q)
    times: dict[str, list[float]] = {k: [] for k in ctrls}
    active: dict[str, int] = {}
    for c in ctrls.values():
        c.set_relative_target(target)
        for _ in range(50):  # warm-up: solver workspaces, caches
            c.step(q)
    row_times: dict[str, list[float]] = {k: [] for k in ctrls}
    for name, c in ctrls.items():  # time the collision rows inside the tick too
        for lim in c.limits:
            if isinstance(lim, CollisionLimit):
                lim.inequalities = _timed(lim.inequalities, row_times[name])
    cold: dict[str, list[float]] = {k: [] for k in ctrls}
    share: dict[str, list[float]] = {k: [] for k in ctrls}
    per_round = 300
    # The two protocols alternate block by block, so a change in the machine's speed (a
    # shared VM's) hits both alike.
    for _ in range(max(1, args.ticks // per_round)):
        for name, c in ctrls.items():
            n = len(row_times[name])
            for _ in range(per_round):
                c.step(q)
                times[name].append(c.last.tick_time)
            share[name] += row_times[name][n:]
        for _ in range(per_round):
            for name, c in ctrls.items():
                c.step(q)
                cold[name].append(c.last.tick_time)
    for name, c in ctrls.items():
        lims = [lim for lim in c.limits if isinstance(lim, CollisionLimit)]
        active[name] = len(lims[0].active_pairs) if lims else 0
    solver = next(iter(ctrls.values()))._solver_arg
    print(f"{system.name} ({args.base}), weighted, {solver}, {args.ticks} ticks, median tick:")
    print(f"  {'':>13}   {'rounds':>10}   {'per tick':>10}   {'collision rows':>14}   active rows")
    for name, t in times.items():
        med, med_cold = statistics.median(t), statistics.median(cold[name])
        rows = statistics.median(share[name]) * 1e6 if share[name] else 0.0
        print(
            f"  {name:>13}: {med * 1e6:7.1f} us   {med_cold * 1e6:7.1f} us   {rows:11.1f} us"
            f"   {active[name]}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
