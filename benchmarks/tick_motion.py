"""Compare the controller's tick-motion schemes (:mod:`dualarm_qp.control.tick_motion`), measured.

    python benchmarks/tick_motion.py paper [--duration S] [--dt S]   # Fig. 3 table per scheme
    python benchmarks/tick_motion.py order [--duration S]            # dt halving, spin cases
    python benchmarks/tick_motion.py scenarios                       # every shipped scenario
    python benchmarks/tick_motion.py timing [--ticks N] [--rounds N] # bench rows, interleaved
    python benchmarks/tick_motion.py timing --baseline DIR           # ... against a checkout

``--schemes a,b`` picks the schemes (default: all of
:data:`~dualarm_qp.control.tick_motion.SCHEMES`).
The timing mode runs the bench's own closed loop
(:class:`dualarm_qp.tools.bench_runners.OursRunner`) once per scheme and row in interleaved
rounds in one process, so that this shared VM's drifting speed hits every scheme alike; the
ratios to ``first_order`` are the numbers to read. With ``--baseline DIR`` (a checkout of
another commit, e.g. ``git worktree add DIR main``) it runs that commit's controller beside this
one's default, in the same process and rounds: its package is copied under another name
(``dualarm_qp_baseline``; its imports are relative).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from dualarm_qp.control.tick_motion import SCHEMES
from dualarm_qp.preset import load_system
from dualarm_qp.tools import bench_runners
from dualarm_qp.tools.scenario import Scenario

PAPER = ("paper_spin0", "paper_spin1", "paper_spin3")


def with_scheme(sc: Scenario, scheme: str) -> Scenario:
    """``sc`` with every variant's controller on ``scheme``."""
    vs = [
        dataclasses.replace(v, controller=dataclasses.replace(v.controller, tick_motion=scheme))
        for v in sc.variants
    ]
    return dataclasses.replace(sc, variants=vs)


def load(name: str, dt: float | None = None, duration: float | None = None) -> Scenario:
    sc = Scenario.load(name)
    changes: dict = {}
    if dt:
        changes["dt"] = dt
    if duration:
        lo = (sc.metrics_window or (0.0, sc.duration))[0]
        changes.update(duration=duration, metrics_window=(min(lo, duration / 2), duration))
    return dataclasses.replace(sc, **changes) if changes else sc


def paper(schemes, dt, duration) -> None:
    print("scenario       scheme        variant       RMS mm     max mm")
    for name in (*PAPER, "paper_mobile"):
        for scheme in schemes:
            res = with_scheme(load(name, dt, duration), scheme).run()
            for vn, r in res.runs.items():
                m = r.metrics
                rms, mx = m["relative_position_rms_mm"], m["relative_position_max_mm"]
                print(f"{name:14s} {scheme:13s} {vn:12s} {rms:9.4g} {mx:9.4g}", flush=True)


def order(schemes, duration) -> None:
    """Steady-state error of the spin cases at dt = 1, 0.5, 0.25 ms (with Psi)."""
    for name in ("paper_spin1", "paper_spin3"):
        for scheme in schemes:
            sc = with_scheme(load(name, None, duration), scheme)
            r = []
            for dt in (1e-3, 5e-4, 2.5e-4):
                run = dataclasses.replace(sc, dt=dt).run(variants=["with_psi"])["with_psi"]
                r.append(run.metrics["relative_position_rms_mm"])
            print(
                f"{name} {scheme:13s} RMS mm at dt 1 / 0.5 / 0.25 ms: "
                + " / ".join(f"{x:.4g}" for x in r)
                + f"   halving ratios {r[0] / r[1]:.2f}, {r[1] / r[2]:.2f}",
                flush=True,
            )


def scenarios(schemes) -> None:
    from dualarm_qp.resources import scenarios_dir

    keys = (
        "relative_position_rms_mm",
        "relative_position_max_mm",
        "relative_rotation_max_deg",
        "reference_position_rms_mm",
        "limit_violations",
        "task_unmet_ticks",
        "solver_failures",
    )
    for path in sorted(scenarios_dir().glob("*.toml")):
        if path.stem in PAPER:
            continue
        try:
            base = Scenario.load(path)
        except Exception as exc:  # a preset whose extra is not installed
            print(f"{path.stem}: skipped ({exc})")
            continue
        for scheme in schemes:
            res = with_scheme(base, scheme).run()
            for vn, r in res.runs.items():
                m = r.metrics
                vals = ", ".join(
                    f"{k} {m[k]:.4g}" if isinstance(m[k], float) else f"{k} {m[k]}" for k in keys
                )
                print(f"{path.stem:20s} {scheme:13s} {vn:10s} {vals}", flush=True)


