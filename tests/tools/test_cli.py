"""The console script's conventions: text printed as written, --version, python -m, help lines.

Nothing here times anything or binds a port.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import io
import logging
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from dualarm_qp.errors import DualArmError
from dualarm_qp.tools import bench_report, bench_runners, cli, paper, playback

TINY = """
name = "tiny"
description = "a line [2 cm] for [bench] users"
system = "dual_ur5_omni"
base = "fixed"
dt = 0.01
duration = 0.2

[relative]
[[relative.segments]]
type = "line"
start = 0.0
end = 0.2
to = [0.0, 0.02, 0.0]

[[variant]]
name = "[v1]"
"""


# -- rich prints text as it is written ----------------------------------------------------------
def _bench_result(pink_missing: str | None) -> dict:
    """The smallest result dict ``bench_report.print_tables`` reads, with brackets in every
    free-text field."""
    row = {
        "name": "ours [weighted] daqp",
        "failures": 0,
        "median_us": 50.0,
        "p99_us": 60.0,
        "max_us": 90.0,
        "step_median_us": 40.0,
        "speedup_vs_pink": None,
    }
    return {
        "nv": 18,
        "ticks": 8,
        "warmup": 2,
        "rounds": 2,
        "machine": {"processor": "cpu [v2]", "cpus": 2, "loadavg": [0.5, 0.25, 0.1]},
        "rows": [row],
        "pink_missing": pink_missing,
        "scaling": [],
        "agreement": {
            "pink_solver": "pink [daqp]",
            "ticks": 5,
            "agree": True,
            "max_velocity_difference": 1e-9,
            "tolerance_velocity": 1e-6,
            "max_error_difference": 1e-9,
            "tolerance_error": 1e-7,
            "max_configuration_difference": 1e-9,
            "pink_proxqp_vs_pink_daqp_max_velocity_difference": 1e-8,
            "ours": {
                "relative_position_m": 1e-3,
                "relative_rotation_rad": 1e-3,
                "reference_position_m": 1e-3,
                "reference_rotation_rad": 1e-3,
            },
        },
        "memory": None,
        "goals": {"speedup_ge_5x": {"value": 1.0, "ok": False, "row": "ours [weighted] daqp"}},
    }


def test_bench_without_pink_prints_the_extra_with_its_brackets(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pink", None)  # `import pink` now raises ImportError
    missing = bench_runners.pink_missing()
    assert missing is not None and "pip install 'dualarm-qp[bench]'" in missing
    bench_report.print_tables(_bench_result(missing))
    out = capsys.readouterr().out
    assert "pip install 'dualarm-qp[bench]'" in out
    # Every other free-text field keeps its brackets too.
    for text in ("ours [weighted] daqp", "cpu [v2]", "[0.5, 0.25, 0.1]", "pink [daqp]"):
        assert text in out, text
    assert "AGREE" in out and "not met" in out  # the coloured words are still printed


def test_scenario_run_prints_description_variant_and_path_with_brackets(tmp_path, capsys):
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    out = tmp_path / "[out]"
    assert cli.main(["run", str(scenario), "--out", str(out)]) == 0  # with the progress bar
    printed = capsys.readouterr()
    assert "a line [2 cm] for [bench] users" in printed.out  # the table's title
    assert "[v1]" in printed.out  # the variant's row
    assert f"wrote {out}/metrics.json" in printed.out
    assert "[v1]" in printed.err  # the progress bar's label
    assert (out / "metrics.json").is_file()


def test_progress_bar_label_keeps_brackets():
    buf = io.StringIO()
    con = Console(file=buf, width=100, markup=False, force_terminal=False)
    with playback.progress_bar(False, console=con) as update:
        update("paper_spin1 [with_psi]", 10, 10)
    assert "paper_spin1 [with_psi]" in buf.getvalue()


def test_paper_table_keeps_brackets(capsys):
    metrics = {
        "rows": [
            {
                "speed_rev_s": 1,
                "rms_mm_with_psi": 0.1,
                "max_mm_with_psi": 0.2,
                "paper_mm_with_psi": 0.2,
                "rms_mm_without_psi": 20.0,
                "max_mm_without_psi": 50.0,
                "paper_mm_without_psi": 3.3,
            }
        ],
        "mobile": [{"label": "eq. (13) [as printed]", "rms_mm": 16.7, "max_mm": 24.0}],
    }
    playback.plain_console().print(paper.table(metrics))
    assert "eq. (13) [as printed]" in capsys.readouterr().out


@pytest.mark.parametrize("module", [bench_report, paper, playback])
def test_no_rich_markup_left_in_the_printing_modules(module):
    """A sibling guard: these modules print through consoles with markup off, so a markup tag
    in their source would print literally; none is left."""
    import inspect
    import re

    src = inspect.getsource(module)
    assert not re.search(r"\[/?(bold|green|red|yellow|dim|italic)\]", src)
    assert "Console()" not in src and "Console(width=120)" not in src


# -- --version and python -m --------------------------------------------------------------------
def _run(argv: list[str], cwd) -> subprocess.CompletedProcess:
    # Not the repository root as cwd: `-m` puts the cwd first on sys.path, and the source tree's
    # dualarm_qp/ is not the installed package (web/ is mapped into it at install time).
    return subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=cwd)


def test_version_from_the_console_script_and_python_m(tmp_path):
    import dualarm_qp

    script = Path(sys.executable).with_name("dualarm-qp")
    assert script.is_file(), "the console script is installed next to the interpreter"
    want = f"dualarm-qp {dualarm_qp.__version__}"
    for argv in ([str(script), "--version"], [sys.executable, "-m", "dualarm_qp", "--version"]):
        done = _run(argv, tmp_path)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == want, argv
    # The package's version is the installed distribution's, not a second number.
    assert dualarm_qp.__version__ == importlib.metadata.version("dualarm-qp")


def test_python_m_runs_the_same_commands(tmp_path):
    done = _run([sys.executable, "-m", "dualarm_qp", "check", "--samples", "0"], tmp_path)
    assert done.returncode == 2
    assert "argument '--samples' must be an integer in [1, 100000], got '0'" in done.stderr
    done = _run([sys.executable, "-m", "dualarm_qp", "web", "--help"], tmp_path)
    assert done.returncode == 0 and "usage: dualarm-qp web" in done.stdout


# -- every option explained, with its default ----------------------------------------------------
def _parsers():
    """(name, parser) of every sub-command and of the viewer's helper scripts."""
    from dualarm_qp.web import measure, screenshot

    root = cli.build_parser()
    sub = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction))
    out = [("dualarm-qp", root)]
    out += [(f"dualarm-qp {name}", p) for name, p in sub.choices.items()]
    out += [("screenshot", screenshot.build_parser()), ("measure", measure.build_parser())]
    return out


