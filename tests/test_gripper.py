"""Grippers (dualarm_qp.gripper): the preset table, the fingers' placements at a command, the
rate-limited command in the controller and the kinematic plant, and every bad value named."""

import math

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.gripper import FingerKinematics, GripperMotion, check_value
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.resources import robots_dir
from dualarm_qp.urdf import robot_data_dir

GRIPPER_A = """[robot_a.gripper]
joints = ["finger_left_joint"]
open = [0.04]
closed = [0.0]
speed = 2.0           # command units per second: open to closed in 0.5 s (80 mm/s per finger)
force = 70.0          # N
"""
JOINTS = 'joints = ["finger_left_joint"]'
needs_robots = pytest.mark.skipif(robot_data_dir() is None, reason="needs the robots extra")


def edit(preset_dir, old, new):
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    assert old in src
    p = preset_dir / "p.toml"
    p.write_text(src.replace(old, new, 1))
    return p


@pytest.fixture(scope="module")
def system():
    return dq.load_system()


def test_default_preset_has_a_parallel_jaw_gripper_per_arm(system):
    for robot in (system.robot_a, system.robot_b):
        g = robot.gripper
        assert g.joints == ("finger_left_joint",)
        assert g.followers == (("finger_right_joint", "finger_left_joint", 1.0, 0.0),)
        assert (g.speed, g.force, g.start) == (2.0, 70.0, 0.0)
        # Locked in the arm model at the start command (open), mimic followed; not QP joints.
        assert robot.locked == {"finger_left_joint": 0.04, "finger_right_joint": 0.04}
        assert robot.joint_names == [f"joint{i}" for i in range(1, 7)]
    assert system.nv == 18 and not any("finger" in n for n in system.velocity_names)


def test_fingers_leave_the_collision_model_as_it_was(system):
    from dualarm_qp.collision import CollisionModel

    cm = CollisionModel(system)
    # The hand is drawn, not collided: no finger or palm geometry, so no new pair.
    assert not any("finger" in n or "palm" in n for n in cm.names)


