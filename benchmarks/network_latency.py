"""Round-trip latency and watchdog timing of the network plant against the fake driver.

::

    python benchmarks/network_latency.py [--seconds 10] [--rate 1000] [--driver-rate 1000]
        [--trials 5] [--watchdog 100] [--system dual_ur5_omni] [--base fixed] [--json]
        [--faults 3] [--latency MS] [--jitter MS]

Starts ``python -m dualarm_qp.plants.drivers.fake`` on loopback (free ports), runs a
:class:`~dualarm_qp.plants.network.NetworkPlant` loop at ``--rate`` Hz for ``--seconds``
(read, send a slow sine on every joint, advance: no QP, so the figures are the transport's and
the two loops'), and prints:

- the round trip, command sent -> the first state echoing it drained by the plant: p50, p99,
  max. It includes the driver's wait for its next tick (up to one driver period) and the
  plant's wait for its next deadline (up to one plant period), so at 1 kHz / 1 kHz it cannot
  be much under 1 ms whatever the transport;
- how late the plant's ticks ended (after the deadline), and the counters;
- the watchdog: over ``--trials`` fresh drivers, the time from SIGKILL of the driver to the
  plant's fault, and the silence the fault reports;
- the plausibility layer (``--faults N`` trials per kind, 0 skips it): for each fault the fake
  driver can inject (``--fault``, :mod:`dualarm_qp.plants.drivers.fake`), the time from the first
  corrupted state leaving the driver to the plant tick that sends the stop, in ms and in plant
  ticks (the stop's own tick included: 1 is the first tick after the injection). The loop
  commands 0.3 rad/s on the faulty joint for ``frozen``, zero for ``drift``
  (what those checks need to see), the slow sine otherwise;
- the plausibility layer's own cost (CPU time of this thread, median of 5 x 2000 calls): one
  state through ``StateCheck.states``, and one tick's ``command`` + ``motion``, for fixed and
  omni bases.

Numbers depend on the machine and its load; they belong in reports, not in test asserts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dualarm_qp.plants.network import NetworkPlant  # noqa: E402
from dualarm_qp.preset import load_system  # noqa: E402


@contextlib.contextmanager
def driver(args: argparse.Namespace, *extra: str):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "dualarm_qp.plants.drivers.fake", "--system", args.system]
    cmd += ["--base", args.base, "--rate", str(args.driver_rate)]
    cmd += ["--latency", str(args.latency), "--jitter", str(args.jitter)]
    cmd += list(extra)
    cmd += ["--state-port", "0", "--command-port", "0", "--duration", str(args.seconds + 60)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        ready = json.loads(lines.get(timeout=60))
        ports = {
            "state_port": int(ready["state"].rsplit(":", 1)[1]),
            "command_port": int(ready["command"].rsplit(":", 1)[1]),
        }
        yield proc, lines, ports
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=20)
        proc.stdout.close()


def command(system, t: float) -> np.ndarray:
    v = np.zeros(system.nv)
    v[system.joint_v] = 0.1 * math.sin(2 * math.pi * 0.5 * t)  # rad/s, well within limits
    return v


def latency_run(args, system) -> dict:
    dt = 1.0 / args.rate
    with driver(args) as (proc, lines, ports):
        plant = NetworkPlant(system, watchdog=args.watchdog, latency_samples=10**6, **ports)
        try:
            plant.reset(system.neutral())
            n = round(args.seconds / dt)
            lateness = np.empty(n)
            t0 = time.monotonic()
            for k in range(n):
                plant.read()
                plant.send(command(system, k * dt))
                plant.advance(dt)
                lateness[k] = time.monotonic() - (t0 + (k + 1) * dt)
            wall = time.monotonic() - t0
            stats = plant.stats()
            lat = plant.latencies() * 1e3
        finally:
            plant.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        exit_lines = []
        with contextlib.suppress(queue.Empty):
            while True:
                exit_lines.append(lines.get(timeout=2))
        counters = json.loads(exit_lines[-1]) if exit_lines else {}
    return {
        "ticks": n,
        "wall_s": wall,
        "round_trip_ms": {
            "n": int(lat.size),
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
        },
        "tick_end_after_deadline_ms": {
            "p50": float(np.percentile(lateness, 50) * 1e3),
            "p99": float(np.percentile(lateness, 99) * 1e3),
            "max": float(lateness.max() * 1e3),
        },
        "plant": {k: v for k, v in stats.items() if k != "round_trip_ms"},
        "driver": {k: v for k, v in counters.items() if k not in ("exit", "q")},
    }


def watchdog_trials(args, system) -> dict:
    dt = 1.0 / args.rate
    to_fault, reported = [], []
    for _ in range(args.trials):
        with driver(args) as (proc, _, ports):
            plant = NetworkPlant(system, watchdog=args.watchdog, **ports)
            try:
                plant.reset(system.neutral())
                k = 0
                for k in range(round(0.3 / dt)):
                    plant.read()
                    plant.send(command(system, k * dt))
                    plant.advance(dt)
                proc.send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
                t_end = t_kill + 10 * args.watchdog / 1e3 + 5
                while plant.fault is None and time.monotonic() < t_end:
                    k += 1
                    plant.read()
                    plant.send(command(system, k * dt))
                    plant.advance(dt)
                if plant.fault is None:
                    raise SystemExit("the watchdog never fired")
                to_fault.append((time.monotonic() - t_kill) * 1e3)
                reported.append(float(plant.fault.split(" for ")[1].split(" ms")[0]))
            finally:
                plant.close()
    return {
        "watchdog_ms": args.watchdog,
        "kill_to_fault_ms": [round(x, 2) for x in to_fault],
        "reported_silence_ms": reported,
        "min": min(to_fault),
        "median": float(np.median(to_fault)),
        "max": max(to_fault),
    }


FAULT_JOINT = "A.joint2"


def check_cost(args) -> dict:
    """CPU us per call of the plausibility layer (see the module docstring)."""
    from dualarm_qp.plants.state_check import StateCheck

    out = {}
    for base in ("fixed", "omni"):
        system = load_system(args.system, base=base)
        check = StateCheck(system)
        q, z = system.neutral(), np.zeros(system.nv)
        check.start(q, 0.0, 0.0)
        Q = q[None, :].copy()
        states, ticks = [], []
        for r in range(5):
            c = time.thread_time()
            for i in range(2000):
                check.states(Q, np.array([r * 10 + i * 1e-3]))
            states.append((time.thread_time() - c) / 2000 * 1e6)
            c = time.thread_time()
            for i in range(2000):
                t = r * 10 + i * 1e-3
                check.command(z, t)
                check.motion(q, t + 1e-4, t, t + 2e-4)
            ticks.append((time.thread_time() - c) / 2000 * 1e6)
        out[base] = {"state_us": float(np.median(states)), "tick_us": float(np.median(ticks))}
    return out


def fault_trials(args, system) -> dict:
    """Injected fault -> the tick that sends the stop, per kind (see the module docstring)."""
    from dualarm_qp.plants.drivers.fake import FAULTS

    dt = 1.0 / args.rate
    j = system.velocity_names.index(FAULT_JOINT)
    out = {}
    for kind in FAULTS:
        ms, ticks, seen, early = [], [], [], 0
        for _ in range(3 * args.faults):
            if len(ms) == args.faults:
                break
            extra = ("--fault", kind, "--fault-at", "0.3", "--fault-joint", FAULT_JOINT)
            with driver(args, *extra) as (_, lines, ports):
                plant = NetworkPlant(system, watchdog=args.watchdog, **ports)
                try:
                    plant.reset(system.neutral())
                    starts = []
                    t_end = time.monotonic() + 10.0
                    k = 0
                    while plant.fault is None and time.monotonic() < t_end:
                        starts.append(time.monotonic())
                        plant.read()
                        v = command(system, k * dt)
                        if kind == "frozen":
                            v[j] = 0.3
                        elif kind == "drift":
                            v[:] = 0.0
                        plant.send(v)
                        plant.advance(dt)
                        k += 1
                    t_stop = time.monotonic()  # the next tick's send is the stop
                    if plant.fault is None:
                        raise SystemExit(f"{kind}: never detected")
                    f = plant.fault
                    as_ = f.split("(", 1)[1].split(":")[0] if "implausible" in f else "watchdog"
                    plant.send(np.zeros(system.nv))
                finally:
                    plant.close()
                injected = None
                with contextlib.suppress(queue.Empty):
                    while injected is None:
                        line = json.loads(lines.get(timeout=5))
                        injected = line if "fault" in line and "at" in line else None
            if injected is None or t_stop < injected["at"]:
                # The plant faulted before the injection (the watchdog, on a machine so busy
                # that the driver stalled past it): not a measurement of this fault; counted
                early += 1
                continue
            seen.append(as_)
            ms.append((t_stop - injected["at"]) * 1e3)
            # Plant ticks from the injection to the stop, the stop's own tick included
            ticks.append(sum(1 for s in starts if s >= injected["at"]) + 1)
        if not ms:
            raise SystemExit(f"{kind}: the plant faulted before every injection ({early})")
        out[kind] = {
            "ms": [round(x, 1) for x in ms],
            "ticks": ticks,
            "median_ms": float(np.median(ms)),
            "max_ms": max(ms),
            "median_ticks": float(np.median(ticks)),
            "detected_as": seen,
            "faulted_before_injection": early,
        }
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=1000.0, help="plant loop, Hz")
    p.add_argument("--driver-rate", type=float, default=1000.0, help="fake driver, Hz")
    p.add_argument("--trials", type=int, default=5, help="watchdog trials")
    p.add_argument("--watchdog", type=float, default=100.0, help="ms")
    p.add_argument("--system", default="dual_ur5_omni")
    p.add_argument("--base", default="fixed")
    p.add_argument("--json", action="store_true")
    p.add_argument("--faults", type=int, default=3, help="trials per injected fault (0: none)")
    p.add_argument("--latency", type=float, default=0.0, help="driver's state latency, ms")
    p.add_argument("--jitter", type=float, default=0.0, help="driver's state jitter, ms")
    args = p.parse_args()
    system = load_system(args.system, base=args.base)
    out = {
        "system": args.system,
        "base": args.base,
        "rate_hz": args.rate,
        "driver_rate_hz": args.driver_rate,
        "latency": latency_run(args, system),
        "watchdog": watchdog_trials(args, system),
    }
    if args.faults:
        out["faults"] = fault_trials(args, system)
    out["check_cost"] = check_cost(args)
    if args.json:
        print(json.dumps(out, indent=2))
        return
    lat, wd = out["latency"], out["watchdog"]
    rt, late = lat["round_trip_ms"], lat["tick_end_after_deadline_ms"]
    print(f"{args.system} ({args.base}), plant {args.rate:g} Hz, driver {args.driver_rate:g} Hz")
    print(f"{lat['ticks']} ticks in {lat['wall_s']:.3f} s")
    print(
        f"round trip (ms, n={rt['n']}): p50 {rt['p50']:.3f}  p99 {rt['p99']:.3f}  "
        f"max {rt['max']:.3f}"
    )
    print(
        f"tick end after deadline (ms): p50 {late['p50']:.3f}  p99 {late['p99']:.3f}  "
        f"max {late['max']:.3f}"
    )
    print(f"plant: {lat['plant']}")
    print(f"driver: {lat['driver']}")
    print(
        f"watchdog {wd['watchdog_ms']:g} ms, kill -> fault (ms) over {len(wd['kill_to_fault_ms'])}"
        f" trials: min {wd['min']:.1f}  median {wd['median']:.1f}  max {wd['max']:.1f}  "
        f"{wd['kill_to_fault_ms']}; reported silence {wd['reported_silence_ms']}"
    )
    cost = ", ".join(
        f"{b}: {c['state_us']:.1f} us a state, {c['tick_us']:.1f} us a tick"
        for b, c in out["check_cost"].items()
    )
    print(f"plausibility check, CPU: {cost}")
    if "faults" in out:
        print(f"injected fault -> stop sent, {args.faults} trials each (ms; plant ticks):")
        for kind, r in out["faults"].items():
            print(
                f"  {kind:<10} median {r['median_ms']:7.1f} ms  max {r['max_ms']:7.1f} ms  "
                f"median {r['median_ticks']:5.1f} ticks   {r['ms']} {r['ticks']} "
                f"{sorted(set(r['detected_as']))}, {r['faulted_before_injection']} redone"
            )


if __name__ == "__main__":
    main()
