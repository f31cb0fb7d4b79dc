"""The session recorder (dualarm_qp.sessions.recorder): what goes in comes out, bit for bit;
the contract is checked; a failed or killed recorder's session is readable."""

from __future__ import annotations

import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.preset import load_system
from dualarm_qp.sessions.format import STOP
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.recorder import SessionRecorder
from dualarm_qp.sessions.replay import replay
from dualarm_qp.teleop import options as teleop

import session_script

DT = session_script.DT


def _bits(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.uint64)


def _same(a, b) -> bool:
    """Equal to the bit, for the argument types a command takes."""
    if a is None or b is None:
        return a is b
    if isinstance(a, pin.SE3):
        return isinstance(b, pin.SE3) and np.array_equal(_bits(a.homogeneous), _bits(b.homogeneous))
    if isinstance(a, np.ndarray | list | tuple) and not isinstance(a, str):
        return np.array_equal(_bits(a), _bits(b))
    return type(a) is type(b) and a == b


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    out = session_script.record(d, sim_clock=True, chunk_seconds=0.5)
    return d, out


def test_session_reads_back_what_the_loop_did(omni):
    d, out = omni
    s = load_session(d)
    assert s.closed and not s.notes
    assert s.ticks == 300 and s.chunks == 6  # 0.5 s chunks on the session's clock
    system = out["system"]
    assert s.position_names == system.position_names
    assert s.velocity_names == system.velocity_names
    assert s.q.shape == (300, system.nq) and s.v.shape == (300, system.nv)
    # Every command the script gave, in order, each argument to the bit.
    assert [(c.name) for c in s.calls] == [name for name, _ in out["calls"]]
    for c, (name, args) in zip(s.calls, out["calls"], strict=True):
        assert len(c.args) >= len(args)
        for got, want in zip(c.args, args, strict=False):
            assert _same(got, want), (name, got, want)
    # Ticks of the calls: the drag's first target before step 0, the hold before step 170.
    hold = [c for c in s.calls if c.name == "hold"]
    assert [(c.tick, c.args) for c in hold] == [(170, [True]), (180, [False])]
    assert set(s.status[170:180]) == {"hold"}
    assert s.kind[250] == STOP and s.reasons == {250: "scripted plant fault"}
    assert s.status[250] == "plant_fault"
    assert (s.kind == STOP).sum() == 1
    # Inputs and events, frozen as they came; two controllers taped, the second strict.
    assert len(s.inputs) == 31
    assert s.inputs[0].msg["source"] == "gizmo" and len(s.inputs[0].msg["pose"]) == 7
    assert [e.kind for e in s.events].count("options") == 2
    opts = next(e for e in s.events if e.kind == "options").fields
    assert opts["rel_gain"] == 15.0 and opts["max_lin_speed"] == 0.3
    lat = next(e for e in s.events if e.kind == "latency").fields
    assert np.array_equal(lat["samples"], [0.1, 0.2])
    assert [t.tick for t in s.tapes] == [0, 240]
    assert s.tapes[1].options["hierarchy"] == "strict" and s.tapes[1].derived
    # The kinematic plant's measured v is the previous command.
    assert np.array_equal(s.v_measured[1:], s.v[:-1])
    assert np.isfinite(s.relative_target).all()
    assert np.isnan(s.reference_target[200]).all()  # dropped at tick 141
    assert np.isfinite(s.reference_target[100]).all()
    assert s.t[0] == 0.0 and np.allclose(np.diff(s.t), DT)
    assert "300 ticks" in s.describe() and "closed" in s.describe()


