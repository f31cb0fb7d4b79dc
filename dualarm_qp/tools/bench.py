"""``dualarm-qp bench``: the controller's tick against pink on the same work, and the floor.

One fixed teleoperation workload ([`Workload`][dualarm_qp.tools.bench_runners.Workload]): the
default 18-DoF system, a relative target drawing a circle in A's end-effector frame {2} while
rocking about the tool axis, and a reference target (A's end-effector in the world) drawing a
slower circle, both with feed-forward; posture, base regularisation and damping; joint
position, joint velocity and base velocity limits. Every row runs that workload in closed loop
(``q <- integrate(q, v, dt)``) and times one *tick*: setting both targets and computing ``v``
from ``q``.

Rows:

- ``ours <hierarchy> <solver>``: [`Controller`][dualarm_qp.control.controller.Controller] for each
  solver (proxsuite, daqp, osqp) and hierarchy (weighted, strict), with collision avoidance off
  (``collision=False``: pink's problem has none); one more row, ``... +collision``, is the default
  controller with it on, to show what it costs;
- ``pink <solver>``: pink's ``solve_ik`` (daqp and proxqp) on ONE Pinocchio model holding both
  robots ([`combined_model`][dualarm_qp.tools.bench_runners.combined_model]), with the same tasks,
  weights and limits ([`PinkRunner`][dualarm_qp.tools.bench_runners.PinkRunner]; the mapping is
  written there);
- ``floor ...``: Pinocchio kinematics and Jacobians of both arms only, and the QP solve only
  (the weighted controller's own QPs replayed into a warm-started dense proxsuite QP, and
  into daqp); and a fixed piece of numpy work about as long as our tick, whose p99 / median
  is the machine's own jitter ([`JitterFloor`][dualarm_qp.tools.bench_runners.JitterFloor]).

Timing is ``time.perf_counter_ns`` around each tick (and, for ours and pink, around the part
after the targets are set: the "step"), after a warm-up; the rows are run in
interleaved rounds so that a load change on a shared machine hits every row alike. The
garbage collector stays on (a real control loop has it too); p99 and max show its cost.

The workload, the runners, the floors and the timing harness are
[`dualarm_qp.tools.bench_runners`][dualarm_qp.tools.bench_runners]; the printed and Markdown tables,
[`dualarm_qp.tools.bench_report`][dualarm_qp.tools.bench_report].

"Same work, shown" ([`agreement`][dualarm_qp.tools.bench.agreement]): our weighted controller and
pink, from the same state, with the same targets (no feed-forward: pink's tasks have none), must
give the same velocity and the same task errors after N ticks.
"""

from __future__ import annotations

import gc
import inspect
import json
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.control.controller import Controller
from dualarm_qp.control.tasks import (
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
)
from dualarm_qp.errors import DualArmError
from dualarm_qp.preset import load_system
from dualarm_qp.robot import Robot, make_base
from dualarm_qp.system import DualArmSystem
from dualarm_qp.tools.bench_report import markdown, print_tables
from dualarm_qp.tools.bench_runners import (
    ROUNDS,
    WARMUP,
    JitterFloor,
    KinematicsFloor,
    OursRunner,
    PinkRunner,
    QPFloor,
    Workload,
    measure,
    pink_missing,
    run_ticks,
    stats,
)
from dualarm_qp.tools.machine import machine

SOLVERS = ("proxsuite", "daqp", "osqp")
HIERARCHIES = ("weighted", "strict")
PINK_SOLVERS = ("daqp", "proxqp")
DEFAULT_TICKS = 3000
# Agreement of our weighted solution and pink's (see :func:`agreement`).
AGREE_TICKS = 500
AGREE_TOL_V = 1e-6  # max |v_ours - v_pink| on any tick, rad/s or m/s
AGREE_TOL_ERR = 1e-7  # |task error ours - task error pink| after AGREE_TICKS, m or rad
MEMORY_TOL_BYTES = 64 * 1024  # traced change over the --memory run that still counts as none
# The circle's tracking (see :func:`circle_tracking`): one turn of the reference circle.
CIRCLE_TICKS = 4000


