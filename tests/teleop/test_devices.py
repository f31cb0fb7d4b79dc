"""The device adapters: SpaceMouse HID reports and keyboard keys -> input messages, alone and
through a real InputServer (a synthetic HID device: there is no SpaceMouse here; a pty for the
keyboard). Every run has a duration or a bounded wait."""

from __future__ import annotations

import argparse
import contextlib
import os
import struct
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.devices import keyboard, spacemouse
from dualarm_qp.teleop.devices.keyboard import KeyboardTeleop, keys_of
from dualarm_qp.teleop.devices.spacemouse import HidState, SpaceMouseTeleop, parse_axis_map, shape
from dualarm_qp.teleop.input_server import InputServer
from dualarm_qp.teleop.messages import DEFAULT_INPUT_PORT
from dualarm_qp.tools import cli
from dualarm_qp.transport import protocol as proto

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]  # the repository (tests, docs), installed or not


def r1(x, y, z) -> list[int]:
    return [1, *struct.pack("<3h", x, y, z)]


def r1_six(x, y, z, rx, ry, rz) -> list[int]:
    return [1, *struct.pack("<6h", x, y, z, rx, ry, rz)]


def r2(rx, ry, rz) -> list[int]:
    return [2, *struct.pack("<3h", rx, ry, rz)]


def r3(buttons: int) -> list[int]:
    return [3, *buttons.to_bytes(2, "little")]


# -- HID parsing ----------------------------------------------------------------------------------
def test_hid_reports_old_and_new_layouts():
    h = HidState()
    assert h.feed(r1(100, -200, 350)) == "translation" and h.axes == [100, -200, 350, 0, 0, 0]
    assert h.feed(r2(-1, 2, -32768)) == "rotation" and h.axes[3:] == [-1, 2, -32768]
    assert h.feed(r1_six(1, 2, 3, 4, 5, 6)) == "axes" and h.axes == [1, 2, 3, 4, 5, 6]
    assert h.feed(r3(0b10)) == "buttons" and h.buttons == 2
    assert h.feed([0x17, 80]) is None  # a battery report: ignored
    assert h.feed([1, 0, 0]) is None  # too short
    assert h.feed(b"") is None
    assert h.axes == [1, 2, 3, 4, 5, 6]


def test_deadband_is_cut_and_the_rest_rescaled_without_a_step():
    assert shape(0.05, 0.1) == 0.0 and shape(-0.1, 0.1) == 0.0
    assert shape(0.1 + 1e-9, 0.1) == pytest.approx(0.0, abs=1e-8)
    assert shape(0.55, 0.1) == pytest.approx(0.5)
    assert shape(-2.0, 0.1) == -1.0  # clipped at full scale
    assert shape(0.3, 0.0) == 0.3


def test_axes_map_to_the_desk_frame_with_scale():
    m = SpaceMouseTeleop(lin_speed=0.2, ang_speed=1.0, deadband=0.1, full_scale=350)
    m.feed(r1(350, 350, -350))  # device: right, toward the user, up (its z points down)
    m.feed(r2(0, 0, 700))  # twisted past full scale about its z (down)
    tw = m.twist()
    assert tw[:3] == pytest.approx([0.2, -0.2, 0.2])  # desk: right, toward the user, up
    assert tw[3:] == pytest.approx([0.0, 0.0, -1.0])  # about the desk's z (up)
    m.feed(r1(20, -20, 0))  # inside the deadband (0.057 of full scale)
    assert m.twist()[:3] == [0.0, 0.0, 0.0]
    flipped = SpaceMouseTeleop(axis_map="-x,y,z,rz,ry,rx")
    flipped.feed(r1_six(350, 0, 0, 350, 0, 0))
    assert flipped.twist() == pytest.approx([-0.1, 0, 0, 0, 0, 0.5])


def test_axis_map_errors_name_the_option():
    assert parse_axis_map("x,-y,-z,rx,-ry,-rz")[1] == (1, -1)
    for bad, text in (
        ("x,y,z", "6 entries"),
        ("x,y,q,rx,ry,rz", "entry 3"),
        ("rx,y,z,x,ry,rz", "maps a rotation to a translation"),
        ("x,x,z,rx,ry,rz", "every device axis once"),
    ):
        with pytest.raises(DualArmError, match=f"--axis-map.*{text}"):
            parse_axis_map(bad)
    with pytest.raises(DualArmError, match="--deadband"):
        SpaceMouseTeleop(deadband=1.0)
    with pytest.raises(DualArmError, match="--targets"):
        SpaceMouseTeleop(targets=("relative", "shoulder"))


