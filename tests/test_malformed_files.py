"""Malformed presets and URDFs: one clear ConfigError each, naming the file and the key.

Extends tests/test_preset.py (which covers a bad ee_frame, a missing URDF, an unknown base,
a short placement, a negative speed, an unknown key, q_neutral outside the limits and a
truncated URDF) with every other key's wrong type, non-finite numbers, empty and binary
files, and URDFs the controller cannot drive.
"""

import re
from pathlib import Path

import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.resources import robots_dir

SRC = (robots_dir() / "dual_ur5_omni.toml").read_text()
Q_NEUTRAL_A = "q_neutral = [2.877212, -1.543935, 1.593301, -0.049365, 1.306415, -1.570796]"
MOUNT = "mount = { xyz = [0.0, 0.0, 0.35], rpy = [0.0, 0.0, 0.0] }"
BASE_VELOCITY = "base_velocity = { linear = 0.5, angular = 1.0 }"


def write(preset_dir: Path, text: str) -> Path:
    p = preset_dir / "p.toml"
    p.write_text(text)
    return p


def edit(preset_dir: Path, old: str, new: str) -> Path:
    assert old in SRC, old
    return write(preset_dir, SRC.replace(old, new, 1))


def config_error(path: Path) -> str:
    """Load ``path``; it must raise exactly one ConfigError (a ValueError). Its message."""
    with pytest.raises(dq.ConfigError) as info:
        dq.load_system(path)
    assert isinstance(info.value, ValueError)
    msg = str(info.value)
    assert "\n" not in msg, "one line, please"
    assert "Traceback" not in msg
    return msg


# -- preset files ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("", "robot_a"),  # an empty file is a valid, empty TOML table
        ("# only a comment\n", "robot_a"),
        ("robot_a = 5\nrobot_b = 6\n", "robot_a"),  # sections that are not tables
        ('robot_a = "ur5.urdf"\nrobot_b = "ur5.urdf"\n', "robot_a"),
        ("robot_a = [1, 2]\nrobot_b = [3]\n", "robot_a"),
        ("[[robot_a]]\n" + SRC[SRC.index("[robot_a]") + len("[robot_a]") :], "robot_a"),
        (SRC[: SRC.index("[robot_b]")], "robot_b"),  # robot_b missing
        (SRC.replace('name = "dual_ur5_omni"', 'name = "x"\nspeed = 3', 1), "speed"),
    ],
)
def test_preset_structure(preset_dir, text, key):
    msg = config_error(write(preset_dir, text))
    assert "p.toml" in msg and f"'{key}'" in msg


def test_binary_preset_is_malformed_toml(preset_dir):
    p = preset_dir / "p.toml"
    p.write_bytes(b"\xff\xfe\x00\x01garbage\x00")
    msg = config_error(p)
    assert "p.toml" in msg and "TOML" in msg


def test_preset_path_is_a_directory(preset_dir):
    (preset_dir / "sub.toml").mkdir()
    msg = config_error(preset_dir / "sub.toml")
    assert "sub.toml" in msg


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('urdf = "ur5.urdf"', "urdf = 5", "robot_a.urdf"),
        ('urdf = "ur5.urdf"', 'urdf = ["ur5.urdf"]', "robot_a.urdf"),
        ('urdf = "ur5.urdf"', 'urdf = "."', "robot_a.urdf"),  # a directory, not a file
        ('ee_frame = "tool0"', "ee_frame = 3", "robot_a.ee_frame"),
        ('base = "omni"', "base = 7", "robot_a.base"),
        ('base = "omni"', "base = true", "robot_a.base"),
        ('base_urdf = "mobile_base.urdf"', "base_urdf = 5", "robot_a.base_urdf"),
        ('base_urdf = "mobile_base.urdf"', 'base_urdf = "nope.urdf"', "robot_a.base_urdf"),
        ("placement = [0.0, 0.0, 0.0]", 'placement = "here"', "robot_a.placement"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [true, 0.0, 0.0]", "robot_a.placement"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [nan, 0.0, 0.0]", "robot_a.placement"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [0.0, -inf, 0.0]", "robot_a.placement"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [0.0, 0.0, 0.0, 0.0]", "robot_a.placement"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [[0.0], 0.0, 0.0]", "robot_a.placement"),
        (MOUNT, "mount = 5", "robot_a.mount"),
        (MOUNT, "mount = { xyz = [0.0, 0.35] }", "robot_a.mount.xyz"),
        (MOUNT, 'mount = { rpy = ["a", 0, 0] }', "robot_a.mount.rpy"),
        (MOUNT, "mount = { xyz = [0.0, 0.0, nan] }", "robot_a.mount.xyz"),
        (MOUNT, "mount = { quat = [0, 0, 0, 1] }", "robot_a.mount"),
        (BASE_VELOCITY, "base_velocity = 3", "robot_a.base_velocity"),
        (BASE_VELOCITY, 'base_velocity = { linear = "fast" }', "robot_a.base_velocity.linear"),
        (BASE_VELOCITY, "base_velocity = { angular = 0 }", "robot_a.base_velocity.angular"),
        (BASE_VELOCITY, "base_velocity = { linear = true }", "robot_a.base_velocity.linear"),
        (BASE_VELOCITY, "base_velocity = { linear = nan }", "robot_a.base_velocity.linear"),
        (BASE_VELOCITY, "base_velocity = { lateral = 1.0 }", "robot_a.base_velocity"),
        (Q_NEUTRAL_A, "q_neutral = [1.0, 2.0]", "robot_a.q_neutral"),
        (Q_NEUTRAL_A, 'q_neutral = "zero"', "robot_a.q_neutral"),
        (Q_NEUTRAL_A, "q_neutral = [nan, 0, 0, 0, 0, 0]", "robot_a.q_neutral"),
        (Q_NEUTRAL_A, "q_neutral = [0, 0, 0, 0, 0, 0, 0]", "robot_a.q_neutral"),
        (Q_NEUTRAL_A, "q_neutral = 0.0", "robot_a.q_neutral"),
    ],
)
def test_wrong_type_for_each_key(preset_dir, old, new, key):
    msg = config_error(edit(preset_dir, old, new))
    assert "p.toml" in msg and f"'{key}'" in msg