def main_table(ticks: int, warmup: int = WARMUP, rounds: int = ROUNDS, progress=None) -> dict:
    """The rows of the comparison table (ours x solvers x hierarchies, pink, floor)."""
    system = load_system()
    wl = Workload.for_system(system)
    runners = []
    record = max(ticks + warmup, 1)
    for h in HIERARCHIES:
        for s in SOLVERS:
            runners.append(
                OursRunner(
                    system, wl, h, s, record=record if (h, s) == ("weighted", "proxsuite") else 0
                )
            )
    if "collision" in inspect.signature(Controller).parameters:
        # Not in pink's problem: one extra row for what collision avoidance costs.
        runners.append(OursRunner(system, wl, "weighted", None, collision=True))
    missing = pink_missing()
    if missing is None:
        # pink runs without feed-forward (its tasks take none): the same targets otherwise.
        wl_pink = Workload.for_system(system, feedforward=False)
        pink_runners = [PinkRunner(system, wl_pink, s, runners[0].ctrl) for s in PINK_SOLVERS]
    else:
        pink_runners = []
    # Run ours first (the QP floor replays what the weighted proxsuite row solved).
    all_times = measure(runners, wl, ticks, warmup, rounds)
    if progress:
        progress("ours done")
    pink_times = measure(pink_runners, wl_pink, ticks, warmup, rounds) if pink_runners else []
    if progress:
        progress("pink done")
    floors = [
        KinematicsFloor(system, runners[0].qps),
        QPFloor(runners[0].qps, "proxsuite"),
        QPFloor(runners[0].qps, "daqp"),
        JitterFloor(),
    ]
    floor_times = measure(floors, wl, ticks, warmup, rounds)
    rows = []
    for r, ns in zip(runners, all_times, strict=True):
        failures = int(r.ctrl.last.failures)
        rows.append(
            stats(
                r.name, ns, kind="ours", hierarchy=r.ctrl.hierarchy, solver=r.solver,
                collision=r.collision, failures=failures,
            )
        )  # fmt: skip
    for r, ns in zip(pink_runners, pink_times, strict=True):
        rows.append(stats(r.name, ns, kind="pink", solver=r.solver))
    for r, ns in zip(floors, floor_times, strict=True):
        rows.append(stats(r.name, ns, kind="floor"))
    pink_rows = [r for r in rows if r["kind"] == "pink"]
    best_pink = min(pink_rows, key=lambda r: r["median_us"]) if pink_rows else None
    for r in rows:
        r["speedup_vs_pink"] = best_pink["median_us"] / r["median_us"] if best_pink else None
    ours_w = [
        r
        for r in rows
        if r["kind"] == "ours" and r["hierarchy"] == "weighted" and not r["collision"]
    ]
    best_ours = min(ours_w, key=lambda r: r["median_us"])
    return {
        "nv": system.nv,
        "rows": rows,
        "speedup_vs_pink": best_ours["speedup_vs_pink"],
        "speedup_row": best_ours["name"],
        "best_pink": best_pink["name"] if best_pink else None,
        "pink_missing": missing,
    }


_STUB_DIR: tempfile.TemporaryDirectory | None = None  # removed at interpreter exit


def _one_arm_system(base: str = "omni") -> DualArmSystem:
    """Robot A alone, in the dual-arm API: robot B is a two-joint stand-in (the library needs
    two robots; a one-joint arm trips ``Robot.update``, whose 6x1 Jacobian comes back from
    Pinocchio as a (6,) vector), on a fixed base, with no task on it. The stub's URDF stays on
    disk for the life of the process: the system may read it again (collision geometry)."""
    global _STUB_DIR
    full = load_system(base=base)
    if _STUB_DIR is None:
        _STUB_DIR = tempfile.TemporaryDirectory(prefix="dualarm-bench-")
    urdf = Path(_STUB_DIR.name) / "stub.urdf"
    urdf.write_text(
        '<robot name="stub"><link name="root"/><link name="mid"/><link name="tip"/>'
        '<joint name="j1" type="revolute"><parent link="root"/><child link="mid"/>'
        '<origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>'
        '<limit lower="-3" upper="3" velocity="3" effort="1"/></joint>'
        '<joint name="j2" type="revolute"><parent link="mid"/><child link="tip"/>'
        '<origin xyz="0 0 0.1"/><axis xyz="0 1 0"/>'
        '<limit lower="-3" upper="3" velocity="3" effort="1"/></joint></robot>'
    )
    stub = Robot("robot_b", urdf, "tip", make_base("fixed", (5.0, 0.0, 0.0)), pin.SE3.Identity())
    return DualArmSystem(full.robot_a, stub, name="one_arm")


