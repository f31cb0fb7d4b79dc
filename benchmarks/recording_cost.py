"""What recording a session costs the control loop, how large a session is, and what a kill
loses.

A teleoperation loop on dual_ur5_omni at dt = 1 ms (the viewer's rate) with both pose targets
set every tick (a drag of both gizmos: the most calls a tick has), the kinematic plant:

- the recorder's own work per tick, in the control thread: ``tick()`` (copies into the
  chunk's arrays, and once a chunk hands them to the writer thread), the tape's bookkeeping
  of a ``step`` and of each taped command (``_call``: the arguments frozen), each timed alone;
  and a taped ``set_relative_target`` against the bare one;
- the writer thread's work per chunk (pack, write, fsync, rename), off the control thread;
- bytes per tick and per minute at 1 kHz; reading a session back (``load_session``);
- the per-chunk CRC32 (format version 2): the writer's packing of the first chunk into memory
  with and without the checksum (interleaved, medians), and verifying it on load;
- ``--kill-trials N``: N recordings at 100 Hz of wall time (1 s chunks), each killed with
  SIGKILL at a random moment between 1.5 and 4.5 s; the wall time between the last tick the
  loop finished and the last tick on disk (the loss), worst over the trials.

    python benchmarks/recording_cost.py [--ticks 5000] [--kill-trials 5]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

os.environ.setdefault("DUALARM_TICK_BUDGET", "none")

from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.preset import load_system
from dualarm_qp.sessions import format as session_format
from dualarm_qp.sessions.format import chunk_body, unpack
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.recorder import SessionRecorder
from dualarm_qp.teleop import options as teleop

DT = 1e-3


def _loop(directory: Path, ticks: int, pace: float | None = None, echo=None) -> dict:
    system = load_system("dual_ur5_omni")
    opts = teleop.TeleopOptions()
    q0 = system.neutral()
    meta = {
        "preset": "dual_ur5_omni",
        "dt": DT if pace is None else pace,
        "controller": opts.to_dict(),
        "plant": {"name": "kinematic", "options": {}},
        "q0": q0.tolist(),
        "source": "benchmarks/recording_cost.py",
    }
    rec = SessionRecorder(directory, meta)
    bare = teleop.build_controller(system, DT, opts)
    ctrl = rec.tape(teleop.build_controller(system, DT, opts))
    plant = KinematicPlant(system, q0)
    T23, T02 = system.relative_pose(q0), system.reference_pose(q0)
    tw = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02])
    pc = time.perf_counter
    samples: dict[str, list[float]] = {
        k: [] for k in ("tick", "stepped", "call", "taped", "bare", "handoff", "grow")
    }
    for k in range(ticks):
        q, vm, t = plant.read()
        off = pin.SE3(np.eye(3), np.array([0.0, 1e-5 * (k % 500), 0.0]))
        A, B = T23 * off, off * T02
        # The tape (forward, then record) and the same call on an untaped controller, in
        # turns first: the first call of a tick pays for the caches the plant's step cooled.
        if k % 2:
            a = pc()
            ctrl.set_relative_target(A, tw)
            b = pc()
            bare.set_relative_target(A, tw)
            c = pc()
            taped, untaped = b - a, c - b
        else:
            a = pc()
            bare.set_relative_target(A, tw)
            b = pc()
            ctrl.set_relative_target(A, tw)
            c = pc()
            taped, untaped = c - b, b - a
        rec._call("set_reference_target", (B, tw))  # the recording alone, as the tape does it
        d = pc()
        ctrl.controller.set_reference_target(B, tw)
        v = ctrl.controller.step(q)
        e = pc()
        rec._stepped(ctrl.controller, 0, None)  # the tape's bookkeeping of the step
        f = pc()
        plant.send(v)
        plant.advance(DT)
        g = pc()
        chunks, capacity, n = rec._chunks, rec._rows.t.shape[0], rec._rows.n
        rec.tick(t, q, v, vm)
        h = pc()
        if rec._chunks != chunks:
            samples["handoff"].append(h - g)  # a tick that handed a chunk to the writer
        elif n == capacity:
            samples["grow"].append(h - g)  # a tick that doubled the chunk's arrays
        samples["taped"].append(taped)
        samples["bare"].append(untaped)
        samples["call"].append(d - c)
        samples["stepped"].append(f - e)
        samples["tick"].append(h - g)
        if echo is not None:
            echo(f"{k} {time.time():.6f} {rec._chunks}")
        if pace is not None:
            time.sleep(pace)
    rec.close()
    out = {k: np.array(v) * 1e6 for k, v in samples.items()}
    out["write"] = np.array(rec.write_seconds) * 1e3  # ms per chunk, in the writer thread
    return out


def paced(seconds: float, record: bool) -> np.ndarray:
    """A 1 kHz loop paced to the wall clock (sleep to the next period), the two targets set
    every tick: each tick's work (commands, step, plant, recorder) in us. With ``record``, the
    writer thread runs beside it, as it would in the viewer's control process."""
    system = load_system("dual_ur5_omni")
    opts = teleop.TeleopOptions()
    q0 = system.neutral()
    ctrl = teleop.build_controller(system, DT, opts)
    tmp = tempfile.TemporaryDirectory()
    rec = None
    if record:
        meta = {"preset": "dual_ur5_omni", "dt": DT, "controller": opts.to_dict(), "q0": q0}
        rec = SessionRecorder(Path(tmp.name) / "s", meta)
        ctrl = rec.tape(ctrl)
    plant = KinematicPlant(system, q0)
    T23, T02 = system.relative_pose(q0), system.reference_pose(q0)
    tw = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02])
    work = []
    n = round(seconds / DT)
    nxt = time.perf_counter()
    for k in range(n):
        nxt += DT
        a = time.perf_counter()
        q, vm, t = plant.read()
        off = pin.SE3(np.eye(3), np.array([0.0, 1e-5 * (k % 500), 0.0]))
        ctrl.set_relative_target(T23 * off, tw)
        ctrl.set_reference_target(off * T02, tw)
        v = ctrl.step(q)
        plant.send(v)
        plant.advance(DT)
        if rec is not None:
            rec.tick(t, q, v, vm)
        work.append(time.perf_counter() - a)
        left = nxt - time.perf_counter()
        if left > 0:
            time.sleep(left)
    if rec is not None:
        rec.close()
    tmp.cleanup()
    return np.array(work) * 1e6