def test_the_hand_changes_neither_kinematics_nor_collision(system, tmp_path):
    """The default preset against the same preset on a UR5 generated without the hand."""
    import importlib.util

    from dualarm_qp.collision import CollisionModel

    spec = importlib.util.spec_from_file_location("generate", robots_dir() / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    bare = gen.arm_urdf(
        "ur5_dh", gen.UR5_DH, gen.UR5_RADII, gen.UR5_LIMITS, gen.UR5_VELOCITY, gen.UR5_EFFORT
    )
    assert "finger" not in bare
    (tmp_path / "ur5.urdf").write_text(bare)
    (tmp_path / "mobile_base.urdf").write_text(gen.base_urdf())
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    (tmp_path / "p.toml").write_text(src.replace(GRIPPER_A, "").replace(
        GRIPPER_A.replace("robot_a", "robot_b"), ""))  # fmt: skip
    old = dq.load_system(tmp_path / "p.toml")
    assert old.robot_a.gripper is None and old.robot_a.locked == {}
    cm_old, cm_new = CollisionModel(old), CollisionModel(system)
    assert cm_old.names == cm_new.names and cm_old.counts == cm_new.counts
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = system.random_configuration(rng)
        assert np.array_equal(old.relative_pose(q).homogeneous, system.relative_pose(q).homogeneous)
        assert np.array_equal(old.relative_jacobian(q), system.relative_jacobian(q))
        assert cm_old.closest(q) == cm_new.closest(q)


def test_joint_values_interpolate_and_follow_mimics(system):
    g = system.robot_a.gripper
    assert g.joint_values(0.0) == {"finger_left_joint": 0.04, "finger_right_joint": 0.04}
    assert g.joint_values(1.0) == {"finger_left_joint": 0.0, "finger_right_joint": 0.0}
    half = g.joint_values(0.25)
    assert half["finger_left_joint"] == pytest.approx(0.03)
    assert half["finger_right_joint"] == half["finger_left_joint"]


@pytest.mark.parametrize("bad", [math.nan, -0.01, 1.01, math.inf, "1", None, True])
def test_bad_command_values_are_named(bad):
    with pytest.raises(dq.DualArmError, match="argument 'value'.*0 = open"):
        check_value(bad)


def test_finger_placements_match_the_arm_model_at_start_and_move_with_the_command(system):
    robot = system.robot_a
    fk = FingerKinematics(robot, robot.gripper)
    assert fk.links == ["finger_left", "finger_right"]
    q = robot.q_arm_neutral
    at_start = fk.placements(q, robot.gripper.start)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    for link, T in at_start.items():
        ref = data.oMf[robot.model.getFrameId(link, pin.BODY)]
        assert np.allclose(T.homogeneous, ref.homogeneous, atol=1e-12)
    tool = data.oMf[robot.ee_id]
    closed = fk.placements(q, 1.0)
    for link, sign in (("finger_left", 1.0), ("finger_right", -1.0)):
        # Each finger slides 40 mm toward the tool axis along the tool's y axis.
        moved = closed[link].translation - at_start[link].translation
        assert np.allclose(moved, -sign * 0.04 * tool.rotation[:, 1], atol=1e-12)
        assert np.allclose(closed[link].rotation, at_start[link].rotation)
    # Closed, the two finger frames meet on the tool axis.
    gap = closed["finger_left"].translation - closed["finger_right"].translation
    assert np.linalg.norm(gap) < 1e-12


def test_finger_placements_on_the_arm_joints(system):
    """What a collision model following the fingers needs: each finger link on the arm
    model's joint it hangs on (joint6), the arm model's own placement at the start command."""
    robot = system.robot_a
    fk = FingerKinematics(robot, robot.gripper)
    start, closed = fk.on_arm_joints(robot.gripper.start), fk.on_arm_joints(1.0)
    j6 = robot.model.getJointId("joint6")
    for link in ("finger_left", "finger_right"):
        frame = robot.model.frames[robot.model.getFrameId(link, pin.BODY)]
        joint, T = start[link]
        assert joint == j6 == frame.parentJoint
        assert np.allclose(T.homogeneous, frame.placement.homogeneous, atol=1e-12)
        # Closing moves each finger 40 mm across the jaw, whatever the arm does.
        assert np.linalg.norm(closed[link][1].translation - T.translation) == pytest.approx(0.04)


def test_gripper_motion_moves_at_speed_and_lands_exactly(system):
    m = GripperMotion(system.robot_a.gripper)
    m.set(1.0)
    values = [m.step(1e-3) for _ in range(600)]
    # 2 units/s at 1 ms: 0.002 a tick, closed after 500 ticks, then still.
    assert values[0] == pytest.approx(0.002) and values[249] == pytest.approx(0.5)
    assert values[498] < 1.0 and values[499] == 1.0 and values[-1] == 1.0
    assert np.all(np.diff(values) <= 0.002 + 1e-15)
    m.set(0.9)
    assert m.step(1.0) == 0.9


@pytest.fixture(scope="module")
def ctrl(system):
    return dq.Controller(system, dt=1e-3, collision=False)


def test_set_gripper_reaches_last_rate_limited(system, ctrl):
    q = system.neutral()
    assert np.array_equal(ctrl.last.gripper_command, [0.0, 0.0])
    ctrl.set_gripper("a", 1.0)
    ctrl.set_gripper("B", 0.5)
    assert np.array_equal(ctrl.last.gripper_command, [1.0, 0.5])
    for _ in range(100):
        ctrl.step(q)
    assert ctrl.last.status in ("ok", "task_unmet")
    assert ctrl.last.gripper_value == pytest.approx([0.2, 0.2])
    # A hold freezes the fingers; releasing it moves them on.
    ctrl.hold(True)
    ctrl.step(q)
    assert ctrl.last.gripper_value == pytest.approx([0.2, 0.2])
    ctrl.hold(False)
    ctrl.stop(q, "test: plant fault")
    assert ctrl.last.gripper_value == pytest.approx([0.2, 0.2])
    for _ in range(400):
        ctrl.step(q)
    assert ctrl.last.gripper_value == pytest.approx([1.0, 0.5])


@pytest.mark.parametrize(
    ("arm", "value", "match"),
    [
        ("a", math.nan, "argument 'value'"),
        ("b", 1.5, "argument 'value'"),
        ("a", -1e-9, "argument 'value'"),
        ("c", 0.5, "argument 'arm'"),
        (0, 0.5, "argument 'arm'"),
    ],
)
def test_set_gripper_bad_arguments_are_named_and_change_nothing(ctrl, arm, value, match):
    before = ctrl.last.gripper_command.copy()
    with pytest.raises(dq.DualArmError, match=match):
        ctrl.set_gripper(arm, value)
    assert np.array_equal(ctrl.last.gripper_command, before)


def test_arm_without_gripper():
    system = dq.load_system("ur5_srs7_omni")
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    assert np.isnan(ctrl.last.gripper_command).all() and np.isnan(ctrl.last.gripper_value).all()
    with pytest.raises(dq.DualArmError, match="argument 'arm': arm 'a' has no gripper"):
        ctrl.set_gripper("a", 1.0)
    ctrl.step(system.neutral())
    assert np.isnan(ctrl.last.gripper_value).all()
    plant = KinematicPlant(system)
    plant.send_gripper([math.nan, math.nan])
    plant.advance(1e-3)
    assert np.isnan(plant.read_gripper()).all()
    with pytest.raises(dq.DualArmError, match=r"values\[1\]"):
        plant.send_gripper([math.nan, 1.0])


def test_kinematic_plant_moves_fingers_at_their_speed(system):
    plant = KinematicPlant(system)
    assert np.array_equal(plant.read_gripper(), [0.0, 0.0])
    plant.send_gripper(np.array([1.0, math.nan]))
    for _ in range(100):
        plant.advance(1e-3)
    assert plant.read_gripper() == pytest.approx([0.2, 0.0])
    # The controller's command, as the loop would pass it on.
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_gripper("b", 1.0)
    q = system.neutral()
    for _ in range(600):
        plant.send(ctrl.step(q))
        plant.send_gripper(ctrl.last.gripper_command)
        plant.advance(1e-3)
    # The controller commands A open (its start), B closed: the plant's fingers follow both.
    assert np.array_equal(plant.read_gripper(), [0.0, 1.0])
    with pytest.raises(dq.DualArmError, match=r"values\[0\]"):
        plant.send_gripper([2.0, 0.0])
    with pytest.raises(dq.DualArmError, match="2 commands"):
        plant.send_gripper([0.0])
    plant.reset(q)
    assert np.array_equal(plant.read_gripper(), [0.0, 0.0])


# -- bad tables -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("speed = 2.0 ", "speed = 0.0 ", "robot_a.gripper.speed"),
        ("speed = 2.0 ", "speed = nan ", "robot_a.gripper.speed"),
        ("speed = 2.0 ", 'speed = "fast" ', "robot_a.gripper.speed"),
        ("force = 70.0 ", "force = -1.0 ", "robot_a.gripper.force"),
        ("force = 70.0 ", "force = inf ", "robot_a.gripper.force"),
        ("force = 70.0 ", "force = 70.0\nstart = 1.5", "robot_a.gripper.start"),
        ("force = 70.0 ", "force = 70.0\ngrip = 1", "robot_a.gripper.grip"),
        ("force = 70.0          # N\n", "", "robot_a.gripper.force"),
        (JOINTS, 'joints = ["no_such_joint"]', "robot_a.gripper.joints[0]"),
        (JOINTS, 'joints = ["finger_right_joint"]', "robot_a.gripper.joints[0]"),
        (JOINTS, 'joints = ["joint6"]', "robot_a.gripper.joints[0]"),
        (JOINTS, "joints = []", "robot_a.gripper.joints"),
        (JOINTS, 'joints = "finger_left_joint"', "robot_a.gripper.joints"),
        ("open = [0.04]", "open = [0.05]", "robot_a.gripper.open[0]"),
        ("open = [0.04]", "open = [0.04, 0.0]", "robot_a.gripper.open"),
        ("closed = [0.0]", "closed = [0.04]", "robot_a.gripper.closed"),
        ("closed = [0.0]", "closed = [true]", "robot_a.gripper.closed[0]"),
        (GRIPPER_A, "[robot_a.gripper]\n", "robot_a.gripper.joints"),
    ],
)  # fmt: skip
def test_bad_gripper_table_names_file_and_key(preset_dir, old, new, key):
    p = edit(preset_dir, old, new)
    with pytest.raises(dq.ConfigError) as info:
        dq.load_system(p)
    msg = str(info.value)
    assert "p.toml" in msg and key in msg, msg


