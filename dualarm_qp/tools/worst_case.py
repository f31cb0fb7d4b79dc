"""``dualarm-qp bench --worst``: the tick's worst case on adversarial starts and targets.

The main bench times one smooth teleoperation workload. A loop is only as good as its slowest
tick, so this one drives the controller where its tick is hardest, in closed loop
(``q <- integrate(q, v, dt)``, dt = 1 ms), from each of these starts, for every base type,
hierarchy and solver:

- ``interpenetrating``: random configurations whose arms interpenetrate by more than 5 cm (the
  first three such seeds of ``system.random_configuration``), holding still;
- ``through the arm``: B's tool target 12 cm behind A's flange (through A's wrist), and B moved
  so that its forearm lands on A's end-effector: the collision rows against a hard task;
- ``singular``: B's tool target 0.6 m beyond reach with A's end-effector target 0.6 m the other
  way (both arms stretched), and A's wrist started at q5 = 0 with a target across it;
- ``outside limits``: every arm joint started 0.1 rad beyond a position limit, holding still.

Each episode gets a fresh default [`Controller`][dualarm_qp.control.controller.Controller]
(collision avoidance on, the default ``tick_budget`` of 0.8 dt): what a user runs. A row per
hierarchy and solver gathers its episodes' ticks: median, p99, p99.9, max, the ticks over 1 ms and
over 5 ms, the safe stops (a timeout is the deadline or a cap doing its job), and the largest
fraction of an iteration cap any solve used.

Beside the rows, the machine's own jitter: after every controller tick, a fixed piece of numpy
work about as long (the main bench's ``floor fixed work``) is timed the same way, so a slow
moment of the machine shows in both. The garbage collector stays on, as in a real loop, after
``gc.freeze()`` of everything built at start-up; every collection during the timed ticks is
counted and timed (``gc.callbacks``), and so is the net number of memory blocks a tick leaves
allocated (``sys.getallocatedblocks``), the hot path's allocation that outlives it.
"""

from __future__ import annotations

import gc
import json
import sys
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from dualarm_qp.control.controller import Controller
from dualarm_qp.errors import DualArmError
from dualarm_qp.preset import load_system
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.tools.bench_runners import JitterFloor
from dualarm_qp.tools.machine import machine, machine_line

SOLVERS = ("daqp", "proxsuite", "osqp")
HIERARCHIES = ("weighted", "strict")
TICKS = 400  # per episode
DT = 1e-3


@dataclass
class Episode:
    """One adversarial start: a name, q0, and the targets (None: hold the measured pose)."""

    case: str
    base: str
    q0: np.ndarray
    relative: pin.SE3 | None = None
    reference: pin.SE3 | None = None


def _offset(T: pin.SE3, dp) -> pin.SE3:
    return pin.SE3(T.rotation, T.translation + np.asarray(dp, float))


def interpenetrating_seeds(system, n: int = 3, depth: float = -0.05) -> list[int]:
    """The first ``n`` seeds whose random configuration interpenetrates by more than ``depth``."""
    seeds, seed = [], 0
    while len(seeds) < n:
        q = system.random_configuration(np.random.default_rng(seed))
        if system.min_distance(q)[0] < depth:
            seeds.append(seed)
        seed += 1
    return seeds


def episodes(base: str) -> list[Episode]:
    """The adversarial starts of one base type (see
    [the module docstring][dualarm_qp.tools.worst_case])."""
    from dualarm_qp.collision import CollisionModel

    system = load_system(base=base)
    q = system.neutral()
    T23 = system.relative_pose(q)
    out = [
        Episode("interpenetrating", base, system.random_configuration(np.random.default_rng(s)))
        for s in interpenetrating_seeds(system)
    ]
    out.append(Episode("through the arm", base, q, pin.SE3(T23.rotation, np.array([0, 0, -0.12]))))
    cm = CollisionModel(system)
    cm.place(q)
    forearm = cm.geom_data.oMg[cm.names.index("B.link3")].translation
    kin = system.update(q, system.new_kinematics())
    m2 = kin.R02.T @ (forearm - kin.p02)
    out.append(Episode("through the arm", base, q, pin.SE3(T23.rotation, T23.translation - m2)))
    T02 = system.reference_pose(q)
    out.append(Episode("singular", base, q, _offset(T23, [0, 0, 0.6]), _offset(T02, [-0.6, 0, 0])))
    qw = q.copy()
    qw[system.q_arm_a.start + 4] = 0.0  # A's wrist singular (UR5 q5 = 0)
    out.append(Episode("singular", base, qw, _offset(system.relative_pose(qw), [0.05, 0.05, 0])))
    lo, hi = system.position_limits()
    qo = q.copy()
    for qs in (system.q_arm_a, system.q_arm_b):
        for i in range(qs.start, qs.stop):
            # Past the nearer limit, by 0.1 rad.
            qo[i] = hi[i] + 0.1 if hi[i] - q[i] < q[i] - lo[i] else lo[i] - 0.1
    out.append(Episode("outside limits", base, qo))
    return out


