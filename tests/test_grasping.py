"""Grasping, part 2 (issue 25): a scenario's gripper segments reach the controller and the plant
and are logged (dualarm_qp.tools.scenario_file, dualarm_qp.tools.scenario)."""

import numpy as np
import pytest

from dualarm_qp.errors import ConfigError
from dualarm_qp.tools.scenario import Scenario
from dualarm_qp.tools.scenario_file import GripperSegment, gripper_command

BASE = """
name = "grip"
system = "dual_ur5_omni"
base = "fixed"
dt = 0.01
duration = 1.0

[relative]
[[relative.segments]]
type = "hold"
start = 0.0
end = 1.0
"""

SEGMENTS = """
[[gripper_a.segments]]
type = "close"
start = 0.1
end = 0.2
[[gripper_a.segments]]
type = "to"
value = 0.25
start = 0.6
end = 0.6001
[[gripper_b.segments]]
type = "close"
start = 0.4
end = 0.4001
"""


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_gripper_command_ramps_then_holds():
    segs = [GripperSegment("close", 1.0, 2.0, 1.0), GripperSegment("to", 3.0, 3.5, 0.4)]
    assert gripper_command(segs, 0.5, 0.2) == 0.2  # before the first: the initial command
    assert gripper_command(segs, 1.5, 0.2) == pytest.approx(0.6)  # half way from 0.2 to 1
    assert gripper_command(segs, 2.5, 0.2) == 1.0  # held between segments
    assert gripper_command(segs, 3.25, 0.2) == pytest.approx(0.7)
    assert gripper_command(segs, 9.0, 0.2) == 0.4  # held after the last


def test_segments_reach_the_controller_and_the_plant(tmp_path):
    sc = Scenario.load(write(tmp_path, BASE + SEGMENTS))
    assert [s.kind for s in sc.gripper_segments[0]] == ["close", "to"]
    log = sc.run().log
    t = log.t
    cmd, val = log.gripper_command, log.gripper_value
    assert np.all(cmd[t < 0.1 - 1e-9, 0] == 0.0)
    assert np.all(cmd[(t > 0.2) & (t < 0.6), 0] == 1.0)
    assert cmd[-1, 0] == 0.25 and cmd[-1, 1] == 1.0
    assert np.all(cmd[t < 0.4 + 1e-9, 1] == 0.0)
    # The kinematic plant's fingers follow at the gripper's speed (2 /s): the measured value at
    # t is what the plant reached by then, one tick behind the command it was sent.
    assert val[0, 0] == 0.0
    k = int(np.searchsorted(t, 0.45))  # B commanded closed from 0.41
    assert 0.0 < val[k, 1] < 0.2
    assert val[-1, 1] == 1.0  # closed 0.5 s after the command
    assert val[-1, 0] == pytest.approx(0.25)
    assert np.all(np.diff(val[:, 1]) <= 2.0 * sc.dt + 1e-12)  # never faster than its speed


def test_no_segments_leave_the_grippers_at_their_start(tmp_path):
    log = Scenario.load(write(tmp_path, BASE)).run().log
    assert np.all(log.gripper_command == 0.0) and np.all(log.gripper_value == 0.0)


A_TIMES, B_TIMES = "start = 0.1\nend = 0.2", "start = 0.4\nend = 0.4001"
BAD = {
    "unknown type": ('type = "close"', 'type = "squeeze"', "gripper_a.segments[0].type"),
    "to without value": ('type = "to"\nvalue = 0.25', 'type = "to"', "gripper_a.segments[1].value"),
    "value out of range": ("value = 0.25", "value = 1.5", "gripper_a.segments[1].value"),
    "value NaN": ("value = 0.25", "value = nan", "gripper_a.segments[1].value"),
    "end before start": (A_TIMES, "start = 0.3\nend = 0.2", "gripper_a.segments[0].end"),
    "past duration": (B_TIMES, "start = 0.4\nend = 5.0", "gripper_b.segments[0].end"),
    "overlap": ("start = 0.6\n", "start = 0.15\n", "gripper_a.segments[1].start"),
    "unknown segment key": (B_TIMES, B_TIMES + "\nforce = 3", "gripper_b.segments[0].force"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_segment_names_the_file_and_key(tmp_path, case):
    old, new, key = BAD[case]
    assert old in SEGMENTS
    p = write(tmp_path, BASE + SEGMENTS.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        Scenario.load(p)
    assert exc.value.key == key and "s.toml" in str(exc.value)


def test_unknown_key_in_the_channel(tmp_path):
    p = write(tmp_path, BASE + "[gripper_a]\nspeed = 3\n")
    with pytest.raises(ConfigError) as exc:
        Scenario.load(p)
    assert exc.value.key == "gripper_a.speed"


def test_segments_for_an_arm_without_a_gripper(tmp_path):
    text = BASE.replace('"dual_ur5_omni"', '"tiago_pair"') + SEGMENTS.split("[[gripper_b")[0]
    with pytest.raises(ConfigError) as exc:
        Scenario.load(write(tmp_path, text))
    assert exc.value.key == "gripper_a" and "no gripper" in str(exc.value)