def _baseline_package(checkout: Path):
    """Another checkout's package, importable beside this one as ``dualarm_qp_baseline``."""
    tmp = Path(tempfile.mkdtemp(prefix="dualarm_baseline_"))
    shutil.copytree(checkout / "dualarm_qp", tmp / "dualarm_qp_baseline")
    for data in ("robots", "scenarios"):  # found next to the package (resources.py)
        shutil.copytree(checkout / data, tmp / data)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("dualarm_qp_baseline")


def timing_against(checkout: Path, ticks, rounds) -> None:
    base = _baseline_package(checkout)
    base_bench = importlib.import_module("dualarm_qp_baseline.bench")
    rows = [
        ("weighted", "daqp", False),
        ("weighted", "proxsuite", False),
        ("strict", "daqp", False),
        ("weighted", None, True),
    ]
    sys_new, sys_old = load_system(), base.load_system()
    wl_new = bench_runners.Workload.for_system(sys_new)
    wl_old = base_bench.Workload.for_system(sys_old)
    runners, wls = [], []
    for h, s, c in rows:
        runners.append(base_bench.OursRunner(sys_old, wl_old, h, s, collision=c))
        runners.append(bench_runners.OursRunner(sys_new, wl_new, h, s, collision=c))
        wls += [wl_old, wl_new]
    res = bench_runners.measure(runners, wls, ticks, bench_runners.WARMUP, rounds)
    med = [float(np.median(ns) / 1e3) for ns, _ in res]
    for i in range(0, len(runners), 2):
        print(
            f"{runners[i].name:32s} baseline {med[i]:6.1f} us  this {med[i + 1]:6.1f} us  "
            f"ratio {med[i + 1] / med[i]:.3f}"
        )


def timing(schemes, ticks, rounds) -> None:
    rows = [
        ("weighted", "daqp", False),
        ("weighted", "proxsuite", False),
        ("strict", "daqp", False),
        ("weighted", None, True),
    ]
    system = load_system()
    wl = bench_runners.Workload.for_system(system)
    runners = []
    for h, s, c in rows:
        for scheme in schemes:
            r = bench_runners.OursRunner(system, wl, h, s, collision=c, tick_motion=scheme)
            r.name += f" [{scheme}]"
            runners.append(r)
    res = bench_runners.measure(runners, wl, ticks, bench_runners.WARMUP, rounds)
    med = {}
    for r, (ns, _) in zip(runners, res, strict=True):
        med[r.name] = float(np.median(ns) / 1e3)
        p99 = float(np.percentile(ns, 99) / 1e3)
        print(f"{r.name:48s} median {med[r.name]:7.1f} us  p99 {p99:7.1f} us")
    n = len(schemes)
    for i in range(0, len(runners), n):
        base = med[runners[i].name]
        ratios = ", ".join(
            f"{s} {med[runners[i + j].name] / base:.3f}" for j, s in enumerate(schemes)
        )
        print(f"{runners[i].name.split(' [')[0]}: median / {schemes[0]}: {ratios}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("what", choices=("paper", "order", "scenarios", "timing"))
    p.add_argument("--schemes", default=",".join(SCHEMES))
    p.add_argument("--dt", type=float, default=None)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--ticks", type=int, default=6000)
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--baseline", type=Path, default=None, help="timing: a checkout to compare")
    a = p.parse_args()
    schemes = a.schemes.split(",")
    if a.what == "paper":
        paper(schemes, a.dt, a.duration)
    elif a.what == "order":
        order(schemes, a.duration or 2.5)
    elif a.what == "scenarios":
        scenarios(schemes)
    elif a.baseline is not None:
        timing_against(a.baseline, a.ticks, a.rounds)
    else:
        timing(schemes, a.ticks, a.rounds)


if __name__ == "__main__":
    main()
