"""The gripper through the input stream (protocol version 2): the ``gripper`` field is parsed and
checked (teleop/messages.py), sent (teleop/input_client.py), owned with the arm's target and
applied (teleop/arbiter.py), and reaches the plant through the teleop loop (teleop/loop.py); the
keyboard's keys and the SpaceMouse's button produce it (teleop/devices/)."""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.devices.keyboard import KeyboardTeleop
from dualarm_qp.teleop.devices.spacemouse import SpaceMouseTeleop
from dualarm_qp.teleop.input_client import InputClient
from dualarm_qp.teleop.messages import GRIPPER_ARM, INPUT_VERSION, parse_input
from dualarm_qp.transport.protocol import Dropped

from input_harness import input_map, make_loop

ZERO = [0.0] * 6


def frames(msg: dict) -> list[bytes]:
    """An unsigned message (the loop's server has no token: loopback)."""
    return [msgpack.packb(msg, use_bin_type=True), b""]


def accept(loop, **fields):
    """The server's verdict on one input map (``input_map`` with ``fields``): the accepted
    message or None (dropped, counted)."""
    fields.setdefault("version", 2)
    fields.setdefault("twist", ZERO)
    fields.setdefault("pose", ...)
    return loop.server.accept(frames(input_map(**fields)), time.monotonic(), time.time())


def ticks(loop, n: int, messages=None) -> None:
    for k in range(n):
        loop.step(messages=(messages or []) if k == 0 else [])


@pytest.fixture
def loop():
    lp = make_loop()  # dual_ur5_omni on fixed bases: both arms have the project's gripper
    try:
        ticks(lp, 5)
        yield lp
    finally:
        lp.close()


def test_the_relative_target_drives_b_and_the_reference_target_a():
    assert GRIPPER_ARM == {"relative": "b", "reference": "a"}


def test_a_gripper_from_the_stream_reaches_the_kinematic_plant(loop):
    ctrl, plant = loop.controller, loop.plant
    assert plant.read_gripper()[1] == 0.0
    c = InputClient(port=loop.server.port, device="hand")
    try:
        got: list = []
        end = time.monotonic() + 20
        while not got and time.monotonic() < end:  # a PUB drops what it sends before connecting
            c.twist("relative", ZERO, gripper=1.0)
            time.sleep(0.02)
            got = loop.server.poll()
        assert got and got[-1].gripper == 1.0 and got[-1].raw["gripper"] == 1.0
        assert got[-1].raw["version"] == INPUT_VERSION == 2
    finally:
        c.close()
    ticks(loop, 1, got)
    assert ctrl.last.gripper_command[1] == 1.0  # B's: the relative target's arm
    assert ctrl.last.gripper_command[0] == 0.0  # A's untouched
    assert loop.arbiter.counters()["gripper_calls"] == 1
    ticks(loop, 3000)  # 3 s: the fingers at their speed limit close fully
    g = plant.read_gripper()
    assert g[1] == pytest.approx(1.0) and g[0] == 0.0
    # the reference target drives A's; a value in between
    m = accept(loop, target="reference", gripper=0.25, seq=1)
    ticks(loop, 1, [m])
    assert ctrl.last.gripper_command[0] == 0.25
    assert ctrl.last.gripper_command[1] == 1.0


def test_a_version_1_message_is_accepted_without_a_gripper(loop):
    m = accept(loop, version=1)
    assert m is not None and m.gripper is None and "gripper" not in m.raw
    # in version 1 a gripper is an unknown field: dropped, counted, never applied
    m1 = accept(loop, version=1, seq=1, gripper=1.0)
    assert m1 is not None and m1.gripper is None and m1.unknown == 1
    assert "gripper" not in m1.raw
    assert loop.server.unknown_fields == 1
    ticks(loop, 5, [m, m1])
    assert loop.controller.last.gripper_command[1] == 0.0
    assert accept(loop, version=3, seq=2) is None
    assert loop.server.dropped["version"] == 1


@pytest.mark.parametrize(
    "value, reason",
    [
        (math.nan, "nonfinite"),
        (math.inf, "nonfinite"),
        (2.0, "schema"),
        (-0.01, "schema"),
        ("closed", "schema"),
        (True, "schema"),
        ([1.0], "schema"),
    ],
)
def test_a_bad_gripper_value_is_dropped_and_counted(loop, value, reason):
    assert accept(loop, gripper=value) is None
    assert loop.server.dropped[reason] == 1
    assert loop.server.accepted == 0
    ticks(loop, 5)
    assert loop.controller.last.gripper_command[1] == 0.0  # never applied


def test_null_means_no_gripper_and_a_base_target_has_none():
    m = parse_input(input_map(version=2, gripper=None, twist=ZERO, pose=...))
    assert m.gripper is None and "gripper" not in m.raw and m.unknown == 0
    with pytest.raises(Dropped, match="'gripper' is for the pose targets"):
        parse_input(input_map(version=2, target="base_a", twist=[0.0] * 3, pose=..., gripper=1.0))