class _GcWatch:
    """Counts and times the collections that run while it is on."""

    def __init__(self):
        self.count = 0
        self.longest = 0.0
        self.total = 0.0
        self._t0 = 0.0
        self.on = False

    def __call__(self, phase: str, info: dict) -> None:
        if not self.on:
            return
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            dt = time.perf_counter() - self._t0
            self.count += 1
            self.total += dt
            self.longest = max(self.longest, dt)


def _stops(r: dict) -> str:
    """A row's safe stops (of which timeouts), and its deadline holds (the last command held,
    decaying, instead of a stop:
    `_deadline_hold`)."""
    if "safe_stops" not in r:
        return "-"
    held = f", {r['deadline_holds']} held" if r.get("deadline_holds") else ""
    return f"{r['safe_stops']} ({r['timeouts']}){held}"


def _stats(name: str, ns: np.ndarray, **extra) -> dict:
    us = ns / 1e3
    row = {
        "name": name,
        "ticks": int(us.size),
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "over_1ms": int((us > 1000).sum()),
        "over_5ms": int((us > 5000).sum()),
    }
    row.update(extra)
    return row


def run(
    ticks: int = TICKS,
    solvers=SOLVERS,
    hierarchies=HIERARCHIES,
    bases=BASE_TYPES,
    progress=None,
) -> dict:
    """Every episode under every (hierarchy, solver); one row each, and the floor row."""
    plan = [ep for base in bases for ep in episodes(base)]
    systems = {b: load_system(base=b) for b in bases}
    floor = JitterFloor().tick  # the main bench's jitter floor: the same work, timed alike
    gc_watch = _GcWatch()
    rows = []
    floor_ns: list[int] = []
    clock = time.perf_counter_ns
    gc.callbacks.append(gc_watch)
    try:
        for hierarchy in hierarchies:
            for solver in solvers:
                if progress:
                    progress(f"worst case: {hierarchy} {solver}")
                ns: list[int] = []
                stops = timeouts = holds = 0
                frac = 0.0
                blocks = 0
                # A real loop freezes what start-up built: the collector never scans it.
                gc.collect()
                gc.freeze()
                for ep in plan:
                    system = systems[ep.base]
                    # Built (with its warm-up tick) right before its episode, as a loop starts.
                    ctrl = Controller(system, dt=DT, hierarchy=hierarchy, solver=solver)
                    if ep.relative is not None:
                        ctrl.set_relative_target(ep.relative)
                    if ep.reference is not None:
                        ctrl.set_reference_target(ep.reference)
                    q = ep.q0.copy()
                    gc_watch.on = True
                    b0 = sys.getallocatedblocks()
                    for _ in range(ticks):
                        t0 = clock()
                        v = ctrl.step(q)
                        t1 = clock()
                        floor(None)
                        t2 = clock()
                        ns.append(t1 - t0)
                        floor_ns.append(t2 - t1)
                        frac = max(frac, ctrl.last.iteration_fraction)
                        q = system.integrate(q, v, DT)
                    blocks += sys.getallocatedblocks() - b0
                    gc_watch.on = False
                    stops += ctrl.last.failures
                    timeouts += ctrl.last.timeouts
                    holds += ctrl.last.deadline_holds
                gc.unfreeze()
                rows.append(
                    _stats(
                        f"{hierarchy} {solver}", np.asarray(ns, dtype=np.int64),
                        hierarchy=hierarchy, solver=solver, safe_stops=int(stops),
                        timeouts=int(timeouts), deadline_holds=int(holds),
                        iteration_fraction=float(frac),
                        net_blocks_per_tick=blocks / max(1, len(ns)),
                        first_tick_max_us=float(
                            np.asarray(ns, dtype=np.int64)[::ticks].max() / 1e3
                        ),
                    )
                )  # fmt: skip
    finally:
        gc.callbacks.remove(gc_watch)
    floor_row = _stats("floor fixed work (machine jitter)", np.asarray(floor_ns, np.int64))
    return {
        "ticks_per_episode": ticks,
        "episodes": [{"case": e.case, "base": e.base} for e in plan],
        "rows": rows,
        "floor": floor_row,
        "gc": {
            "collections": gc_watch.count,
            "longest_us": gc_watch.longest * 1e6,
            "total_ms": gc_watch.total * 1e3,
        },
        "goals": goals(rows, floor_row),
        "machine": machine(),
    }


