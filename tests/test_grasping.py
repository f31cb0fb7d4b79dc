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


# -- MuJoCo fingers (dualarm_qp.plants.mujoco) -----------------------------------------------------
def _mujoco():
    pytest.importorskip("mujoco", reason="the MuJoCo plant needs the sim extra (mujoco)")
    from dualarm_qp.plants.mujoco import MujocoPlant

    return MujocoPlant


def test_mujoco_fingers_are_force_limited_servos_and_measured():
    import dualarm_qp as dq

    MujocoPlant = _mujoco()
    system = dq.load_system(base="fixed")
    bare = MujocoPlant(system, dt=1e-3)
    plant = MujocoPlant(system, dt=1e-3, fingers=True)
    assert not bare.fingers and plant.model.nv == bare.model.nv + 4  # two fingers per hand
    m = plant.model
    fingers = [i for i in range(m.nu) if m.actuator(i).name.endswith("/finger")]
    assert len(fingers) == 4
    for i in fingers:
        assert m.actuator_forcelimited[i] and np.allclose(m.actuator_forcerange[i], [-70, 70])
    plant.send(np.zeros(system.nv))
    plant.send_gripper([1.0, np.nan])
    values = []
    for _ in range(700):
        plant.advance(1e-3)
        values.append(plant.read_gripper())
    values = np.array(values)
    # The value moves at the gripper's speed (2 /s), the servo a few ms behind it; B's stays open.
    assert 0.45 < values[249, 0] < 0.5 and values[-1, 0] > 0.999
    assert np.all(values[:, 1] < 1e-6)
    q, _, _ = plant.read()
    assert np.abs(q - system.neutral()).max() < 1e-6  # the arm did not feel its fingers move
    # Without simulated fingers the plant's fingers are ideal, as the kinematic plant's.
    bare.send_gripper([1.0, np.nan])
    for _ in range(250):
        bare.advance(1e-3)
    assert bare.read_gripper()[0] == pytest.approx(0.5)


def test_a_cube_lifted_by_friction_alone():
    """A's fingers close on a 5 cm, 0.1 kg cube on a table and the arm lifts it 10 cm: the cube
    rises with the hand and hardly moves in it; the fingers stop on its faces (25 mm each)."""
    import mujoco
    import pinocchio as pin

    import dualarm_qp as dq
    from dualarm_qp.tools.scenario_file import ControllerOptions

    MujocoPlant = _mujoco()
    system = dq.load_system(base="fixed")
    q0, dt = system.neutral(), 1e-3
    T = system.reference_pose(q0)
    centre = T.translation + T.rotation @ np.array([0.0, 0.0, 0.05])  # between the pads
    cube = {"name": "cube", "size": [0.05] * 3, "mass": 0.1, "position": list(centre)}
    table = {"size": [0.4, 0.6, 0.04], "position": [centre[0], 0.0, centre[2] - 0.025]}
    plant = MujocoPlant(system, dt=dt, objects=[cube], table=table)
    assert plant.fingers  # objects: the fingers are simulated
    ctrl = ControllerOptions().build(system, dt, with_reference=True)
    ctrl.set_relative_target(system.relative_pose(q0))
    ctrl.set_gripper("a", 1.0)
    body = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_BODY, "box/cube")
    slip = []
    for k in range(3500):
        t = k * dt
        lift = 0.1 * min(1.0, max(0.0, t - 1.0) / 2.0)
        ctrl.set_reference_target(pin.SE3(T.rotation, T.translation + np.array([0.0, 0.0, lift])))
        q, _, _ = plant.read()
        plant.send(ctrl.step(q))
        plant.send_gripper(ctrl.last.gripper_command)
        plant.advance(dt)
        if t >= 1.0:
            hand = system.reference_pose(plant.read()[0])
            slip.append(hand.actInv(plant.data.xpos[body].copy()))
    assert plant.fault is None
    z = plant.data.xpos[body][2]
    assert z - centre[2] > 0.095, z - centre[2]
    slip = np.array(slip)
    assert np.abs(slip - slip[0]).max() < 1e-3
    assert plant.read_gripper()[0] == pytest.approx(0.375, abs=0.01)  # (40 - 25) / 40 mm


