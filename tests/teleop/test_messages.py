"""The input stream's wire format (dualarm_qp.teleop.messages): parse_input names the field it
drops a message for, and the reference client of docs/devices.md, which speaks the format with
nothing but pyzmq, msgpack and hmac, drives a real teleop loop (and is refused without the
token). Every wait is bounded; no assertion is on a duration.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time

import pytest

from dualarm_qp.teleop.messages import parse_input
from dualarm_qp.transport import protocol as proto
from dualarm_qp.transport.protocol import Dropped

from input_harness import ROOT, TOKEN, input_map, make_loop

pytestmark = pytest.mark.timeout(300)


# -- parse_input -----------------------------------------------------------------------------------
def test_parse_input_names_the_field():
    base = input_map()
    msg = parse_input(dict(base))
    assert msg.mode == "pose" and msg.frame == "parent" and len(msg.pose) == 7
    cases = {
        "'device'": dict(device=3),
        "'target'": dict(target=None),
        "'clutch'": dict(clutch="yes"),
        "'deadman'": dict(deadman=...),
        "'frame'": dict(frame="world"),
        "exactly one of 'pose' and 'twist'": dict(twist=[0.0] * 6),
        "'pose' must be a list of 7": dict(pose=[0.0] * 3),
        "quaternion": dict(pose=[0, 0, 0, 0, 0, 0, 0]),
        "more than 100 m": dict(pose=[1e3, 0, 0, 0, 0, 0, 1]),
        "'twist' must be a list of 3": dict(target="base_a", pose=..., twist=[0.0] * 6),
    }
    for text, fields in cases.items():
        with pytest.raises(Dropped, match=text):
            parse_input({k: v for k, v in {**base, **fields}.items() if v is not Ellipsis})
    # A slightly denormalised quaternion (a float32 bridge) is normalised.
    m = parse_input({**base, "pose": [0, 0, 0, 0, 0, 0, 1.004]})
    assert m.pose[6] == 1.0
    with pytest.raises(Dropped) as exc:
        parse_input({**base, "target": "base_b", "pose": [0.0] * 3}, targets=("relative",))
    assert exc.value.reason == "target"


# -- the reference client of docs/devices.md -------------------------------------------------------
DOC = ROOT / "docs" / "devices.md"


def reference_client() -> str:
    """The code block under the reference-client marker in docs/devices.md."""
    text = DOC.read_text()
    start = text.index("```python\n", text.index("<!-- reference-client")) + len("```python\n")
    return text[start : text.index("```", start)]


def test_the_reference_client_is_short_and_plain():
    import ast

    code = reference_client()
    assert len(code.strip().splitlines()) <= 40
    mods = set()
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mods.add(node.module.split(".")[0])
    assert mods == {"hashlib", "hmac", "math", "os", "secrets", "time", "msgpack", "zmq"}


@pytest.mark.parametrize(
    "server_token,client_token",
    [(None, None), (TOKEN, TOKEN), (TOKEN, "not-the-token")],
    ids=["loopback", "token", "wrong-token"],
)
def test_the_reference_client_drives_a_real_teleop_loop(server_token, client_token):
    loop = make_loop(token=server_token, stale=0.2)
    env = dict(os.environ, INPUT_PORT=str(loop.server.port), DURATION="2")
    env.pop(proto.TOKEN_ENV, None)
    if client_token:
        env[proto.TOKEN_ENV] = client_token
    proc = subprocess.Popen([sys.executable, "-c", reference_client()], env=env, cwd=ROOT)

    def stop_after_the_client():
        # The loop ends on the client's exit (however late it started), once its input has
        # gone stale: 0.5 s past the 0.2 s stale is a lower bound, later is as good.
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=60)
        time.sleep(0.5)
        loop.stop()

    threading.Thread(target=stop_after_the_client, daemon=True).start()
    try:
        summary = loop.run(duration=90.0)  # real time, the client streaming meanwhile; a bound
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    inputs, rel = summary["inputs"], summary["targets"]["relative"]
    if client_token != server_token:
        assert inputs["accepted"] == 0 and inputs["dropped"]["auth"] > 40
        assert rel["owner"] is None and summary["moved"]["B_tool_m"] < 1e-9
        return
    assert inputs["accepted"] > 40 and sum(inputs["dropped"].values()) == 0
    assert (rel["owner"], rel["state"]) == ("my-bridge", "hold")
    assert rel["reason"].startswith("disengaged; stale: nothing from my-bridge for")
    assert summary["moved"]["B_tool_m"] > 0.01  # the circle moved B's tool
    assert summary["latency"]["total"]["n"] > 40


def test_the_readme_shows_the_same_reference_client():
    """The README's copy of the client is the one tested above, byte for byte."""
    assert reference_client() in (ROOT / "README.md").read_text()