def test_buttons_are_clutch_and_mode():
    m = SpaceMouseTeleop()
    assert m.messages()[-1]["clutch"] is False and m.target == "relative"
    m.feed(r3(1))  # left pressed: engaged
    m.feed(r3(0))  # released: still engaged (toggle)
    assert m.engaged and m.messages() == [
        dict(target="relative", twist=[0.0] * 6, clutch=True, deadman=True)
    ]
    m.feed(r3(1))
    m.feed(r3(0))
    assert not m.engaged
    m.feed(r3(1))
    m.feed(r3(3))  # right pressed too: next target, disengaged
    assert m.target == "reference" and not m.engaged
    msgs = m.messages()
    assert [(x["target"], x["clutch"]) for x in msgs] == [("relative", False), ("reference", False)]
    assert m.messages()[0]["target"] == "reference"  # the release went out once
    assert m.notes[-1].startswith("mode: reference")
    hold = SpaceMouseTeleop(clutch="hold", targets=("base_a",))
    hold.feed(r3(1))
    assert hold.engaged
    hold.feed(r1(350, 0, 0))
    hold.feed(r2(0, 0, -350))
    assert hold.messages()[-1]["twist"] == pytest.approx([0.1, 0.0, 0.5])  # [vx, vy, wyaw]
    hold.feed(r3(0))
    assert not hold.engaged


class FakeHid:
    """A HID device playing ``script``: (seconds after the first read, report)."""

    def __init__(self, script):
        self.script = list(script)
        self.start = None
        self.closed = False

    def read(self, max_length: int, timeout_ms: int = 0):
        now = time.monotonic()
        if self.start is None:
            self.start = now
        if self.script and self.start + self.script[0][0] <= now:
            return list(self.script.pop(0)[1])
        wait = timeout_ms / 1e3
        if self.script:
            wait = min(wait, self.start + self.script[0][0] - now)
        time.sleep(max(0.0, wait))
        return []

    def open_path(self, path):
        assert path == b"/dev/hidraw-test"

    def close(self):
        self.closed = True


@contextlib.contextmanager
def polling(server: InputServer):
    """Poll ``server`` in a thread meanwhile (a SUB socket attaches a new publisher, and so
    subscribes to it, only when it is used); the messages accepted, at the end."""
    out: list = []
    stop = threading.Event()

    def body():
        while not stop.is_set():
            out.extend(server.poll())
            time.sleep(0.005)
        time.sleep(0.1)
        out.extend(server.poll())

    th = threading.Thread(target=body, daemon=True)
    th.start()
    try:
        yield out
    finally:
        stop.set()
        th.join(timeout=10)


SCRIPT = [
    (0.3, r3(1)),  # engage
    (0.35, r3(0)),
    (0.7, r1(350, 0, 0)),  # full right
    (1.1, r1(0, 0, 0)),  # let go
    (1.5, r3(2)),  # next target
    (1.55, r3(0)),
]


def test_spacemouse_cli_end_to_end_through_a_real_server(monkeypatch, capsys):
    dev = FakeHid(SCRIPT)
    fake = types.ModuleType("hid")
    fake.device = lambda: dev
    fake.enumerate = lambda *a: [
        dict(path=b"/dev/hidraw-other", vendor_id=0x1234, product_id=1, usage_page=1, usage=8),
        dict(path=b"/dev/hidraw-test", vendor_id=0x256F, product_id=0xC635, usage_page=1, usage=8),
    ]
    monkeypatch.setitem(sys.modules, "hid", fake)
    # The run ends on an event, not a fixed length that races the script on a loaded machine:
    # once the script has played and five messages went out after it (--duration: a bound).
    real_run = spacemouse.run

    def run_until_played(client, mouse, read, out=print, rate=50.0, duration=None, **_):
        sent_after, twist = [0], client.twist

        def counting(**m):
            sent_after[0] += not dev.script
            return twist(**m)

        client.twist = counting
        return real_run(client, mouse, read, out, rate, duration, lambda: sent_after[0] >= 5)

    monkeypatch.setattr(spacemouse, "run", run_until_played)
    with InputServer(port=0) as server, polling(server) as msgs:
        code = cli.main(["device", "spacemouse", "--port", str(server.port), "--duration", "30"])
        assert code == 0 and dev.closed and not dev.script
    out = capsys.readouterr().out
    assert "relative: engaged" in out and "mode: reference" in out
    assert len(msgs) > 20 and {m.device for m in msgs} == {"spacemouse"}
    assert server.drop_counts() == dict.fromkeys(server.dropped, 0)
    # In order: disengaged, engaged at rest, engaged moving +x at 0.1 m/s, at rest again, the
    # release of the relative target at the switch, the reference target disengaged.
    states = []
    for m in msgs:
        moving = m.twist[0] > 0.099
        s = (m.target, m.clutch, moving)
        if not states or states[-1] != s:
            states.append(s)
    assert states[-4:] == [
        ("relative", True, True),
        ("relative", True, False),
        ("relative", False, False),
        ("reference", False, False),
    ]
    assert all(m.deadman for m in msgs if m.clutch)
    assert max(m.twist[0] for m in msgs) == pytest.approx(0.1)