@pytest.mark.parametrize(
    "option, value, match",
    [
        ("fingers", "yes", "fingers"),
        ("objects", [{"name": "c", "colour": 1}], "colour"),
        ("objects", [{"mass": -1.0}], r"objects\[0\].mass"),
        ("objects", [{"size": [0.05, 0.05]}], r"objects\[0\].size"),
        ("objects", [{"name": "no spaces"}], r"objects\[0\].name"),
        ("objects", [{"position": [0, 0, float("nan")]}], r"objects\[0\].position"),
        ("table", {"height": 1.0}, "table"),
        ("table", {"size": [0.1, -0.1, 0.1]}, "table.size"),
    ],
)
def test_bad_object_options_are_named(option, value, match):
    import dualarm_qp as dq
    from dualarm_qp.errors import DualArmError

    MujocoPlant = _mujoco()
    with pytest.raises(DualArmError, match=match):
        MujocoPlant(dq.load_system(base="fixed"), dt=1e-3, **{option: value})


# -- boxes and a table in a scenario (dualarm_qp.tools.scenario_file, scenario.object_metrics) ----
PICK = """
name = "pick"
system = "dual_ur5_omni"
base = "fixed"
dt = 0.002
duration = 4.0
plant = "mujoco"

[table]
size = [0.5, 0.7, 0.04]
position = [0.65, 0.05, 0.625]

[[box]]
name = "cube"
size = [0.05, 0.05, 0.05]
mass = 0.1
position = [0.57, 0.0, 0.65]
goal = [0.57, 0.0, 0.75]

[reference]
[[reference.segments]]
type = "line"
start = 0.2
end = 1.5
to = [0.0, 0.0, -0.10]
[[reference.segments]]
type = "line"
start = 2.2
end = 3.5
to = [0.0, 0.0, 0.10]

[[gripper_a.segments]]
type = "close"
start = 1.5
end = 1.8
"""


def test_a_scenario_picks_a_cube_off_its_table():
    """A comes down on the cube, closes and lifts it 10 cm to its goal: held by A (only), hardly
    slipping, never dropped; the goal reached within 1 cm."""
    _mujoco()
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "pick.toml"
        p.write_text(PICK)
        sc = Scenario.load(p)
    assert sc.boxes[0]["name"] == "cube" and sc.table is not None
    run = sc.run().runs["default"]
    m, log = run.metrics, run.log
    assert m["plant_fault"] is None
    cube = m["objects"]["cube"]
    assert cube["held_by_a_s"] > 1.5 and cube["held_by_b_s"] == 0.0
    assert m["object_success"] is True and m["object_dropped"] is False
    assert m["object_final_error_mm"] < 10.0 and m["object_max_slip_mm"] < 2.0
    assert log.object_position.shape == (len(log.t), 1, 3)
    assert log.object_position[-1, 0, 2] - 0.65 > 0.09  # lifted
    # Not held by both hands: no internal force from the contacts.
    assert m["internal_force_rms_n"] is None


def test_a_box_dropped_is_reported(tmp_path):
    """A lifts the cube and opens its jaws mid-air: dropped, no success."""
    _mujoco()
    text = PICK.replace('type = "close"\nstart = 1.5\nend = 1.8', (
        'type = "close"\nstart = 1.5\nend = 1.8\n[[gripper_a.segments]]\ntype = "open"\n'
        "start = 3.5\nend = 3.6"
    ))  # fmt: skip
    p = tmp_path / "drop.toml"
    p.write_text(text)
    m = Scenario.load(p).run().runs["default"].metrics
    assert m["object_dropped"] is True and m["object_success"] is False


BAD_BOX = {
    "no position": ("position = [0.57, 0.0, 0.65]\n", "", "box[0].position"),
    "bad name": ('name = "cube"', 'name = "a cube"', "box[0].name"),
    "unknown key": ("mass = 0.1", "mass = 0.1\ncolour = 1", "box[0].colour"),
    "bad size": ("size = [0.05, 0.05, 0.05]", "size = [0.05, 0.0, 0.05]", "box[0].size"),
    "bad goal": ("goal = [0.57, 0.0, 0.75]", "goal = [0.57, 0.0]", "box[0].goal"),
    "table key": ("position = [0.65, 0.05, 0.625]", "height = 3", "table.height"),
    "kinematic plant": ('plant = "mujoco"', 'plant = "kinematic"', "box"),
}


