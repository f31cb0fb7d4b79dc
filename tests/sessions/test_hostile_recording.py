"""Hostile inputs to the recording surface (issue 23, items 6-10): what the recorder is given
cannot raise into the control loop or grow without bound, a full disk is said at once and the
summary still prints, a bit flipped anywhere in a session is caught naming the file, and the
exports stay bounded and name the field they refuse.

The live-loop cases run ``dualarm-qp teleop --record`` as a real process fed by a separate
sender process over loopback (both bounded in time); the rest drive the recorder directly.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import queue
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.preset import load_system
from dualarm_qp.sessions import recorder
from dualarm_qp.sessions.export_mcap import MAX_JSON_DEPTH, export_mcap
from dualarm_qp.sessions.export_scenario import export_scenario
from dualarm_qp.sessions.format import (
    MAX_RECORD_BYTES,
    TICK_ARRAYS,
    TRAILER_SIZE,
    Unrecorded,
    frame_chunk,
    meta_checksum,
    pack,
    tick_shape,
)
from dualarm_qp.sessions.reader import load_session
from dualarm_qp.sessions.recorder import SessionRecorder
from dualarm_qp.sessions.replay import replay
from dualarm_qp.teleop import options as teleop
from dualarm_qp.transport import protocol as proto

import session_script

ROOT = Path(__file__).resolve().parents[2]
DT = session_script.DT
BOUND = 120.0  # s: the most any process here may run (a bound on the test, not a check)

# A device process: honest twists to the relative target at 100 Hz for SECONDS, each one
# carrying an extra field: "deep" (an array nested 1023 levels: msgpack's packer refuses
# more than 511), "pad" (200 strings of 4000 bytes: 800 kB a message) or none ("plain").
SENDER = textwrap.dedent(
    f"""
    import os, sys, threading, time
    threading.Timer({BOUND!r}, lambda: os._exit(3)).start()
    import msgpack
    from dualarm_qp.teleop.input_client import InputClient
    port, mode, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    c = InputClient(port=port, device="hostile")
    pack = c._tx._packb
    MARK = "@@extra@@"

    def packb(msg):
        if mode == "deep":
            msg["extra"] = MARK
            return pack(msg).replace(pack(MARK), b"\\x91" * 1023 + b"\\xc0")
        if mode == "pad":
            msg["pad"] = ["x" * 4000] * 200
        return pack(msg)

    c._tx._packb = packb
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        c.twist("relative", [0.02, 0, 0, 0, 0, 0.1])
        n += 1
        time.sleep(0.01)
    time.sleep(0.3)
    c.close()
    print("sent", n, flush=True)
    os._exit(0)
    """
)


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.pop(proto.TOKEN_ENV, None)
    return env


@contextlib.contextmanager
def _process(cmd: list[str]):
    """``cmd`` running, its stdout and stderr lines as they come, each with its arrival time;
    killed at the end whatever happens."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT
    )
    out: queue.Queue = queue.Queue()
    err: list[tuple[float, str]] = []
    threading.Thread(target=lambda: [out.put(x) for x in proc.stdout], daemon=True).start()
    threading.Thread(
        target=lambda: [err.append((time.monotonic(), x)) for x in proc.stderr], daemon=True
    ).start()
    killer = threading.Timer(BOUND, proc.kill)
    killer.start()
    try:
        yield proc, out, err
    finally:
        killer.cancel()
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def _teleop(*args: str) -> list[str]:
    return [sys.executable, "-m", "dualarm_qp", "teleop", "--input-port", "0", *args]


def _port(lines: queue.Queue) -> int:
    first = lines.get(timeout=BOUND)
    assert first.startswith("teleop: "), first
    return int(first.split("input on ")[1].split()[0].rsplit(":", 1)[1])


def _drain(lines: queue.Queue) -> list[str]:
    out = []
    with contextlib.suppress(queue.Empty):
        while True:
            out.append(lines.get(timeout=5))
    return out