def test_values_are_exact_to_the_bit(tmp_path):
    """Odd floats in arguments, inputs and events: subnormals, -0.0, 1/3, NaN, infinities,
    numpy scalar types."""
    system = load_system("dual_ur5_omni", base="fixed")
    opts = teleop.TeleopOptions()
    q0 = system.neutral()
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta.update(controller=opts.to_dict(), q0=q0)
    rec = SessionRecorder(tmp_path / "s", meta)
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    T = system.relative_pose(q0) * pin.SE3(pin.exp3(np.array([1 / 3, 0.0, 5e-324])), np.zeros(3))
    twist = np.array([5e-324, -0.0, 1 / 3, 1e-300, -2.5e-310, math.pi])
    ctrl.set_relative_target(T, twist)
    ctrl.set_joint_velocity("A.joint6", np.float64(1 / 3))
    odd = {
        "nan": math.nan,
        "inf": -math.inf,
        "f32": np.float32(0.1),
        "i64": np.arange(3, dtype=np.int64),
        "nested": {"deep": [np.array([[math.nan, 1e-310]]), "text", None, True]},
    }
    rec.input({"source": "device", "pose": np.array([1 / 3, -0.0, 5e-324])}, received=1 / 7)
    rec.event("notice", **odd)
    q, _, t = KinematicPlant(system, q0).read()
    v = ctrl.step(q)
    rec.tick(t, q, v, None)
    rec.close()

    s = load_session(tmp_path / "s")
    (c1, c2) = s.calls
    assert _same(c1.args[0], T) and _same(c1.args[1], twist)
    assert _bits(c1.args[1])[1] == _bits(-0.0)  # the sign of zero survives
    assert c2.args == ["A.joint6", 1 / 3]
    assert np.array_equal(_bits(s.inputs[0].msg["pose"]), _bits([1 / 3, -0.0, 5e-324]))
    assert _bits(s.inputs[0].received) == _bits(1 / 7)
    f = s.events[0].fields
    assert math.isnan(f["nan"]) and f["inf"] == -math.inf
    assert type(f["f32"]) is np.float32 and f["f32"] == np.float32(0.1)
    assert f["i64"].dtype == np.int64 and f["i64"].tolist() == [0, 1, 2]
    deep = f["nested"]["deep"]
    assert np.isnan(deep[0][0, 0]) and deep[0][0, 1] == 1e-310 and deep[1:] == ["text", None, True]
    assert np.array_equal(_bits(s.v[0]), _bits(v))
    assert np.isnan(s.v_measured[0]).all()  # v_measured None