def cost(ticks: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "s"
        us = _loop(d, ticks)
        t0 = time.perf_counter()
        s = load_session(d)
        load_s = time.perf_counter() - t0
        first = sorted(d.glob("chunk-*.msgpack"))[0]
        data = first.read_bytes()
        chunk = unpack(chunk_body(first, data))
        crc = checksum_cost(first, data)
        per_tick = s.bytes / s.ticks
        med = {k: float(np.median(v)) for k, v in us.items() if v.size}
        return {
            "ticks": s.ticks,
            "chunks": s.chunks,
            "tick_us_median": med["tick"],
            "tick_us_p99": float(np.percentile(us["tick"], 99)),
            "tick_us_max": float(us["tick"].max()),
            "handoff_us_max": float(us["handoff"].max()) if us["handoff"].size else None,
            "grow_us_max": float(us["grow"].max()) if us["grow"].size else None,
            "stepped_us_median": med["stepped"],
            "call_record_us_median": med["call"],
            "taped_call_us_median": med["taped"],
            "bare_call_us_median": med["bare"],
            # A tick of the loop above: tick(), a step's bookkeeping, two recorded commands.
            "recorder_us_per_tick": med["tick"] + med["stepped"] + 2 * med["call"],
            "chunk_ticks": int(chunk["n"]),
            "chunk_bytes": len(data),
            "writer_chunk_ms": [float(x) for x in us["write"]],
            "bytes_per_tick": per_tick,
            "mb_per_minute_1khz": per_tick * 60_000 / 1e6,
            "load_us_per_tick": load_s / s.ticks * 1e6,
            **crc,
        }


class _Sink:
    """A file that keeps nothing: the writer's work without the disk's."""

    def write(self, b) -> None:
        pass


def checksum_cost(path: Path, data: bytes, reps: int = 100) -> dict:
    """The writer's in-memory work on the chunk at ``path`` with and without its CRC32 (the
    chunk re-read as the recorder holds it: arrays, log entries as packed payloads)."""
    import msgpack

    def keep_ext(code, b):  # the log's payloads stay packed, as in the recorder's memory
        if code == session_format.EXT_NDARRAY:
            return session_format._ext_hook(code, b)
        return msgpack.ExtType(code, b)

    chunk = msgpack.unpackb(
        chunk_body(path, data), ext_hook=keep_ext, raw=False, strict_map_key=False
    )
    packer = session_format.new_packer()
    plain, crc = [], []
    for _ in range(reps):  # interleaved, so load on the machine falls on both alike
        t0 = time.perf_counter()
        session_format._write_map(_Sink(), chunk, packer)
        plain.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        session_format.write_chunk(_Sink(), chunk, packer)
        crc.append(time.perf_counter() - t0)
    verify = []
    for _ in range(reps):
        t0 = time.perf_counter()
        chunk_body(path, data)
        verify.append(time.perf_counter() - t0)
    return {
        "chunk_pack_ms_median": float(np.median(plain)) * 1e3,
        "chunk_pack_crc_ms_median": float(np.median(crc)) * 1e3,
        "crc_verify_ms_median": float(np.median(verify)) * 1e3,
    }


def kill_trials(n: int, seed: int = 1) -> dict:
    rng = random.Random(seed)
    losses, ticks_lost = [], []
    for _ in range(n):
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp) / "s"
            proc = subprocess.Popen(
                [sys.executable, __file__, "--child", str(d)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            when = rng.uniform(1.5, 4.5)
            first_wall = None
            lines = []
            try:
                for line in proc.stdout:
                    lines.append(line)
                    wall = float(line.split()[1])
                    first_wall = first_wall or wall
                    if wall - first_wall >= when:
                        break
                proc.send_signal(signal.SIGKILL)
                rest, _ = proc.communicate(timeout=30)
            finally:
                if proc.poll() is None:
                    proc.kill()
            lines += rest.splitlines()
            k, wall, _ = lines[-1].split()
            s = load_session(d)
            losses.append(float(wall) - float(s.wall[-1]) if s.ticks else float("inf"))
            ticks_lost.append(int(k) + 1 - s.ticks)
    return {
        "trials": n,
        "loss_s_max": max(losses),
        "loss_s_median": float(np.median(losses)),
        "ticks_lost_max": max(ticks_lost),
        "losses_s": losses,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000, help="ticks of the timed loop")
    ap.add_argument("--kill-trials", type=int, default=5, help="killed recordings (0: none)")
    ap.add_argument(
        "--paced", type=float, default=8.0, help="seconds of the 1 kHz paced loops (0: none)"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:  # a kill trial's recorder: 100 Hz of wall time until killed

        def echo(line: str) -> None:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

        _loop(Path(a.child), 10**6, pace=0.01, echo=echo)
        return 0
    out = {"cost": cost(a.ticks)}
    if a.paced:
        runs = {False: [], True: []}
        for _ in range(2):  # interleaved: without, with, without, with
            for record in (False, True):
                runs[record].append(paced(a.paced / 2, record))
        out["paced"] = {}
        for record, parts in runs.items():
            w = np.concatenate(parts)
            out["paced"]["recorded" if record else "bare"] = {
                "ticks": int(w.size),
                "median_us": float(np.median(w)),
                "p99_us": float(np.percentile(w, 99)),
                "p999_us": float(np.percentile(w, 99.9)),
                "max_us": float(w.max()),
                "over_800us": int((w > 800).sum()),
            }
    if a.kill_trials:
        out["kill"] = kill_trials(a.kill_trials)
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    c, lines = out["cost"], []
    lines.append(f"recorder cost per tick, dual_ur5_omni at 1 kHz ({c['ticks']} ticks, medians):")
    lines.append(
        f"  tick(): {c['tick_us_median']:.2f} us (p99 {c['tick_us_p99']:.2f}, max "
        f"{c['tick_us_max']:.1f})"
    )
    if c["handoff_us_max"] is not None:
        lines.append(f"  a tick that hands a chunk to the writer: {c['handoff_us_max']:.1f} us")
    if c["grow_us_max"] is not None:  # a loop faster than real time outgrows the estimate
        lines.append(f"  a tick that doubles the chunk's arrays: {c['grow_us_max']:.1f} us")
    lines.append(f"  a step's bookkeeping: {c['stepped_us_median']:.2f} us")
    lines.append(f"  recording one command: {c['call_record_us_median']:.2f} us")
    lines.append(
        f"  taped vs bare set_relative_target: {c['taped_call_us_median']:.2f} vs "
        f"{c['bare_call_us_median']:.2f} us"
    )
    lines.append(f"  total, two commands a tick: {c['recorder_us_per_tick']:.2f} us")
    ms = ", ".join(f"{x:.1f}" for x in c["writer_chunk_ms"])
    lines.append(
        f"writer thread per chunk (the first: {c['chunk_ticks']} ticks, "
        f"{c['chunk_bytes'] / 1e6:.2f} MB): {ms} ms (pack, write, fsync, rename)"
    )
    lines.append(
        f"CRC32 per chunk: the writer's packing {c['chunk_pack_ms_median']:.2f} ms without, "
        f"{c['chunk_pack_crc_ms_median']:.2f} ms with (medians of 100, in memory); verifying "
        f"on load {c['crc_verify_ms_median']:.2f} ms"
    )
    lines.append(
        f"size: {c['bytes_per_tick']:.0f} bytes per tick, {c['mb_per_minute_1khz']:.1f} MB per "
        f"minute at 1 kHz; load_session {c['load_us_per_tick']:.2f} us per tick"
    )
    if "paced" in out:
        lines.append("a 1 kHz loop paced to the wall clock, each tick's work in us:")
        for name, p in out["paced"].items():
            lines.append(
                f"  {name:>8}: median {p['median_us']:.0f}, p99 {p['p99_us']:.0f}, p99.9 "
                f"{p['p999_us']:.0f}, max {p['max_us']:.0f}; {p['over_800us']} of {p['ticks']} "
                "over 0.8 ms"
            )
    if "kill" in out:
        k = out["kill"]
        lines.append(
            f"killed with SIGKILL ({k['trials']} trials, 1 s chunks, 100 Hz): lost at most "
            f"{k['loss_s_max']:.3f} s of wall time (median {k['loss_s_median']:.3f} s), at most "
            f"{k['ticks_lost_max']} ticks"
        )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