def _summary(lines: list[str]) -> dict:
    text = next(x for x in lines if x.startswith("summary: "))
    return json.loads(text[len("summary: ") :])


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _run_with_sender(tmp_path: Path, mode: str, seconds: float = 2.5, rss: list | None = None):
    """``teleop --record`` with a sender of ``mode`` for ``seconds`` s; the loop is stopped
    (SIGINT, as Ctrl-C) 0.5 s after the sender is done (a sender starting under load may take
    seconds to import). (exit code, stdout lines, stderr text, summary, the session, sent).
    ``rss``: gets the teleop process's RSS (kB) before the sender and after it."""
    d = tmp_path / "session"
    with _process(_teleop("--base", "fixed", "--record", str(d))) as (proc, out, err):
        port = _port(out)
        if rss is not None:
            rss.append(_rss_kb(proc.pid))
        sender = subprocess.run(
            [sys.executable, "-c", SENDER, str(port), mode, str(seconds)],
            capture_output=True,
            text=True,
            env=_env(),
            cwd=ROOT,
            timeout=BOUND,
        )
        time.sleep(0.5)
        if rss is not None:
            rss.append(_rss_kb(proc.pid))
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=BOUND)
        lines = _drain(out)
    assert sender.returncode == 0, sender.stderr
    sent = int(sender.stdout.split()[1])
    return rc, lines, "".join(x for _, x in err), _summary(lines), d, sent


# -- item 6: what the recorder cannot encode never reaches the loop ------------------------------
def test_a_deeply_nested_input_field_does_not_kill_teleop_record(tmp_path):
    """Every input carries a field nested 1023 levels, the most the stream decodes (main's
    recorder nested it once more, past msgpack's 1024, and died in the loop's thread): the
    loop runs, prints its summary, exits 0, and the session holds every accepted input, the
    field whole (the recorder packs the map itself, no deeper than it came) or as a marker
    (or absent, if the stream strips unknown fields)."""
    rc, _lines, err, summary, d, sent = _run_with_sender(tmp_path, "deep")
    assert rc == 0, err[-3000:]
    assert "Traceback" not in err and len(err) < 2000, err[-3000:]
    assert summary["ticks"] > 0 and summary["recording"]["state"] == "closed"
    s = load_session(d)
    assert s.closed and s.ticks == summary["ticks"]  # every tick the loop ran is recorded
    accepted = summary["inputs"]["accepted"]
    assert len(s.inputs) == accepted
    assert s.cut.get("unencodable", 0) == summary["recording"]["cut"]["unencodable"]
    for i in s.inputs:
        assert i.msg["target"] == "relative" and len(i.msg["twist"]) == 6  # the known fields
        x = i.msg.get("extra")
        if isinstance(x, Unrecorded):  # cut: a marker, and the cut said
            assert "unencodable" in x.repr and i.cut.startswith("unencodable")
        elif x is not None:  # whole, to the last level
            depth = 0
            while isinstance(x, list):
                x, depth = x[0], depth + 1
            assert depth == 1023 and i.cut is None
    if accepted:
        assert summary["moved"]["B_tool_m"] > 0  # the inputs were applied, not only recorded
    assert sent > 100


