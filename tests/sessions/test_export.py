"""The export command (dualarm_qp.tools.export, ``dualarm-qp export``): what it writes
plays with ``dualarm-qp run``; its errors are one line each."""

from __future__ import annotations

import json

import pytest

from dualarm_qp.sessions.export_mcap import export_mcap
from dualarm_qp.sessions.export_scenario import export_scenario
from dualarm_qp.tools import cli

import session_script


@pytest.fixture(scope="module")
def omni(tmp_path_factory):
    d = tmp_path_factory.mktemp("omni") / "session"
    session_script.record(d, sim_clock=True)
    return d


def test_cli_run_plays_the_exported_scenario(omni, tmp_path, capsys):
    path = tmp_path / "demo.toml"
    assert cli.main(["export", str(omni), "--scenario", str(path)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {path}" in printed and "largest target deviation" in printed
    assert cli.main(["run", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["runs"]["default"]["ticks"] == 300


def test_export_errors(omni, tmp_path, capsys):
    assert cli.main(["export", str(omni)]) == 2
    assert "nothing to write" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "none"), "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert "none: no such session directory" in capsys.readouterr().err
    with pytest.raises(ValueError, match="'tolerance' must be > 0"):
        export_scenario(omni, tmp_path / "x.toml", tolerance=0)
    with pytest.raises(ValueError, match="'--rate' must be >= 0"):
        export_mcap(omni, tmp_path / "x.mcap", rate=-1)