def test_robot_b_keys_are_named_too(preset_dir):
    i = SRC.index("[robot_b]")
    text = SRC[:i] + SRC[i:].replace('base = "omni"', 'base = "tank"', 1)
    msg = config_error(write(preset_dir, text))
    assert "'robot_b.base'" in msg


def test_infinite_base_speed_is_rejected(preset_dir):
    msg = config_error(edit(preset_dir, BASE_VELOCITY, "base_velocity = { linear = inf }"))
    assert "'robot_a.base_velocity.linear'" in msg


def test_name_must_be_a_string(preset_dir):
    msg = config_error(edit(preset_dir, 'name = "dual_ur5_omni"', "name = 5"))
    assert "'name'" in msg


# -- URDF files -----------------------------------------------------------------------------

JOINT = (
    '<joint name="j1" type="{type}"><parent link="a"/><child link="b"/>'
    '<axis xyz="{axis}"/>{limit}</joint>'
)
LIMIT = '<limit lower="{lo}" upper="{hi}" velocity="{vel}" effort="1"/>'


GOOD_LIMIT = LIMIT.format(lo=-1, hi=1, vel=1)


def urdf(type_="revolute", axis="0 0 1", limit=GOOD_LIMIT) -> str:
    return (
        '<robot name="r"><link name="a"/><link name="b"/><link name="tool0"/>'
        + JOINT.format(type=type_, axis=axis, limit=limit)
        + '<joint name="t" type="fixed"><parent link="b"/><child link="tool0"/></joint></robot>'
    )


def with_urdf(preset_dir: Path, text: str | bytes, name: str = "arm.urdf") -> Path:
    """A preset whose robot A uses the URDF ``text`` (and no q_neutral of another size)."""
    f = preset_dir / name
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    src = re.sub(r"\[robot_a\.gripper\]\n(?:[^\[\n].*\n)*", "", SRC, count=1)  # its fingers
    return write(preset_dir, src.replace(Q_NEUTRAL_A, "", 1).replace("ur5.urdf", name, 1))


def test_a_one_joint_urdf_loads(preset_dir):
    """The template itself is fine, so each case below fails for its own reason only."""
    system = dq.load_system(with_urdf(preset_dir, urdf()))
    assert system.robot_a.nv_arm == 1


def test_a_continuous_joint_is_an_unbounded_revolute_one(preset_dir):
    text = urdf(type_="continuous", limit='<limit velocity="2" effort="1"/>')
    system = dq.load_system(with_urdf(preset_dir, text))
    r = system.robot_a
    assert r.nq_arm == r.nv_arm == 1 and r.arm_velocity[0] == 2.0
    assert r.arm_lower[0] == -np.inf and r.arm_upper[0] == np.inf


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("", "malformed URDF"),
        (b"\xff\xfe\x00garbage\x00", "malformed URDF"),
        ("<html><body>hello</body></html>", "malformed URDF"),
        ("<robot name='x'><link name='a'>", "malformed URDF"),
        # A continuous joint the arm drives needs a velocity limit (a wheel's is optional).
        (urdf(type_="continuous", limit=""), "velocity"),
        (urdf(type_="floating", limit=""), "j1"),
        (urdf(type_="planar", limit=""), "j1"),
        (
            '<robot name="r"><link name="a"/><link name="tool0"/><joint name="t" type="fixed">'
            '<parent link="a"/><child link="tool0"/></joint></robot>',
            "no movable joints",
        ),
    ],
)
def test_bad_urdf_names_preset_urdf_and_key(preset_dir, text, words):
    msg = config_error(with_urdf(preset_dir, text))
    assert "p.toml" in msg and "arm.urdf" in msg and "'robot_a." in msg
    assert words in msg


@pytest.mark.parametrize(
    "text",
    [
        urdf(limit=""),  # a revolute joint without <limit>
        urdf(limit=LIMIT.format(lo="abc", hi=1, vel=1)),
        urdf(limit=LIMIT.format(lo="nan", hi=1, vel=1)),
    ],
    ids=["no-limit", "non-numeric-limit", "nan-limit"],
)
def test_urdf_parse_error_names_the_joint(preset_dir, text):
    msg = config_error(with_urdf(preset_dir, text))
    assert "arm.urdf" in msg and "j1" in msg


@pytest.mark.parametrize(
    "text",
    [
        urdf(limit=LIMIT.format(lo=1, hi=-1, vel=1)),  # lower > upper
        urdf(limit=LIMIT.format(lo=-1, hi=1, vel=0)),  # a joint that may never move
        urdf(limit=LIMIT.format(lo=-1, hi=1, vel=-2)),
        urdf(axis="0 0 0"),  # a joint that moves nothing
    ],
    ids=["inverted-limits", "zero-velocity", "negative-velocity", "zero-axis"],
)
def test_urdf_with_undrivable_joint_is_rejected(preset_dir, text):
    msg = config_error(with_urdf(preset_dir, text))
    assert "arm.urdf" in msg and "j1" in msg