def test_any_value_an_input_or_event_carries_is_recorded_or_cut_never_raised(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta["controller"] = teleop.TeleopOptions().to_dict()
    meta["q0"] = system.neutral()
    lines = []
    rec = SessionRecorder(tmp_path / "s", meta, report=lines.append)
    ctrl = rec.tape(teleop.build_controller(system, DT, teleop.TeleopOptions()))
    deep: list = []
    for _ in range(2000):
        deep = [deep]
    hostile = [
        {"target": "relative", "extra": deep},  # deeper than msgpack packs
        {"target": "relative", "extra": 10**30},  # an int over 64 bits: its repr
        {"target": "relative", "extra": object()},  # no encoding: its repr
        {"target": "relative", "extra": "x" * (4 * MAX_RECORD_BYTES)},  # oversized
        {str(k): k for k in range(20000)},  # many fields: over the cap, 64 keep theirs
    ]
    q = system.neutral()
    for msg in hostile:
        rec.input(msg, received=0.0)
        rec.event("notice", detail=msg.get("extra"))
        v = ctrl.step(q)
        rec.tick(0.0, q, v)
    assert rec.state == "recording" and lines == []  # nothing stopped the recording
    # Inputs: 1 unencodable, 2 oversized; events: 1 and 1 (the last event has no extra).
    assert rec.cut["unencodable"] == 2 and rec.cut["oversized"] == 3
    rec.close()
    s = load_session(tmp_path / "s")
    assert s.ticks == 5 and len(s.inputs) == 5 and len(s.events) == 5
    assert [i.cut is not None for i in s.inputs] == [True, False, False, True, True]
    assert s.inputs[1].msg["extra"] == Unrecorded(repr(10**30))
    assert s.inputs[0].msg["target"] == "relative"
    assert "unencodable" in s.inputs[0].msg["extra"].repr
    assert "bytes" in s.inputs[3].msg["extra"].repr
    assert len(s.inputs[4].msg) == 65 and "more fields" in s.inputs[4].msg["..."].repr
    for f in (tmp_path / "s").glob("chunk-*"):
        assert f.stat().st_size < 2 * MAX_RECORD_BYTES + 20000  # each record within its cap
    assert any("bounds cut" in n for n in s.notes)


def test_an_error_inside_the_recorder_stops_recording_not_the_loop(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta["controller"] = teleop.TeleopOptions().to_dict()
    meta["q0"] = system.neutral()
    lines = []
    clock = [0.0]
    rec = SessionRecorder(
        tmp_path / "s", meta, chunk_seconds=0.05, clock=lambda: clock[0], report=lines.append
    )
    ctrl = rec.tape(teleop.build_controller(system, DT, teleop.TeleopOptions()))
    q = system.neutral()
    for k in range(20):
        v = ctrl.step(q)
        clock[0] = (k + 1) * DT
        rec.tick(k * DT, q if k != 12 else q[:3], v)  # tick 12: a q of the wrong length
    assert rec.state == "stopped" and "recording tick 12" in rec.error
    assert len(lines) == 1 and lines[0].startswith("recording stopped: recording tick 12")
    with pytest.raises(DualArmError, match="session recording failed: recording tick 12"):
        rec.close()
    s = load_session(tmp_path / "s")  # what was written before reads back, and says why
    assert s.ticks == 10 and any("stopped early: recording tick 12" in n for n in s.notes)


# -- item 7: bounded per record and per chunk -----------------------------------------------------
def test_padded_inputs_into_teleop_record_stay_within_the_bounds(tmp_path):
    """800 kB inputs at up to 100 Hz for 5 s (main: 1.32 GB and 1.66 GB of RSS in 5 s): the
    loop runs, the session stays within the per-record cap (each padded field cut to a
    marker, counted), and the teleop process's memory does not grow with what was offered."""
    rss: list[int] = []
    rc, _lines, err, summary, d, sent = _run_with_sender(tmp_path, "pad", 5.0, rss)
    assert rc == 0, err[-3000:]
    s = load_session(d)
    assert s.closed and s.ticks == summary["ticks"]
    assert len(s.inputs) == summary["inputs"]["accepted"]
    padded = [i for i in s.inputs if "pad" in i.msg]
    for i in padded:
        assert isinstance(i.msg["pad"], Unrecorded) and i.cut.startswith("8")  # its size
    assert s.cut.get("oversized", 0) == len(padded) == summary["recording"]["cut"]["oversized"]
    # The documented bound: ticks as recorded plus at most a cap per input.
    per_tick = s.bytes / max(s.ticks, 1)
    assert s.bytes < s.ticks * 2000 + len(s.inputs) * (MAX_RECORD_BYTES + 512), per_tick
    assert s.bytes < 20e6 and sent > 100
    grown_mb = (rss[1] - rss[0]) / 1024
    offered_mb = sent * 0.8
    print(
        f"padded: {sent} sent ({offered_mb:.0f} MB), {len(s.inputs)} recorded, session "
        f"{s.bytes / 1e6:.1f} MB, RSS {rss[0] / 1024:.0f} -> {rss[1] / 1024:.0f} MB"
    )
    assert grown_mb < 100, (rss, offered_mb)


def test_a_chunk_takes_at_most_its_budget_and_counts_the_rest(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta["controller"] = teleop.TeleopOptions().to_dict()
    meta["q0"] = system.neutral()
    rec = SessionRecorder(tmp_path / "s", meta, max_chunk_bytes=100_000, chunk_seconds=10)
    ctrl = rec.tape(teleop.build_controller(system, DT, teleop.TeleopOptions()))
    q = system.neutral()
    msg = {"target": "relative", "blob": "y" * 30_000}  # under the record cap, 4 to a chunk
    for _ in range(10):
        rec.input(msg, received=0.0)
    rec.tick(0.0, q, ctrl.step(q))
    ctrl.hold(True)  # a call is kept whatever the budget: a replay needs it
    rec.tick(0.0, q, ctrl.step(q))
    assert rec.cut["chunk_full"] == 7 and rec.cut_bytes > 7 * 30_000
    rec.close()
    s = load_session(tmp_path / "s")
    assert len(s.inputs) == 3 and [c.name for c in s.calls] == ["hold"]
    assert s.cut == {"chunk_full": 7} and s.meta["cut"]["chunk_full"] == 7


# -- item 9: a full disk -------------------------------------------------------------------------
def _unshare_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
         "mount -t tmpfs -o size=64k tmpfs /mnt && test -w /mnt"],
        capture_output=True,
        timeout=30,
    )  # fmt: skip
    return probe.returncode == 0


def test_a_full_disk_stops_recording_at_once_and_the_summary_prints(tmp_path):
    """``teleop --record`` onto a real 1 MiB tmpfs (its own mount namespace: nothing else sees
    it) at 1 kHz (~0.5 MB of ticks a second of loop): when the disk fills the loop says so at
    once (one stderr line, then every status line), goes on until stopped (SIGTERM, three
    status lines later), prints its summary and exits 1; what was written loads and replays."""
    if not _unshare_tmpfs():
        pytest.skip("no unprivileged mount namespace here (unshare): see the injected test")
    fs = tmp_path / "fs"
    fs.mkdir()
    keep, pidfile = tmp_path / "kept", tmp_path / "pid"
    teleop_cmd = " ".join(_teleop("--base", "fixed", "--record", f"{fs}/s"))
    script = (
        f"mount -t tmpfs -o size=1m tmpfs {fs} || exit 9; {teleop_cmd} & echo $! > {pidfile}; "
        f"wait $!; rc=$?; cp -r {fs}/s {keep}; exit $rc"
    )
    cmd = ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script]
    with _process(cmd) as (proc, out, err):
        lines: list[str] = []
        end = time.monotonic() + BOUND
        while time.monotonic() < end and not any("recording stopped" in x for _, x in err):
            with contextlib.suppress(queue.Empty):
                lines.append(out.get(timeout=0.2))
        failed_at = len(lines)
        while (
            time.monotonic() < end and sum(x.startswith("teleop ") for x in lines[failed_at:]) < 3
        ):
            with contextlib.suppress(queue.Empty):
                lines.append(out.get(timeout=0.2))
        os.kill(int(pidfile.read_text()), signal.SIGTERM)  # the teleop process this test started
        rc = proc.wait(timeout=BOUND)
        lines += _drain(out)
    err_text = "".join(x for _, x in err)
    assert rc == 1, err_text[-3000:]
    summary = _summary(lines)  # the summary printed despite the failure
    rec = summary["recording"]
    assert rec["state"] == "stopped" and "No space left on device" in rec["error"]
    assert summary["ticks"] > rec["ticks_written"] > 0  # the loop went on after the failure
    stops = [x for _, x in err if x.startswith("recording stopped: cannot write")]
    assert len(stops) == 1 and "No space left on device" in stops[0]
    assert "Traceback" not in err_text
    # Every status line after it says so (the first may have been printed before it: the two
    # pipes are read apart).
    after = [x for x in lines[failed_at:] if x.startswith("teleop ")]
    assert len(after) >= 3 and all("rec STOPPED" in x for x in after[-2:]), after
    assert "the recording stopped early" in err_text
    s = load_session(keep)
    assert s.ticks == rec["ticks_written"] and s.chunks == rec["chunks_written"]
    assert any("stopped early" in n for n in s.notes)
    assert not list(keep.glob(".*.tmp"))  # the partial chunk's space was given back
    r = replay(s)
    assert r.ticks == s.ticks and r.max_dv == 0.0


