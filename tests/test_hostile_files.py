"""Hostile files, each from a real separate process: ``dualarm-qp run FILE`` (scenarios) and
``dualarm-qp web --system FILE`` (presets). Every class must end in exit code 2 and one line on
stderr naming the file (and the key, where there is one), with no traceback, in bounded time
and memory (the child's peak RSS from wait4). The in-process tests cover the other readers
of dualarm_qp.config_file: session metadata, URDF, SRDF, TOML values on the command line.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import dualarm_qp as dq
from dualarm_qp.config_file import MAX_DEPTH, MAX_TOML_BYTES, load_json, toml_value
from dualarm_qp.errors import DualArmError
from dualarm_qp.resources import robots_dir

pytestmark = pytest.mark.timeout(600)

CHILD_SECONDS = 180  # a child's start-up (imports) is ~10 s here; the limit is generous
CHILD_RSS_KB = 1_000_000  # a child that starts to allocate a huge log or QP goes far past this
SCENARIO_HEAD = 'name = "hostile"\nsystem = "dual_ur5_omni"\ndt = 0.001\n'
PRESET = (robots_dir() / "dual_ur5_omni.toml").read_text()


def run_cli(*args: str) -> tuple[int, str, float, int]:
    """(exit code, stderr, seconds, peak RSS in kB) of ``python -m dualarm_qp ARGS``; the
    child is reaped with wait4, so the RSS is its own."""
    t0 = time.monotonic()
    p = subprocess.Popen(
        [sys.executable, "-m", "dualarm_qp", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    err: list[bytes] = []
    reader = threading.Thread(target=lambda: err.append(p.stderr.read()), daemon=True)
    reader.start()
    while True:
        pid, status, usage = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() - t0 > CHILD_SECONDS:
            p.kill()
            os.wait4(p.pid, 0)
            p.returncode = -9
            pytest.fail(f"dualarm-qp {' '.join(args)} ran over {CHILD_SECONDS} s")
        time.sleep(0.05)
    p.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait
    seconds = time.monotonic() - t0
    reader.join(timeout=10)
    p.stderr.close()
    return p.returncode, b"".join(err).decode(errors="replace"), seconds, usage.ru_maxrss


def assert_one_clear_line(code: int, err: str, file: Path, key: str | None, words: str) -> None:
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("dualarm-qp ") and ": error: " in line, line
    assert str(file) in line, line
    if key is not None:
        assert f"key '{key}'" in line, line
    assert words in line, line
    assert len(line) < 700, line


# -- scenarios: dualarm-qp run FILE ------------------------------------------------------------
SCENARIOS = {
    # class: (file bytes, key named, words in the message)
    "int_10e400": (SCENARIO_HEAD + "duration = 1" + "0" * 400 + "\n", "duration", "64-bit"),
    "int_5000_digits": (SCENARIO_HEAD + "duration = 1" + "0" * 5000 + "\n", "duration", "4300"),
    "deep_nesting": (
        SCENARIO_HEAD + "duration = 1.0\nx = " + "[" * 5000 + "]" * 5000 + "\n",
        "x",
        "nested deeper",
    ),
    "nesting_past_the_cap": (
        SCENARIO_HEAD
        + "duration = 1.0\n[relative]\noffset = "
        + "[" * (MAX_DEPTH + 5)
        + "]" * (MAX_DEPTH + 5)
        + "\n",
        "relative.offset[0]",
        "nested deeper",
    ),
    "not_utf8": (
        (SCENARIO_HEAD + 'duration = 1.0\ndescription = "').encode() + b'\xff\xfe"\n',
        None,
        "not UTF-8 text",
    ),
    "duration_1e9": (SCENARIO_HEAD + "duration = 1e9\n", "duration", "at most 3600 s"),
    "ticks_past_the_cap": (
        SCENARIO_HEAD.replace("0.001", "0.0001") + "duration = 3000.0\n",
        "duration",
        "600000 ticks",
    ),
    "oversized": ("#" * (MAX_TOML_BYTES + 1) + "\n", None, "larger than the 8 MiB"),
}


@pytest.mark.parametrize("kind", list(SCENARIOS))
def test_hostile_scenario_from_dualarm_qp_run(tmp_path, kind):
    text, key, words = SCENARIOS[kind]
    f = tmp_path / f"{kind}.toml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    code, err, seconds, rss = run_cli("run", str(f), "--quiet", "--out", str(tmp_path / "out"))
    assert_one_clear_line(code, err, f, key, words)
    assert not (tmp_path / "out").exists()  # refused before anything ran or was written
    assert seconds < CHILD_SECONDS and rss < CHILD_RSS_KB, (seconds, rss)


def test_a_scenario_whose_preset_is_hostile_names_both(preset_dir):
    """The scenario-to-preset path: the scenario's ``system`` key, and the preset's key."""
    bad = preset_dir / "bad.toml"
    bad.write_text(PRESET.replace("max_pairs = 20", "max_pairs = 1000000000000"))
    sc = preset_dir / "sc.toml"
    sc.write_text('name = "x"\nsystem = "bad.toml"\ndt = 0.001\nduration = 1.0\n')
    code, err, _, rss = run_cli("run", str(sc), "--quiet", "--out", str(preset_dir / "o"))
    assert_one_clear_line(code, err, sc, "system", "key 'collision.max_pairs'")
    assert str(bad) in err and rss < CHILD_RSS_KB


# -- presets: dualarm-qp web --system FILE -----------------------------------------------------
PRESETS = {
    "int_10e400": (
        PRESET.replace("placement = [0.0, 0.0, 0.0]", "placement = [1" + "0" * 400 + ", 0, 0]", 1),
        "robot_a.placement[0]",
        "64-bit",
    ),
    "int_5000_digits": (
        PRESET.replace("max_pairs = 20", "max_pairs = 1" + "0" * 5000, 1),
        "max_pairs",
        "4300",
    ),
    "deep_nesting": (PRESET + "\nextra = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n", "extra", ""),
    "not_utf8": (PRESET.encode() + b"\n# \xc3\x28\n", None, "not UTF-8 text"),
    "max_pairs_1e12": (
        PRESET.replace("max_pairs = 20", "max_pairs = 1000000000000", 1),
        "collision.max_pairs",
        "[1, 1000]",
    ),
    "oversized": (PRESET + "#" * MAX_TOML_BYTES + "\n", None, "larger than the 8 MiB"),
}


@pytest.mark.parametrize("kind", list(PRESETS))
def test_hostile_preset_from_dualarm_qp_web(preset_dir, kind):
    text, key, words = PRESETS[kind]
    f = preset_dir / f"{kind}.toml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    # --port 0 and no input stream: if the file were accepted, nothing would clash; it is not.
    code, err, seconds, rss = run_cli("web", "--system", str(f), "--port", "0", "--no-input")
    assert_one_clear_line(code, err, f, key, words)
    assert seconds < CHILD_SECONDS and rss < CHILD_RSS_KB, (seconds, rss)


# -- the other readers, in process ---------------------------------------------------------------
def test_session_meta_hostile_json(tmp_path):
    from dualarm_qp.sessions.reader import load_session

    s = tmp_path / "session"
    s.mkdir()
    meta = s / "session.json"
    for text, words in [
        ("[" * 100000 + "]" * 100000, "nested deeper"),
        ('{"format": 1' + "0" * 5000 + "}", "not valid JSON"),
        ('{"dt": 1' + "0" * 400 + "}", "64-bit"),
        (b'{"a": "\xff"}', "not UTF-8"),
    ]:
        meta.write_bytes(text if isinstance(text, bytes) else text.encode())
        with pytest.raises(dq.ConfigError) as info:
            load_session(s)
        msg = str(info.value)
        assert "session.json" in msg and words in msg and "\n" not in msg, msg
    assert load_json  # the same reader, used directly by tools


def test_hostile_urdf_and_srdf(tmp_path):
    from dualarm_qp.config_file import MAX_XML_BYTES
    from dualarm_qp.srdf import load_srdf
    from dualarm_qp.urdf import Urdf

    big = tmp_path / "big.urdf"
    with open(big, "wb") as f:
        f.write(b'<robot name="r">')
        f.seek(MAX_XML_BYTES + 10)
        f.write(b"</robot>")
    with pytest.raises(dq.ConfigError, match=r"big\.urdf.*larger than the 64 MiB"):
        Urdf(big)
    latin = tmp_path / "latin.srdf"
    latin.write_bytes(b'<?xml version="1.0" encoding="utf-8"?><robot name="\xff"/>')
    with pytest.raises(dq.ConfigError, match=r"latin\.srdf.*malformed SRDF"):
        load_srdf(latin)
    bomb = tmp_path / "bomb.urdf"
    ents = "".join(f'<!ENTITY e{i} "{f"&e{i - 1};" * 10}">' for i in range(1, 12))
    bomb.write_text(f'<!DOCTYPE r [<!ENTITY e0 "x">{ents}]><robot name="&e11;"/>')
    t0 = time.monotonic()
    with pytest.raises(dq.ConfigError, match=r"bomb\.urdf.*malformed URDF"):
        Urdf(bomb)
    assert time.monotonic() - t0 < 30  # expat refuses the expansion; it never builds 1e11 x


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("1" + "0" * 400, "64-bit"),
        ("1" + "0" * 5000, "4300"),
        ("[" * 3000 + "]" * 3000, "nested deeper"),
    ],
)
def test_hostile_toml_values_on_the_command_line(text, words):
    from dualarm_qp.sessions.replay import parse_overrides
    from dualarm_qp.tools.cli import plant_options

    with pytest.raises(DualArmError, match=words) as info:
        plant_options([f"servo_hz={text}"])
    assert "--plant-option servo_hz" in str(info.value)
    with pytest.raises(DualArmError, match=words) as info:
        parse_overrides([f"rel_gain={text}"])
    assert "--set rel_gain" in str(info.value)
    assert toml_value("40", "x") == 40


def test_error_messages_are_one_printable_line_of_bounded_length(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO_HEAD + 'duration = 1.0\n"\\u001b[31mkey" = 1\n')
    with pytest.raises(dq.ConfigError) as info:
        dq.Scenario.load(f)
    msg = str(info.value)
    assert "\x1b" not in msg and "key '\\x1b[31mkey'" in msg and "\n" not in msg, msg
    f.write_text(SCENARIO_HEAD + "duration = 1.0\n[relative]\noffset = [" + "1, " * 100000 + "1]\n")
    with pytest.raises(dq.ConfigError) as info:
        dq.Scenario.load(f)
    msg = str(info.value)  # the value is echoed, 300 kB of it: cut
    assert "key 'relative.offset'" in msg and msg.endswith("... (cut)") and len(msg) < 2200


# -- numeric flags -------------------------------------------------------------------------------
FLAGS = [
    (["web", "--port", "70000"], "--port"),
    (["web", "--port", "1" + "0" * 5000], "--port"),
    (["web", "--rate", "1e9"], "--rate"),
    (["web", "--input-port", "-5"], "--input-port"),
    (["teleop", "--rate", "nan"], "--rate"),
    (["teleop", "--duration", "1e400"], "--duration"),
    (["teleop", "--duration", "0"], "--duration"),
    (["teleop", "--input-port", "65536"], "--input-port"),
    (["device", "keyboard", "--port", "0"], "--port"),
    (["device", "keyboard", "--rate", "1e6"], "--rate"),
    (["device", "keyboard", "--pulse", "-1"], "--pulse"),
    (["device", "spacemouse", "--deadband", "1"], "--deadband"),
    (["device", "spacemouse", "--full-scale", "inf"], "--full-scale"),
    (["paper", "--dt", "1e-9"], "--dt"),
    (["paper", "--duration", "1e9"], "--duration"),
    (["bench", "--ticks", "0"], "--ticks"),
    (["bench", "--rounds", "1e3"], "--rounds"),  # not an integer
    (["bench", "--memory-ticks", "10" + "0" * 20], "--memory-ticks"),
    (["check", "--seed", "-1"], "--seed"),
    (["replay", "s", "--tolerance", "-1"], "--tolerance"),
    (["export", "s", "--rate", "inf"], "--rate"),
    (["export", "s", "--tolerance", "0"], "--tolerance"),
]


@pytest.mark.parametrize(("argv", "flag"), FLAGS)
def test_numeric_flags_out_of_range_name_the_flag(capsys, argv, flag):
    from dualarm_qp.tools import cli

    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and f"argument '{flag}' must be " in lines[0], err
    assert lines[0].startswith(f"dualarm-qp {argv[0]}: error: ") and len(lines[0]) < 200


def test_paper_ticks_are_capped_too():
    from dualarm_qp.tools.paper import _load

    with pytest.raises(DualArmError, match="at most 600000 ticks"):
        _load("paper_spin0", 1e-4, 3000.0)
    sc = _load("paper_spin0", None, None)
    import dataclasses

    with pytest.raises(DualArmError, match="at most 600000 ticks"):
        dataclasses.replace(sc, dt=1e-6).run()  # the run itself refuses, before allocating


if __name__ == "__main__":  # the table in docs/reliability.md: python tests/test_hostile_files.py
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for f in robots_dir().glob("*.urdf"):
            shutil.copy(f, d)
        cases = [("run", k, *v) for k, v in SCENARIOS.items()]
        cases += [("web --system", k, *v) for k, v in PRESETS.items()]
        print("| command | class | exit | s | peak RSS MB | stderr |\n|---|---|---|---|---|---|")
        for cmd, kind, text, _, _ in cases:
            f = d / f"{kind}.toml"
            f.write_bytes(text if isinstance(text, bytes) else text.encode())
            extra = ["--quiet"] if cmd == "run" else ["--port", "0", "--no-input"]
            code, err, s, rss = run_cli(*cmd.split(), str(f), *extra)
            line = err.strip().replace(str(d) + "/", "")
            line = line if len(line) < 110 else line[:110] + "..."
            print(f"| {cmd} | {kind} | {code} | {s:.1f} | {rss / 1024:.0f} | `{line}` |")