def test_gripper_that_is_no_table(preset_dir):
    src = (robots_dir() / "dual_ur5_omni.toml").read_text().replace(GRIPPER_A, "", 1)
    p = preset_dir / "p.toml"
    p.write_text(src.replace('urdf = "ur5.urdf"\n', 'urdf = "ur5.urdf"\ngripper = 3\n', 1))
    with pytest.raises(dq.ConfigError, match="p.toml: key 'robot_a.gripper': expected a table"):
        dq.load_system(p)


def test_a_fault_of_the_arm_is_named_before_the_gripper_s(preset_dir):
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    src = src.replace(JOINTS, 'joints = ["no_such_joint"]', 1)
    p = preset_dir / "p.toml"
    p.write_text(src.replace('ee_frame = "tool0"', 'ee_frame = "nowhere"', 1))
    with pytest.raises(dq.ConfigError, match="robot_a.ee_frame.*unknown frame 'nowhere'"):
        dq.load_system(p)
    p.write_text(src)
    with pytest.raises(dq.ConfigError, match=r"robot_a.gripper.joints\[0\]"):
        dq.load_system(p)


def test_finger_joint_also_locked_is_an_error(preset_dir):
    p = edit(
        preset_dir,
        'urdf = "ur5.urdf"\n',
        'urdf = "ur5.urdf"\nlocked_joints = { finger_right_joint = 0.01 }\n',
    )
    with pytest.raises(dq.ConfigError, match="robot_a.locked_joints.finger_right_joint"):
        dq.load_system(p)