def test_an_injected_enospc_is_said_at_once_and_the_loop_summary_keeps_it(tmp_path, monkeypatch):
    """The same through the in-process loop, the writer's OSError(ENOSPC) injected from the
    third chunk on: reported once from the writer thread while the loop runs; run() returns
    its summary (no raise) with the recording's error and what is on disk."""
    from dualarm_qp.teleop.loop import TeleopLoop

    real = recorder.write_atomic
    calls = []

    def full_disk(path, data, fsync):
        if path.name.startswith("chunk-"):
            calls.append(path.name)
            if len(calls) >= 3:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, data, fsync)

    monkeypatch.setattr(recorder, "write_atomic", full_disk)
    reported: list[tuple[float, str]] = []
    loop = TeleopLoop(system="dual_ur5_omni", base="fixed", input_port=0, record_dir=tmp_path / "s")
    loop.recorder._report = lambda line: reported.append((time.monotonic(), line))
    loop.recorder.chunk_seconds = 0.25
    status: list[str] = []
    loop.status_out = status.append
    summary = loop.run(2.5)
    assert len(reported) == 1 and "No space left on device" in reported[0][1]
    assert "chunk-000002.msgpack" in reported[0][1]
    rec = summary["recording"]
    assert rec["state"] == "stopped" and rec["chunks_written"] == 2
    assert summary["ticks"] > rec["ticks_written"] > 0
    assert any("rec STOPPED" in x for x in status)
    s = load_session(tmp_path / "s")
    assert s.ticks == rec["ticks_written"] and any("stopped early" in n for n in s.notes)


