"""The bench's runners, floors and timing harness (dualarm_qp.tools.bench_runners): the
workload's feed-forward, the combined model's maps, ours and pink on the same work, and what
``measure`` returns. Never timings."""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.tools import bench, bench_runners


def test_combined_model_maps_q_and_v_both_ways():
    system = dq.load_system()
    cm = bench_runners.combined_model(system)
    assert cm.model.nv == system.nv == 18
    rng = np.random.default_rng(3)
    q = system.random_configuration(rng)
    v = rng.normal(size=system.nv)
    assert np.allclose(cm.from_q(cm.to_q(q), q), q)
    assert np.array_equal(cm.from_v(cm.to_v(v)), v)
    # Same relative pose and same motion: integrate both models and compare.
    data = cm.model.createData()
    q2 = system.integrate(q, v, 1e-2)
    qc2 = pin.integrate(cm.model, cm.to_q(q), cm.to_v(v) * 1e-2)
    assert np.allclose(cm.from_q(qc2, q), q2, atol=1e-12)
    pin.framesForwardKinematics(cm.model, data, qc2)
    T2 = data.oMf[cm.model.getFrameId(cm.ee_a)]
    T3 = data.oMf[cm.model.getFrameId(cm.ee_b)]
    assert np.allclose(T2.actInv(T3).homogeneous, system.relative_pose(q2).homogeneous, atol=1e-10)


def _pair():
    pytest.importorskip("pink")
    system = dq.load_system()
    wl = bench_runners.Workload.for_system(system, feedforward=False)
    ours = bench_runners.OursRunner(system, wl)
    return system, wl, ours, bench_runners.PinkRunner(system, wl, "daqp", ours.ctrl)


def test_pink_and_ours_give_the_same_velocity_and_a_mismatch_is_caught():
    _system, wl, ours, theirs = _pair()
    for k in range(5):
        tg = wl.targets(k)
        ours.tick(tg)
        theirs.tick(tg)
        assert np.abs(ours.v - theirs.cm.from_v(theirs.v)).max() < bench.AGREE_TOL_V
        ours.advance()
        theirs.advance()
    assert np.abs(ours.v).max() > 1e-3  # it moves: the agreement is not 0 == 0
    # A pink gain that does not match ours (the pink gain is K dt) shows at once.
    _system, wl, ours, theirs = _pair()
    theirs.rel.gain = ours.ctrl.relative_task.gain  # forgetting the dt
    tg = wl.targets(40)
    ours.tick(tg)
    theirs.tick(tg)
    assert np.abs(ours.v - theirs.cm.from_v(theirs.v)).max() > 1e3 * bench.AGREE_TOL_V


def test_workload_feedforward_is_the_derivative_of_the_targets():
    wl = bench_runners.Workload.for_system(dq.load_system())
    h = 1e-3
    for k in (0, 700, 1500):
        T23, tw23, _, tw02 = (x.copy() if isinstance(x, np.ndarray) else x for x in wl.targets(k))
        T23b, _, T02b, _ = wl.targets(k + 1)
        T23a, _, T02a, _ = wl.targets(k - 1)
        dp = (T23b.translation - T23a.translation) / (2 * h)
        assert np.allclose(dp, tw23[:3], atol=1e-4)
        # Angular velocity of the target in {2}: log3(R_a^T R_b) / 2h, rotated into {2}.
        w = T23.rotation @ pin.log3(T23a.rotation.T @ T23b.rotation) / (2 * h)
        assert np.allclose(w, tw23[3:], atol=1e-4)
        assert np.allclose((T02b.translation - T02a.translation) / (2 * h), tw02[:3], atol=1e-4)
    assert np.abs(tw23).max() > 0.05  # the target really moves


def test_measure_interleaves_rounds_and_times_every_tick():
    """``measure``: the warm-up untimed, then every runner's ``ticks`` timed in interleaved
    rounds, each runner's own loop carried across them (its ``k`` counts all of them)."""
    wl = bench_runners.Workload.for_system(dq.load_system())

    class Recorder(bench_runners.JitterFloor):
        def __init__(self, log, tag):
            super().__init__(products=1)
            self.log, self.tag = log, tag

        def tick(self, tg):
            super().tick(tg)
            self.log.append((self.tag, self.k))

    log: list = []
    a, b = Recorder(log, "a"), Recorder(log, "b")
    (ns_a, step_a), (ns_b, _) = bench_runners.measure([a, b], wl, ticks=7, warmup=2, rounds=3)
    assert ns_a.shape == ns_b.shape == step_a.shape == (7,)
    assert (ns_a > 0).all() and a.k == b.k == 9
    # Warm-up of a then b, then rounds of 3, 2, 2 ticks alternating a and b.
    order = "".join(tag for tag, _ in log)
    assert order == "aabb" + "aaabbb" + "aabb" + "aabb"
    assert [k for tag, k in log if tag == "a"] == list(range(9))
    row = bench_runners.stats("a", (ns_a, step_a), kind="floor")
    assert row["ticks"] == 7 and row["kind"] == "floor"
    assert row["median_us"] <= row["p99_us"] <= row["max_us"]
