"""Smoke tests of ``dualarm-qp bench`` (dualarm_qp.tools.bench): its tables' structure and the
like-for-like check, never timings. The run they read is tests/tools/conftest.py's."""

import inspect
import json

import pytest

import dualarm_qp as dq
from dualarm_qp.tools import bench
from dualarm_qp.tools.cli import main as cli_main

pytest.importorskip("pink")


def test_json_has_every_row_and_the_issue_keys(bench_result):
    out = bench_result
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


def test_tables_agreement_memory_and_goals(bench_result):
    r = bench_result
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


def test_circle_tracking_is_not_damped_by_a_rotation_lag(bench_result, bench_circle_ticks):
    """A's end-effector on the bench's circle: the default controller tracks it as well as with
    its pose tasks' Levenberg-Marquardt damping off, and as pink does. The relative task's
    rotation lag (the rocking tool, ~30 mrad without feed-forward) once counted as a 3 cm miss
    against the 2 cm threshold, damped the whole QP and tripled this error."""
    tr = bench_result["tracking"]
    assert tr["ticks"] == bench_circle_ticks
    rows = {r["name"]: r for r in tr["rows"]}
    default, undamped = rows["ours default"], rows["ours lm_damping=0"]
    assert default["rms_m"] == pytest.approx(undamped["rms_m"], rel=1e-6)
    assert default["max_m"] == pytest.approx(undamped["max_m"], rel=1e-6)
    assert 1e-3 < default["rms_m"] < 1.25 * rows["pink daqp"]["rms_m"]
    # Feed-forward takes most of the lag away.
    assert rows["ours default, feed-forward"]["rms_m"] < 0.6 * default["rms_m"]
    assert all(r["failures"] == 0 for r in tr["rows"])


def test_without_pink_the_bench_still_runs(monkeypatch):
    monkeypatch.setattr(bench, "pink_missing", lambda: "pink not installed (test)")
    t = bench.main_table(ticks=3, warmup=1, rounds=1)
    assert not any(r["name"].startswith("pink") for r in t["rows"])
    assert t["speedup_vs_pink"] is None and t["pink_missing"]


@pytest.mark.parametrize("flag", ["--ticks", "--rounds", "--memory-ticks"])
def test_bad_counts_are_one_line_and_exit_2(capsys, flag):
    assert cli_main(["bench", flag, "0"]) == 2
    err = capsys.readouterr().err
    assert flag in err and err.count("\n") == 1
