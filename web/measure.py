"""Measure the control loop's tick period with browsers connected (and soak the viewer).

``python -m dualarm_qp.web.measure --seconds 60 --browser --drag`` starts the app on a free
port, opens it in headless Chromium (which renders the scene in software, the heaviest client
this machine can have), optionally drags the relative-target gizmo in a circle at 20 Hz with a
protocol client, and collects **every** tick period the control process measured
(start-to-start, ``time.perf_counter``, from its ring buffer in shared memory, read faster than
it wraps). It prints p50, p99, max, the achieved rate and the machine's load, as one JSON line
with ``--json``.

With ``--seconds 600 --drag`` it is also the scripted 10-minute soak of the viewer: it fails
(exit code 1) if the control process dies, a tick raises, or the achieved rate drops below
``--min-rate`` of the target over any 10 s window.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import threading
import time

import numpy as np


def _collect(proc, seconds: float, on_tick=None) -> tuple[np.ndarray, list[float]]:
    """Every period written during ``seconds``, and the tick rate over each 10 s window."""
    from dualarm_qp.web.shared_state import RING

    periods = []
    m = proc.read()
    seen = int(m.f.ring_index[()])
    t_end = time.monotonic() + seconds
    window_t0, window_n0 = time.monotonic(), int(m.f.tick[()])
    rates = []
    while time.monotonic() < t_end:
        time.sleep(0.5)
        if on_tick is not None:
            on_tick()
        m = proc.read()
        n = int(m.f.ring_index[()])
        k = min(n - seen, RING)
        if n - seen > RING:
            print(f"warning: {n - seen - RING} periods lost (reader too slow)", file=sys.stderr)
        idx = np.arange(n - k, n) % RING
        periods.append(m.f.period_ring[idx].copy())
        seen = n
        now = time.monotonic()
        if now - window_t0 >= 10.0:
            tick = int(m.f.tick[()])
            rates.append((tick - window_n0) / (now - window_t0))
            window_t0, window_n0 = now, tick
        if not proc.alive:
            break
    out = np.concatenate(periods) if periods else np.zeros(0)
    return out[out > 0], rates


def _circle_drag(client, center7: np.ndarray, stop: threading.Event, radius: float = 0.05):
    """Drag the relative gizmo round a circle (period 4 s) at 20 Hz until ``stop``."""
    name = "/ee_a/relative_target"
    t0 = time.monotonic()
    client.drag_start(name)
    k = 0
    while not stop.is_set():
        t = time.monotonic() - t0
        p = center7[:3] + radius * np.array(
            [math.cos(t * math.pi / 2) - 1, math.sin(t * math.pi / 2), 0]
        )
        client.drag_update(name, p, center7[3:])
        k += 1
        if k % 100 == 0:  # end and restart the drag now and then, as a user does
            client.drag_end(name)
            client.drag_start(name)
        stop.wait(0.05)
    client.drag_end(name)


def build_parser() -> argparse.ArgumentParser:
    from dualarm_qp.tools.cli import HelpFormatter

    parser = argparse.ArgumentParser(
        prog="python -m dualarm_qp.web.measure",
        description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--seconds", type=float, default=30.0, help="how long to measure, s")
    parser.add_argument("--rate", type=float, default=1000.0, help="control rate in Hz")
    parser.add_argument("--system", default="dual_ur5_omni", help="robot preset name or path")
    parser.add_argument("--browser", action="store_true", help="connect headless Chromium")
    parser.add_argument("--drag", action="store_true", help="drag the gizmo with a client")
    parser.add_argument(
        "--min-rate",
        type=float,
        default=0.95,
        help="soak: fail if any 10 s window's rate is below this fraction of --rate",
    )
    parser.add_argument(
        "--priority",
        default="realtime",
        choices=("realtime", "high", "normal"),
        help="control-process scheduling, as for dualarm-qp web",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.seconds > 0:
        print(f"argument '--seconds' must be > 0, got {args.seconds}", file=sys.stderr)
        return 2

    from dualarm_qp.web.app import WebApp
    from dualarm_qp.web.client import ViserClient
    from dualarm_qp.web.screenshot import CHROMIUM, CHROMIUM_FLAGS

    app = WebApp(system=args.system, port=0, rate=args.rate, verbose=False, priority=args.priority)
    app.start()
    pw = ctx = client = None
    stop = threading.Event()
    drag_thread = None
    profile = tempfile.TemporaryDirectory(prefix="dualarm-chromium-")
    try:
        if not app.wait_ready(60):
            print("the control process did not start", file=sys.stderr)
            return 1
        if args.browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            ctx = pw.chromium.launch_persistent_context(
                profile.name,
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_FLAGS,
                viewport={"width": 1280, "height": 800},
            )
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=60000)
            time.sleep(3.0)  # the scene is loaded and rendering
        if args.drag:
            client = ViserClient(app.url)
            client.uuid("Reset")
            center = app.proc.read().f.rel_goal.copy()
            drag_thread = threading.Thread(
                target=_circle_drag, args=(client, center, stop), daemon=True
            )
            drag_thread.start()
        clients = len(app.server.get_clients())
        load0 = os.getloadavg()
        periods, rates = _collect(app.proc, args.seconds)
        load1 = os.getloadavg()
        m = app.proc.read()
        alive = app.proc.alive
        error = m.text("error")
    finally:
        stop.set()
        if drag_thread is not None:
            drag_thread.join(2.0)
        if client is not None:
            client.close()
        if ctx is not None:
            ctx.close()
        if pw is not None:
            pw.stop()
        app.stop()
        profile.cleanup()
    ms = periods * 1e3
    result = {
        "seconds": args.seconds,
        "rate_target_hz": args.rate,
        "browser": bool(args.browser),
        "drag": bool(args.drag),
        "clients": clients,
        "ticks_measured": int(ms.size),
        "rate_hz": float(1e3 / ms.mean()) if ms.size else 0.0,
        "period_p50_ms": float(np.percentile(ms, 50)) if ms.size else None,
        "period_p99_ms": float(np.percentile(ms, 99)) if ms.size else None,
        "period_max_ms": float(ms.max()) if ms.size else None,
        "late_over_2ms": int((ms > 2.0).sum()),
        "min_window_rate_hz": min(rates) if rates else None,
        "loadavg_1min_start_end": [load0[0], load1[0]],
        "cpus": os.cpu_count(),
        "control_scheduling": m.text("sched"),
        "control_process_alive": alive,
        "control_error": error,
    }
    ok = alive and not error
    if rates and min(rates) < args.min_rate * args.rate:
        ok = False
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>24}: {v}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
