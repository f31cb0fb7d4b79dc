"""The panel's settings as the control process applies them: ranges, validation, and their
fields in the command block.

Both processes use this module: the viewer writes the settings into the command block
(`write_settings`), the control loop reads them back (`settings_from_commands`) and
validates them again, so nothing the viewer writes can crash the loop: a value outside
`RANGES` is clamped and logged, one that is not a finite number is ignored and the previous
value kept, a choice index out of range likewise. `teleop_options` is the library's
[`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] of a `Settings` (the controller the loop
builds, and what a recorded session stores).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace

from dualarm_qp.teleop.options import TeleopOptions
from dualarm_qp.web.shared_state import BASE_CHOICES, FORMS, HIERARCHIES, SOLVERS

# name: (lowest, highest, default). Values outside are clamped (and logged); NaN is rejected.
RANGES: dict[str, tuple[float, float, float]] = {
    "rel_gain": (0.5, 200.0, 20.0),  # 1/s
    "ref_gain": (0.1, 100.0, 10.0),  # 1/s
    "max_lin_speed": (0.01, 3.0, 0.5),  # m/s, the targets' speed cap
    "max_ang_speed": (0.05, 10.0, 2.0),  # rad/s
    "velocity_scale": (0.05, 1.0, 1.0),  # fraction of every velocity limit
    # s without a sign of life from the browser dragging a gizmo before its input counts as
    # lost. Not "without an update": a pointer held still sends none. The viewer pings that
    # browser ~10 times a second, so below ~0.2 s even a live one would read as lost.
    "stale_timeout": (0.2, 10.0, 1.0),
}
SPIN_RANGE = (-5.0, 5.0)  # rev/s on A's joint six


@dataclass
class Settings(TeleopOptions):
    """The GUI settings the control process applies (validated): the teleoperation
    controller's options, the base type and the lost-input hold."""

    base: str = "preset"
    stale_timeout: float = 1.0

    def structural(self) -> tuple:
        """What needs a new controller (or a new system, for the base) when it changes."""
        return (*super().structural(), self.base)


def teleop_options(s: Settings) -> TeleopOptions:
    """The library's [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] from the panel's
    settings."""
    names = {f.name for f in dataclasses.fields(TeleopOptions)}
    return TeleopOptions(**{k: v for k, v in dataclasses.asdict(s).items() if k in names})


def clamp_setting(name: str, value: float, problems: list[str]) -> float | None:
    """``value`` clamped into RANGES[name]; None (and a problem) when it is not a number."""
    lo, hi, _ = RANGES[name]
    try:
        x = float(value)
    except (TypeError, ValueError):
        problems.append(f"{name}: not a number ({value!r}), ignored")
        return None
    if not math.isfinite(x):
        problems.append(f"{name}: {x} is not finite, ignored")
        return None
    if x < lo or x > hi:
        problems.append(f"{name}: {x:g} outside [{lo:g}, {hi:g}], clamped")
        x = min(max(x, lo), hi)
    return x


def _choice(name, options, index, previous, problems):
    i = int(index)
    if 0 <= i < len(options):
        return options[i]
    problems.append(f"{name}: index {i} is not one of {len(options)} options, ignored")
    return previous


def settings_from_commands(f, previous: Settings) -> tuple[Settings, list[str]]:
    """Read and validate the settings in command fields ``f``; keep ``previous`` for bad ones."""
    problems: list[str] = []
    new = replace(previous)
    new.hierarchy = _choice("hierarchy", HIERARCHIES, f.hierarchy, previous.hierarchy, problems)
    new.form = _choice("form", FORMS, f.form, previous.form, problems)
    new.solver = _choice("solver", SOLVERS, f.solver, previous.solver, problems)
    new.base = _choice("base", BASE_CHOICES, f.base, previous.base, problems)
    new.acceleration_limit = bool(f.acceleration_limit)
    new.collision = bool(f.collision)
    for name in RANGES:
        x = clamp_setting(name, getattr(f, name)[()], problems)
        if x is not None:
            setattr(new, name, x)
    return new, problems


def write_settings(f, s: Settings) -> None:
    """Write ``s`` into command fields ``f`` (the viewer's side)."""
    f.hierarchy[()] = HIERARCHIES.index(s.hierarchy)
    f.form[()] = FORMS.index(s.form)
    f.solver[()] = SOLVERS.index(s.solver)
    f.base[()] = BASE_CHOICES.index(s.base)
    f.acceleration_limit[()] = int(s.acceleration_limit)
    f.collision[()] = int(s.collision)
    for name in RANGES:
        getattr(f, name)[()] = getattr(s, name)
