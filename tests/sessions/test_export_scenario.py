"""Session export as a scenario (dualarm_qp.sessions.export_scenario): a scenario that loads,
runs and asks for the recorded targets."""

from __future__ import annotations

import numpy as np
import pytest

from dualarm_qp.sessions.export_scenario import export_scenario
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.replay import recorded_errors
from dualarm_qp.tools.scenario import load_scenario

import session_script


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    session_script.record(d, sim_clock=True)
    return d


def test_exported_scenario_loads_runs_and_tracks_the_recorded_targets(omni, tmp_path):
    s = load_session(omni)
    out = export_scenario(s, tmp_path / "demo.toml", tolerance=1e-4)
    # The file as loaded asks for the recorded targets, at every tick, within the tolerance.
    assert set(out.deviation) == {"relative", "reference"}
    for name, (dp, dr) in out.deviation.items():
        assert dp <= 1e-4 + 1e-12 and dr <= 1e-4 + 1e-12, (name, dp, dr)
    assert out.segments["relative"] >= 1 and out.knots["relative"] > 10
    assert out.spins == 2
    text = " ".join(out.notes)
    assert "2 base goals" not in text and "1 base goals" in text  # the None frees it
    assert "1 holds" in text and "1 safe-stop ticks" in text
    assert "options changed at ticks [220, 240]" in text

    sc = load_scenario(out.path)
    assert sc.dt == s.dt and sc.ticks == s.ticks
    assert np.array_equal(sc.initial_q, np.asarray(s.meta["q0"]))
    assert [(x.joint, x.start, x.end) for x in sc.spins] == [
        ("A.joint6", 0.9, 1.3),
        ("B.joint6", 1.1, 1.3),
    ]
    assert sc.spins[0].rev_s * 2 * np.pi == pytest.approx(1.5, rel=1e-15)
    result = sc.run()
    log = result.log
    # The run's targets are the recorded ones...
    assert np.abs(log.relative_target[:, :3] - s.relative_target[:, :, 3]).max() <= 1e-4
    have = np.isfinite(s.reference_target).all(axis=(1, 2))
    ref = log.reference_target[have, :3] - s.reference_target[have, :, 3]
    assert np.abs(ref).max() <= 1e-4
    # ...and the controller tracks them about as well as it did live (the errors a regression
    # test would watch; the live reference lags its 0.1 m/s line by ~1 cm at gain 10).
    rec_rel, rec_ref = recorded_errors(s)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(log.relative_position_error) < 2.0 * rms(rec_rel) + 0.5e-3
    assert rms(log.reference_position_error[have]) < 2.0 * rms(rec_ref[have]) + 1e-3
    m = result.metrics["runs"]["default"]
    assert m["solver_failures"] == 0 and m["limit_violations"] == 0


def test_exported_numbers_are_rounded_and_pauses_are_not_knot_after_knot(omni, tmp_path):
    """The file holds what the controller can tell apart: no 17-digit floats or 1e-17 noise in
    the segments, and no run of knots repeating the same pose (a pause) where fewer meet the
    tolerance; the deviations are measured on the file as written."""
    import re

    s = load_session(omni)
    out = export_scenario(s, tmp_path / "demo.toml", tolerance=1e-4)
    text = out.path.read_text()
    keys = ("points", "rotations", "times", "start", "end")
    segments = "\n".join(
        line
        for block in text.split("[[")
        if ".segments]]" in block.split("\n", 1)[0]
        for line in block.splitlines()
        if line.startswith(keys)
    )
    assert segments.count("points") >= 2
    for number in re.findall(r"-?\d+\.\d+(?:e-?\d+)?", segments):
        mantissa = number.split("e")[0]
        assert len(mantissa.split(".")[1]) <= 9, number  # at most 1e-9 m, rad or s
        assert "e-1" not in number or abs(float(number)) >= 1e-9, number
    sc = load_scenario(out.path)
    for seg in sc.relative.segments + sc.reference.segments:
        pts, rots = np.asarray(seg.points), np.asarray(seg.rotations)
        same = (np.abs(np.diff(pts, axis=0)).max(axis=1) == 0) & (
            np.abs(np.diff(rots, axis=0)).max(axis=1) == 0
        )
        # Three equal knots in a row: the middle one was kept only if the spline needed it
        # (a clamped cubic overshoots a pause otherwise); count them to see it is rare.
        triples = int(np.sum(same[1:] & same[:-1]))
        assert triples <= max(2, len(pts) // 10), (triples, len(pts))
    for _name, (dp, dr) in out.deviation.items():
        assert dp <= 1e-4 + 1e-12 and dr <= 1e-4 + 1e-12


def test_export_scenario_refuses_a_tolerance_of_zero(omni, tmp_path):
    with pytest.raises(ValueError, match="'tolerance' must be > 0"):
        export_scenario(omni, tmp_path / "x.toml", tolerance=0)
