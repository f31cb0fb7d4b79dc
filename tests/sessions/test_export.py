"""Session export (dualarm_qp.sessions.export): a scenario that loads, runs and asks for the
recorded targets; an MCAP file that mcap's own reader reads back to the session's values."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.sessions.export import export_mcap, export_scenario
from dualarm_qp.sessions.recording import STOP, load_session
from dualarm_qp.sessions.replay import recorded_errors
from dualarm_qp.tools import cli
from dualarm_qp.tools.scenario import load_scenario

import session_script

mcap_reader = pytest.importorskip("mcap.reader", reason="MCAP export needs the record extra")


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    session_script.record(d, sim_clock=True)
    return d


# -- scenario -------------------------------------------------------------------------------------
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


def test_cli_run_plays_the_exported_scenario(omni, tmp_path, capsys):
    path = tmp_path / "demo.toml"
    assert cli.main(["export", str(omni), "--scenario", str(path)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {path}" in printed and "largest target deviation" in printed
    assert cli.main(["run", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["runs"]["default"]["ticks"] == 300


def test_export_errors(omni, tmp_path, capsys):
    assert cli.main(["export", str(omni)]) == 2
    assert "nothing to write" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "none"), "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert "none: no such session directory" in capsys.readouterr().err
    with pytest.raises(ValueError, match="'tolerance' must be > 0"):
        export_scenario(omni, tmp_path / "x.toml", tolerance=0)
    with pytest.raises(ValueError, match="'--rate' must be >= 0"):
        export_mcap(omni, tmp_path / "x.mcap", rate=-1)


# -- MCAP ---------------------------------------------------------------------------------------
def _read(path: Path) -> dict[str, list]:
    """Every message by topic, decoded from JSON, with its schema name and log time."""
    by_topic = defaultdict(list)
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)  # a valid JSON schema document
            by_topic[channel.topic].append(
                (schema.name, message.log_time, json.loads(message.data))
            )
    return by_topic


def test_mcap_reads_back_with_mcaps_own_reader(omni, tmp_path):
    s = load_session(omni)
    out = export_mcap(s, tmp_path / "s.mcap", rate=0)
    got = _read(out.path)
    assert {t: len(m) for t, m in got.items()} == out.counts
    n = s.ticks
    t0 = out.start_ns
    want_ns = [t0 + round((s.t[k] - s.t[0]) * 1e9) for k in range(n)]

    joints = got["/joint_states"]
    assert len(joints) == n
    assert {x[0] for x in joints} == {"dualarm_qp.JointState"}
    assert [x[1] for x in joints] == want_ns
    for k, (_, ns, msg) in enumerate(joints):
        assert msg["tick"] == k and msg["timestamp"] == {"sec": ns // 10**9, "nsec": ns % 10**9}
        assert msg["position"] == s.q[k].tolist()  # JSON floats: every bit
        assert msg["velocity"] == s.v[k].tolist()
    assert joints[0][2]["velocity_names"] == s.velocity_names
    assert joints[0][2]["velocity_measured"] == s.v_measured[0].tolist()

    status = got["/status"]
    assert [m["status"] for _, _, m in status] == s.status.tolist()
    assert status[250][2]["command"] == "stop" and s.kind[250] == STOP
    assert status[250][2]["reason"] == "scripted plant fault"

    targets = got["/relative/target"]
    assert {x[0] for x in targets} == {"foxglove.PoseInFrame"} and len(targets) == n
    for k in (0, 77, n - 1):
        pose = targets[k][2]["pose"]
        p = [pose["position"][a] for a in "xyz"]
        assert p == s.relative_target[k, :, 3].tolist()
        q = pose["orientation"]
        R = pin.Quaternion(q["w"], q["x"], q["y"], q["z"]).toRotationMatrix()
        assert np.abs(R - s.relative_target[k, :, :3]).max() < 1e-12
    have = np.isfinite(s.reference_target).all(axis=(1, 2))
    assert len(got["/reference/target"]) == int(have.sum()) < n
    assert len(got["/reference/measured"]) == n and len(got["/tf"]) == n
    frames = {t["child_frame_id"] for t in got["/tf"][0][2]["transforms"]}
    assert frames == {"A/ee", "B/tool", "A/root", "B/root", "B/tool_target", "A/ee_target"}

    calls = got["/calls"]
    assert [m["name"] for _, _, m in calls] == [c.name for c in s.calls]
    assert [m["tick"] for _, _, m in calls] == [c.tick for c in s.calls]
    assert [ns for _, ns, _ in calls] == [want_ns[min(c.tick, n - 1)] for c in s.calls]
    goals = [c for c in s.calls if c.name == "set_relative_target"]
    assert len(got["/relative/goal"]) == len(goals)
    first = got["/relative/goal"][0][2]["pose"]["position"]
    assert [first[a] for a in "xyz"] == goals[0].args[0].translation.tolist()
    spin = next(m for _, _, m in calls if m["name"] == "set_joint_velocity")
    assert spin["args"] == ["A.joint6", 1.5]

    inputs = got["/inputs"]
    assert len(inputs) == len(s.inputs)
    assert [m["msg"] for _, _, m in inputs] == [i.msg for i in s.inputs]
    assert [m["received"] for _, _, m in inputs] == [i.received for i in s.inputs]
    options = got["/events/options"]
    assert [m["fields"] for _, _, m in options] == [
        e.fields for e in s.events if e.kind == "options"
    ]
    assert len(got["/events/latency"]) == 3
    assert len(got["/events/controller"]) == 2  # the two taped controllers
    log = [m["message"] for _, _, m in got["/log"]]
    assert "tick 250: plant_fault (scripted plant fault)" in log
    assert any(x.startswith("tick 170: hold") for x in log)


def test_mcap_rate_thins_the_per_tick_channels_only(omni, tmp_path):
    s = load_session(omni)
    out = export_mcap(s, tmp_path / "s.mcap", rate=10.0)  # dt 0.01: every 10th tick
    assert out.ticks == [*range(0, 300, 10), 299]
    got = _read(out.path)
    assert [m["tick"] for _, _, m in got["/joint_states"]] == out.ticks
    assert len(got["/status"]) == len(out.ticks)
    assert len(got["/calls"]) == len(s.calls)  # every command, whatever the rate
    assert len(got["/inputs"]) == len(s.inputs)