# -- item 8: checksums ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    d = tmp_path_factory.mktemp("scripted") / "session"
    session_script.record(d, sim_clock=True, chunk_seconds=0.5)
    return d


def _flip(path: Path, bit: int) -> None:
    data = bytearray(path.read_bytes())
    data[bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(data))


def test_a_bit_flipped_anywhere_in_any_chunk_is_caught_by_name(scripted, tmp_path):
    """Every chunk of the scripted session (the first: tapes and options; middle ones: inputs,
    calls, a hold and a fault's stops; the last: the rebuild), 40 random bits each, one at a
    time (seeded): 100% raise a ConfigError naming that chunk, replay and export included."""
    rng = random.Random(23)
    d = tmp_path / "s"
    shutil.copytree(scripted, d)
    chunks = sorted(d.glob("chunk-*.msgpack"))
    assert len(chunks) == 6
    tried = caught = 0
    for f in chunks:
        good = f.read_bytes()
        bits = rng.sample(range(8 * len(good)), 40)
        bits += [8 * (len(good) - TRAILER_SIZE) + rng.randrange(8 * TRAILER_SIZE)]  # trailer
        for bit in bits:
            _flip(f, bit)
            tried += 1
            with pytest.raises(ConfigError) as exc:
                load_session(d)
            caught += f.name in str(exc.value) and "corrupt chunk" in str(exc.value)
            f.write_bytes(good)
    assert caught == tried == 6 * 41
    load_session(d)  # and the restored session loads