def test_spacemouse_list_and_missing_hidapi(monkeypatch, capsys):
    fake = types.ModuleType("hid")
    fake.device = object
    fake.enumerate = lambda *a: [
        dict(path=b"/dev/hidraw5", vendor_id=0x046D, product_id=0xC626, usage_page=0, usage=0),
        dict(path=b"/dev/hidraw6", vendor_id=0x046D, product_id=0xC52B, usage_page=1, usage=6),
    ]
    monkeypatch.setitem(sys.modules, "hid", fake)
    assert [d["path"] for d in spacemouse.candidates(fake)] == [b"/dev/hidraw5"]
    assert cli.main(["device", "spacemouse", "--list"]) == 0
    assert "SpaceNavigator" in capsys.readouterr().out
    # No device: said on stderr with what was looked for, and exit 1 (not a silent 0).
    fake.enumerate = lambda *a: [dict(path=b"/dev/hidraw6", vendor_id=0x1234, product_id=0x5678)]
    assert cli.main(["device", "spacemouse", "--list"]) == 1
    out = capsys.readouterr()
    assert out.out == "" and "no 3Dconnexion HID device found" in out.err
    monkeypatch.setitem(sys.modules, "hid", None)
    with pytest.raises(DualArmError, match=r"pip install 'dualarm-qp\[spacemouse\]'"):
        spacemouse.import_hid()


# -- the keyboard ---------------------------------------------------------------------------------
def test_keys_to_twist_steps():
    kb = KeyboardTeleop(lin_speed=0.05, ang_speed=0.3, pulse=0.15)
    assert kb.messages(0.0) == [
        dict(target="relative", twist=[0.0] * 6, clutch=False, deadman=True, frame="parent")
    ]
    assert kb.press("c", 0.0) == "relative: engaged" and kb.clutch
    kb.press("w", 1.0)
    kb.press("j", 1.0)
    assert kb.twist(1.1) == [0.05, 0, 0, 0, 0, 0.3]
    assert kb.twist(1.16) == [0.0] * 6  # the pulse is over: a released key stops
    kb.press("a", 2.0)
    kb.press("d", 2.05)  # the opposite key: that axis turns round
    assert kb.twist(2.1) == [0, -0.05, 0, 0, 0, 0]
    kb.press("x", 2.1)
    assert kb.twist(2.11) == [0.0] * 6
    assert kb.press("+", 3.0).startswith("speed 0.075")
    kb.press("r", 3.0)
    assert kb.twist(3.01)[2] == pytest.approx(0.075)
    assert kb.press(" ", 3.0).startswith("hold:")  # the deadman, off
    assert kb.messages(3.0)[-1]["deadman"] is False
    kb.press(" ", 3.1)
    assert kb.press("g", 3.2) == "frame: target axes"
    assert kb.press("t", 3.3).startswith("target reference") and not kb.clutch
    msgs = kb.messages(3.3)
    assert [(m["target"], m["clutch"]) for m in msgs] == [("relative", False), ("reference", False)]
    assert kb.press("h", 4) == keyboard.HELP and kb.press("?", 4) == keyboard.HELP
    assert kb.press("z", 4) is None and not kb.quit
    assert kb.press("q", 4) == "quit" and kb.quit