@pytest.mark.parametrize("case", sorted(BAD_BOX))
def test_a_bad_box_or_table_names_the_file_and_key(tmp_path, case):
    old, new, key = BAD_BOX[case]
    assert old in PICK
    p = tmp_path / "s.toml"
    p.write_text(PICK.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        Scenario.load(p)
    assert exc.value.key == key and "s.toml" in str(exc.value)


# -- scenarios/pick_handover.toml ----------------------------------------------------------------
def test_pick_handover_succeeds_with_the_cube_moved(tmp_path):
    """The shipped pick and hand-over on one seed (the cube moved and turned): A picks it, both
    hold it, B takes it and sets it down within 1 cm of its goal, never dropped; run through the
    CLI, which writes the metrics."""
    import json

    _mujoco()
    from dualarm_qp.tools import cli

    sc = Scenario.load("pick_handover").with_seed(3)
    ((d, yaw),) = sc.box_displacements()
    assert np.abs(d).max() <= 0.02 and abs(yaw) <= np.radians(15) and np.abs(d).max() > 0.005
    goal = sc.boxes_now()[0]["goal"]
    start = sc.boxes_now()[0]["position"]
    assert np.linalg.norm(goal - start) == pytest.approx(0.20)  # the goal moves with the cube
    out = tmp_path / "out"
    assert cli.main(["run", "pick_handover", "--seed", "3", "--quiet", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["runs"]["default"]
    cube = m["objects"]["cube"]
    assert m["plant_fault"] is None and m["object_success"] is True
    assert m["object_dropped"] is False and m["object_final_error_mm"] < 10.0
    assert cube["held_by_a_s"] > 3.0 and cube["held_by_b_s"] > 3.0 and cube["held_by_both_s"] > 0.5
    assert m["object_max_slip_mm"] < 5.0
    assert m["internal_force_max_n"] is not None and m["internal_force_max_n"] > 0.0
    log = np.load(out / "log-default.npz")
    assert log["object_held"].shape == (6000, 1) and log["gripper_value"].shape == (6000, 2)


def test_seed_and_follow_are_checked(tmp_path):
    with pytest.raises(Exception, match="seed"):
        Scenario.load("pick_handover").with_seed(-1)
    text = PICK.replace(
        "[reference]\n", '[reference]\nfollow = "ball"\nfollow_start = 0.1\nfollow_end = 1.0\n'
    )
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        Scenario.load(p)
    assert exc.value.key == "reference.follow"


def _box_log(held, in_hand_x, z, dt=0.01):
    from types import SimpleNamespace

    n = len(held)
    box = {"name": "cube", "goal": np.array([0.0, 0.0, z[-1]])}
    sc = SimpleNamespace(boxes=[box], boxes_now=lambda: [box], dt=dt)
    in_hand = np.zeros((n, 1, 2, 3))
    in_hand[:, 0, 0, 0] = in_hand_x
    pos = np.zeros((n, 1, 3))
    pos[:, 0, 2] = z
    log = SimpleNamespace(
        object_position=pos,
        object_held=np.array(held, np.int8)[:, None],
        object_in_hand=in_hand,
        object_force=np.zeros((n, 1, 2, 3)),
    )
    return sc, log


def test_slip_is_measured_across_a_short_break_in_the_contacts():
    from dualarm_qp.tools.scenario import object_metrics

    # Held by A; the contacts break for 20 ms (under HOLD_GAP) while the box shifts 3 mm in the
    # hand: one hold, 3 mm of slip.
    held = [1] * 10 + [0] * 2 + [1] * 10
    x = [0.0] * 10 + [0.003] * 12
    z = [0.7] * 22
    m = object_metrics(*_box_log(held, x, z))
    assert m["object_max_slip_mm"] == pytest.approx(3.0)
    assert m["object_dropped"] is False and m["object_success"] is True
    # A break of 0.2 s ends the hold: the second hold starts where the box then sits.
    held = [1] * 10 + [0] * 20 + [1] * 10
    m = object_metrics(*_box_log(held, [0.0] * 10 + [0.003] * 30, [0.7] * 40))
    assert m["object_max_slip_mm"] == pytest.approx(0.0)
    # Let go and 5 cm lower with no hand on it: dropped, no success.
    m = object_metrics(*_box_log([1] * 10 + [0] * 10, [0.0] * 20, [0.7] * 10 + [0.65] * 10))
    assert m["object_dropped"] is True and m["object_success"] is False
