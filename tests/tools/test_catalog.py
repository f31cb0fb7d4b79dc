"""``dualarm-qp presets`` and ``dualarm-qp scenarios``: every shipped file listed, its text never
cut, and the help of ``--system`` naming every shipped preset."""

from __future__ import annotations

import os
import subprocess
import sys

from dualarm_qp.errors import ConfigError
from dualarm_qp.preset import resolve_preset
from dualarm_qp.resources import robots_dir, scenarios_dir
from dualarm_qp.tools import catalog, cli
from dualarm_qp.tools.scenario_file import resolve_scenario


def _words(text: str) -> list[str]:
    return text.split()


def test_presets_lists_every_shipped_preset_in_full_at_80_columns():
    text = catalog.presets_text(width=80)
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80, max(lines, key=len)
    joined = " ".join(_words(text))
    for path in robots_dir().glob("*.toml"):
        assert f"\n{path.stem} " in "\n" + text, path.stem
    for p in catalog.shipped_presets():
        # The description survives wrapping word for word: nothing is cut with an ellipsis.
        assert " ".join(_words(p["description"])) in joined, p["name"]
        assert ("built in" if p["extra"] is None else f"[{p['extra']}]") in joined


def test_scenarios_lists_every_shipped_scenario_with_its_preset():
    text = catalog.scenarios_text(width=80)
    assert max(len(line) for line in text.splitlines()) <= 80
    joined = " ".join(_words(text))
    names = sorted(p.stem for p in scenarios_dir().glob("*.toml"))
    assert [s["name"] for s in catalog.shipped_scenarios()] == names
    for s in catalog.shipped_scenarios():
        assert f"{s['name']} {s['system']} " in joined
        assert " ".join(_words(s["description"])) in joined


def test_the_commands_print_the_listings():
    for command, name in (("presets", "dual_ur5_omni"), ("scenarios", "handover_omni")):
        out = subprocess.run(
            [sys.executable, "-m", "dualarm_qp", command],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "COLUMNS": "80"},
        )
        assert out.returncode == 0, out.stderr
        assert name in out.stdout and not out.stderr


def test_system_help_names_every_shipped_preset(capsys):
    for command in ("web", "teleop"):
        try:
            cli.main([command, "--help"])
        except SystemExit:
            pass
        text = " ".join(capsys.readouterr().out.split())
        for name in catalog.preset_names():
            assert name in text, (command, name)


def test_unknown_names_are_named_as_typed_not_by_the_shipped_folder():
    for resolve, kind in ((resolve_preset, "preset"), (resolve_scenario, "scenario")):
        try:
            resolve("no_such_thing")
        except ConfigError as exc:
            text = str(exc)
        else:  # pragma: no cover - the assertion below reports it
            text = ""
        assert text.startswith(f"{kind} 'no_such_thing': unknown {kind}"), text
        # The message lists the shipped names, never a site-packages or checkout path.
        assert str(robots_dir()) not in text and str(scenarios_dir()) not in text
        assert "/" not in text, text