def test_keyboard_on_a_base_target():
    kb = KeyboardTeleop(targets=("base_a",))
    kb.press("c", 0)
    kb.press("s", 0)
    kb.press("l", 0)
    assert kb.twist(0.1) == [-0.05, 0.0, -0.3]  # [vx, vy, wyaw]
    assert "no such axis" in kb.press("r", 0)
    with pytest.raises(DualArmError, match="argument 'targets'"):
        KeyboardTeleop(targets=("relative", "knee"))
    with pytest.raises(DualArmError, match="argument 'pulse'"):
        KeyboardTeleop(pulse=0)


def test_escape_sequences_are_skipped_even_across_reads():
    state = [0]
    assert keys_of(b"\x1b[Aw\x1bOPc", state) == ["w", "c"]  # an arrow, F1
    assert keys_of(b"W \x1b[1", state) == ["w", " "]
    assert keys_of(b";5Da", state) == ["a"]  # the rest of ESC [ 1 ; 5 D


def test_keyboard_through_a_pty_end_to_end():
    import pty
    import termios

    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    out: list[bytes] = []

    def drain():
        with contextlib.suppress(OSError):
            while True:
                data = os.read(master, 1024)
                if not data:
                    return
                out.append(data)

    with InputServer(port=0) as server:
        cmd = [
            sys.executable,
            "-m",
            "dualarm_qp.teleop.devices.keyboard",
            "--port",
            str(server.port),
        ]
        cmd += ["--duration", "30", "--device", "kb"]
        proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env, cwd=ROOT)
        threading.Thread(target=drain, daemon=True).start()
        try:
            msgs = []
            end = time.monotonic() + 60
            while not msgs and time.monotonic() < end:  # up, connected and sending
                msgs += server.poll()
                time.sleep(0.02)
            assert msgs and not msgs[-1].clutch
            os.write(master, b"c")
            moving = []
            end = time.monotonic() + 30
            while not moving and time.monotonic() < end:
                os.write(master, b"w")  # as a held key's auto-repeat would
                time.sleep(0.03)
                moving = [m for m in server.poll() if m.clutch and m.twist[0] > 0]
            assert moving and moving[0].device == "kb" and moving[0].twist[0] == pytest.approx(0.05)
            os.write(master, b"q")
            assert proc.wait(timeout=30) == 0
            last = []
            end = time.monotonic() + 5
            while not last and time.monotonic() < end:  # the release left before the exit
                last = server.poll()
                time.sleep(0.02)
            assert last and not last[-1].clutch  # released on the way out
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    after = termios.tcgetattr(slave)
    os.close(slave)
    os.close(master)
    assert after[3] == before[3]  # echo and line mode restored
    assert b"keys:" in b"".join(out)


def test_keyboard_needs_a_terminal():
    with InputServer(port=0) as server:
        done = subprocess.run(
            [sys.executable, "-m", "dualarm_qp", "device", "keyboard", "--port", str(server.port)],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
    assert done.returncode == 2 and "needs a terminal" in done.stderr


# -- the command line's help ---------------------------------------------------------------------
def _all_parsers():
    root = cli.build_parser()
    sub = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction))
    out = [("dualarm-qp teleop", sub.choices["teleop"])]
    dev = sub.choices["device"]
    inner = next(a for a in dev._actions if isinstance(a, argparse._SubParsersAction))
    out += [(f"dualarm-qp device {k}", p) for k, p in inner.choices.items()]
    return out


@pytest.mark.parametrize("name,parser", _all_parsers(), ids=[n for n, _ in _all_parsers()])
def test_every_device_and_teleop_option_states_its_default(name, parser, capsys):
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        label = action.option_strings[0]
        line = " ".join(formatter._expand_help(action).split())
        assert action.help and line in text, f"{name} {label}"
        if isinstance(action, argparse._StoreTrueAction):
            continue
        if action.default is None:
            assert "default" in line, f"{name} {label}: says nothing about its default"
        else:
            assert f"default: {action.default}" in line, f"{name} {label}"


def test_the_cli_input_port_is_the_library_default():
    p = dict(_all_parsers())
    assert p["dualarm-qp teleop"].get_default("input_port") == DEFAULT_INPUT_PORT
    assert p["dualarm-qp device keyboard"].get_default("port") == DEFAULT_INPUT_PORT
