"""Session export as MCAP (dualarm_qp.sessions.export_mcap): an MCAP file that mcap's own
reader reads back to the session's values."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.sessions.export_mcap import export_mcap
from dualarm_qp.sessions.format import STOP
from dualarm_qp.sessions.reader import load_session

import session_script

mcap_reader = pytest.importorskip("mcap.reader", reason="MCAP export needs the record extra")


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    session_script.record(d, sim_clock=True)
    return d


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


def test_export_mcap_refuses_a_negative_rate(omni, tmp_path):
    with pytest.raises(ValueError, match="'--rate' must be >= 0"):
        export_mcap(omni, tmp_path / "x.mcap", rate=-1)
