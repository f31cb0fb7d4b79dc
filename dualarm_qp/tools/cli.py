"""``dualarm-qp``: one console script, one sub-command per job.

Each sub-command's module is imported only when that sub-command runs, so ``dualarm-qp check``
never loads the viewer. A bad input file is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from dualarm_qp import __version__
from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.registry import PLANTS


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help line ends with its default, unless the line already says it.

    Flags (``store_true``) and options whose default is None (help says what None means) are
    left as written; a test checks that every option of every sub-command has a help line and
    that the line states the default.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # Identity, not ==: a default of 0 (== False) is a value worth stating.
        if (
            not action.option_strings
            or "default" in text
            or any(action.default is x for x in (None, False, argparse.SUPPRESS))
        ):
            return text
        return f"{text} (default: %(default)s)"


class FlagError(Exception):
    """A numeric flag out of its range or not a number. Not a ValueError, so argparse lets it
    through (its own message would not say the range): `main` prints it on one line
    and exits with code 2, as for every other bad input."""


def number(
    flag: str, lo: float, hi: float, kind: type = float, lo_open: bool = False, unit: str = ""
):
    """An argparse ``type`` for ``flag``: a ``kind`` (float or int) in [lo, hi] (``(lo, hi]`` with
    ``lo_open``), else a [`FlagError`][dualarm_qp.tools.cli.FlagError] naming the flag and the
    range."""
    what = "a number" if kind is float else "an integer"
    fmt = (lambda x: f"{x:g}") if kind is float else (lambda x: f"{int(x)}")
    span = f"{'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}]" + (f" {unit}" if unit else "")

    def parse(text: str):
        try:
            x = kind(text)
        except (TypeError, ValueError):  # also int() of more than 4300 digits
            x = None
        # NaN and inf fail the comparison too.
        if x is None or not lo <= x <= hi or (lo_open and x == lo):
            shown = text if len(text) <= 40 else text[:40] + "..."
            raise FlagError(f"argument '{flag}' must be {what} in {span}, got {shown!r}")
        return x

    parse.__name__ = kind.__name__
    return parse


def _port(flag: str):
    return number(flag, 0, 65535, int)  # 0: any free port


def _rate(flag: str = "--rate"):
    return number(flag, 1, 10000, unit="Hz")  # the control loops' rates


def _duration(flag: str = "--duration"):
    return number(flag, 0, 1e7, lo_open=True, unit="s")  # ~116 days; nothing is kept per s


def _check(args: argparse.Namespace) -> int:
    from dualarm_qp.tools.verify import jacobian_report

    if args.samples < 1:
        raise DualArmError(f"argument '--samples' must be >= 1, got {args.samples}")
    rows = jacobian_report(samples=args.samples, seed=args.seed)
    print(
        f"Worst |J - J_finite_difference| over {args.samples} random configurations per row "
        "(central differences, h = 1e-6)"
    )
    head = (
        f"{'preset':<16} {'base':<11} {'nv':>3} {'exact':>10} {'paper (13)':>11} "
        f"{'no_wrench':>10} {'reference':>10}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['preset']:<16} {r['base']:<11} {r['nv']:>3} {r['exact']:>10.1e} "
            f"{r['paper']:>11.1e} {r['no_wrench']:>10.1e} {r['reference']:>10.1e}"
        )
    worst = max(r["exact"] for r in rows)
    print(f"\nexact form: worst {worst:.1e} ({'PASS' if worst < 1e-6 else 'FAIL'} at 1e-6)")
    return 0 if worst < 1e-6 else 1


def _presets(args: argparse.Namespace) -> int:
    from dualarm_qp.tools.catalog import presets_text

    print(presets_text())
    return 0


def _scenarios(args: argparse.Namespace) -> int:
    from dualarm_qp.tools.catalog import scenarios_text

    print(scenarios_text())
    return 0


# The base types (dualarm_qp.robot.BASE_TYPES; not imported here: it loads pinocchio).
BASE_CHOICES = ("fixed", "omni", "diff_drive")


def _robot_arguments(p: argparse.ArgumentParser) -> None:
    """``--system PRESET`` and ``--base TYPE``, as each command that loads the robots takes them."""
    p.add_argument("--system", default="dual_ur5_omni", metavar="PRESET", help=_system_help())
    p.add_argument(
        "--base",
        default=None,
        choices=BASE_CHOICES,
        help="base type for both robots (default: the preset's own)",
    )


def _system_help() -> str:
    from dualarm_qp.tools.catalog import preset_names

    return (
        f"robot preset: a shipped name ({', '.join(preset_names())}; dualarm-qp presets "
        "describes them) or a preset TOML path"
    )


def plant_options(items: list[str]) -> dict:
    """``["servo_hz=40", "joint_limits=false"]`` -> ``{"servo_hz": 40, ...}`` (TOML values)."""
    from dualarm_qp.config_file import TOMLDecodeError, toml_value

    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise DualArmError(f"argument --plant-option: expected KEY=VALUE, got {item!r}")
        try:
            options[key.strip()] = toml_value(
                value.strip(), f"argument --plant-option {key.strip()}"
            )
        except TOMLDecodeError:
            raise DualArmError(
                f"argument --plant-option {key.strip()}: {value!r} is not a TOML value "
                '(strings need quotes: host="10.0.0.2")'
            ) from None
    return options


def _plant_arguments(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--plant",
        choices=PLANTS,
        default=None,
        help="where the commands go: the kinematic integrator, MuJoCo physics (the sim extra) "
        f"or a robot's driver over the network (default: {default})",
    )
    p.add_argument(
        "--plant-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a plant option, VALUE in TOML syntax (servo_hz=40, joint_limits=false, "
        'host="10.0.0.2"); repeat for several',
    )


def _teleop_arguments(add) -> None:
    """``teleop`` (the headless loop fed by the input stream) and ``device keyboard|spacemouse``
    (the adapters, each its own process sending to the stream)."""
    from dualarm_qp.transport.protocol import TOKEN_ENV

    # 5562: teleop.messages.DEFAULT_INPUT_PORT (not imported here: it loads pinocchio)
    port, token = 5562, f"the shared secret (default: ${TOKEN_ENV}, else none: loopback only)"
    p = add("teleop", "teleoperate headless: devices over the input stream, the QP, a plant")
    _robot_arguments(p)
    p.add_argument("--rate", type=_rate(), default=1000.0, help="control rate in Hz, 1 to 10000")
    p.add_argument(
        "--duration", type=_duration(), default=None, help="s, then stop (default: until Ctrl-C)"
    )
    _plant_arguments(p, "kinematic")
    p.add_argument(
        "--input-host",
        default="127.0.0.1",
        help="address the input stream binds; any other than loopback needs a token, and then "
        "anyone who can reach the port and holds the token can move the robot",
    )
    p.add_argument(
        "--input-port",
        type=_port("--input-port"),
        default=port,
        help="input stream port (0: a free one)",
    )
    p.add_argument("--token", default=None, help=token)
    p.add_argument(
        "--stale",
        type=float,
        default=0.2,
        help="s without input before a target's goal holds, 0.005 to 5",
    )
    p.add_argument(
        "--max-age",
        type=float,
        default=1.0,
        help="s: inputs stamped further than this from this machine's clock are dropped (a "
        "replayed capture); 0.01 to 60; keep the devices' clocks synchronised (NTP) within it",
    )
    p.add_argument(
        "--keyboard", action="store_true", help="also drive it from this terminal's keyboard"
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="record the session into DIR (default: no recording)",
    )
    p.set_defaults(module="dualarm_qp.tools.teleop")

    p = add("device", "run a device adapter that sends to a teleop input stream")
    sub = p.add_subparsers(dest="device_kind", required=True, metavar="{keyboard,spacemouse}")
    kinds = {
        "keyboard": "keyboard teleoperation in this terminal (h: help)",
        "spacemouse": "a 3Dconnexion SpaceMouse over HID (the spacemouse extra)",
    }
    for kind, text in kinds.items():
        d = sub.add_parser(kind, help=text, description=text, formatter_class=HelpFormatter)
        d.add_argument("--host", default="127.0.0.1", help="the teleop process's address")
        d.add_argument(
            "--port",
            type=number("--port", 1, 65535, int),
            default=port,
            help="its input stream port",
        )
        d.add_argument("--token", default=None, help=token)
        d.add_argument("--device", default=kind, help="this device's id in status lines")
        d.add_argument(
            "--targets",
            default="relative,reference",
            help="targets to switch between: relative, reference, base_a, base_b",
        )
        d.add_argument(
            "--rate", type=number("--rate", 1, 1000), default=50.0, help="messages per second"
        )
        d.add_argument(
            "--duration", type=_duration(), default=None, help="s, then stop (default: until quit)"
        )
        fast = kind == "spacemouse"
        d.add_argument(
            "--lin-speed",
            type=number("--lin-speed", 0, 10, lo_open=True, unit="m/s"),
            default=0.1 if fast else 0.05,
            help="m/s " + ("at full deflection" if fast else "of a pressed key"),
        )
        d.add_argument(
            "--ang-speed",
            type=number("--ang-speed", 0, 50, lo_open=True, unit="rad/s"),
            default=0.5 if fast else 0.3,
            help="rad/s " + ("at full deflection" if fast else "of a pressed key"),
        )
        if kind == "keyboard":
            d.add_argument(
                "--pulse",
                type=number("--pulse", 0, 10, lo_open=True),
                default=0.15,
                help="s a key press moves",
            )
        else:
            d.add_argument(
                "--deadband",
                type=number("--deadband", 0, 0.99),
                default=0.1,
                help="fraction of full scale cut at zero",
            )
            d.add_argument(
                "--full-scale",
                type=number("--full-scale", 1, 1e6),
                default=350.0,
                help="counts of full scale",
            )
            d.add_argument(
                "--axis-map",
                default="x,-y,-z,rx,-ry,-rz",
                help="device axis per twist axis x,y,z,rx,ry,rz (signed)",
            )
            d.add_argument(
                "--clutch",
                choices=("toggle", "hold"),
                default="toggle",
                help="left button: each press toggles, or engaged while held",
            )
            d.add_argument(
                "--gripper-button",
                type=number("--gripper-button", 0, 32, int),
                default=0,
                help="button 2-32 whose press toggles the target's gripper (0: none; 2 gives up "
                "target switching)",
            )
            d.add_argument(
                "--path", default=None, help="HID device path (default: the first SpaceMouse)"
            )
            d.add_argument("--list", action="store_true", help="list the HID devices and exit")
        d.set_defaults(module=f"dualarm_qp.teleop.devices.{kind}")


def _skip_corrupt_argument(p) -> None:
    p.add_argument(
        "--skip-corrupt",
        action="store_true",
        help="a chunk that fails its checksum: load the chunks before it and skip it and the "
        "later ones, saying so (default: stop with an error naming it)",
    )


def _replay_parser(add) -> None:
    """``dualarm-qp replay`` (dualarm_qp.sessions.replay)."""
    p = add("replay", "re-run a recorded session against a plant, base or controller options")
    p.add_argument("session", help="a session directory (recorded with --record)")
    _plant_arguments(p, "the recorded plant; kinematic for a session recorded on the network")
    p.add_argument(
        "--base",
        default=None,
        choices=BASE_CHOICES,
        help="base type for both robots (default: the recorded one); q and v are matched by name",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a controller option over the recorded ones (hierarchy=strict, rel_gain=10; "
        "TeleopOptions keys); repeat for several",
    )
    p.add_argument(
        "--plot",
        default=None,
        metavar="OUT.png",
        help="write a figure of the recorded and replayed session (default: none)",
    )
    p.add_argument(
        "--json", default=None, metavar="OUT", help="write the comparison as JSON (default: none)"
    )
    p.add_argument(
        "--tolerance",
        type=number("--tolerance", 0, 1e9),
        default=None,
        help="exit 1 if max |v_replay - v_recorded| exceeds this (default: no check)",
    )
    _skip_corrupt_argument(p)
    p.set_defaults(module="dualarm_qp.tools.replay")


def _export_parser(add) -> None:
    """``dualarm-qp export`` (dualarm_qp.tools.export)."""
    p = add("export", "turn a recorded session into a scenario file or an MCAP file (Foxglove)")
    p.add_argument("session", help="a session directory (recorded with --record)")
    p.add_argument(
        "--scenario",
        default=None,
        metavar="OUT.toml",
        help="write the tracked targets as a scenario (waypoints), for dualarm-qp run "
        "(default: none)",
    )
    p.add_argument(
        "--mcap", default=None, metavar="OUT.mcap", help="write an MCAP file (default: none)"
    )
    p.add_argument(
        "--rate",
        type=number("--rate", 0, 10000, unit="Hz"),
        default=100.0,
        help="MCAP: per-tick channels at this rate in Hz, 0 for every tick",
    )
    p.add_argument(
        "--tolerance",
        type=number("--tolerance", 0, 1, lo_open=True),
        default=1e-4,
        help="scenario: the most the waypoints may leave the recorded targets, in m and rad",
    )
    _skip_corrupt_argument(p)
    p.set_defaults(module="dualarm_qp.tools.export")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dualarm-qp",
        description="Dual-arm mobile teleoperation through the relative Jacobian and a QP.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def add(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=help, formatter_class=HelpFormatter)

    p = add("web", "start the browser teleoperation viewer")
    _robot_arguments(p)
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to serve on; a loopback address keeps the viewer to this machine, any "
        "other (0.0.0.0: every interface) needs --token, and then anyone who can reach the "
        "port and holds the token can move the robot",
    )
    p.add_argument(
        "--port",
        type=_port("--port"),
        default=8080,
        help="port to serve on (0: any free port); if it is busy the next free one is used "
        "and the printed URL says which",
    )
    p.add_argument("--rate", type=_rate(), default=1000.0, help="control rate in Hz, 1 to 10000")
    p.add_argument(
        "--priority",
        choices=("realtime", "high", "normal"),
        default="realtime",
        help="control-process scheduling: SCHED_FIFO if permitted (else nice -10), nice -10, "
        "or unchanged",
    )
    _plant_arguments(p, "kinematic")
    p.add_argument(
        "--input-host",
        default="127.0.0.1",
        help="address of the device input stream (docs/devices.md); off loopback it needs --token",
    )
    p.add_argument(
        "--input-port",
        type=_port("--input-port"),
        default=5562,
        help="port of the device input stream (0: any)",
    )
    p.add_argument("--no-input", action="store_true", help="no device input stream")
    p.add_argument(
        "--token",
        default=None,
        help="the shared secret of the viewer and the input stream (default: "
        "$DUALARM_QP_TOKEN, else none: loopback only); with one, only a browser that opens "
        "the printed URL (it carries the token) can move the robot",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="record a session from the start into DIR/session-<time> (the Record button "
        "records there too; default: none, the button records into runs/sessions)",
    )
    p.set_defaults(module="dualarm_qp.web.app")

    p = add("run", "play a scenario file")
    p.add_argument(
        "scenario",
        help="path to a scenario TOML, or a shipped scenario's name (dualarm-qp scenarios)",
    )
    p.add_argument("--out", default=None, help="output folder (default: runs/<name>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--variant",
        action="append",
        default=None,
        metavar="NAME",
        help="play only this variant (repeat for several; default: all of them)",
    )
    p.add_argument(
        "--seed",
        type=number("--seed", 0, 2**32 - 1, int),
        default=None,
        help="move each [[box]]'s start by up to +-2 cm and +-15 deg, from this seed "
        "(default: where the file puts them)",
    )
    _plant_arguments(p, "the scenario's plant key, else kinematic")
    p.set_defaults(module="dualarm_qp.tools.playback")

    p = add("paper", "reproduce the paper's Fig. 3")
    p.add_argument("--out", default=None, help="output folder (default: runs/paper-<time>)")
    p.add_argument("--mobile", action="store_true", help="also run the mobile-base variant")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--dt",
        type=number("--dt", 1e-4, 1.0, unit="s"),
        default=None,
        help="control period in s (default: the scenarios' own, 0.001)",
    )
    p.add_argument(
        "--duration",
        type=number("--duration", 1, 3600, lo_open=True, unit="s"),
        default=None,
        help="run length in s, > 1 (default: the scenarios' own, 10)",
    )
    p.set_defaults(module="dualarm_qp.tools.paper")

    p = add("bench", "benchmark the tick against pink")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables")
    p.add_argument(
        "--ticks", type=number("--ticks", 1, 1e7, int), default=3000, help="timed ticks per row"
    )
    p.add_argument(
        "--warmup",
        type=number("--warmup", 0, 1e7, int),
        default=300,
        help="untimed ticks per row first",
    )
    p.add_argument(
        "--rounds",
        type=number("--rounds", 1, 1000, int),
        default=10,
        help="interleaved rounds over the rows",
    )
    p.add_argument("--no-scaling", action="store_true", help="skip the scaling table")
    p.add_argument("--memory", action="store_true", help="also measure memory growth (tracemalloc)")
    p.add_argument(
        "--memory-ticks",
        type=number("--memory-ticks", 1, 1e8, int),
        default=100_000,
        help="ticks for --memory",
    )
    p.add_argument(
        "--circle-ticks", type=int, default=4000,
        help="ticks of the circle-tracking rows (A's end-effector error; 0: skip them)",
    )  # fmt: skip
    p.add_argument(
        "--worst",
        action="store_true",
        help="instead: the worst case on adversarial starts (interpenetrating arms, targets "
        "through the other arm, singular poses, joints outside their limits), every base, "
        "hierarchy and solver",
    )
    p.add_argument(
        "--worst-ticks",
        type=number("--worst-ticks", 1, 1e6, int),
        default=400,
        help="ticks per --worst episode",
    )
    p.set_defaults(module="dualarm_qp.tools.bench")

    p = add("check", "print finite-difference errors of every Jacobian form")
    p.add_argument(
        "--samples",
        type=number("--samples", 1, 100000, int),
        default=20,
        help="random configurations per preset and base type",
    )
    p.add_argument(
        "--seed",
        type=number("--seed", 0, 2**32 - 1, int),
        default=0,
        help="seed of the random configurations",
    )
    p.set_defaults(func=_check)
    add("presets", "list the shipped robot presets, and the extra each needs").set_defaults(
        func=_presets
    )
    add("scenarios", "list the shipped scenarios, and the preset each plays on").set_defaults(
        func=_scenarios
    )
    _replay_parser(add)
    _teleop_arguments(add)
    _export_parser(add)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser().parse_args(argv)
    except FlagError as exc:
        command = next((a for a in argv if not a.startswith("-")), "")
        print(f"dualarm-qp {command}: error: {exc}", file=sys.stderr)
        return 2
    try:
        if getattr(args, "func", None) is not None:
            return args.func(args)
        return int(importlib.import_module(args.module).main(args) or 0)
    except DualArmError as exc:
        print(f"dualarm-qp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
