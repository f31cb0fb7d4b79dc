"""The input-stream tests' harness: a device in another process, and a teleop loop ticked by
the test.

A real device process (``tests/input_sender.py``, a ZeroMQ PUB in another process) sends to
the :class:`~dualarm_qp.teleop.input_server.InputServer` of a
:class:`~dualarm_qp.teleop.loop.TeleopLoop` that runs the real teleop controller on a
:class:`~dualarm_qp.plants.plant.KinematicPlant`, ticked by the test (``loop.step``) so that
what each tick sees is known. Used by tests/teleop/test_messages.py, test_input_server.py and
test_arbiter.py (the ``loop`` fixture is in tests/teleop/conftest.py). Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dualarm_qp.teleop.input_server import InputServer
from dualarm_qp.teleop.loop import TeleopLoop
from dualarm_qp.teleop.messages import InputMessage
from dualarm_qp.transport import protocol as proto

ROOT = Path(__file__).resolve().parents[1]  # the repository (tests, docs), installed or not
SENDER = Path(__file__).resolve().with_name("input_sender.py")
TOKEN = "input-test-token"
IDENT = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


# -- a device process ------------------------------------------------------------------------------
class Sender:
    """``tests/input_sender.py`` in its own process; calling it sends one command."""

    def __init__(self, port: int, token: str | None = None):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
        env.pop(proto.TOKEN_ENV, None)
        cmd = [sys.executable, str(SENDER), str(port), *([token] if token else [])]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(
            target=lambda: [self.lines.put(x) for x in self.proc.stdout], daemon=True
        ).start()

    def __call__(self, **cmd) -> int:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        line = self.lines.get(timeout=30)
        assert line.startswith("ok"), line
        return int(line.split()[1])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def sender(server: InputServer, token: str | None = None):
    s = Sender(server.port, token)
    try:
        connect(s, server)
        yield s
    finally:
        s.close()


def connect(send: Sender, server: InputServer) -> None:
    """Probe until the server hears the process (a PUB drops what it sends before ZeroMQ has
    connected), then drain the probes still in flight."""
    end = time.monotonic() + 20
    while time.monotonic() < end:
        send(op="pose", device="probe", target="relative", values=IDENT, clutch=False)
        time.sleep(0.02)
        if server.poll():
            time.sleep(0.1)
            server.poll()
            return
    raise AssertionError("the device process never reached the server")


def handled(server: InputServer) -> int:
    return server.accepted + sum(server.dropped.values())


def receive(server: InputServer, count: int, timeout: float = 20.0) -> list[InputMessage]:
    """Poll until ``count`` more messages have been accepted or dropped; the accepted ones."""
    start = handled(server)
    out: list[InputMessage] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out += server.poll()
        if handled(server) - start >= count:
            return out
        time.sleep(0.002)
    raise AssertionError(f"{handled(server) - start} of {count} messages arrived")


# -- the loop --------------------------------------------------------------------------------------
def make_loop(**kw) -> TeleopLoop:
    kw.setdefault("base", "fixed")
    kw.setdefault("stale", 30.0)  # no stale holds while the test ticks, unless asked for
    return TeleopLoop(input_port=0, status=lambda line: None, **kw)


def ee(loop: TeleopLoop) -> np.ndarray:
    """A's end-effector {2} and B's tool {3} in the world (m), stacked."""
    q = loop.plant.read()[0]
    s = loop.system
    return np.r_[s.reference_pose(q).translation, s.tool_pose(q).translation]


def rel(loop: TeleopLoop) -> np.ndarray:
    """{3}'s position in {2}."""
    return loop.system.relative_pose(loop.plant.read()[0]).translation.copy()


def ref(loop: TeleopLoop) -> np.ndarray:
    return loop.system.reference_pose(loop.plant.read()[0]).translation.copy()


def run(loop: TeleopLoop, n: int, messages: list[InputMessage] | None = None) -> float:
    """``n`` ticks (the first with ``messages``, the others with none); the largest motion of
    either end point away from where it started (m)."""
    x0 = ee(loop)
    worst = 0.0
    for k in range(n):
        loop.step(messages=(messages or []) if k == 0 else [])
        worst = max(worst, float(np.abs(ee(loop) - x0).max()))
    return worst


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, base: list[float] | None = None):
    """A device pose far from any target's: 3 m out, turned 120 deg about (1, 1, 1)."""
    p = [3.0 + x, -2.0 + y, 1.5 + z]
    return [*p, 0.5, 0.5, 0.5, 0.5] if base is None else base


def settle(loop: TeleopLoop) -> None:
    """3 s of control time: after a 5 cm move the end points are still by ~1e-9 m per tick
    window (the slowest mode, the weighted reference task, decays ~8x per 0.3 s)."""
    run(loop, 3000)


def status(loop: TeleopLoop, target: str):
    return loop.arbiter.status()[target]


# -- raw messages ----------------------------------------------------------------------------------
def input_map(**fields) -> dict:
    """An honest-looking input map (device "evil", +30 cm) with ``fields`` changed; a field
    set to ``...`` is left out."""
    msg = {
        "type": "input",
        "version": 1,
        "session": 77,
        "seq": 0,
        "stamp": time.time(),
        "device": "evil",
        "target": "relative",
        "pose": pose(x=0.3),
        "clutch": True,
        "deadman": True,
    }
    msg.update(fields)
    return {k: v for k, v in msg.items() if v is not Ellipsis}
