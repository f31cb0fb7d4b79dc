"""The paper's Fig. 3 reproduction, shortened to 2.5 s (the drawing runs from 1 s) to stay fast.

The full 10 s numbers are in the README; here we check the trend on the first 1.5 s of the
drawing task, below the paper's figures with Psi, and that the with-Psi error left is the
discretisation of the second-order rows (it quarters when dt halves; first-order rows halve it).
"""

import argparse
import dataclasses
import json

import pytest

from dualarm_qp.tools import cli, paper
from dualarm_qp.tools.scenario import Scenario

DURATION = 2.5


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    args = argparse.Namespace(out=str(out), mobile=True, quiet=True, dt=None, duration=DURATION)
    assert paper.main(args) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_outputs_written(outputs):
    out, m = outputs
    assert [r["speed_rev_s"] for r in m["rows"]] == [0, 1, 3]
    for r in m["rows"]:
        for key in (
            "rms_mm_with_psi",
            "rms_mm_without_psi",
            "max_mm_with_psi",
            "max_mm_without_psi",
        ):
            assert isinstance(r[key], float) and r[key] >= 0
    assert [x["form"] for x in m["mobile"]] == ["exact", "paper"]
    for name in ("fig3.png", "mobile.png", "mobile-topview.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert (out / "logs" / "paper_spin3-without_psi.npz").is_file()
    assert m["settings"]["dt_s"] == 0.001 and m["settings"]["relative_gain_per_s"] == 20.0


def test_trend_with_and_without_psi(outputs):
    rows = {r["speed_rev_s"]: r for r in outputs[1]["rows"]}
    # With Psi: RMS and max below the paper's figures (0.1 / 0.2 / 0.45 mm) at every speed.
    for s in (0, 1, 3):
        paper_mm = rows[s]["paper_mm_with_psi"]
        assert rows[s]["rms_mm_with_psi"] < paper_mm and rows[s]["max_mm_with_psi"] < paper_mm
    # At rest essentially exact; at 3 rev/s (first-order rows: 0.74 mm max) well under.
    assert rows[0]["max_mm_with_psi"] < 1e-4
    assert rows[3]["max_mm_with_psi"] < 0.05
    # Without Psi: the error grows with the spin, by more than an order of magnitude ...
    wo = [rows[s]["rms_mm_without_psi"] for s in (0, 1, 3)]
    assert wo[0] < wo[1] < wo[2]
    # Measured at 0fd913d: 1.14, 9.5, 32.2 mm, 28x from rest to 3 rev/s over this 2.5 s window
    # (51x over the full 10 s; at rest the wrong JR0 still errs as A's end-effector draws).
    # What this guards: a spin that does not reach the JR0 loop leaves the ratio near 1 (a JR0
    # that became JR is the next check's). The JR0 path is chaotic (34x before the reference
    # task's free roll stopped flipping at half a turn, tasks/pose.py), so the bound is 20x:
    # 20 times the no-growth ratio, 30% under the figure.
    assert wo[2] > 20 * wo[0]
    # ... and stays orders of magnitude above the with-Psi error whenever A's end-effector
    # spins: the second-order rows cannot make up for a wrong Jacobian.
    for s in (1, 3):
        assert rows[s]["rms_mm_without_psi"] > 1000 * rows[s]["rms_mm_with_psi"]


def _spin3_rms(tick_motion: str, dt_factor: float) -> float:
    sc = Scenario.load("paper_spin3")
    v = sc.variants[0]
    assert v.name == "with_psi"
    v = dataclasses.replace(
        v, controller=dataclasses.replace(v.controller, tick_motion=tick_motion)
    )
    sc = dataclasses.replace(
        sc,
        dt=sc.dt * dt_factor,
        duration=DURATION,
        metrics_window=(1.0, DURATION),
        variants=[v],
    )
    return sc.run()["with_psi"].metrics["relative_position_rms_mm"]


def test_with_psi_error_is_second_order_in_dt():
    # The default rows describe the whole tick (dualarm_qp.control.tick_motion): halving dt quarters
    # the error (measured 4.0x).
    coarse, fine = _spin3_rms("extrapolated", 1.0), _spin3_rms("extrapolated", 0.5)
    assert coarse / fine >= 3.5


def test_first_order_rows_only_halve_the_error():
    # The tangent at the tick's start: first order in dt (the Jacobian itself is exact).
    coarse, fine = _spin3_rms("first_order", 1.0), _spin3_rms("first_order", 0.5)
    assert 1.6 < coarse / fine < 2.5


def test_cli_rejects_bad_dt(capsys, tmp_path):
    out = tmp_path / "out"
    assert cli.main(["paper", "--dt", "-1", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--dt" in err and err.count("\n") == 1
    assert not out.exists()
