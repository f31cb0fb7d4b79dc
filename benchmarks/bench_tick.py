"""The tick benchmark, for pytest-benchmark or as a plain script.

pytest-benchmark (``pip install 'dualarm-qp[bench]'``)::

    pytest benchmarks/bench_tick.py --benchmark-only -p no:randomly
    pytest benchmarks/bench_tick.py --benchmark-only --benchmark-compare   # against a saved run

Plain runner (the same tables as ``dualarm-qp bench``)::

    python benchmarks/bench_tick.py [--ticks N] [--json] [--memory]

A loop to profile (one row's closed loop, untimed), e.g. with py-spy::

    py-spy record -r 1000 -o tick.svg -- python benchmarks/bench_tick.py profile weighted daqp 20000

Every benchmark is one row of :mod:`dualarm_qp.tools.bench`: the same workload and closed loop
(:mod:`dualarm_qp.tools.bench_runners`).
pytest-benchmark times ``tick`` only; the simulation step (``advance``) and the next targets run
in its untimed ``setup``.
"""

from __future__ import annotations

import sys

import pytest

from dualarm_qp.preset import load_system
from dualarm_qp.tools import bench, bench_runners

ROUNDS = 2000
WARMUP = 200


def _pedantic(benchmark, runner, workload):
    state = {"first": True}

    def setup():
        if not state["first"]:
            runner.advance()
        state["first"] = False
        return (workload.targets(runner.k),), {}

    benchmark.pedantic(runner.tick, setup=setup, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)


@pytest.fixture(scope="module")
def system():
    return load_system()


@pytest.mark.parametrize("solver", bench.SOLVERS)
@pytest.mark.parametrize("hierarchy", bench.HIERARCHIES)
def test_tick_ours(benchmark, system, hierarchy, solver):
    wl = bench_runners.Workload.for_system(system)
    benchmark.group = "tick"
    _pedantic(benchmark, bench_runners.OursRunner(system, wl, hierarchy, solver), wl)


@pytest.mark.parametrize("solver", bench.PINK_SOLVERS)
def test_tick_pink(benchmark, system, solver):
    pytest.importorskip("pink")
    wl = bench_runners.Workload.for_system(system, feedforward=False)
    ours = bench_runners.OursRunner(system, wl)
    benchmark.group = "tick"
    _pedantic(benchmark, bench_runners.PinkRunner(system, wl, solver, ours.ctrl), wl)


@pytest.fixture(scope="module")
def recorded(system):
    """The weighted controller's QPs and configurations over ROUNDS + WARMUP ticks."""
    wl = bench_runners.Workload.for_system(system)
    n = ROUNDS + WARMUP
    r = bench_runners.OursRunner(system, wl, record=n)
    bench_runners.run_ticks(r, wl, n, [], timed=False)
    return r.qps


def test_floor_kinematics(benchmark, system, recorded):
    benchmark.group = "floor"
    _pedantic(
        benchmark,
        bench_runners.KinematicsFloor(system, recorded),
        bench_runners.Workload.for_system(system),
    )


@pytest.mark.parametrize("solver", ["proxsuite", "daqp"])
def test_floor_qp(benchmark, system, recorded, solver):
    benchmark.group = "floor"
    _pedantic(
        benchmark,
        bench_runners.QPFloor(recorded, solver),
        bench_runners.Workload.for_system(system),
    )


def profile_loop(
    hierarchy: str = "weighted", solver: str = "proxsuite", ticks: int = 20000
) -> None:
    """Run one row's closed loop for ``ticks`` ticks, untimed: the thing to point a profiler at."""
    system = load_system()
    wl = bench_runners.Workload.for_system(system)
    if solver.startswith("pink"):
        ours = bench_runners.OursRunner(system, wl)
        wl = bench_runners.Workload.for_system(system, feedforward=False)
        runner = bench_runners.PinkRunner(system, wl, solver.split(":", 1)[-1] or "daqp", ours.ctrl)
    else:
        runner = bench_runners.OursRunner(system, wl, hierarchy, solver)
    bench_runners.run_ticks(runner, wl, ticks, [], timed=False)


if __name__ == "__main__":
    if sys.argv[1:2] == ["profile"]:
        a = sys.argv[2:]
        # profile [weighted|strict] [proxsuite|daqp|osqp|pink:daqp|pink:proxqp] [ticks]
        profile_loop(*a[:2], *(int(x) for x in a[2:3]))
        sys.exit(0)
    from dualarm_qp.tools.cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
