"""``dualarm-qp teleop``: the headless teleoperation loop
([`TeleopLoop`][dualarm_qp.teleop.loop.TeleopLoop]) from the command line (the options:
``dualarm-qp teleop --help``): the flags checked and named, the input stream bound (a warning
once it is bound off loopback), the keyboard on this terminal with ``--keyboard``, and the
summary printed at the end.
"""

from __future__ import annotations

import json
import math
import sys

from dualarm_qp.errors import BindError, DualArmError
from dualarm_qp.teleop.input_server import DEFAULT_MAX_AGE, MAX_AGE_RANGE
from dualarm_qp.teleop.loop import TeleopLoop
from dualarm_qp.teleop.messages import STALE_FLAG_RANGE, check_range
from dualarm_qp.tools.cli import plant_options
from dualarm_qp.transport import protocol as proto


def remote_warning(host: str, port: int) -> str | None:
    """The one-line warning for an input stream bound off loopback (None on loopback)."""
    if proto.is_loopback(host):
        return None
    return (
        f"warning: the input stream listens on {host}:{port}, not loopback: anyone who can reach "
        f"that port and holds the token can move the robot"
    )


def _local_address(host: str) -> str:
    """An address this machine's own clients reach a server bound at ``host`` on."""
    return "127.0.0.1" if host.strip("[]") in ("*", "0.0.0.0", "::", "") else host


def main(args) -> int:
    """``dualarm-qp teleop`` (the options: ``dualarm-qp teleop --help``)."""
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise DualArmError(f"argument '--duration' must be a positive number of s: {args.duration}")
    check_range(args.stale, "argument '--stale'", STALE_FLAG_RANGE)
    max_age = getattr(args, "max_age", DEFAULT_MAX_AGE)
    if max_age is not None:
        check_range(max_age, "argument '--max-age'", MAX_AGE_RANGE)
    token = proto.resolve_token(args.token, "argument '--token'")
    proto.require_token_off_loopback(args.input_host, token, "argument '--input-host'", "--token")
    keyboard = None
    if args.keyboard and not sys.stdin.isatty():
        raise DualArmError("argument '--keyboard': stdin is not a terminal")
    try:
        loop = TeleopLoop(
            system=args.system,
            base=args.base,
            rate=args.rate,
            plant=args.plant or "kinematic",
            plant_options=plant_options(args.plant_option),
            input_host=args.input_host,
            input_port=args.input_port,
            token=args.token,
            stale=args.stale,
            max_age=max_age,
            record_dir=args.record,
        )
    except BindError as exc:
        # Named by the flags the user typed, not by the library's argument.
        raise DualArmError(
            str(exc).replace("argument 'port'", "arguments '--input-host' and '--input-port'", 1)
        ) from None
    # Said once the stream is bound: before, a warning for an address this machine does not
    # have only preceded the error.
    warning = remote_warning(args.input_host, loop.server.port)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    print(
        f"teleop: {loop.system.name} (bases {', '.join(loop.system.base_types)}) at "
        f"{loop.rate:g} Hz, plant {loop.plant.describe()}; input on {loop.endpoint} "
        f"(targets: {', '.join(loop.targets)}); Ctrl-C stops",
        flush=True,
    )
    if loop.recorder is not None and hasattr(loop.recorder, "directory"):
        print(f"teleop: recording into {loop.recorder.directory}", flush=True)
    try:
        if args.keyboard:
            from dualarm_qp.teleop.devices.keyboard import start_in_thread

            keyboard = start_in_thread(
                host=_local_address(args.input_host),
                port=loop.server.port,
                token=args.token,
                targets=loop.targets,
                on_quit=loop.stop,
            )
        summary = loop.run(args.duration)
    finally:
        loop.close()
        if keyboard is not None:
            keyboard.stop()
    print("summary: " + json.dumps(summary), flush=True)
    rec = summary.get("recording") or {}
    if rec.get("error"):
        print(
            f"teleop: the recording stopped early ({rec['error']}); the "
            f"{rec['chunks_written']} chunks written ({rec['ticks_written']} ticks) load",
            file=sys.stderr,
            flush=True,
        )
        return 1
    if loop.recorder is not None and hasattr(loop.recorder, "directory"):
        print(f"teleop: session recorded in {loop.recorder.directory}", flush=True)
    return 0
