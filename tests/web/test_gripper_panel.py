"""The viewer's gripper control (issue 25, part 4): the panel's slider per arm that has a
gripper, through the guard and the command block into the control loop, which calls
``ctrl.set_gripper`` and sends ``ctrl.last.gripper_command`` to the plant each tick.

The loop tests drive a ControlLoop tick by tick in this process (the viewer's ControlProcess
handle for commands and state); the browser tests run the whole viewer on 127.0.0.1 and send
raw values with tests/panel_sender.py, as tests/web/test_hostile_panel.py does.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dualarm_qp.web.control_loop import ControlLoop
from dualarm_qp.web.control_process import ControlProcess

from waiting import wait_for as _wait

SENDER = Path(__file__).resolve().parents[1].joinpath("panel_sender.py")
SLIDER_A = "Gripper A (0 open, 1 closed)"
SLIDER_B = "Gripper B (0 open, 1 closed)"


def _loop(preset: str = "dual_ur5_omni"):
    proc = ControlProcess(preset, rate=1000.0)
    return ControlLoop(preset, 1000.0, proc.state, proc.cmd, []), proc


def _ticks(lp, n):
    for _ in range(n):
        lp.safe_tick()


@pytest.fixture
def loop():
    lp, proc = _loop()
    yield lp, proc
    proc.close()


# -- the control loop ----------------------------------------------------------------------------
def test_the_panel_command_reaches_the_kinematic_plant(loop):
    lp, proc = loop
    _ticks(lp, 5)
    assert np.array_equal(lp.plant.read_gripper(), [0.0, 0.0])  # the preset starts open
    proc.set_gripper(0, 1.0)
    _ticks(lp, 250)  # 2 /s: half way after 0.25 s
    assert lp.ctrl.last.gripper_command[0] == 1.0
    assert lp.plant.read_gripper()[0] == pytest.approx(0.5, abs=0.01)
    assert lp.plant.read_gripper()[1] == 0.0  # B untouched
    _ticks(lp, 300)
    assert np.array_equal(lp.plant.read_gripper(), [1.0, 0.0])
    m = proc.read()
    assert np.array_equal(m.f.gripper_command, [1.0, 0.0])
    assert np.array_equal(m.f.gripper_value, [1.0, 0.0])  # the plant's measurement
    proc.set_gripper(1, 0.4)
    proc.set_gripper(0, 0.0)
    _ticks(lp, 600)
    assert np.array_equal(lp.plant.read_gripper(), [0.0, 0.4])


def test_a_bad_command_in_the_block_is_ignored_and_logged(loop, caplog):
    lp, proc = loop
    proc.set_gripper(0, 0.6)
    _ticks(lp, 400)
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    for bad in (float("nan"), 2.0, -0.1, float("inf")):
        proc.set_gripper(0, bad)
        _ticks(lp, 5)
        assert "ignored a bad gripper command" in proc.read().text("notice")
    _ticks(lp, 300)
    assert lp.ctrl.last.gripper_command[0] == 0.6
    assert lp.plant.read_gripper()[0] == 0.6
    assert lp.ctrl.last.status != "error" and lp.error == ""
    assert "ignored a bad gripper command" in caplog.text


def test_a_command_for_an_arm_without_a_gripper_is_ignored():
    lp, proc = _loop("panda_ur5_omni")  # a Franka hand on A; B's UR5 has none here
    try:
        _ticks(lp, 5)
        assert np.isnan(lp.ctrl.last.gripper_command[1])
        proc.set_gripper(1, 1.0)
        _ticks(lp, 5)
        assert "arm B: it has no gripper" in proc.read().text("notice")
        assert np.isnan(proc.read().f.gripper_command[1])
        assert lp.error == ""
        proc.set_gripper(0, 1.0)
        _ticks(lp, 500)  # 1.25 /s from 0.5
        assert lp.plant.read_gripper()[0] == 1.0
    finally:
        proc.close()


def test_a_rebuild_and_a_reset_keep_and_drop_the_command(loop):
    lp, proc = loop
    proc.set_gripper(0, 1.0)
    _ticks(lp, 200)
    value = float(lp.ctrl.last.gripper_value[0])
    assert 0.2 < value < 1.0
    proc.update_settings(solver="osqp")  # a new controller: the fingers carry on from there
    _ticks(lp, 1)
    assert lp.settings.solver == "osqp"
    assert lp.ctrl.last.gripper_command[0] == 1.0
    assert abs(lp.ctrl.last.gripper_value[0] - value) <= 2 * 2.0e-3
    _ticks(lp, 500)
    assert lp.plant.read_gripper()[0] == 1.0
    proc.reset()
    _ticks(lp, 5)
    assert np.array_equal(lp.ctrl.last.gripper_command, [0.0, 0.0])
    assert np.array_equal(lp.plant.read_gripper(), [0.0, 0.0])


def test_a_scenario_keeps_the_panel_command_for_when_it_ends(loop):
    lp, proc = loop
    lp.scenario_owns = True  # as while a scenario plays: its own controller scripts the fingers
    proc.set_gripper(0, 1.0)
    _ticks(lp, 3)
    assert lp.gripper[0] == 1.0
    assert lp.ctrl.last.gripper_command[0] == 0.0  # not applied to the scenario's controller
    lp.scenario_owns = False
    lp.take_over_from_scenario()
    _ticks(lp, 1)
    assert lp.ctrl.last.gripper_command[0] == 1.0


# -- the panel, in a running viewer ---------------------------------------------------------------
def _app(preset: str, tmp_path):
    from dualarm_qp.web.app import WebApp

    a = WebApp(
        system=preset,
        host="127.0.0.1",
        port=0,
        rate=1000.0,
        verbose=False,
        priority="high",
        input_port=None,
        record_folder=tmp_path,
    )
    a.start()
    assert a.wait_ready(60), a.proc.read().text("error")
    return a


def _send(url: str, commands: list[dict]) -> list[str]:
    lines = [json.dumps(c) for c in [*commands, {"op": "sleep", "seconds": 0.3}]]
    out = subprocess.run(
        [sys.executable, str(SENDER), url],
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    answers = out.stdout.split("\n")
    assert answers[: 1 + len(lines)] == ["ready"] + ["ok"] * len(lines), out.stdout
    return answers


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = _app("dual_ur5_omni", tmp_path_factory.mktemp("sessions"))
    try:
        yield a
    finally:
        a.stop()


def _dropped(app, label: str) -> dict[str, int]:
    counts, _ = app.guard.snapshot()
    return {why: n for (lab, why), n in counts.items() if lab == label}


def test_the_slider_moves_the_fingers_and_bad_values_are_dropped_and_counted(app):
    before = app.proc.read()
    assert np.array_equal(before.f.gripper_command, [0.0, 0.0])
    c0 = sum(_dropped(app, SLIDER_A).values())
    bad = [float("nan"), 2.0, -0.5, "1", True, False, None, [1.0]]
    _send(app.url, [{"op": "set", "label": SLIDER_A, "value": v} for v in bad])
    _wait(lambda: sum(_dropped(app, SLIDER_A).values()) >= c0 + len(bad), 10.0, "drops counted")
    reasons = _dropped(app, SLIDER_A)
    assert reasons.get("not finite", 0) >= 1
    assert reasons.get("outside [0, 1]", 0) >= 2
    assert sum(n for why, n in reasons.items() if why.startswith("not a number")) >= 5
    tick = app.proc.read().f.tick[()]
    _wait(lambda: app.proc.read().f.tick[()] > tick + 100, 10.0, "the loop ticking")
    m = app.proc.read()
    assert np.array_equal(m.f.gripper_command, [0.0, 0.0])  # none of them applied
    assert np.array_equal(m.f.gripper_value, [0.0, 0.0])
    assert app.panel.gripper_sliders[0].value == 0.0  # the server's value untouched
    # A good value goes through: the control process closes A's fingers on the plant.
    _send(app.url, [{"op": "set", "label": SLIDER_A, "value": 1.0}])
    _wait(lambda: app.proc.read().f.gripper_value[0] == 1.0, 10.0, "A's gripper closed")
    assert app.proc.read().f.gripper_value[1] == 0.0
    _wait(lambda: "A: 1.00 (command 1.00" in app.panel.gripper_text.content, 5.0, "the line")
    assert "0.0 mm" in app.panel.gripper_text.content  # the UR5 hand's finger, closed
    view = app.scene.robots[0]
    _wait(lambda: view._last_gripper == 1.0, 5.0, "the fingers drawn closed")
    slot = view.finger_slots["finger_left_joint"]
    assert view.cfg[slot] == 0.0


def test_an_arm_without_a_gripper_shows_no_control(tmp_path):
    a = _app("panda_ur5_omni", tmp_path)
    try:
        sliders = a.panel.gripper_sliders
        assert sliders[0] is not None and sliders[0].label == SLIDER_A
        assert sliders[0].value == 0.5  # the Franka hand starts half open
        assert sliders[1] is None
        labels = {h.label for h in a.server.gui._gui_input_handle_from_uuid.values()}
        assert SLIDER_A in labels and SLIDER_B not in labels
    finally:
        a.stop()
