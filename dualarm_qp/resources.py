"""Where the shipped robots/ and scenarios/ folders are, installed or in a source checkout."""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _find(name: str) -> Path:
    # Installed wheel: dualarm_qp/<name>. Source checkout or editable install: <repo>/<name>.
    for candidate in (_PKG / name, _PKG.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"cannot find the shipped '{name}' folder next to {_PKG}")


def robots_dir() -> Path:
    return _find("robots")


def scenarios_dir() -> Path:
    return _find("scenarios")
