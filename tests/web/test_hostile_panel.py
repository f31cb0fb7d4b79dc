"""Hostile panel values and gizmo poses, and the viewer's token, end to end.

The viewer runs here (127.0.0.1, a free port, with a token); the hostile browser is a real
separate process (``tests/panel_sender.py``, viser's websocket protocol) that sends each
malformed class to each kind of control, once, and leaves. Each test asserts that nothing
moved (q, every target, the settings, collision avoidance, no spin imposed), that the loop
kept ticking, and that the guard counted the drop by control and reason. The auth tests:
off loopback without a token the viewer refuses to start; with one, a client without it moves
nothing (and is counted), one with it (or opening the printed URL) moves the robot.
"""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dualarm_qp.web.shared_state import STATE_LAYOUT, Mirror, set_text

from waiting import wait_for as _wait

TOKEN = "hostile-panel-token"
SENDER = Path(__file__).resolve().parents[1].joinpath("panel_sender.py")
NAN, INF = float("nan"), float("inf")
REL, REF, BASE_A = "/ee_a/relative_target", "/reference_target", "/base_target_a"


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from dualarm_qp.web.app import WebApp

    a = WebApp(
        system="dual_ur5_omni",
        host="127.0.0.1",
        port=0,
        rate=1000.0,
        verbose=False,
        priority="high",
        input_port=None,
        token=TOKEN,
        record_folder=tmp_path_factory.mktemp("sessions"),
    )
    a.start()
    try:
        assert a.wait_ready(60), a.proc.read().text("error")
        _wait(lambda: a.proc.read().f.rel_goal_version[()] > 0, 20.0, "targets latched")
        time.sleep(0.5)  # settled at the start pose
        yield a
    finally:
        a.stop()


