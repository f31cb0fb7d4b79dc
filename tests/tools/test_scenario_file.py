"""Scenario files (dualarm_qp.tools.scenario_file): every malformed file is one error naming
the file and the key, before anything runs."""

import pytest

from dualarm_qp.errors import ConfigError
from dualarm_qp.tools import cli
from dualarm_qp.tools.scenario_file import ScenarioFile

from tiny_scenario import TINY, write


# -- malformed files ------------------------------------------------------------------------------
def _swap(old, new):
    assert old in TINY
    return TINY.replace(old, new)


BAD = {
    "unknown top key": ("speed = 1\n" + TINY, "speed"),
    "unknown nested key": (
        TINY + "\n[controller.relative]\ngian = 3.0\n",
        "controller.relative.gian",
    ),
    "wrong type": (_swap("dt = 0.01", 'dt = "fast"'), "dt"),
    "missing dt": (_swap("dt = 0.01", ""), "dt"),
    "missing preset": (_swap('system = "dual_ur5_omni"', 'system = "no_such_preset"'), "system"),
    "bad base": (_swap('base = "fixed"', 'base = "hover"'), "base"),
    "dt not positive": (_swap("dt = 0.01", "dt = -0.01"), "dt"),
    "segment after duration": (_swap("end = 0.5\nto", "end = 0.9\nto"), "relative.segments[0].end"),
    "square is not a relative type": (
        _swap('type = "line"', 'type = "square"'),
        "relative.segments[0].type",
    ),
    "negative radius": (
        TINY + '\n[[relative.segments]]\ntype = "circle"\nradius = -0.1\n',
        "relative.segments[1].radius",
    ),
    "unknown joint": (_swap('joint = "A.joint6"', 'joint = "A.joint9"'), "spin[0].joint"),
    "unstable gain": (TINY + "\n[controller.relative]\ngain = 500.0\n", "controller.relative.gain"),
    "bad hierarchy": (TINY + '\n[controller]\nhierarchy = "fast"\n', "controller.hierarchy"),
    "bad solver": (TINY + '\n[controller]\nsolver = "magic"\n', "controller.solver"),
    "bad tick motion": (
        TINY + '\n[controller]\ntick_motion = "midpoint"\n',
        "controller.tick_motion",
    ),
    "axis weights size": (
        TINY + "\n[controller.reference]\naxis_weights = [1, 1]\n",
        "controller.reference.axis_weights",
    ),
    "variant key": (
        TINY + '\n[[variant]]\nname = "x"\ncontroller = { fomr = "exact" }\n',
        "variant[0].controller.fomr",
    ),
    "base on a fixed robot": (
        TINY + '\n[[base_a]]\ntype = "drive"\nvelocity = [0.1, 0, 0]\n',
        "base_a[0].type",
    ),
    "initial q size": (TINY + "\n[initial]\nq = [0.0, 1.0]\n", "initial.q"),
    "waypoint times": (
        TINY
        + '\n[[relative.segments]]\ntype = "waypoints"\nstart = 0.1\nend = 0.3\n'
        + "points = [[0, 0, 0.01], [0, 0, 0.02]]\ntimes = [0.3, 0.2]\n",
        "relative.segments[1]",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_file_names_file_and_key(tmp_path, case):
    text, key = BAD[case]
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        ScenarioFile.load(p)
    msg = str(err.value)
    assert str(p) in msg
    assert f"'{key}'" in msg, msg
    assert any(w in msg for w in ("expected", "unknown", "must")), msg


def test_drive_faster_than_the_base_is_rejected(tmp_path):
    text = _swap('base = "fixed"', 'base = "omni"') + (
        '\n[[base_b]]\ntype = "drive"\nvelocity = [0.0, 0.9, 0.0]\n'
    )
    with pytest.raises(ConfigError, match=r"'base_b\[0\]\.velocity'.*base limits"):
        ScenarioFile.load(write(tmp_path, text))


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        ScenarioFile.load(write(tmp_path, "dt = = 1"))
    with pytest.raises(ConfigError, match="not found"):
        ScenarioFile.load(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="scenario 'nope': unknown scenario"):
        ScenarioFile.load("nope")


def test_cli_bad_file_is_one_line_exit_2(tmp_path, capsys):
    p = write(tmp_path, "speed = 1\n" + TINY)
    code = cli.main(["run", str(p), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "speed" in err and str(p) in err
    assert not (tmp_path / "out").exists()  # caught before the run started
