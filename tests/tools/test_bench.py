"""Smoke tests of ``dualarm-qp bench``: its structure and the like-for-like check, never timings."""

import contextlib
import inspect
import io
import json

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.tools import bench
from dualarm_qp.tools.cli import main as cli_main

pytest.importorskip("pink")

CIRCLE_TICKS = 1500  # past the relative task's rotation lag of the rocking tool (~30 mrad)


@pytest.fixture(scope="module")
def quick_result():
    """One short run through the CLI, every part on (``--json`` parsed back)."""
    argv = ["bench", "--json", "--ticks", "8", "--warmup", "2", "--rounds", "2", "--memory"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli_main([*argv, "--memory-ticks", "50", "--circle-ticks", str(CIRCLE_TICKS)])
    assert code == 0
    return json.loads(out.getvalue())


def test_json_has_every_row_and_the_issue_keys(quick_result):
    out = quick_result
    assert out["nv"] == 18
    names = [r["name"] for r in out["rows"]]
    for h in bench.HIERARCHIES:
        for s in bench.SOLVERS:
            assert f"ours {h} {s}" in names
    assert {n for n in names if n.startswith("pink")} == {"pink daqp", "pink proxqp"}
    assert sum(n.startswith("floor") for n in names) == 4  # kinematics, 2 QPs, jitter
    for r in out["rows"]:
        assert r["ticks"] == 8
        assert 0 < r["median_us"] <= r["p99_us"] <= r["max_us"]
        assert 0 < r["step_median_us"] <= r["median_us"]  # the step is part of each tick
        assert r["speedup_vs_pink"] > 0
    best_pink = min(r["median_us"] for r in out["rows"] if r["name"].startswith("pink"))
    row = next(r for r in out["rows"] if r["name"] == out["speedup_row"])
    assert out["speedup_vs_pink"] == pytest.approx(best_pink / row["median_us"])


def test_no_scaling_flag(capsys):
    assert cli_main(["bench", "--json", "--ticks", "2", "--warmup", "1", "--no-scaling"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scaling"] == [] and out["memory"] is None
    extra = int("collision" in inspect.signature(dq.Controller).parameters)  # the +collision row
    assert len(out["rows"]) == 6 + 2 + 4 + extra
    # pink's problem has no collision avoidance: every compared row runs without it.
    assert sum(r.get("collision", False) for r in out["rows"]) == extra
    assert not next(r for r in out["rows"] if r["name"] == out["speedup_row"])["collision"]


def test_tables_agreement_memory_and_goals(quick_result):
    r = quick_result
    labels = [row["name"] for row in r["scaling"]]
    pr2 = next(p for p in dq.preset_info() if p["name"] == "pr2")["available"]
    assert len(labels) == 7 + pr2 and labels[0].endswith("(default)")
    nv = {row["name"]: row["nv"] for row in r["scaling"]}
    assert nv[labels[0]] == 18 and nv["fixed bases"] == 12
    assert nv["6-DOF + 7-DOF arms (ur5_srs7_omni)"] == 19
    assert nv["one robot, two arms (mobile_bimanual)"] == 16  # the base and lift once
    if pr2:
        assert nv["one robot, two arms (pr2, vendor URDF)"] == 18
    assert min(nv.values()) < 18  # the one-arm case is smaller
    a = r["agreement"]
    assert a["ticks"] == bench.AGREE_TICKS and a["agree"]
    assert a["max_velocity_difference"] <= bench.AGREE_TOL_V
    assert a["max_error_difference"] <= bench.AGREE_TOL_ERR
    # The errors compared are real (mm), far above the tolerance.
    assert a["ours"]["relative_position_m"] > 1e3 * bench.AGREE_TOL_ERR
    m = r["memory"]
    assert m["ticks"] == 50 and isinstance(m["growth_bytes"], int) and m["failures"] == 0
    assert m["peak_bytes"] >= m["end_bytes"] >= 0
    assert [c[0] for c in m["checkpoints"]][-1] == 50 and len(m["checkpoints"]) == 21
    assert set(r["goals"]) >= {
        "weighted_median_le_80us",
        "strict_median_le_150us",
        "speedup_ge_5x",
        "p99_le_3x_median",
        "no_memory_growth",
    }
    assert r["machine"]["cpus"] >= 1
    assert all(row["failures"] == 0 for row in r["rows"] if row["kind"] == "ours")


def test_circle_tracking_is_not_damped_by_a_rotation_lag(quick_result):
    """A's end-effector on the bench's circle: the default controller tracks it as well as with
    its pose tasks' Levenberg-Marquardt damping off, and as pink does. The relative task's
    rotation lag (the rocking tool, ~30 mrad without feed-forward) once counted as a 3 cm miss
    against the 2 cm threshold, damped the whole QP and tripled this error."""
    tr = quick_result["tracking"]
    assert tr["ticks"] == CIRCLE_TICKS
    rows = {r["name"]: r for r in tr["rows"]}
    default, undamped = rows["ours default"], rows["ours lm_damping=0"]
    assert default["rms_m"] == pytest.approx(undamped["rms_m"], rel=1e-6)
    assert default["max_m"] == pytest.approx(undamped["max_m"], rel=1e-6)
    assert 1e-3 < default["rms_m"] < 1.25 * rows["pink daqp"]["rms_m"]
    # Feed-forward takes most of the lag away.
    assert rows["ours default, feed-forward"]["rms_m"] < 0.6 * default["rms_m"]
    assert all(r["failures"] == 0 for r in tr["rows"])


def test_printed_tables(quick_result, capsys):
    bench._print(quick_result)
    out = capsys.readouterr().out
    assert "pink daqp" in out and "Scaling" in out and "AGREE" in out and "Goals" in out
    md = bench.markdown(quick_result)
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    # header + 11 rows, header + 6 scaling rows, header + 4 tracking rows
    n = (
        len(quick_result["rows"])
        + len(quick_result["scaling"])
        + len(quick_result["tracking"]["rows"])
    )
    assert len(rows) == 3 + n
    assert "agree." in md


def test_combined_model_maps_q_and_v_both_ways():
    system = dq.load_system()
    cm = bench.combined_model(system)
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
    system = dq.load_system()
    wl = bench.Workload.for_system(system, feedforward=False)
    ours = bench.OursRunner(system, wl)
    return system, wl, ours, bench.PinkRunner(system, wl, "daqp", ours.ctrl)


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
    wl = bench.Workload.for_system(dq.load_system())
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


def test_without_pink_the_bench_still_runs(monkeypatch):
    monkeypatch.setattr(bench, "_pink_available", lambda: "pink not installed (test)")
    t = bench.main_table(ticks=3, warmup=1, rounds=1)
    assert not any(r["name"].startswith("pink") for r in t["rows"])
    assert t["speedup_vs_pink"] is None and t["pink_missing"]


@pytest.mark.parametrize("flag", ["--ticks", "--rounds", "--memory-ticks"])
def test_bad_counts_are_one_line_and_exit_2(capsys, flag):
    assert cli_main(["bench", flag, "0"]) == 2
    err = capsys.readouterr().err
    assert flag in err and err.count("\n") == 1
