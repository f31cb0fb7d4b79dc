"""The input-flood benchmark: a flood of invalid input messages into the real headless teleop
loop at 1 kHz; the loop's ticks per second (counted), worst tick gap, RSS growth, and the time
Ctrl-C (SIGINT) takes to stop it while the flood goes on.

    python benchmarks/input_flood.py [--seconds 10] [--rate 1000] [--json]

Three processes: this one (the driver), the loop (this script with ``--loop``: a
:class:`~dualarm_qp.teleop.loop.TeleopLoop`, kinematic plant, fixed bases, a token, its
SIGINT handler the loop's own) and the flooder (``tests/hostile_sender.py``: one PUB socket per
kind, each sending as fast as that process can). The kinds: ``small`` (16 bytes of garbage),
``oversized`` (a 1 MB signed map), ``slow`` (1 MB of nested arrays, the issue's slow-to-decode
payload), ``slow_small`` (a 2 kB array of 2000 nils), ``mac`` and ``mac_big`` (a map, 1 kB and
1 MB, signed with another token). SIGINT goes to the loop ``seconds`` into the flood, the
flood still running; "Ctrl-C" is from the signal to ``run()`` returning (the loop stopped, the
plant sent zero, everything closed).

The loop records the monotonic time of every tick and its RSS every 50 ms; the figures
are over the flood's window (its first 0.5 s, the connections coming up, left out). Goals
(issue 23): >= 990 ticks/s, no gap over 5 ms, RSS growth <= 50 MB, Ctrl-C within 1 s.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SENDER = HERE.parent / "tests" / "hostile_sender.py"
TOKEN = "flood-bench-token"
KINDS = ["small", "oversized", "slow", "slow_small", "mac", "mac_big"]


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _Probe:
    """A recorder for the loop: every tick's time; and the RSS every 50 ms, from a thread of
    its own (a loop stalled in a poll takes no samples of its own)."""

    def __init__(self, capacity: int):
        self.t = np.zeros(capacity)
        self.n = 0
        self.rss: list[tuple[float, int]] = []
        threading.Thread(target=self._sample, daemon=True).start()

    def _sample(self):
        while True:
            self.rss.append((time.monotonic(), _rss()))
            time.sleep(0.05)

    def tape(self, ctrl):
        return ctrl

    def input(self, msg, received):
        pass

    def event(self, kind, **fields):
        pass

    def close(self):
        pass

    def tick(self, t, q, v, vm):
        now = time.monotonic()
        if self.n < self.t.size:
            self.t[self.n] = now
        self.n += 1


def loop_main(rate: float, out: str) -> None:
    from dualarm_qp.teleop.loop import TeleopLoop

    probe = _Probe(int(rate * 120))
    loop = TeleopLoop(
        base="fixed", rate=rate, input_port=0, token=TOKEN, recorder=probe,
        status=lambda line: None,
    )  # fmt: skip
    print(f"port {loop.server.port}", flush=True)
    summary = loop.run(120.0)  # SIGINT ends it (the loop's own handler)
    stopped = time.monotonic()
    n = min(probe.n, probe.t.size)
    np.savez(out, t=probe.t[:n], rss=np.array(probe.rss, dtype=float), stopped=stopped)
    d = summary["inputs"]["dropped"]
    import dualarm_qp

    where = str(Path(dualarm_qp.__file__).parents[1])  # which checkout ran (before/after)
    print("done " + json.dumps({"dropped": d, "accepted": summary["inputs"]["accepted"],
                                "package": where}))  # fmt: skip


def poll_cost(seconds: float, kinds: list[str]) -> dict:
    """What the viewer's control loop pays per tick: ``InputServer.poll()`` (its call, once a
    tick) timed every 1 ms under the flood, in this process."""
    from dualarm_qp.teleop.input_server import InputServer

    env = dict(os.environ)
    env.pop("DUALARM_QP_TOKEN", None)
    with InputServer(port=0, token=TOKEN) as server:
        sender = subprocess.Popen(
            [sys.executable, str(SENDER), str(server.port), TOKEN],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        sender.stdin.write(json.dumps(dict(op="flood", kinds=kinds, seconds=seconds)) + "\n")
        sender.stdin.flush()
        costs = []
        end = time.monotonic() + seconds + 1.0
        while time.monotonic() < end:
            t = time.perf_counter()
            server.poll()
            costs.append(time.perf_counter() - t)
            time.sleep(1e-3)
        sender.stdin.close()
        sender.wait(timeout=60)
        c = np.array(costs) * 1e3
        return {
            "polls": len(c),
            "p50_ms": float(np.percentile(c, 50)),
            "p99_ms": float(np.percentile(c, 99)),
            "max_ms": float(c.max()),
            "dropped": server.drop_counts(),
        }


def _lines(proc) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [q.put(x) for x in proc.stdout], daemon=True).start()
    return q


def drive(seconds: float, rate: float, kinds: list[str]) -> dict:
    out = f"/tmp/input_flood_{os.getpid()}.npz"
    env = dict(os.environ)
    env.pop("DUALARM_QP_TOKEN", None)
    loop = subprocess.Popen(
        [sys.executable, __file__, "--loop", "--rate", str(rate), "--out", out],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    ll = _lines(loop)
    port = int(ll.get(timeout=300).split()[1])
    sender = subprocess.Popen(
        [sys.executable, str(SENDER), str(port), TOKEN],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    sl = _lines(sender)

    def cmd(**c):
        sender.stdin.write(json.dumps(c) + "\n")
        sender.stdin.flush()
        return sl.get(timeout=seconds + 120)

    cmd(op="capture", device="none")  # the sender is up
    time.sleep(1.0)  # the loop settled in
    t0 = time.monotonic()
    reply: list = []
    th = threading.Thread(
        target=lambda: reply.append(cmd(op="flood", kinds=kinds, seconds=seconds + 3.0))
    )
    th.start()
    time.sleep(seconds)
    t_int = time.monotonic()
    loop.send_signal(signal.SIGINT)
    try:
        done = ll.get(timeout=120)
        loop.wait(timeout=120)
    finally:
        if loop.poll() is None:
            loop.kill()
    th.join(timeout=60)
    sender.stdin.close()
    sender.wait(timeout=30)
    data = np.load(out)
    os.unlink(out)
    t = data["t"]
    lo, hi = t0 + 0.5, t_int
    w = t[(t >= lo) & (t <= hi)]
    # the gaps within the window, and the one from the last tick before it to the first in it
    # (or to the SIGINT, if the window saw no tick at all)
    inside = t[(t >= lo) & (t <= hi)]
    prior = t[t < lo][-1:]
    gaps = np.diff(np.r_[prior, inside, [] if inside.size else [hi]])
    rss = data["rss"]
    before = rss[rss[:, 0] < t0][:, 1]
    during = rss[(rss[:, 0] >= t0) & (rss[:, 0] <= hi)][:, 1]
    sent = json.loads(reply[0][3:]) if reply and reply[0].startswith("ok ") else reply
    return {
        "flood_s": seconds,
        "kinds": kinds,
        "rate_hz": rate,
        "ticks_per_s": len(w) / (hi - lo),
        "worst_gap_ms": 1e3 * float(gaps.max()) if gaps.size else None,
        "gaps_over_5ms": int((gaps > 5e-3).sum()),
        "p99_gap_ms": 1e3 * float(np.percentile(gaps, 99)) if gaps.size else None,
        "rss_before_mb": float(before[-1]) / 2**20 if before.size else None,
        "rss_growth_mb": (float(during.max() - before[-1]) / 2**20)
        if before.size and during.size
        else None,
        "ctrl_c_s": float(data["stopped"]) - t_int,
        "sent": sent,
        "loop": json.loads(done[5:]) if done.startswith("done ") else done,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="s of flood before the SIGINT")
    p.add_argument("--rate", type=float, default=1000.0, help="the loop's rate (Hz)")
    p.add_argument(
        "--kinds",
        default=",".join(KINDS),
        help="comma-separated kinds of tests/hostile_sender.py ('' : no flood, the baseline)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--poll-only",
        action="store_true",
        help="time InputServer.poll() under the flood instead (the viewer's per-tick call)",
    )
    p.add_argument("--loop", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.loop:
        loop_main(a.rate, a.out)
        return
    kinds = [k for k in a.kinds.split(",") if k]
    if a.poll_only:
        print(json.dumps(poll_cost(a.seconds, kinds)))
        return
    r = drive(a.seconds, a.rate, kinds)
    if a.json:
        print(json.dumps(r))
        return
    what = ", ".join(r["kinds"]) or "nothing (baseline)"
    print(f"flood {r['flood_s']:g} s of {what} into the loop at {r['rate_hz']:g} Hz")
    gap = "-" if r["worst_gap_ms"] is None else f"{r['worst_gap_ms']:.1f} ms"
    p99 = "-" if r["p99_gap_ms"] is None else f"{r['p99_gap_ms']:.2f} ms"
    print(f"  ticks/s {r['ticks_per_s']:.1f}   worst gap {gap} "
          f"(p99 {p99}, {r['gaps_over_5ms']} over 5 ms)")  # fmt: skip
    print(f"  RSS {r['rss_before_mb']:.0f} MB, growth {r['rss_growth_mb']:.1f} MB")
    print(f"  Ctrl-C -> stopped in {r['ctrl_c_s'] * 1e3:.0f} ms")
    print(f"  sent {r['sent']}")
    print(f"  loop {r['loop']}")


if __name__ == "__main__":
    main()