def test_the_contract_is_checked(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    opts = teleop.TeleopOptions()
    meta = {"preset": "dual_ur5_omni", "dt": DT, "controller": opts.to_dict()}
    meta["q0"] = system.neutral()
    with pytest.raises(DualArmError, match="key 'dt' missing"):
        SessionRecorder(tmp_path / "a", {k: v for k, v in meta.items() if k != "dt"})
    with pytest.raises(DualArmError, match="'chunk_seconds' must be > 0"):
        SessionRecorder(tmp_path / "a", meta, chunk_seconds=0)
    with pytest.raises(DualArmError, match="not JSON-serialisable"):
        SessionRecorder(tmp_path / "b", {**meta, "source": object()})
    rec = SessionRecorder(tmp_path / "c", meta)
    with pytest.raises(DualArmError, match="already holds a session"):
        SessionRecorder(tmp_path / "c", meta)
    q = system.neutral()
    with pytest.raises(DualArmError, match="tape the controller first"):
        rec.tick(0.0, q, np.zeros(system.nv))
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    with pytest.raises(DualArmError, match="no step since the last tick"):
        rec.tick(0.0, q, np.zeros(system.nv))
    v = ctrl.step(q)
    with pytest.raises(DualArmError, match="a second step without tick"):
        ctrl.step(q)
    rec.tick(0.0, q, v)
    # A rejected command changes nothing and is not recorded.
    with pytest.raises(DualArmError):
        ctrl.set_joint_velocity("no.such.joint", 1.0)
    rec.close()
    rec.close()  # idempotent
    assert load_session(tmp_path / "c").calls == []
    with pytest.raises(DualArmError, match="'q0' has 3 entries"):
        SessionRecorder(tmp_path / "d", {**meta, "q0": [0.0, 0.0, 0.0]}).tape(ctrl)


def test_the_taped_controller_is_the_controller(tmp_path):
    """Attributes read and set through the tape reach the controller."""
    system = load_system("dual_ur5_omni", base="fixed")
    opts = teleop.TeleopOptions()
    meta = {"preset": "dual_ur5_omni", "dt": DT, "controller": opts.to_dict()}
    meta["q0"] = system.neutral()
    rec = SessionRecorder(tmp_path / "s", meta)
    inner = teleop.build_controller(system, DT, opts)
    ctrl = rec.tape(inner)
    assert ctrl.controller is inner and ctrl.last is inner.last and ctrl.system is system
    ctrl.tick_budget = 0.5
    assert inner.tick_budget == 0.5
    teleop.apply_options(ctrl, opts)  # through the tape, as a loop does
    assert rec.tape(ctrl).controller is inner  # taping a tape tapes the controller
    rec.close()


def test_a_write_failure_stops_recording_and_says_why(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    opts = teleop.TeleopOptions()
    d = tmp_path / "s"
    meta = {"preset": "dual_ur5_omni", "dt": DT, "controller": opts.to_dict()}
    meta["q0"] = system.neutral()
    clock = [0.0]
    rec = SessionRecorder(d, meta, chunk_seconds=0.05, clock=lambda: clock[0])
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    q = system.neutral()
    shutil.rmtree(d)  # the folder goes away under the recorder
    for k in range(10):
        v = ctrl.step(q)
        clock[0] = (k + 1) * DT
        rec.tick(k * DT, q, v)  # the loop goes on
    with pytest.raises(DualArmError, match=r"session recording failed: .*chunk-000000\.msgpack"):
        rec.close()
    assert rec.error is not None


# -- a killed recorder ----------------------------------------------------------------------------
def test_a_killed_session_is_readable_with_at_most_a_chunk_lost(tmp_path):
    """A recording subprocess at 100 Hz of wall time (1 s chunks, the default), killed with
    SIGKILL in the middle of its third chunk: every tick of the whole chunks reads back, and
    at most the chunk being written and the ticks after it are lost."""
    d = tmp_path / "killed"
    script = Path(session_script.__file__)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(d), "--ticks", "100000", "--pace", "0.01"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,  # the environment as it is: the child imports the dualarm_qp this test does
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120.0  # a bound on the test, not an assertion
        seen_two = None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            k, _, chunks = line.split()
            if int(chunks) >= 2 and seen_two is None:
                seen_two = int(k)
            if seen_two is not None and int(k) >= seen_two + 50:  # half a chunk later
                break
        proc.send_signal(signal.SIGKILL)
        rest, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines += rest.splitlines()
    assert proc.returncode == -signal.SIGKILL, err
    assert seen_two is not None, f"the recorder never wrote two chunks: {err}"
    last_k = lines[-1].split()[0]
    done = int(last_k) + 1  # ticks the loop had completed when it was killed

    s = load_session(d)
    assert not s.closed
    assert any("not closed" in n for n in s.notes)
    assert s.chunks >= 2 and s.ticks >= 100
    # At most the chunk the writer thread had in hand and the ticks after it are lost (the
    # documented bound: chunk_seconds plus the writer's time), counted in the child's own
    # reports (tick, wall, chunks handed to the writer), not against a wall-clock window.
    rows = [(int(r.split()[0]), int(r.split()[2])) for r in lines]
    queued = rows[-1][1]
    since = next(k for k, c in rows if c == queued - 1)  # the chunk before it was handed over
    assert s.chunks >= queued - 1, (s.chunks, queued)
    lost_ticks = done - s.ticks
    assert 0 <= lost_ticks <= done - since, (lost_ticks, done, since)
    assert f"{s.ticks} ticks" in s.describe()
    # And what was kept replays exactly.
    r = replay(s)
    assert r.ticks == s.ticks and r.max_dv == 0.0 and r.status_mismatches == 0
