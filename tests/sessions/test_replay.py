"""Session replay (dualarm_qp.sessions.replay): the kinematic plant with the recorded options gives
the recorded velocities back to the bit; another plant, base or option gives a difference, and
says how large."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.replay import parse_overrides, replay
from dualarm_qp.tools import cli

import session_script


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    """On omni bases, with a tick that timed out live (tick 60)."""
    d = tmp_path_factory.mktemp("omni") / "session"
    session_script.record(d, timeout_tick=60, sim_clock=True)
    return d


@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    d = tmp_path_factory.mktemp("fixed") / "session"
    session_script.record(d, base="fixed", sim_clock=True)
    return d


@pytest.mark.parametrize("which", ["omni", "fixed"])
def test_kinematic_replay_reproduces_v_to_the_bit(which, request):
    s = load_session(request.getfixturevalue(which))
    r = replay(s)
    assert r.ticks == s.ticks == 300
    assert r.max_dv <= 1e-9
    assert r.max_dv == 0.0 and r.max_dq == 0.0  # measured: bit-identical
    assert np.array_equal(r.v, s.v) and np.array_equal(r.q, s.q)
    assert r.status_mismatches == 0 and list(r.status) == list(s.status)
    assert r.skipped == {}
    assert r.controllers == 2  # the structural change at tick 240 built a new one
    assert r.plant == "kinematic"
    assert "bit-identical" in r.report()


def test_the_options_event_may_come_before_or_after_the_new_controller(tmp_path):
    d = tmp_path / "session"
    session_script.record(d, base="fixed", sim_clock=True, tape_first=False)
    s = load_session(d)
    assert [e.tick for e in s.events if e.kind == "options"] == [220, 240]
    r = replay(s)
    assert r.max_dv == 0.0 and r.controllers == 2 and r.status_mismatches == 0
    assert r.notes == []


def test_a_session_with_no_ticks(tmp_path):
    d = tmp_path / "session"
    session_script.record(d, base="fixed", ticks=0)
    r = replay(d)
    assert r.ticks == 0 and r.max_dv == 0.0 and "0 of 0 ticks" in r.report()


def test_a_recorded_timeout_is_replayed_as_one(omni):
    s = load_session(omni)
    assert s.status[60] == "deadline_hold"  # one late tick holds the last command
    r = replay(s)
    assert r.forced_timeouts == 1 and r.status[60] == "deadline_hold"
    # Without it the replay solves that tick, and differs from there on.
    r2 = replay(s, replay_timeouts=False)
    assert r2.status[60] == "ok" and r2.status_mismatches >= 1
    assert r2.dv[60] > 1e-3 and r2.dv[:60].max() == 0.0


def test_an_option_override_changes_the_replay(omni):
    s = load_session(omni)
    r = replay(s, overrides=parse_overrides(["rel_gain=5", "hierarchy=weighted"]))
    assert r.overrides == {"rel_gain": 5, "hierarchy": "weighted"}
    assert r.options["rel_gain"] == 5.0
    assert r.max_dv > 1e-3  # the override took: a softer relative task


def test_bad_overrides_name_the_key(omni):
    with pytest.raises(ValueError, match="unknown key 'nope'"):
        replay(omni, overrides={"nope": 1})
    with pytest.raises(ValueError, match="'rel_gain' must be a float"):
        replay(omni, overrides=parse_overrides(["rel_gain=fast"]))
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_overrides(["rel_gain"])


def test_another_base_is_matched_by_name(omni):
    s = load_session(omni)
    r = replay(s, base="fixed")
    assert r.ticks == 300
    assert not any(n.startswith(("A.v", "A.w", "B.v", "B.w")) for n in r.dv_by_name)
    assert "A.joint6" in r.dv_by_name and len(r.dv_by_name) == 12
    # The base goals cannot be taken by fixed bases: skipped and counted, the rest replays.
    assert sum(n for why, n in r.skipped.items() if why.startswith("set_base_goal")) == 2
    assert np.isfinite(r.v).all() and r.max_dv > 0.0
    assert any("matched by name" in n for n in r.notes)


def test_replay_on_mujoco_runs_and_reports_the_difference(omni):
    pytest.importorskip("mujoco", reason="the MuJoCo plant needs the sim extra (mujoco)")
    s = load_session(omni)
    r = replay(s, plant="mujoco")
    assert r.plant == "mujoco" and r.ticks == 300 and r.plant_fault is None
    assert np.isfinite(r.v).all()
    # Physics is not the kinematic integral, but close to it: measured 0.076 rad/s, where the
    # velocity caps allow up to 6.3 (a replay that lost the recorded state or fought the
    # plant would get there). 0.3 is 4x the figure and 20x below the most possible.
    assert 0.0 < r.max_dv < 0.3, r.max_dv
    assert np.nanmax(r.relative_error) < 0.05  # m: the arms still track the targets
    assert np.isfinite(r.v_measured[1:]).all()  # MuJoCo measures its joint velocities
    assert f"{r.max_dv:.3e}" in r.report()


def test_cli_replay(omni, tmp_path, capsys):
    out_json, png = tmp_path / "r.json", tmp_path / "r.png"
    code = cli.main(
        ["replay", str(omni), "--json", str(out_json), "--plot", str(png), "--tolerance", "1e-9"]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "max |v_replay - v_recorded| = 0.000e+00 (bit-identical)" in text
    summary = json.loads(out_json.read_text())
    assert summary["bit_identical_v"] and summary["ticks"] == 300
    assert summary["max_abs_dv"] == 0.0 and summary["forced_timeouts"] == 1
    assert png.stat().st_size > 20_000


def test_cli_replay_errors(omni, tmp_path, capsys):
    assert cli.main(["replay", str(omni), "--set", "nope=1"]) == 2
    assert "unknown key 'nope'" in capsys.readouterr().err
    assert cli.main(["replay", str(tmp_path / "missing")]) == 2
    assert "missing: no such session directory" in capsys.readouterr().err
    assert cli.main(["replay", str(omni), "--plot", str(tmp_path / "no" / "x.png")]) == 2
    assert "argument '--plot'" in capsys.readouterr().err
    # A tolerance the replay does not meet: exit 1.
    assert cli.main(["replay", str(omni), "--set", "rel_gain=5", "--tolerance", "1e-9"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_replay_on_mujoco_without_the_extra_says_so_before_loading(monkeypatch, tmp_path, capsys):
    """The missing extra is named first: the session (here: a folder that is no session at all)
    is not even read, so a long session does not load for minutes before the error."""
    import importlib.util

    from dualarm_qp.tools import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a)
    )
    code = cli.main(["replay", str(tmp_path / "not-a-session"), "--plant", "mujoco"])
    err = capsys.readouterr().err
    assert code == 2 and "'--plant mujoco' needs MuJoCo" in err and "not-a-session" not in err
