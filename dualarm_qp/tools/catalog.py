"""What ships: the presets and scenarios ``dualarm-qp presets`` and ``dualarm-qp scenarios`` list.

Reads only the files' headers (``description``, ``extra``, ``system``), so listing never loads
a robot model; a scenario file that does not parse is listed as unreadable rather than hidden.
"""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path
from typing import Any

from dualarm_qp.resources import robots_dir, scenarios_dir

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def _header(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as exc:
        return {"description": f"(unreadable: {type(exc).__name__})"}


def shipped_presets() -> list[dict[str, Any]]:
    """One dict per shipped preset (see
    [`dualarm_qp.preset.preset_info`][dualarm_qp.preset.preset_info])."""
    from dualarm_qp.preset import preset_info

    return preset_info()


def preset_names() -> list[str]:
    """The shipped presets' names, from the file names alone (cheap: for ``--help`` texts)."""
    return sorted(p.stem for p in robots_dir().glob("*.toml"))


def shipped_scenarios() -> list[dict[str, Any]]:
    """One dict per shipped scenario: ``name``, ``description`` and the preset it plays on
    (``system``)."""
    out = []
    for path in sorted(scenarios_dir().glob("*.toml")):
        cfg = _header(path)
        out.append(
            {
                "name": path.stem,
                "description": str(cfg.get("description", "")),
                "system": str(cfg.get("system", "dual_ur5_omni")),
            }
        )
    return out


def table(rows: list[tuple[str, str, str]], heads: tuple[str, str, str], width: int = 0) -> str:
    """Rows of (name, tag, text) laid out to ``width`` columns (default: the terminal's, at
    least 60): names and tags in full, the text wrapped under its own column, never cut."""
    width = width or max(60, shutil.get_terminal_size((80, 24)).columns)
    w0 = max(len(heads[0]), *(len(r[0]) for r in rows)) if rows else len(heads[0])
    w1 = max(len(heads[1]), *(len(r[1]) for r in rows)) if rows else len(heads[1])
    indent = w0 + w1 + 4
    lines = [f"{heads[0]:<{w0}}  {heads[1]:<{w1}}  {heads[2]}"]
    for name, tag, text in rows:
        wrapped = textwrap.wrap(text, max(20, width - indent)) or [""]
        lines.append(f"{name:<{w0}}  {tag:<{w1}}  {wrapped[0]}")
        lines += [" " * indent + more for more in wrapped[1:]]
    return "\n".join(lines)


def presets_text(width: int = 0) -> str:
    """The ``dualarm-qp presets`` listing."""
    rows = []
    for p in shipped_presets():
        if p["extra"] is None:
            tag = "built in"
        else:
            tag = f"[{p['extra']}]" + ("" if p["available"] else " not installed")
        rows.append((p["name"], tag, p["description"]))
    foot = (
        "Use one with --system NAME (web, teleop), or give a preset TOML path "
        "(docs/robots.md: bring your own robot)."
    )
    return table(rows, ("preset", "needs", "description"), width) + "\n\n" + _fill(foot, width)


def scenarios_text(width: int = 0) -> str:
    """The ``dualarm-qp scenarios`` listing."""
    rows = [(s["name"], s["system"], s["description"]) for s in shipped_scenarios()]
    foot = "Play one with: dualarm-qp run NAME (or a scenario TOML path)."
    return table(rows, ("scenario", "preset", "description"), width) + "\n\n" + _fill(foot, width)


def _fill(text: str, width: int) -> str:
    return textwrap.fill(text, width or max(60, shutil.get_terminal_size((80, 24)).columns))