def scaling_table(ticks: int, warmup: int = WARMUP, rounds: int = ROUNDS) -> list[dict]:
    """How the weighted tick (default solver) grows with size, same workload shape on each."""

    def a_only():
        return [FramePoseTask(), PostureTask(), BaseRegularizationTask(), DampingTask()]

    cases = [
        ("two 6-DOF arms, omni bases, all tasks (default)", load_system(), None),
        ("one arm (A on its omni base; B a 2-joint stub)", _one_arm_system(), a_only),
        ("fixed bases", load_system(base="fixed"), None),
        ("diff-drive bases", load_system(base="diff_drive"), None),
        ("6-DOF + 7-DOF arms (ur5_srs7_omni)", load_system("ur5_srs7_omni"), None),
        (
            "relative task only (+1e-4 damping)",
            load_system(),
            lambda: [RelativePoseTask(), DampingTask()],
        ),
        ("one robot, two arms (mobile_bimanual)", load_system("mobile_bimanual"), None),
    ]
    from dualarm_qp.preset import preset_info

    if next(p for p in preset_info() if p["name"] == "pr2")["available"]:  # the robots extra
        cases.append(("one robot, two arms (pr2, vendor URDF)", load_system("pr2"), None))
    runners = []
    for label, system, tasks in cases:
        wl = Workload.for_system(system)
        tasks = tasks() if tasks else None
        runners.append(OursRunner(system, wl, "weighted", None, tasks=tasks, name=label))
    # Each case has its own targets (from its own start pose).
    times = measure(runners, [r.workload for r in runners], ticks, warmup, rounds)
    rows = []
    for r, ns in zip(runners, times, strict=True):
        m = int(r.ctrl.problem.M.shape[0])
        rows.append(stats(r.name, ns, nv=r.system.nv, task_rows=m, solver=r.solver))
    base = rows[0]["median_us"]
    for row in rows:
        row["ratio_vs_default"] = row["median_us"] / base
    return rows


# -- same work, shown --------------------------------------------------------------------------
def _make(cls, **kw):
    """``cls(**kw)`` without the keywords this version of ``cls`` does not take."""
    params = inspect.signature(cls).parameters
    return cls(**{k: v for k, v in kw.items() if k in params})


