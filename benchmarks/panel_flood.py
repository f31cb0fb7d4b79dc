"""What a flood of malformed panel values costs the viewer and the control loop.

``python benchmarks/panel_flood.py [--messages 5000]`` starts the viewer (127.0.0.1, a free
port, a token), waits until it is settled, then a separate process connects with the token and
sends ``--messages`` malformed values as fast as it can (a bool to the spin slider, None to
the collision checkbox, 1e300 to a gizmo, an unknown id, an undecodable message, in turn),
and a second one, without the token, as many valid ones. It prints the control loop's rate
before and during the flood (ticks over wall time, from the state block), how long the viewer
took to drop them all, the counts, and the gate's own cost per message (measured in-process
on the same message kinds). A third client, with the token, presses Hold once 20 values
have been dropped: the script gives the time until the control process has it. Nothing else
may move: the script says whether q moved.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import time

import numpy as np

SENDER = textwrap.dedent(
    """
    import sys, time
    from dualarm_qp.web.client import ViserClient
    url, token, n = sys.argv[1], (sys.argv[2] or None), int(sys.argv[3])
    c = ViserClient(url, token=token)
    spin, coll = c.uuid("Spin A's joint six (rev/s)"), c.uuid("Collision avoidance")
    kinds = [
        ("GuiUpdateMessage", dict(uuid=spin, updates={"value": True})),
        ("GuiUpdateMessage", dict(uuid=coll, updates={"value": None})),
        ("TransformControlsUpdateMessage", dict(name="/base_target_a", position=[1e300, 0, 0],
                                                wxyz=[1, 0, 0, 0], owner="")),
        ("GuiUpdateMessage", dict(uuid="nope", updates={"value": 1})),
        ("TransformControlsUpdateMessage", dict(name="/ee_a/relative_target")),
    ]
    if token is None:  # the unauthenticated sender sends valid values
        kinds = [("GuiUpdateMessage", dict(uuid=spin, updates={"value": 1.0}))]
    t0 = time.perf_counter()
    sent = 0
    try:
        for i in range(n):
            t, f = kinds[i % len(kinds)]
            c.send(t, **f)
            sent += 1
    except Exception:  # the viewer cut us off
        pass
    print(time.perf_counter() - t0, sent, flush=True)
    time.sleep(1.0)
    c.close()
    """
)


def gate_cost(app, repeats: int = 20000) -> float:
    """Median µs per message of the guard's check on the flood's message kinds."""
    from viser import _messages

    panel = app.panel
    spin = panel.spin._impl.uuid
    msgs = [
        _messages.GuiUpdateMessage(spin, {"value": True}),
        _messages.GuiUpdateMessage(spin, {"value": 0.5}),
        _messages.TransformControlsUpdateMessage("/base_target_a", (1, 0, 0, 0), (1e300, 0, 0)),
        _messages.GuiUpdateMessage("nope", {"value": 1}),
    ]
    times = []
    for m in msgs:
        kind = type(m).__name__
        t0 = time.perf_counter()
        for _ in range(repeats):
            app.guard._check(kind, m)
        times.append((time.perf_counter() - t0) / repeats * 1e6)
    return float(np.median(times))


def main() -> int:
    """Run the flood once and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=5000)
    args = ap.parse_args()
    from dualarm_qp.web.app import WebApp

    token = "flood-token"
    app = WebApp(host="127.0.0.1", port=0, verbose=False, priority="high", input_port=None,
                 token=token)  # fmt: skip
    app.start()
    try:
        assert app.wait_ready(60)
        time.sleep(2.0)
        m = app.proc.read()
        b0, tb = int(m.f.tick[()]), time.perf_counter()
        time.sleep(5.0)  # the loop's rate without the flood, on this machine now
        m = app.proc.read()
        baseline = (int(m.f.tick[()]) - b0) / (time.perf_counter() - tb)
        q0 = m.f.q[: int(m.f.nq[()])].copy()
        tick0, t0 = int(m.f.tick[()]), time.perf_counter()
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", SENDER, app.url, tok, str(args.messages)],
                stdout=subprocess.PIPE,
                text=True,
            )
            for tok in (token, "")
        ]
        from dualarm_qp.web.client import ViserClient

        operator = ViserClient(app.url, token=token)  # a third browser, pressing Hold mid-flood
        operator.uuid("Hold (E-stop)")
        while app.guard.dropped < 20 and time.perf_counter() - t0 < 120:
            time.sleep(0.001)  # until the flood is well under way
        t_hold = time.perf_counter()
        operator.click("Hold (E-stop)")
        while app.proc.read().f.hold[()] != 1 and time.perf_counter() - t_hold < 120:
            time.sleep(0.001)
        hold_s = time.perf_counter() - t_hold
        answers = [p.communicate(timeout=120)[0].split() for p in procs]
        seen, t_seen = -1, time.perf_counter()
        while time.perf_counter() - t_seen < 1.0:  # until the counts stand still for 1 s
            counts, refused = app.guard.snapshot()
            n = sum(counts.values()) + sum(refused.values()) + app.guard.after_cut
            if n != seen:
                seen, t_seen = n, time.perf_counter()
            time.sleep(0.01)
        t_done = t_seen - t0
        m = app.proc.read()
        ticks = int(m.f.tick[()]) - tick0
        dq = float(np.abs(m.f.q[: q0.size] - q0).max())  # with Hold on from mid-flood
        operator.click("Release hold")
        operator.close()
        counts, refused = app.guard.snapshot()
        out = {
            "messages_offered": 2 * args.messages,
            "sent_before_cut_off": [int(a[1]) for a in answers],
            "send_s": [round(float(a[0]), 3) for a in answers],
            "all_checked_after_s": round(t_done, 3),
            "loop_ticks_per_s_before": round(baseline, 1),
            "loop_ticks_per_s_during": round(ticks / t_done, 1),
            "dropped": sum(counts.values()),
            "refused": sum(refused.values()),
            "disconnected": app.guard.disconnected,
            "dropped_after_cut_off": app.guard.after_cut,
            "hold_during_flood_s": round(hold_s, 3),
            "max_abs_dq": dq,
            "gate_us_per_message": round(gate_cost(app), 2),
        }
        print(json.dumps(out, indent=1))
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