def test_the_cli_names_the_corrupt_chunk_and_can_skip_it(scripted, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(scripted, d)
    f = d / "chunk-000003.msgpack"
    _flip(f, 8 * 500 + 3)
    for cmd in (["export", str(d), "--mcap", str(tmp_path / "o.mcap")], ["replay", str(d)]):
        p = subprocess.run(
            [sys.executable, "-m", "dualarm_qp", *cmd],
            capture_output=True,
            text=True,
            env=_env(),
            cwd=ROOT,
            timeout=BOUND,
        )
        assert p.returncode == 2 and "chunk-000003.msgpack: corrupt chunk: CRC32" in p.stderr
        assert "Traceback" not in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "dualarm_qp", "replay", str(d), "--skip-corrupt"],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=ROOT,
        timeout=BOUND,
    )
    assert p.returncode == 0, p.stderr
    assert "chunk-000003.msgpack is corrupt, skipped with the 2 chunks after it" in p.stdout
    assert "150 ticks" in p.stdout


def test_a_bit_flip_in_session_json_is_caught_or_changes_nothing(scripted, tmp_path):
    """session.json is JSON (for people): a flip is either caught (bad JSON, a bad field, the
    checksum) naming the file, or left the content the same (whitespace)."""
    rng = random.Random(9)
    d = tmp_path / "s"
    shutil.copytree(scripted, d)
    f = d / "session.json"
    good = f.read_bytes()
    meta = load_session(d).meta
    caught = same = 0
    for bit in rng.sample(range(8 * len(good)), 200):
        _flip(f, bit)
        try:
            m = load_session(d).meta
        except ConfigError as exc:
            assert "session.json" in str(exc)
            caught += 1
        else:
            assert m == meta
            same += 1
        f.write_bytes(good)
    assert caught + same == 200 and caught >= 150