def goals(rows: list[dict], floor: dict) -> dict:
    """The issue's goals, measured (never asserted: this machine is noisy)."""
    worst = max(r["max_us"] for r in rows)
    over = sum(r["over_5ms"] for r in rows)
    p999 = {r["name"]: r["p999_us"] for r in rows}
    ratio = worst / floor["max_us"]
    return {
        "no_tick_over_5ms": {"value": over, "ok": over == 0},
        "p999_le_1ms": {"value": p999, "ok": max(p999.values()) <= 1000},
        "max_le_3x_floor_max": {"value": ratio, "ok": ratio <= 3},
    }


def _print(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if not con.is_terminal:
        con = Console(width=130)
    m = result["machine"]
    t = Table(
        title=f"Worst case: {len(result['episodes'])} adversarial episodes of "
        f"{result['ticks_per_episode']} ticks per row (dt = 1 ms, default controller)",
        caption=f"{m['processor']}, {m['cpus']} CPUs, load {m['loadavg']}",
    )
    cols = ("row", "median µs", "p99 µs", "p99.9 µs", "max µs", "> 1 ms", "> 5 ms",
            "safe stops (timeouts), holds", "cap used")  # fmt: skip
    for col in cols:
        t.add_column(col, justify="left" if col == "row" else "right")
    for r in [*result["rows"], result["floor"]]:
        stops = _stops(r)
        frac = f"{r['iteration_fraction']:.0%}" if "iteration_fraction" in r else "-"
        t.add_row(
            r["name"], f"{r['median_us']:.0f}", f"{r['p99_us']:.0f}", f"{r['p999_us']:.0f}",
            f"{r['max_us']:.0f}", str(r["over_1ms"]), str(r["over_5ms"]), stops, frac,
        )  # fmt: skip
    con.print(t)
    g = result["gc"]
    con.print(
        f"Garbage collections during the timed ticks: {g['collections']}, longest "
        f"{g['longest_us']:.0f} µs, {g['total_ms']:.1f} ms in all"
    )
    for k, v in result["goals"].items():
        val = v["value"]
        if isinstance(val, dict):
            val = f"worst {max(val.values()):.0f} µs"
        elif isinstance(val, float):
            val = f"{val:.2f}"
        con.print(f"  {k}: {val} {'met' if v['ok'] else 'NOT MET'}", markup=False)


def markdown(result: dict) -> str:
    out = [
        f"{len(result['episodes'])} adversarial episodes x {result['ticks_per_episode']} ticks "
        "per row; " + machine_line(result["machine"]),
        "",
        "| row | median µs | p99 µs | p99.9 µs | max µs | ticks > 1 ms | ticks > 5 ms | "
        "safe stops (timeouts), holds | most of a cap used |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in [*result["rows"], result["floor"]]:
        stops = _stops(r)
        frac = f"{r['iteration_fraction']:.0%}" if "iteration_fraction" in r else "-"
        out.append(
            f"| {r['name']} | {r['median_us']:.0f} | {r['p99_us']:.0f} | {r['p999_us']:.0f} | "
            f"{r['max_us']:.0f} | {r['over_1ms']} | {r['over_5ms']} | {stops} | {frac} |"
        )
    g = result["gc"]
    out += ["", f"Garbage collections during the timed ticks: {g['collections']} "
            f"(longest {g['longest_us']:.0f} µs)."]  # fmt: skip
    return "\n".join(out) + "\n"


def main(args) -> int:
    ticks = int(getattr(args, "worst_ticks", TICKS))
    if ticks < 1:
        raise DualArmError(f"argument '--worst-ticks' must be >= 1, got {ticks}")
    as_json = bool(getattr(args, "json", False))
    progress = None if as_json else (lambda msg: print(f"... {msg}", file=sys.stderr, flush=True))
    result = run(ticks=ticks, progress=progress)
    if as_json:
        print(json.dumps(result))
    elif getattr(args, "markdown", False):
        print(markdown(result), end="")
    else:
        _print(result)
    return 0