def agreement(ticks: int = AGREE_TICKS, solver: str = "daqp") -> dict:
    """Our weighted controller and pink from the same state with the same targets, side by side.

    Both run the workload without feed-forward (pink's tasks have none) and with the target rate
    limiter of our pose tasks off (``max_target_speed=None``, so the target each task sees is the
    commanded one on both sides; the workload never moves faster than that limiter anyway), and with
    our pose tasks' Levenberg-Marquardt damping off (``lm_damping=0``): ours starts past its
    thresholds (2 cm, 0.1 rad), pink's (``lm_damping``, 0 by default) has none, so the two cannot be
    made equal; both are zero here ([`circle_tracking`][dualarm_qp.tools.bench.circle_tracking]
    shows that the default damping leaves this near work undamped). Our controller uses proxsuite;
    pink ``solver`` (daqp by default: an exact active set). Reported: the largest |v_ours - v_pink|
    over all ticks (velocities mapped between the two models), and each task error after ``ticks``
    ticks on both sides, measured by our kinematics from each side's own final q.
    """
    system = load_system()
    wl = Workload.for_system(system, feedforward=False)
    tasks = [
        _make(RelativePoseTask, max_target_speed=None, lm_damping=0.0),
        _make(FramePoseTask, max_target_speed=None, lm_damping=0.0),
        PostureTask(),
        BaseRegularizationTask(),
        DampingTask(),
    ]
    # pink's rows are the tangent at the tick's start: ours are made the same (first order;
    # the default carries them to the tick's midpoint, dualarm_qp.control.tick_motion).
    ours = OursRunner(system, wl, "weighted", "proxsuite", tasks=tasks, tick_motion="first_order")
    theirs = PinkRunner(system, wl, solver, ours.ctrl)
    cm = theirs.cm
    # pink with proxqp, from the same state each tick: how close its default tolerances get.
    loose = PinkRunner(system, wl, "proxqp", ours.ctrl)
    dv = dv_loose = 0.0
    for _ in range(ticks):
        tg = wl.targets(ours.k)
        ours.tick(tg)
        theirs.tick(tg)
        loose.q = theirs.q
        loose.tick(tg)
        dv = max(dv, float(np.abs(ours.v - cm.from_v(theirs.v)).max()))
        dv_loose = max(dv_loose, float(np.abs(theirs.v - loose.v).max()))
        ours.advance()
        theirs.advance()
    T23, _, T02, _ = wl.targets(ticks)

    def errors(q):
        e_rel = pin.log6(T23.actInv(system.relative_pose(q))).vector
        e_ref = pin.log6(T02.actInv(system.reference_pose(q))).vector
        return {
            "relative_position_m": float(np.linalg.norm(e_rel[:3])),
            "relative_rotation_rad": float(np.linalg.norm(e_rel[3:])),
            "reference_position_m": float(np.linalg.norm(e_ref[:3])),
            "reference_rotation_rad": float(np.linalg.norm(e_ref[3:])),
        }

    q_pink = cm.from_q(theirs.q, ours.q)
    e_ours, e_pink = errors(ours.q), errors(q_pink)
    derr = max(abs(e_ours[k] - e_pink[k]) for k in e_ours)
    dq_ = float(np.abs(ours.q - q_pink).max())
    return {
        "ticks": ticks,
        "pink_solver": f"pink {solver}",
        "ours": e_ours,
        "pink": e_pink,
        "max_error_difference": derr,
        "max_velocity_difference": dv,
        "max_configuration_difference": dq_,
        "pink_proxqp_vs_pink_daqp_max_velocity_difference": dv_loose,
        "tolerance_error": AGREE_TOL_ERR,
        "tolerance_velocity": AGREE_TOL_V,
        "agree": bool(derr <= AGREE_TOL_ERR and dv <= AGREE_TOL_V),
    }


def circle_tracking(ticks: int = CIRCLE_TICKS, solver: str = "daqp") -> dict:
    """How closely A's end-effector follows the circle: the reference task's position error
    ``|0p2 - 0p2*|`` (m) over ``ticks`` ticks (by default one turn of the reference circle),
    RMS and max, each tick's q against the target of the tick it reached.

    Rows, all from the same start on the same targets: our default controller (its tasks as
    they come: target rate limiter, Levenberg-Marquardt damping, midpoint rows) with and
    without feed-forward; the same without feed-forward and with the pose tasks' damping off
    (``lm_damping=0``); and pink ``solver`` (no feed-forward: its tasks take none), when pink
    is installed. The first two without feed-forward should be equal: the circle is near, and
    a near target should not be damped.
    """
    system = load_system()
    rows = []

    def run_one(name, runner, wl):
        errs = np.empty(ticks)
        for k in range(ticks):
            runner.tick(wl.targets(runner.k))
            runner.advance()
            q = runner.q if runner.kind == "ours" else runner.cm.from_q(runner.q, system.neutral())
            p_star = wl.targets(runner.k)[2].translation
            errs[k] = float(np.linalg.norm(system.reference_pose(q).translation - p_star))
        rows.append(
            {
                "name": name,
                "rms_m": float(np.sqrt(np.mean(errs**2))),
                "max_m": float(errs.max()),
                "failures": int(runner.ctrl.last.failures) if runner.kind == "ours" else 0,
            }
        )
        return runner

    wl_ff = Workload.for_system(system)
    wl = Workload.for_system(system, feedforward=False)
    run_one("ours default, feed-forward", OursRunner(system, wl_ff, "weighted", None), wl_ff)
    ours = run_one("ours default", OursRunner(system, wl, "weighted", None), wl)
    no_lm = [
        _make(RelativePoseTask, lm_damping=0.0),
        _make(FramePoseTask, lm_damping=0.0),
        PostureTask(),
        BaseRegularizationTask(),
        DampingTask(),
    ]
    run_one("ours lm_damping=0", OursRunner(system, wl, "weighted", None, tasks=no_lm), wl)
    if pink_missing() is None:
        run_one(f"pink {solver}", PinkRunner(system, wl, solver, ours.ctrl), wl)
    return {"ticks": ticks, "rows": rows}