def test_a_session_json_nested_without_end_is_one_error_naming_it(tmp_path):
    d = tmp_path / "deep"
    d.mkdir()
    (d / "session.json").write_text('{"format": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ConfigError, match=r"deep/session\.json: not valid JSON: nested deeper"):
        load_session(d)


def test_a_version_1_session_still_loads_and_says_it_is_unverified(scripted, tmp_path):
    d = tmp_path / "v1"
    shutil.copytree(scripted, d)
    for f in d.glob("chunk-*.msgpack"):
        f.write_bytes(f.read_bytes()[:-TRAILER_SIZE])
    meta = json.loads((d / "session.json").read_text())
    meta["version"] = 1
    del meta["checksum"]
    (d / "session.json").write_text(json.dumps(meta))
    s = load_session(d)
    assert s.ticks == 300 and "format version 1: no checksums" in " ".join(s.notes)
    assert replay(s).max_dv == 0.0


# -- item 10: bounded exports, and the field named ------------------------------------------------
def test_mcap_export_of_a_deeply_nested_input_is_bounded(tmp_path):
    system = load_system("dual_ur5_omni", base="fixed")
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta["controller"] = teleop.TeleopOptions().to_dict()
    meta["q0"] = system.neutral()
    rec = SessionRecorder(tmp_path / "s", meta)
    ctrl = rec.tape(teleop.build_controller(system, DT, teleop.TeleopOptions()))
    deep: list = [1.0]
    for _ in range(500):  # packs (msgpack's limit is 511), so it is recorded whole
        deep = [deep]
    rec.input({"target": "relative", "extra": deep}, received=0.0)
    rec.event("notice", nested={"a": deep})
    q = system.neutral()
    for k in range(3):
        rec.tick(k * DT, q, ctrl.step(q))
    rec.close()
    s = load_session(tmp_path / "s")
    assert s.inputs[0].cut is None  # whole in the session
    out = export_mcap(s, tmp_path / "o.mcap", rate=0)
    assert out.counts["/inputs"] == 1
    from mcap.reader import make_reader

    with open(tmp_path / "o.mcap", "rb") as fh:
        msgs = {
            ch.topic: json.loads(m.data)
            for _, ch, m in make_reader(fh).iter_messages(topics=["/inputs", "/events/notice"])
        }
    x = msgs["/inputs"]["msg"]["extra"]
    depth = 0
    while isinstance(x, list):
        x, depth = x[0], depth + 1
    assert x == f"<cut: nested deeper than {MAX_JSON_DEPTH} levels>" and depth < MAX_JSON_DEPTH
    assert "cut" in json.dumps(msgs["/events/notice"])


def test_a_q0_of_the_wrong_length_is_one_clear_error_for_export_and_replay(scripted, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(scripted, d)
    meta = json.loads((d / "session.json").read_text())
    meta["q0"] = meta["q0"][:-2]
    meta["checksum"] = meta_checksum(meta)  # a valid file: the field is what is wrong
    (d / "session.json").write_text(json.dumps(meta))
    want = r"session\.json: key 'q0': has \d+ entries, but the session records \d+ positions"
    with pytest.raises(ConfigError, match=want):
        export_scenario(d, tmp_path / "x.toml")
    with pytest.raises(ConfigError, match=want):
        replay(d)
    # Without the names (a session cut before its controller was taped), export checks q0
    # against the preset.
    del meta["position_names"], meta["velocity_names"]
    meta["checksum"] = meta_checksum(meta)
    (d / "session.json").write_text(json.dumps(meta))
    chunks = sorted(d.glob("chunk-*"))
    for f in chunks:
        f.unlink()
    _one_tick_chunks(d, len(meta["q0"]))
    with pytest.raises(ConfigError, match=r"session\.json: key 'q0': has \d+ entries, the preset"):
        export_scenario(d, tmp_path / "x.toml")
    assert not (tmp_path / "x.toml").exists()


def _one_tick_chunks(d: Path, nq: int) -> None:
    """Two ticks of zeros in one valid chunk, for a session of ``nq`` positions and no v."""
    codes = ("status", "kind")
    ticks = {
        name: np.zeros((2, *tick_shape(name, nq, 0)), np.uint8 if name in codes else float)
        for name in TICK_ARRAYS
    }
    chunk = {"chunk": 0, "first_tick": 0, "n": 2, "status_names": ["ok"], "ticks": ticks, "log": []}
    body = pack(chunk)
    (d / "chunk-000000.msgpack").write_bytes(frame_chunk(body))
    meta = json.loads((d / "session.json").read_text())
    meta.update(ticks=2, chunks=1)
    meta["checksum"] = meta_checksum(meta)
    (d / "session.json").write_text(json.dumps(meta))


def test_the_viewer_says_when_its_recording_stopped(tmp_path):
    """The viewer's Record path (web/operator_io.SessionLink): a recorder that stopped on a
    failure shows as stopped in the panel, not as recording, and Record then closes it with
    the reason."""
    import types

    from dualarm_qp.web.operator_io import SessionLink

    system = load_system("dual_ur5_omni", base="fixed")
    meta = {"preset": "dual_ur5_omni", "base": "fixed", "dt": DT}
    meta["controller"] = teleop.TeleopOptions().to_dict()
    meta["q0"] = system.neutral()
    link = SessionLink(tmp_path)
    link.recorder = SessionRecorder(tmp_path / "s", meta, report=lambda line: None)
    link.path = tmp_path / "s"
    loop = types.SimpleNamespace(sim_time=1.0)
    assert link.panel_text(loop).startswith("**⏺ Recording**")
    link.recorder._fail("cannot write chunk-000004.msgpack: OSError: No space left on device")
    text = link.panel_text(loop)
    assert text.startswith("**⏹ Recording stopped**") and "No space left on device" in text
    said = link.stop()
    assert "failed to close" in said and "No space left on device" in said
    assert not link.active
