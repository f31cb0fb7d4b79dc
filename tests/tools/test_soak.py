"""The soak run (``python -m dualarm_qp.tools.soak``): 100k ticks of random teleop per base type.

The full soak is marked slow (``pytest -m slow tests/tools/test_soak.py``). The quick tests check
the soak itself: a short run is clean, a controller that breaks a limit is caught, and the
results file is written atomically.
"""

import json

import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.tools import soak


def test_short_soak_is_clean():
    r = soak.run("omni", ticks=400, warmup=50, trace_memory=False, seed=1)
    assert r.violations == 0
    assert sum(r.statuses.values()) == 400
    assert r.max_velocity_excess <= 0.0 and r.max_position_excess <= 1e-12


@pytest.mark.parametrize("base", BASE_TYPES)
def test_a_short_soak_of_every_base_type(base):
    """The soak in the default suite: 2000 ticks at 100 Hz (20 s of random teleop, about 2 s
    of CPU) per base type; the 100k-tick runs with memory tracing are marked slow
    (docs/development.md says where they run). At 100 Hz the random operator drives some
    joints into their velocity limits: with the joint velocity limit removed this run counts
    11 (fixed) and 17 (omni) violations, where 400 ticks at 1 kHz count none."""
    r = soak.run(base, ticks=2000, warmup=0, dt=1e-2, trace_memory=False, seed=1)
    assert r.violations == 0, r
    assert r.nonfinite_velocities == 0
    assert sum(r.statuses.values()) == 2000
    assert not {"solver_failed", "solver_timeout"} & set(r.statuses), r.statuses


def test_soak_catches_a_controller_that_breaks_a_limit():
    class Overdriven(dq.Controller):
        def step(self, q):
            v = super().step(q)
            v[0] = 10.0  # A's joint 1 at 10 rad/s: beyond its 3.15 rad/s, and past +2 pi
            return v

    r = soak.run(
        "fixed",
        ticks=400,
        warmup=0,
        dt=1e-2,
        trace_memory=False,
        controller_factory=lambda s, dt: Overdriven(s, dt=dt),
    )
    assert r.velocity_violations == 400 and r.max_velocity_excess > 6.0
    assert r.position_violations > 0 and r.max_position_excess > 0.0


def test_operator_rejects_nonfinite_input_and_keeps_the_target():
    system = dq.load_system(base="fixed")
    ctrl = dq.Controller(system)
    q = system.neutral()
    op = soak.Operator(system, q, np.random.default_rng(0), 1e-3)
    ctrl.set_relative_target(system.relative_pose(q))
    before = ctrl.relative_task.target.goal
    assert op._bad_input(ctrl) == 1
    assert ctrl.relative_task.target.goal is before


def test_results_are_written_atomically(tmp_path):
    out = tmp_path / "soak.json"
    soak.write_json_atomic(out, [{"ticks": 1}])
    assert json.loads(out.read_text()) == [{"ticks": 1}]
    with pytest.raises(TypeError):
        soak.write_json_atomic(out, [{"ticks": object()}])  # fails half-way through dump
    assert json.loads(out.read_text()) == [{"ticks": 1}]  # the old file, whole
    assert [p.name for p in tmp_path.iterdir()] == ["soak.json"]  # no temp file left


@pytest.mark.slow
@pytest.mark.parametrize("base", BASE_TYPES)
def test_soak_100k_ticks_no_violation_no_memory_growth(base):
    r = soak.run(base, ticks=100_000)
    assert r.violations == 0, r
    assert r.nonfinite_velocities == 0
    # No leak: a per-tick leak of even one small object would be >= 5 MB over 100k ticks.
    # Allocator and cache warm-up settles in the first half; the second half must be flat.
    assert r.tracemalloc_growth_bytes < 256 * 1024, r.tracemalloc_top
    assert r.tracemalloc_growth_second_half < 64 * 1024, r.tracemalloc_top
    assert r.rss_growth_second_half < 4 * 1024 * 1024