def test_one_robot_gripper_goes_under_the_arm(preset_dir):
    src = (robots_dir() / "mobile_bimanual.toml").read_text()
    p = preset_dir / "p.toml"
    p.write_text(src + '\n[robot.gripper]\njoints = ["a_joint6"]\n')
    with pytest.raises(dq.ConfigError, match="robot.gripper"):
        dq.load_system(p)


# -- vendor hands ---------------------------------------------------------------------------------
@needs_robots
def test_panda_hand_as_it_ships_starts_half_open():
    system = dq.load_system("panda_ur5_omni")
    g = system.robot_a.gripper
    assert g.joints == ("panda_finger_joint1",) and g.followers[0][:2] == (
        "panda_finger_joint2",
        "panda_finger_joint1",
    )
    assert system.robot_a.locked == {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}
    assert system.robot_b.gripper is None
    fk = FingerKinematics(system.robot_a, g)
    q = system.robot_a.q_arm_neutral
    opened, closed = fk.placements(q, 0.0), fk.placements(q, 1.0)
    width = np.linalg.norm(
        opened["panda_leftfinger"].translation - opened["panda_rightfinger"].translation
    )
    assert width == pytest.approx(0.08)
    assert np.linalg.norm(
        closed["panda_leftfinger"].translation - closed["panda_rightfinger"].translation
    ) == pytest.approx(0.0, abs=1e-12)


@needs_robots
def test_pr2_grippers_turn_with_their_mimics():
    system = dq.load_system("pr2")
    for robot, side in ((system.robot_a, "l"), (system.robot_b, "r")):
        g = robot.gripper
        assert g.joints == (f"{side}_gripper_l_finger_joint",) and len(g.followers) == 5
        fk = FingerKinematics(robot, g)
        q = robot.q_arm_neutral
        # At start (closed) the placements are the arm model's; opened, the fingers turn apart.
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, q)
        start = fk.placements(q, g.start)
        for link, T in start.items():
            ref = data.oMf[robot.model.getFrameId(link, pin.BODY)]
            assert np.allclose(T.homogeneous, ref.homogeneous, atol=1e-9), link
        for link, (joint, T) in fk.on_arm_joints(g.start).items():
            frame = robot.model.frames[robot.model.getFrameId(link, pin.BODY)]
            assert joint == frame.parentJoint > 0
            assert np.allclose(T.homogeneous, frame.placement.homogeneous, atol=1e-9), link
        opened = fk.placements(q, 0.0)
        tips = [f"{side}_gripper_l_finger_tip_link", f"{side}_gripper_r_finger_tip_link"]
        assert np.linalg.norm(opened[tips[0]].translation - opened[tips[1]].translation) > (
            np.linalg.norm(start[tips[0]].translation - start[tips[1]].translation) + 0.03
        )
