"""The parts of an SRDF (MoveIt's semantic robot description) that the controller uses.

- ``<disable_collisions link1=".." link2=".."/>``: link pairs never checked for collision
  (adjacent links, or links that can never touch), as the vendor states them;
- ``<group_state name=".." group=".."><joint name=".." value=".."/></group_state>``: named
  poses, which a preset may take as its start pose (``q_neutral = "NAME"``).

Everything else (groups, end effectors, virtual joints) is ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from dualarm_qp.config_file import parse_xml
from dualarm_qp.errors import ConfigError


@dataclass
class Srdf:
    path: Path
    disabled: set[frozenset[str]] = field(default_factory=set)
    group_states: dict[str, dict[str, float]] = field(default_factory=dict)

    def state(self, name: str, key: str = "q_neutral") -> dict[str, float]:
        """The joint values of group state ``name`` (every group of that name, merged)."""
        if name not in self.group_states:
            raise ConfigError(
                self.path,
                key,
                f"unknown group_state '{name}'; the SRDF has {sorted(self.group_states)}",
            )
        return self.group_states[name]

    def allows(self, link1: str, link2: str) -> bool:
        """False if the SRDF disables collisions between the two links."""
        return frozenset((link1, link2)) not in self.disabled


def load_srdf(path: str | Path) -> Srdf:
    """Read an SRDF; a malformed file is a ConfigError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, None, "SRDF file not found")
    root = parse_xml(path, "SRDF").getroot()  # size and syntax: one ConfigError
    if root.tag != "robot":
        raise ConfigError(path, None, f"malformed SRDF: root element is <{root.tag}>, not <robot>")
    out = Srdf(path)
    for d in root.findall("disable_collisions"):
        a, b = d.get("link1"), d.get("link2")
        if not a or not b:
            raise ConfigError(path, "disable_collisions", "needs link1 and link2")
        out.disabled.add(frozenset((a, b)))
    for gs in root.findall("group_state"):
        name = gs.get("name")
        if not name:
            raise ConfigError(path, "group_state", "needs a name")
        values = out.group_states.setdefault(name, {})
        for j in gs.findall("joint"):
            jname, raw = j.get("name"), j.get("value")
            try:
                value = float(raw.split()[0])
            except (AttributeError, ValueError, IndexError):
                value = math.nan
            if not jname or not math.isfinite(value):
                why = f"joint {jname!r} needs a finite value, got {raw!r}"
                raise ConfigError(path, f"group_state {name}", why)
            values[jname] = value
    return out