@pytest.mark.parametrize("name,parser", _parsers(), ids=[n for n, _ in _parsers()])
def test_every_option_has_help_stating_its_default(name, parser, capsys):
    with pytest.raises(SystemExit) as done:
        parser.parse_args(["--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        label = action.option_strings[0] if action.option_strings else action.dest
        assert action.help, f"{name} {label}: no help line"
        line = " ".join(formatter._expand_help(action).split())
        assert line in text, f"{name} {label}: help not printed"
        flag = isinstance(action, (argparse._StoreTrueAction, argparse._VersionAction))
        if flag:
            continue
        if action.default is None:
            # None means "not given": the line must say what happens then.
            if action.option_strings:
                assert "default" in line, f"{name} {label}: says nothing about its default"
        else:
            assert f"default: {action.default}" in line, f"{name} {label}: default not stated"


# -- where the viewer listens ------------------------------------------------------------------
@pytest.mark.parametrize(
    "host,loopback",
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("", False),
        ("::", False),
        ("192.168.1.20", False),
        ("robot-pc", False),  # a name may resolve to anything
    ],
)
def test_exposure_warning_for_every_non_loopback_host(host, loopback):
    from dualarm_qp.web.app import exposure_warning

    warning = exposure_warning(host, 8080)
    if loopback:
        assert warning is None
    else:
        assert warning is not None and "\n" not in warning
        assert "anyone who can reach port 8080 and holds the token can move the robot" in warning


def test_web_app_off_loopback_needs_a_token_and_warns_only_once_bound(caplog, monkeypatch):
    from dualarm_qp.errors import DualArmError
    from dualarm_qp.web.app import WebApp

    monkeypatch.delenv("DUALARM_QP_TOKEN", raising=False)
    caplog.set_level(logging.WARNING, logger="dualarm_qp.web")
    WebApp(host="127.0.0.1", port=0, verbose=False)  # constructed only: nothing is bound
    with pytest.raises(DualArmError, match="'--host'.*--token"):
        WebApp(host="0.0.0.0", port=0, verbose=False)
    app = WebApp(host="0.0.0.0", port=0, verbose=False, token="t")
    # No warning yet: it is printed once the server is bound (in start()), so it never
    # announces a server that failed to start.
    assert not caplog.records
    assert app.server is None and app.proc is None  # still nothing started


def test_viewer_url_for_every_kind_of_host():
    from dualarm_qp.web.app import viewer_url

    assert viewer_url("127.0.0.1", 8080) == "http://127.0.0.1:8080"
    assert viewer_url("0.0.0.0", 8080) == "http://localhost:8080"
    assert viewer_url("::", 8080) == "http://localhost:8080"
    assert viewer_url("::1", 8080) == "http://[::1]:8080"
    assert viewer_url("[::1]", 8080) == "http://[::1]:8080"


def test_bad_port_and_host_are_clear_errors_before_anything_starts(capsys):
    from dualarm_qp.web.app import WebApp

    assert cli.main(["web", "--port", "70000"]) == 2
    assert (
        "argument '--port' must be an integer in [0, 65535], got '70000'" in capsys.readouterr().err
    )
    # 192.0.2.1 is TEST-NET-1: no machine has it, so it cannot be bound (viser would retry a
    # thousand ports and then wait for ever).
    app = WebApp(host="192.0.2.1", port=0, verbose=False, token="t")  # off loopback: a token
    with pytest.raises(DualArmError, match="argument '--host': cannot serve on '192.0.2.1'"):
        app.start()
    assert app.proc is None and app.server is None


def test_ctrl_c_as_the_url_is_printed_still_stops_the_viewer(monkeypatch):
    """A Ctrl-C that lands between printing the URL and waiting used to escape dualarm-qp web
    (exit 130), skipping the stop of the control process and the shared memory."""
    from dualarm_qp.web import app as web_app

    events = []

    class FakeApp:
        requested_port, port = 8080, 8080

        def __init__(self, **kwargs):
            pass

        def start(self):
            events.append("start")
            return "http://127.0.0.1:8080"

        def stop(self):
            events.append("stop")

    def print_then_interrupted(*args, **kwargs):
        events.append(" ".join(map(str, args)))
        if "open http" in events[-1]:
            raise KeyboardInterrupt

    monkeypatch.setattr(web_app, "WebApp", FakeApp)
    monkeypatch.setattr(web_app, "print", print_then_interrupted, raising=False)
    args = cli.build_parser().parse_args(["web"])
    try:
        code = web_app.main(args)
    except KeyboardInterrupt:  # uncaught, it would stop the whole test session
        pytest.fail("the Ctrl-C escaped dualarm-qp web")
    assert code == 0
    assert events[0] == "start" and events[-1] == "stop"
    assert "dualarm-qp web: stopping" in events


# -- tables that fit the terminal ---------------------------------------------------------------
def _held_box_like_result():
    """A result with every column of the widest summary (a physical plant, a held object)."""
    from types import SimpleNamespace

    metrics = dict(
        relative_position_rms_mm=0.412345,
        relative_position_max_mm=1.23456,
        relative_rotation_max_deg=0.0456,
        reference_position_rms_mm=6.789,
        limit_violations=0,
        task_unmet_ticks=12,
        solve_time_median_ms=0.0712,
        solve_time_p99_ms=0.2345,
        torque_saturations=3,
        internal_force_rms_n=3.54321,
        internal_torque_rms_nm=0.98765,
    )
    runs = {
        name: SimpleNamespace(metrics=dict(metrics, limit_violations=k))
        for k, name in enumerate(("with Psi (JR, eq. 2)", "without Psi (JR0)"))
    }
    scenario = SimpleNamespace(
        name="held_box", description="A box held by both hands", plant="mujoco", held_object=1
    )
    return SimpleNamespace(scenario=scenario, runs=runs)


@pytest.mark.parametrize("width", [60, 80, 100, 200])
def test_run_summary_never_cuts_a_cell(width):
    result = _held_box_like_result()
    buf = io.StringIO()
    console = Console(file=buf, width=width, markup=False)
    console.print(playback.summary_table(result, width=width))
    text = buf.getvalue()
    assert "…" not in text, text
    assert max(len(line) for line in text.splitlines()) <= width, text
    words = set(text.replace("│", " ").replace("┃", " ").split())
    for name in result.runs:  # a header may wrap at its spaces, but no word of it is cut
        assert set(name.split()) <= words, (width, name, text)
    for value in ("0.412", "1.23", "6.79", "3.54", "0.988", "0.071", "0.234", "12"):
        assert value in words, (width, value, text)


def test_the_cli_base_choices_are_the_robot_base_types():
    # cli keeps its own copy (importing dualarm_qp.robot would load pinocchio for --help).
    from dualarm_qp.robot import BASE_TYPES

    assert cli.BASE_CHOICES == BASE_TYPES