def send(url: str, commands: list[dict], token: str | None = TOKEN, strict: bool = True) -> list:
    """Run the hostile browser with these commands; its answers ('ok' per command, checked
    unless not ``strict``: a browser the viewer cut off gets errors)."""
    lines = [json.dumps(c) for c in [*commands, {"op": "sleep", "seconds": 0.3}]]
    argv = [sys.executable, str(SENDER), url] + ([token] if token is not None else [])
    out = subprocess.run(
        argv,
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    answers = out.stdout.split("\n")
    assert out.returncode == 0, out.stderr[-2000:]
    assert answers[0] == "ready", out.stdout + out.stderr[-2000:]
    if strict:
        assert answers[1 : 1 + len(lines)] == ["ok"] * len(lines), out.stdout
    return answers


def snapshot(app) -> dict:
    m = app.proc.read()
    f = m.f
    nq, nv = int(f.nq[()]), int(f.nv[()])
    return {
        "tick": int(f.tick[()]),
        "sim_time": float(f.sim_time[()]),
        "q": f.q[:nq].copy(),
        "v": f.v[:nv].copy(),
        "rel_goal": f.rel_goal.copy(),
        "ref_goal": f.ref_goal.copy(),
        "ref_enabled": int(f.ref_enabled[()]),
        "base_pose": f.base_pose.copy(),
        "base_goal": f.base_goal.copy(),
        "base_cmd": f.base_cmd.copy(),
        "spin": float(f.spin[()]),
        "hold": int(f.hold[()]),
        "recording": int(f.recording[()]),
        "collision_rows": int(f.collision_rows[()]),
        "settings": app.proc.settings,
    }


def assert_unmoved(app, before: dict, base_grabbed: bool = False) -> None:
    """Nothing moved since ``before``, and the loop kept ticking."""
    _wait(lambda: snapshot(app)["tick"] > before["tick"] + 100, 10.0, "the loop ticking")
    after = snapshot(app)
    assert after["sim_time"] > before["sim_time"]  # no reset
    assert np.abs(after["q"] - before["q"]).max() < 1e-6
    assert np.abs(after["v"]).max() < 1e-6  # no joint velocity imposed
    # (to 1e-9: a drag's start and end re-send the gizmo's pose, a float round trip away)
    assert np.abs(after["rel_goal"] - before["rel_goal"]).max() < 1e-9
    assert np.abs(after["ref_goal"] - before["ref_goal"]).max() < 1e-9
    assert after["ref_enabled"] == before["ref_enabled"]
    assert np.abs(after["base_pose"] - before["base_pose"]).max() < 1e-6
    if base_grabbed:  # a drag's start and end commanded the base to where it stands
        assert np.abs(after["base_goal"][0] - before["base_pose"][0]).max() < 1e-6
    else:
        assert np.array_equal(after["base_goal"], before["base_goal"])
        assert np.array_equal(after["base_cmd"], before["base_cmd"])
    assert after["spin"] == 0.0 and after["hold"] == 0 and after["recording"] == 0
    assert after["settings"] == before["settings"]
    assert after["settings"].collision is True and after["collision_rows"] >= 0
    assert app.proc.alive


def counted(app, label: str, reason: str) -> int:
    counts, _ = app.guard.snapshot()
    return sum(n for (lab, why), n in counts.items() if lab == label and why.startswith(reason))


def expect_counts(app, before: dict, expected: dict[tuple[str, str], int]) -> None:
    """The guard counted at least ``expected`` more drops per (label, reason prefix)."""

    def done():
        return all(counted(app, *k) >= before.get(k, 0) + n for k, n in expected.items())

    try:
        _wait(done, 10.0, f"drops counted: {expected}")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; counted: {app.guard.snapshot()[0]}") from None


def counts_now(app, keys) -> dict:
    return {k: counted(app, *k) for k in keys}


# -- each malformed class to each kind of control ---------------------------------------------
WRONG_TYPES = [True, False, None, "1", "", [1.0], {"x": 1}]
NON_FINITE = [NAN, INF, -INF, 1e300, -1e300]


@pytest.mark.parametrize(
    "label, out_of_range",
    [
        ("Spin A's joint six (rev/s)", [3.5, -3.01, 6.28]),
        ("Target speed cap (m/s)", [0.0, 3.5, -1.0]),
        ("Relative gain (1/s)", [1e9, 0.0, -5.0]),
    ],
)
def test_sliders_drop_wrong_types_bools_none_nonfinite_and_out_of_range(app, label, out_of_range):
    before = snapshot(app)
    keys = [(label, "not a number"), (label, "not finite"), (label, "outside")]
    c0 = counts_now(app, keys)
    values = WRONG_TYPES + NON_FINITE + out_of_range
    send(app.url, [{"op": "set", "label": label, "value": v} for v in values])
    # 1e300 is finite: it counts as out of range, as the other out-of-range values do.
    expect_counts(app, c0, {keys[0]: len(WRONG_TYPES), keys[1]: 3, keys[2]: len(out_of_range) + 2})
    assert_unmoved(app, before)


@pytest.mark.parametrize(
    "label",
    ["Collision avoidance", "Command base A", "Acceleration limit", "A's world target (secondary)"],
)
def test_checkboxes_take_only_real_bools(app, label):
    """``None``, ``0``, ``""`` used to switch collision avoidance off (``bool(value)``)."""
    before = snapshot(app)
    key = (label, "not a bool")
    c0 = counts_now(app, [key])
    values = [None, 0, 1, "", "false", 0.0, NAN, [], {}]
    send(app.url, [{"op": "set", "label": label, "value": v} for v in values])
    expect_counts(app, c0, {key: len(values)})
    assert_unmoved(app, before)


@pytest.mark.parametrize("label", ["Hierarchy", "Solver", "Base type", "Jacobian", "Scenario"])
def test_dropdowns_take_only_their_options(app, label):
    before = snapshot(app)
    keys = [(label, "not a string"), (label, "not an option")]
    c0 = counts_now(app, keys)
    send(
        app.url,
        [
            {"op": "set", "label": label, "value": v}
            for v in [None, 1, True, ["weighted"], NAN, "chaos", "", "WEIGHTED"]
        ],
    )
    expect_counts(app, c0, {keys[0]: 5, keys[1]: 3})
    assert_unmoved(app, before)


@pytest.mark.parametrize("label", ["Hold (E-stop)", "Reset", "Record / stop", "Release hold"])
def test_buttons_take_only_a_click(app, label):
    before = snapshot(app)
    key = (label, "not a click")
    c0 = counts_now(app, [key])
    values = [False, 1, 1.0, None, "true", [True]]
    send(app.url, [{"op": "set", "label": label, "value": v} for v in values])
    expect_counts(app, c0, {key: len(values)})
    assert_unmoved(app, before)


BAD_POSES = [
    # (position, wxyz, reason prefix)
    ([1e300, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "outside the workspace"),
    ([NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "position not finite"),
    ([0.0, INF, 0.0], [1.0, 0.0, 0.0, 0.0], "position not finite"),
    ([0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "position not 3 numbers"),
    ([0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "position not 3 numbers"),
    ([True, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "position not numbers"),
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], "not a unit quaternion"),
    ([0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], "not a unit quaternion"),
    ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], "quaternion not 4 numbers"),
    ([0.0, 0.0, 0.0], [NAN, 0.0, 0.0, 0.0], "quaternion not finite"),
    ([0.0, 0.0, 0.0], [True, False, False, False], "quaternion not numbers"),
]


@pytest.mark.parametrize(
    "name, label, far",
    [
        (REL, "the relative target", [60.0, 0.0, 0.0]),
        (REF, "A's world target", [0.0, 0.0, 30.0]),
        (BASE_A, "base A's target", [20.0, 0.0, 0.02]),
    ],
)
def test_gizmo_poses_must_be_finite_unit_and_inside_the_workspace(app, name, label, far):
    before = snapshot(app)
    poses = [*BAD_POSES, (far, [1.0, 0.0, 0.0, 0.0], "outside the workspace")]
    reasons = {}
    for _, _, why in poses:
        reasons[(label, why)] = reasons.get((label, why), 0) + 1
    c0 = counts_now(app, reasons)
    # Updates alone (no drag start): a hostile client need not drag first.
    send(
        app.url,
        [
            {
                "op": "raw",
                "type": "TransformControlsUpdateMessage",
                "fields": {"name": name, "position": p, "wxyz": q, "owner": ""},
            }
            for p, q, _ in poses
        ],
    )
    expect_counts(app, c0, reasons)
    assert_unmoved(app, before)


def test_a_base_drag_to_1e300_never_becomes_a_goal(app):
    """The issue's case: a whole drag (start, update, end) of base A to [1e300, 0, 0]."""
    before = snapshot(app)
    key = ("base A's target", "outside the workspace")
    c0 = counts_now(app, [key])
    send(
        app.url,
        [
            {
                "op": "drag",
                "name": BASE_A,
                "position": [1e300, 0.0, 0.02],
                "wxyz": [1.0, 0.0, 0.0, 0.0],
            }
        ],
    )
    expect_counts(app, c0, {key: 1})
    time.sleep(1.0)  # the base would have driven ~0.2 m by now
    assert_unmoved(app, before, base_grabbed=True)
    send(app.url, [{"op": "set", "label": "Command base A", "value": False}])  # leave it as found
    _wait(lambda: snapshot(app)["base_cmd"][0] == 0, 5.0, "base A back to the QP")


def test_unknown_ids_other_properties_and_inert_controls_are_dropped(app):
    before = snapshot(app)
    spin_max = app.panel.spin.max
    unknown = ("an unknown control", "unknown id")
    unknown_gizmo = ("an unknown gizmo", "unknown id")
    spin = "Spin A's joint six (rev/s)"
    keys = [
        unknown,
        unknown_gizmo,
        (spin, "sets"),
        ("Collision avoidance", "sets"),
        ("Restart controller", "hidden"),
    ]
    c0 = counts_now(app, keys)
    send(
        app.url,
        [
            {
                "op": "raw",
                "type": "GuiUpdateMessage",
                "fields": {"uuid": "nope", "updates": {"value": 1}},
            },
            {
                "op": "raw",
                "type": "GuiButtonHoldMessage",
                "fields": {"uuid": "nope", "frequency": 10.0},
            },
            {
                "op": "raw",
                "type": "TransformControlsUpdateMessage",
                "fields": {
                    "name": "/nope",
                    "position": [0, 0, 0],
                    "wxyz": [1, 0, 0, 0],
                    "owner": "",
                },
            },
            {"op": "raw", "type": "TransformControlsDragStartMessage", "fields": {"name": "/nope"}},
            {"op": "update", "label": spin, "updates": {"max": 1e9}},
            {"op": "update", "label": spin, "updates": {"value": 0.5, "max": 100.0}},
            {"op": "update", "label": spin, "updates": {}},
            {"op": "update", "label": spin, "updates": [1, 2]},
            {"op": "update", "label": "Collision avoidance", "updates": {"disabled": True}},
            {"op": "set", "label": "Restart controller", "value": True},  # hidden while it runs
        ],
    )
    expect_counts(
        app,
        c0,
        {
            unknown: 2,
            unknown_gizmo: 2,
            (spin, "sets"): 4,
            ("Collision avoidance", "sets"): 1,
            ("Restart controller", "hidden"): 1,
        },
    )
    assert app.panel.spin.max == spin_max
    assert_unmoved(app, before)


def test_a_hidden_gizmo_cannot_be_dragged(app):
    before = snapshot(app)
    key = ("A's world target", "hidden")
    c0 = counts_now(app, [key])
    g = [float(x) for x in before["ref_goal"]]
    app.scene.reference_gizmo.visible = False  # as when its task is off
    try:
        send(
            app.url,
            [
                {
                    "op": "raw",
                    "type": "TransformControlsDragStartMessage",
                    "fields": {"name": REF, "owner": ""},
                },
                {
                    "op": "raw",
                    "type": "TransformControlsUpdateMessage",
                    "fields": {"name": REF, "position": g[:3], "wxyz": g[3:], "owner": ""},
                },
            ],
        )
        expect_counts(app, c0, {key: 2})
    finally:
        app.scene.reference_gizmo.visible = True
    assert_unmoved(app, before)


def test_messages_viser_cannot_decode_are_dropped_and_the_browser_stays(app):
    """A None pose, a missing field, an unknown message type: viser's decoder raises on each
    (it used to close the connection with a traceback); now each is counted and dropped, and
    the same connection's next message still arrives (the last, counted as a bad value)."""
    before = snapshot(app)
    undecodable = ("a message", "undecodable")
    malformed = ("a message", "malformed")
    last = ("Hold (E-stop)", "not a click")
    c0 = counts_now(app, [undecodable, malformed, last])
    gizmo = {"name": REL, "position": None, "wxyz": [1.0, 0.0, 0.0, 0.0], "owner": ""}
    send(
        app.url,
        [
            {"op": "raw", "type": "TransformControlsUpdateMessage", "fields": gizmo},
            {"op": "raw", "type": "TransformControlsUpdateMessage", "fields": {"name": REL}},
            {"op": "raw", "type": "GuiUpdateMessage", "fields": {"updates": {"value": 1.0}}},
            {"op": "raw", "type": "NoSuchMessage", "fields": {"value": 1}},
            {"op": "raw", "type": "GuiUpdateMessage", "fields": {"uuid": [1], "updates": {}}},
            {"op": "drag", "name": REL, "position": ["a", 0.0, 0.0], "wxyz": "wxyz"},
            {"op": "set", "label": "Hold (E-stop)", "value": 0},
        ],
    )
    expect_counts(app, c0, {undecodable: 5, malformed: 1, last: 1})
    assert_unmoved(app, before)


def test_a_burst_is_logged_once_and_the_panel_shows_the_counters(app, caplog):
    from dualarm_qp.web.client import ViserClient
    from dualarm_qp.web.guard import LOG_PERIOD

    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    label = "Target speed cap (m/s)"
    key = (label, "not a number")
    time.sleep(LOG_PERIOD + 0.1)  # after any earlier line's quiet period
    caplog.clear()
    c0 = counts_now(app, [key])
    send(app.url, [{"op": "set", "label": label, "value": True}] * 30)
    expect_counts(app, c0, {key: 30})
    lines = [r.getMessage() for r in caplog.records if "ignored bad GUI value" in r.getMessage()]
    assert len(lines) == 1 and label in lines[0]
    time.sleep(LOG_PERIOD + 0.1)
    send(app.url, [{"op": "set", "label": label, "value": None}])
    expect_counts(app, c0, {key: 31})
    lines = [r.getMessage() for r in caplog.records if "ignored bad GUI value" in r.getMessage()]
    assert len(lines) == 2 and "and 29 more since the last line" in lines[1]
    viewer = ViserClient(app.url, token=TOKEN)
    try:
        text = viewer.wait_text("Panel values dropped", timeout=10.0)
        assert "Target speed cap" in text
    finally:
        viewer.close()


# -- the token ----------------------------------------------------------------------------------
def test_off_loopback_without_a_token_the_viewer_refuses_to_start(monkeypatch, caplog):
    from dualarm_qp import DualArmError
    from dualarm_qp.web.app import WebApp

    monkeypatch.delenv("DUALARM_QP_TOKEN", raising=False)
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    for host in ("0.0.0.0", "192.168.1.20", "::"):
        with pytest.raises(DualArmError, match=r"'--host'.*not a loopback.*--token"):
            WebApp(host=host, port=0, verbose=False, input_port=None)
    assert not caplog.records  # no "serving on ..." warning: nothing was bound
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "dualarm_qp.tools.cli",
            "web",
            "--host",
            "0.0.0.0",
            "--port",
            "0",
            "--no-input",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={k: v for k, v in os.environ.items() if k != "DUALARM_QP_TOKEN"},
    )
    assert out.returncode == 2, out.stderr[-2000:]
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and "'--host'" in err[0] and "--token" in err[0], out.stderr
    assert "serving on" not in out.stdout + out.stderr


@pytest.mark.parametrize("token", [None, "wrong-token", ""])
def test_a_browser_without_the_token_cannot_move_anything(app, token):
    before = snapshot(app)
    _, r0 = app.guard.snapshot()
    spin = "Spin A's joint six (rev/s)"
    g = before["rel_goal"]
    commands = [
        {"op": "set", "label": spin, "value": 1.0},  # a valid value: refused for who sent it
        {"op": "set", "label": "Collision avoidance", "value": False},
        {"op": "set", "label": "Hold (E-stop)", "value": True},
        {"op": "set", "label": "Reset", "value": True},
        {"op": "set", "label": "Record / stop", "value": True},
        {
            "op": "drag",
            "name": REL,
            "position": [float(g[0]) + 0.05, float(g[1]), float(g[2])],
            "wxyz": [float(x) for x in g[3:]],
        },
        {"op": "raw", "type": "ShareUrlRequest"},
    ]
    send(app.url, commands, token=token)
    want = sum(r0.values()) + 4 + 3 + 1  # four values, a drag's three messages, the share
    _wait(lambda: sum(app.guard.snapshot()[1].values()) >= want, 10.0, "refusals counted")
    time.sleep(0.5)
    assert_unmoved(app, before)
    assert app.server._share_tunnel is None


def test_a_flooding_browser_is_disconnected(app):
    """Without the token, REFUSE_LIMIT messages; with it, DROP_LIMIT bad values in a second:
    cut off (each message costs the event loop that serves every browser's Hold)."""
    from dualarm_qp.web.guard import DROP_LIMIT, REFUSE_LIMIT

    before = snapshot(app)
    spin = "Spin A's joint six (rev/s)"
    d0 = app.guard.disconnected
    send(
        app.url,
        [{"op": "set", "label": spin, "value": 1.0}] * (2 * REFUSE_LIMIT),
        token=None,
        strict=False,
    )
    _wait(lambda: app.guard.disconnected == d0 + 1, 10.0, "the refused browser cut off")
    send(app.url, [{"op": "set", "label": spin, "value": True}] * (3 * DROP_LIMIT), strict=False)
    _wait(lambda: app.guard.disconnected == d0 + 2, 10.0, "the flooding browser cut off")
    assert_unmoved(app, before)
    assert "flooding browsers disconnected" in app.guard.summary()


def test_a_browser_with_the_token_moves_the_robot(app):
    from dualarm_qp.web.guard import url_with_token

    spin = "Spin A's joint six (rev/s)"
    before = snapshot(app)
    send(
        app.url,
        [
            {"op": "set", "label": spin, "value": 0.5},
            {"op": "set", "label": "Collision avoidance", "value": False},
        ],
    )
    _wait(lambda: snapshot(app)["spin"] == 0.5, 5.0, "the spin applied")
    _wait(lambda: app.proc.settings.collision is False, 5.0, "collision avoidance off")
    _wait(lambda: np.abs(snapshot(app)["q"] - before["q"]).max() > 0.05, 10.0, "joint six turning")
    # The printed URL carries the token to the websocket: a client opening it needs no other.
    url = app.open_url
    assert url == url_with_token(app.url, TOKEN) and "websocket=" in url and TOKEN in url
    send(
        url,
        [
            {"op": "set", "label": spin, "value": 0.0},
            {"op": "set", "label": "Collision avoidance", "value": True},
        ],
        token=None,
    )
    _wait(lambda: snapshot(app)["spin"] == 0.0, 5.0, "the spin stopped")
    _wait(lambda: app.proc.settings.collision is True, 5.0, "collision avoidance on again")
    send(app.url, [{"op": "set", "label": "Reset", "value": True}])
    _wait(lambda: snapshot(app)["sim_time"] < 1.0, 10.0, "reset")
    _wait(lambda: app.proc.read().f.rel_goal_version[()] > 0, 10.0, "targets latched again")
    time.sleep(0.5)


# -- external text in the panel is text, not Markdown -------------------------------------------
UNESCAPED = re.compile(r"(?<!\\)[<>\[\]]")  # tags, links: not preceded by a backslash
HOSTILE = [
    "<img src=x onerror=alert(1)>",
    "**bold** [link](javascript:alert(1))",
    "# heading\n- item\n<script>alert(1)</script>",
    "`code` _em_ ~~del~~ | table |",
]


@pytest.mark.parametrize("text", HOSTILE)
def test_escape_leaves_no_markup(text):
    from dualarm_qp.web.markdown import escape

    out = escape(text)
    assert "\n" not in out
    for ch in "<>*[]()`|~#":  # each one escaped wherever it appears
        assert out.count(ch) == out.count("\\" + ch) == text.count(ch)
    assert escape("handover_omni tcp://127.0.0.1:5562") == "handover_omni tcp://127.0.0.1:5562"
    assert escape("- x").startswith("\\-") and escape("1. x") == "1\\. x"


def test_the_panel_escapes_every_external_string(app):
    """Notice, error, plant and fault texts from the control process, and device ids in the
    Inputs line, reach the Markdown as text."""
    from dualarm_qp.web.operator_io import InputLink

    m = Mirror(STATE_LAYOUT)
    m.f.ready[()] = 1
    m.f.nv[()] = 0
    for field in ("notice", "error", "plant", "plant_fault"):
        set_text(getattr(m.f, field), HOSTILE[0] + " " + field)
    app.panel._notice = (HOSTILE[0], time.monotonic())
    text = app.panel.status_text(m, time.monotonic())
    assert not UNESCAPED.search(text)
    assert text.count("\\<img") == 4  # notice, error, plant, fault

    class Status:
        owner, state, reason = "<script>x</script>", "hold", "**[a](javascript:b)**"

    link = InputLink("127.0.0.1", 0, None)
    try:

        class Arbiter:
            def status(self, now):
                return {"relative": Status()}

        link.arbiter = Arbiter()
        lines = link.panel_text(time.monotonic())
    finally:
        link.close()
    assert not UNESCAPED.search(lines) and "\\<script\\>" in lines
    assert "](" not in lines and "\\*\\*\\[a\\]\\(javascript" in lines


@pytest.mark.browser
def test_a_real_browser_moves_the_robot_only_from_the_printed_url(app):
    """Chromium on the plain URL clicks Hold: refused, no hold. On the printed URL (the
    token through viser's ?websocket= parameter): Hold and Release take effect."""
    from dualarm_qp.web.screenshot import CHROMIUM, ViewerPage

    if not Path(CHROMIUM).exists():
        if os.environ.get("DUALARM_REQUIRE_BROWSER") == "1":
            pytest.fail(f"{CHROMIUM} is missing and DUALARM_REQUIRE_BROWSER=1")
        pytest.skip(f"{CHROMIUM} is missing")

    def refused_updates() -> int:
        return app.guard.snapshot()[1].get("GuiUpdateMessage", 0)

    r0 = refused_updates()
    with ViewerPage(app.url, timeout=90.0) as viewer:
        viewer.page.get_by_text("View only").wait_for()  # it is told it only watches
        viewer.page.get_by_text("Hold (E-stop)").click()
        _wait(lambda: refused_updates() > r0, 30.0, "the click refused")
        time.sleep(0.5)
        assert snapshot(app)["hold"] == 0
    with ViewerPage(app.open_url, timeout=90.0) as viewer:
        viewer.page.get_by_text("Hold (E-stop)").click()
        _wait(lambda: snapshot(app)["hold"] == 1, 30.0, "the hold applied")
        assert viewer.page.get_by_text("View only").count() == 0
        viewer.page.get_by_text("Release hold").click()
        _wait(lambda: snapshot(app)["hold"] == 0, 30.0, "the hold released")