def test_only_the_owner_engaged_moves_the_gripper(loop):
    ctrl = loop.controller
    owner = accept(loop, device="owner", session=1)
    ticks(loop, 2, [owner])
    other = accept(loop, device="other", session=2, clutch=False, gripper=1.0)
    ticks(loop, 2, [other])
    # a device that does not have the target cannot move its gripper, even engaging later
    assert ctrl.last.gripper_command[1] == 0.0
    off = accept(loop, device="owner", session=1, seq=1, clutch=False, gripper=1.0)
    ticks(loop, 2, [off])
    assert ctrl.last.gripper_command[1] == 0.0  # disengaged: the gripper holds
    on = accept(loop, device="owner", session=1, seq=2, gripper=1.0)
    ticks(loop, 2, [on])
    assert ctrl.last.gripper_command[1] == 1.0


def test_a_preset_without_that_gripper_ignores_the_field_and_counts_it():
    lp = make_loop(system="panda_ur5_omni")  # the Panda hand on A, no gripper on B
    try:
        ticks(lp, 2)
        assert lp.server.grippers == ("reference",)
        m = accept(lp, gripper=1.0, twist=[0.02, 0, 0, 0, 0, 0])
        assert m is not None and m.gripper is None and m.gripper_ignored
        assert "gripper" not in m.raw
        assert lp.server.ignored_grippers == 1
        x0 = lp.system.relative_pose(lp.plant.read()[0]).translation.copy()
        ticks(lp, 50, [m])
        # the arm still moves: the message was accepted, only its gripper left out
        x1 = lp.system.relative_pose(lp.plant.read()[0]).translation
        assert np.linalg.norm(x1 - x0) > 1e-4
        assert lp.arbiter.errors == 0 and lp.arbiter.counters()["gripper_calls"] == 0
        assert lp.summary()["inputs"]["ignored_grippers"] == 1
        # A's hand takes it
        ma = accept(lp, target="reference", gripper=1.0, seq=1)
        ticks(lp, 1, [ma])
        assert lp.controller.last.gripper_command[0] == 1.0
    finally:
        lp.close()


def test_the_client_checks_its_gripper_argument():
    c = InputClient(port=1, device="t")
    try:
        for bad in (math.nan, 1.5, "open"):
            with pytest.raises(DualArmError, match="'gripper'"):
                c.twist("relative", ZERO, gripper=bad)
        with pytest.raises(DualArmError, match="'gripper'"):
            c.twist("base_a", [0.0] * 3, gripper=1.0)
        assert c.sent == 0
    finally:
        c.close()


def test_the_keyboard_keys_close_and_open():
    kb = KeyboardTeleop(targets=("relative", "reference", "base_a"))
    assert "gripper" not in kb.messages(0.0)[-1]  # nothing until a key says so
    assert "v/b" in kb.press("h", 0.0)
    kb.press("c", 0.0)
    assert "close" in kb.press("v", 0.0)
    assert kb.messages(0.0)[-1]["gripper"] == 1.0
    kb.press("b", 0.1)
    assert kb.messages(0.1)[-1]["gripper"] == 0.0
    kb.press("t", 0.2)  # reference: its own gripper, not set yet
    assert "gripper" not in kb.messages(0.2)[-1]
    kb.press("v", 0.2)
    assert kb.messages(0.2)[-1]["gripper"] == 1.0
    kb.press("t", 0.3)  # a base: no gripper
    assert "no gripper" in kb.press("v", 0.3)
    assert "gripper" not in kb.messages(0.3)[-1]


def test_keyboard_messages_pass_the_server(loop):
    kb = KeyboardTeleop()
    kb.press("c", 0.0)
    kb.press("v", 0.0)
    m = accept(loop, **{k: v for k, v in kb.messages(0.0)[-1].items()})
    assert m is not None and m.gripper == 1.0
    ticks(loop, 1, [m])
    assert loop.controller.last.gripper_command[1] == 1.0


def _buttons(mask: int) -> bytes:
    return bytes([3, *mask.to_bytes(4, "little")])


def test_the_spacemouse_button_toggles_the_gripper():
    sm = SpaceMouseTeleop(gripper_button=3)
    assert "gripper" not in sm.messages()[-1]
    sm.feed(_buttons(0b100))
    assert sm.messages()[-1]["gripper"] == 1.0
    sm.feed(_buttons(0))
    assert sm.messages()[-1]["gripper"] == 1.0  # a release changes nothing
    sm.feed(_buttons(0b100))
    assert sm.messages()[-1]["gripper"] == 0.0
    assert sm.target == "relative"
    # button 2 as the gripper (two-button models): no target switch
    sm2 = SpaceMouseTeleop(gripper_button=2)
    sm2.feed(_buttons(0b10))
    assert sm2.target == "relative" and sm2.messages()[-1]["gripper"] == 1.0
    # off by default: the right button switches targets, no gripper
    sm3 = SpaceMouseTeleop()
    sm3.feed(_buttons(0b10))
    assert sm3.target == "reference" and "gripper" not in sm3.messages()[-1]
    for bad in (1, 33, -1, 2.0):
        with pytest.raises(DualArmError, match="--gripper-button"):
            SpaceMouseTeleop(gripper_button=bad)
