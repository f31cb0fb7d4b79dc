"""The gripper in a recording (sessions/recorder.py, sessions/replay.py): ``set_gripper`` calls
are taped, and the replay on the kinematic plant gives back the velocities bit-identical and
sends the plant the same gripper commands, tick by tick."""

from __future__ import annotations

import time

import msgpack
import numpy as np

from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.sessions.format import TAPED
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.replay import replay

from input_harness import input_map, make_loop


def _message(loop, seq: int, target: str, gripper: float, vx: float):
    msg = input_map(
        version=2, seq=seq, target=target, pose=..., twist=[vx, 0, 0, 0, 0, 0], gripper=gripper
    )
    frames = [msgpack.packb(msg, use_bin_type=True), b""]
    m = loop.server.accept(frames, time.monotonic(), time.time())
    assert m is not None and m.gripper == gripper
    return m


def test_gripper_calls_are_taped_and_replayed_bit_identical(tmp_path, monkeypatch):
    sent: list[np.ndarray] = []
    original = KinematicPlant.send_gripper

    def logged(self, command):
        sent.append(np.array(command, dtype=float))
        original(self, command)

    monkeypatch.setattr(KinematicPlant, "send_gripper", logged)
    d = tmp_path / "session"
    loop = make_loop(record_dir=d)
    try:
        script = {
            10: ("relative", 1.0, 0.02),
            400: ("reference", 0.6, -0.02),
            700: ("relative", 0.0, 0.0),
        }
        seq = 0
        for k in range(1000):
            msgs = []
            if k in script:
                msgs.append(_message(loop, seq, *script[k]))
                seq += 1
            loop.step(messages=msgs)
    finally:
        loop.close()
    live = np.array(sent)
    assert live.shape == (1000, 2)
    assert live[-1].tolist() == [0.6, 0.0] and live[:, 1].max() == 1.0

    assert "set_gripper" in TAPED
    s = load_session(d)
    calls = [(c.name, c.args) for c in s.calls if c.name == "set_gripper"]
    assert calls == [("set_gripper", ["b", 1.0]), ("set_gripper", ["a", 0.6]),
                     ("set_gripper", ["b", 0.0])]  # fmt: skip
    assert [m.msg.get("gripper") for m in s.inputs] == [1.0, 0.6, 0.0]

    sent.clear()
    r = replay(s)
    assert not r.skipped
    assert r.ticks == 1000
    assert r.max_dv == 0.0 and r.max_dq == 0.0  # bit-identical
    np.testing.assert_array_equal(np.array(sent), live)  # the same commands, tick by tick
