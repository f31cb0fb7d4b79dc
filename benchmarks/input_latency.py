"""Latency of the input stream on loopback, per stage, through the real teleop loop.

::

    python benchmarks/input_latency.py [--seconds 10] [--rate 1000] [--input-rate 100]
        [--mode twist|pose] [--system dual_ur5_omni] [--base fixed] [--json]

Runs a :class:`~dualarm_qp.teleop.loop.TeleopLoop` (the teleop controller on a kinematic plant
at ``--rate`` Hz, real time) and, in another process, a device
(:class:`~dualarm_qp.teleop.input_client.InputClient`) that streams ``--input-rate`` messages a
second to the relative target for ``--seconds`` (a slow twist, or a slowly moving pose as a VR
tracker would send). Then prints p50, p99 and max per stage:

- ``transport``: the device's ``time.time()`` stamp -> the loop drained the message (the
  loop drains while it waits for its next tick, so this is ZeroMQ + msgpack + HMAC-free
  checks, plus the sender's and the loop's scheduling);
- ``wait``: drained -> the start of the tick whose controller first uses it (at most one tick
  period, plus lateness);
- ``tick``: that tick's start -> its command sent to the plant (the arbiter, the QP);
- ``total``: stamp -> sent.

Numbers depend on the machine and its load; they belong in reports, not in test asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dualarm_qp.teleop.loop import TeleopLoop  # noqa: E402

DEVICE = textwrap.dedent(
    """
    import math, sys, time
    from dualarm_qp.teleop.input_client import InputClient

    port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    mode = sys.argv[4]
    with InputClient(port=port, device="bench") as c:
        t0 = time.monotonic()
        k = 0
        while True:
            t = time.monotonic() - t0
            if t >= seconds:
                break
            if mode == "twist":
                c.twist("relative", [0.01 * math.sin(t), 0, 0, 0, 0, 0])
            else:
                c.pose("relative", [0.02 * math.sin(t), 0, 0, 0, 0, 0, 1])
            k += 1
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
        c.release("relative")
        time.sleep(0.05)
    """
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="s of streaming (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="loop Hz (default 1000)")
    p.add_argument("--input-rate", type=float, default=100.0, help="messages/s (default 100)")
    p.add_argument("--mode", choices=("twist", "pose"), default="twist", help="(default twist)")
    p.add_argument("--system", default="dual_ur5_omni", help="preset (default dual_ur5_omni)")
    p.add_argument("--base", default="fixed", help="base type (default fixed)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()
    loop = TeleopLoop(
        system=args.system,
        base=args.base,
        rate=args.rate,
        input_port=0,
        status=(lambda line: None) if args.json else None,
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-c", DEVICE, str(loop.server.port), str(args.input_rate)]
    cmd += [str(args.seconds), args.mode]
    # The device starts streaming while the loop runs (a SUB attaches a publisher only once it
    # is polled); the loop outlasts it by a second.
    device = []
    threading.Timer(0.5, lambda: device.append(subprocess.Popen(cmd, env=env))).start()
    summary = loop.run(duration=args.seconds + 2.0)
    for d in device:
        d.wait(timeout=30)
    result = {
        "rate_hz": args.rate,
        "input_rate_hz": args.input_rate,
        "mode": args.mode,
        "accepted": summary["inputs"]["accepted"],
        "dropped": sum(summary["inputs"]["dropped"].values()),
        "superseded": summary["inputs"]["superseded"],
        "period_ms": summary["period"],
        "late_ticks": summary["late_ticks"],
        "controller_failures": summary["controller"]["failures"],
        "latency": summary["latency"],
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"\nloopback, loop {args.rate:g} Hz, device {args.input_rate:g} msg/s ({args.mode}), "
        f"{result['accepted']} accepted, {result['dropped']} dropped, "
        f"{result['superseded']} superseded; late ticks {result['late_ticks']}, "
        f"controller safe stops {result['controller_failures']}"
    )
    per = result["period_ms"]
    print(
        f"tick period p50 {per['p50_ms']:.3f} ms, p99 {per['p99_ms']:.3f}, max {per['max_ms']:.2f}"
    )
    print(f"{'stage':<10} {'n':>7} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for stage, row in result["latency"].items():
        if "p50_ms" in row:
            print(
                f"{stage:<10} {row['n']:>7} {row['p50_ms']:>8.3f} {row['p99_ms']:>8.3f} "
                f"{row['max_ms']:>8.3f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
