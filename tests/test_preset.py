"""Bad presets and URDFs give one clear ValueError that names the file and the key."""

from pathlib import Path

import pytest

import dualarm_qp as dq
from dualarm_qp.resources import robots_dir


def write(preset_dir: Path, text: str) -> Path:
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    p = preset_dir / "p.toml"
    p.write_text(text if text else src)
    return p


def edit(preset_dir, old, new):
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    assert old in src
    p = preset_dir / "p.toml"
    p.write_text(src.replace(old, new, 1))
    return p


def test_shipped_presets_load():
    assert {"dual_ur5_omni", "ur5_srs7_omni"} <= set(dq.list_presets())
    info = {p["name"]: p for p in dq.preset_info()}
    assert info["dual_ur5_omni"]["extra"] is None and info["panda_ur5_omni"]["extra"] == "robots"
    for name, p in info.items():
        if p["available"]:
            dq.load_system(name)
        else:  # a clear error naming the extra to install
            with pytest.raises(dq.ConfigError, match=r"dualarm-qp\[robots\]"):
                dq.load_system(name)


def test_copy_of_default_preset_loads(preset_dir):
    assert dq.load_system(write(preset_dir, "")).nv == 18


def test_missing_preset_names_the_file():
    with pytest.raises(ValueError, match="no_such_preset"):
        dq.load_system("no_such_preset")
    with pytest.raises(ValueError, match="not found"):
        dq.load_system("/tmp/definitely/missing.toml")


def test_malformed_toml_names_the_file(preset_dir):
    p = write(preset_dir, "name = [unclosed\n")
    with pytest.raises(dq.ConfigError, match=r"p\.toml.*not valid TOML"):
        dq.load_system(p)


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('ee_frame = "tool0"', 'ee_frame = "no_such_frame"', "robot_a.ee_frame"),
        ('urdf = "ur5.urdf"', 'urdf = "missing.urdf"', "robot_a.urdf"),
        ('base = "omni"', 'base = "hovercraft"', "robot_a.base"),
        ("placement = [0.0, 0.0, 0.0]", "placement = [0.0, 0.0]", "robot_a.placement"),
        ("linear = 0.5", "linear = -1.0", "robot_a.base_velocity.linear"),
        ('ee_frame = "tool0"', 'ee_frame = "tool0"\ncolour = "red"', "robot_a.colour"),
        ("q_neutral = [2.877212,", "q_neutral = [99.0,", "robot_a.q_neutral"),
    ],
)
def test_bad_key_names_file_and_key(preset_dir, old, new, key):
    p = edit(preset_dir, old, new)
    with pytest.raises(dq.ConfigError) as info:
        dq.load_system(p)
    msg = str(info.value)
    assert "p.toml" in msg and key in msg


def test_malformed_urdf_names_the_urdf(preset_dir):
    (preset_dir / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    p = edit(preset_dir, 'urdf = "ur5.urdf"', 'urdf = "broken.urdf"')
    with pytest.raises(dq.ConfigError, match=r"broken\.urdf"):
        dq.load_system(p)


def test_bad_base_override():
    with pytest.raises(ValueError, match="base"):
        dq.load_system(base="tank")