# -- memory --------------------------------------------------------------------------------
def memory_growth(
    ticks: int = 100_000, warmup: int = 1000, top: int = 5, samples: int = 20
) -> dict:
    """Traced Python memory of the default controller (default solver, collision avoidance as
    the controller has it by default) over ``ticks`` ticks (tracemalloc).

    Untraced warm-up first (solver workspaces, caches), then tracing starts and one tenth of
    ``ticks`` (at least 100) runs before the baseline. Growth is the traced size after
    ``ticks`` more ticks minus the baseline; ``samples`` checkpoints in between give the
    range and the least-squares trend (bytes per 1k ticks), which is what a leak shows as.
    The traced size first fills by ~10-15 kB over the first few thousand traced ticks
    (interpreter free lists and caches, attributed to the lines that first allocated them) and
    then stays flat, so a bounded range, not zero, is "no growth".
    """
    system = load_system()
    wl = Workload.for_system(system)
    # The default controller, without its deadline: tracemalloc slows every allocation, and
    # the run measures memory, not time.
    r = OursRunner(system, wl, solver=None, collision=None, tick_budget=None)
    run_ticks(r, wl, warmup, [], timed=False)
    gc.collect()
    tracemalloc.start(1)
    try:
        run_ticks(r, wl, max(100, ticks // 10), [], timed=False)
        # Preallocated, so that recording the checkpoints allocates nothing that stays.
        marks = np.array([ticks * i // samples for i in range(samples + 1)], dtype=np.int64)
        sizes = np.zeros(samples + 1, dtype=np.int64)
        gc.collect()
        start_snap = tracemalloc.take_snapshot()
        start, _ = tracemalloc.get_traced_memory()
        sizes[0] = start
        t0 = time.perf_counter()
        for i in range(1, samples + 1):
            run_ticks(r, wl, int(marks[i] - marks[i - 1]), [], timed=False)
            gc.collect()
            sizes[i] = tracemalloc.get_traced_memory()[0]
        wall = time.perf_counter() - t0
        end, peak = tracemalloc.get_traced_memory()
        end_snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    diff = end_snap.compare_to(start_snap, "lineno")
    growers = [
        {
            "where": str(d.traceback[0]),
            "size_diff_bytes": int(d.size_diff),
            "count_diff": int(d.count_diff),
        }
        for d in diff[:top]
        if d.size_diff > 0
    ]
    slope = float(np.polyfit(marks, sizes, 1)[0]) if samples else 0.0
    return {
        "ticks": ticks,
        "start_bytes": int(start),
        "end_bytes": int(end),
        "growth_bytes": int(end - start),
        "range_bytes": int(sizes.max() - sizes.min()),
        "trend_per_1k_ticks_bytes": slope * 1000.0,
        "peak_bytes": int(peak),
        "growth_per_1k_ticks_bytes": (end - start) * 1000.0 / ticks,
        "checkpoints": np.column_stack([marks, sizes]).tolist(),
        "top_growth": growers,
        "wall_s": wall,
        "failures": int(r.ctrl.last.failures),
    }


def goals(table: dict, memory: dict | None) -> dict:
    """The issue's goals, as measured in this run (reported, never asserted)."""
    rows = [r for r in table["rows"] if r["kind"] == "ours" and not r.get("collision")]
    best = {
        h: min((r for r in rows if r["hierarchy"] == h), key=lambda r: r["median_us"])
        for h in HIERARCHIES
    }
    w, st = best["weighted"], best["strict"]
    sp = table["speedup_vs_pink"]
    out = {
        "weighted_median_le_80us": {
            "row": w["name"],
            "value": w["median_us"],
            "ok": w["median_us"] <= 80,
        },
        "strict_median_le_150us": {
            "row": st["name"],
            "value": st["median_us"],
            "ok": st["median_us"] <= 150,
        },
        "speedup_ge_5x": {
            "row": table["speedup_row"],
            "value": sp,
            "ok": sp is not None and sp >= 5,
        },
        "p99_le_3x_median": {
            "value": {r["name"]: r["p99_us"] / r["median_us"] for r in rows},
            "ok": all(r["p99_us"] <= 3 * r["median_us"] for r in best.values()),
            "judged_on": [b["name"] for b in best.values()],
        },
    }
    if memory is not None:
        # "No growth": the traced size stays within MEMORY_TOL_BYTES of the baseline at every
        # checkpoint. One leaked 3-vector (112 B) per tick would be ~11 MB over 100k ticks; one
        # per 100 ticks, ~110 kB.
        worst = max(abs(b - memory["start_bytes"]) for _, b in memory["checkpoints"])
        out["no_memory_growth"] = {"value": memory["growth_bytes"], "ok": worst < MEMORY_TOL_BYTES}
    return out


def run(
    ticks: int = DEFAULT_TICKS,
    warmup: int = WARMUP,
    rounds: int = ROUNDS,
    scaling: bool = True,
    agree_ticks: int = AGREE_TICKS,
    memory_ticks: int | None = None,
    progress=None,
    circle_ticks: int = CIRCLE_TICKS,
) -> dict:
    """Everything ``dualarm-qp bench`` reports, as one dict (the ``--json`` object)."""
    result = main_table(ticks, warmup, rounds, progress)
    result["ticks"] = ticks
    result["warmup"] = warmup
    result["rounds"] = rounds
    if progress:
        progress("scaling")
    result["scaling"] = scaling_table(ticks, warmup, rounds) if scaling else []
    if progress:
        progress("agreement")
    result["agreement"] = agreement(agree_ticks) if result["pink_missing"] is None else None
    if progress:
        progress("circle tracking")
    result["tracking"] = circle_tracking(circle_ticks) if circle_ticks else None
    result["memory"] = None
    if memory_ticks:
        if progress:
            progress("memory")
        result["memory"] = memory_growth(memory_ticks)
    result["goals"] = goals(result, result["memory"])
    result["machine"] = machine()
    return result


def main(args) -> int:
    if getattr(args, "worst", False):
        from dualarm_qp.tools.worst_case import main as worst_main

        return worst_main(args)
    ticks = int(getattr(args, "ticks", DEFAULT_TICKS))
    warmup = int(getattr(args, "warmup", WARMUP))
    rounds = int(getattr(args, "rounds", ROUNDS))
    memory_ticks = int(getattr(args, "memory_ticks", 100_000))
    circle_ticks = int(getattr(args, "circle_ticks", CIRCLE_TICKS))
    for name, value, least in (
        ("--ticks", ticks, 1),
        ("--warmup", warmup, 0),
        ("--rounds", rounds, 1),
        ("--memory-ticks", memory_ticks, 1),
        ("--circle-ticks", circle_ticks, 0),
    ):
        if value < least:
            raise DualArmError(f"argument '{name}' must be >= {least}, got {value}")
    if not getattr(args, "memory", False):
        memory_ticks = None
    as_json = bool(getattr(args, "json", False))
    progress = None if as_json else (lambda msg: print(f"... {msg}", file=sys.stderr, flush=True))
    result = run(
        ticks=ticks,
        warmup=warmup,
        rounds=rounds,
        scaling=not getattr(args, "no_scaling", False),
        memory_ticks=memory_ticks,
        progress=progress,
        circle_ticks=circle_ticks,
    )
    if as_json:
        print(json.dumps(result))
    elif getattr(args, "markdown", False):
        print(markdown(result), end="")
    else:
        print_tables(result)
    return 0
