"""The panel's settings (dualarm_qp.web.settings): what the viewer writes into the command block
is what the control loop reads back, and a bad value is clamped or ignored with a problem that
names the setting, never applied as sent. In-process, on a private copy of the command block.
"""

from __future__ import annotations

import dataclasses
import math

from dualarm_qp.teleop.options import TeleopOptions
from dualarm_qp.web.settings import (
    RANGES,
    Settings,
    clamp_setting,
    settings_from_commands,
    teleop_options,
    write_settings,
)
from dualarm_qp.web.shared_state import COMMAND_LAYOUT, SOLVERS, Mirror


def test_written_settings_read_back_unchanged():
    s = Settings(solver=SOLVERS[-1], base="omni", rel_gain=33.0, stale_timeout=2.5)
    m = Mirror(COMMAND_LAYOUT)
    write_settings(m.f, s)
    back, problems = settings_from_commands(m.f, Settings())
    assert problems == [] and back == s


def test_bad_values_are_clamped_or_ignored_and_named():
    previous = Settings(rel_gain=30.0, solver=SOLVERS[0])
    m = Mirror(COMMAND_LAYOUT)
    write_settings(m.f, previous)
    m.f.rel_gain[()] = math.nan
    m.f.max_lin_speed[()] = 1e300
    m.f.solver[()] = len(SOLVERS) + 3
    new, problems = settings_from_commands(m.f, previous)
    assert new.rel_gain == 30.0  # not a number: the previous value stays
    assert new.max_lin_speed == RANGES["max_lin_speed"][1]  # clamped to the top of its range
    assert new.solver == SOLVERS[0]
    named = sorted(p.split(":")[0] for p in problems)
    assert named == ["max_lin_speed", "rel_gain", "solver"]
    assert any("clamped" in p for p in problems) and any("not finite" in p for p in problems)


def test_clamp_setting_rejects_what_is_not_a_number():
    problems: list[str] = []
    assert clamp_setting("ref_gain", "fast", problems) is None
    assert clamp_setting("ref_gain", None, problems) is None
    assert clamp_setting("ref_gain", -math.inf, problems) is None
    assert clamp_setting("ref_gain", 0.0, problems) == RANGES["ref_gain"][0]
    assert len(problems) == 4 and all(p.startswith("ref_gain: ") for p in problems)


def test_every_range_holds_its_default_and_the_defaults_are_the_settings():
    s = Settings()
    for name, (lo, hi, default) in RANGES.items():
        assert lo <= default <= hi, name
        assert getattr(s, name) == default, name


def test_teleop_options_keep_only_the_controllers_fields():
    s = Settings(base="fixed", stale_timeout=3.0, ref_gain=7.0)
    opts = teleop_options(s)
    assert type(opts) is TeleopOptions and opts.ref_gain == 7.0
    names = {f.name for f in dataclasses.fields(TeleopOptions)}
    assert opts == TeleopOptions(**{k: getattr(s, k) for k in names})
