"""The viewer's start-up notes and plots, without a server: what a first look shows."""

from __future__ import annotations

import contextlib

import dualarm_qp as dq
from dualarm_qp.resources import scenarios_dir
from dualarm_qp.web.gui import Panel
from dualarm_qp.web.scenarios import list_scenarios


class _FakeGui:
    def __init__(self):
        self.plots = []

    def add_folder(self, name):
        return contextlib.nullcontext()

    def add_uplot(self, data, series, **kw):
        self.plots.append(kw)
        return object()


def test_plots_have_a_seconds_axis_not_a_date_axis():
    gui = _FakeGui()
    Panel._build_plots(Panel.__new__(Panel), gui)
    assert len(gui.plots) == 3
    for kw in gui.plots:
        # uPlot's x scale is a time scale unless told otherwise: "1/1/70 12:00am" for t = 0.
        assert kw["scales"]["x"]["time"] is False, kw["title"]
        assert kw["axes"][0]["label"] == "t (s)"


def test_scenarios_of_other_presets_are_not_reported_as_problems(tmp_path):
    system = dq.load_system()
    entries, broken, elsewhere = list_scenarios(system)
    shipped = {p.name for p in scenarios_dir().glob("*.toml")}
    assert broken == []  # every shipped file reads
    assert {e.path.name for e in entries} | set(elsewhere) == shipped
    assert "handover_pr2.toml" in elsewhere and "handover_omni.toml" not in elsewhere
    # A file that does not parse is the one kind of note worth a warning.
    (tmp_path / "bad.toml").write_text("dt = = 1")
    (tmp_path / "pr2ish.toml").write_text('system = "pr2"\n')
    entries, broken, elsewhere = list_scenarios(system, tmp_path)
    assert entries == [] and elsewhere == ["pr2ish.toml"]
    assert len(broken) == 1 and broken[0].startswith("bad.toml: ")


def _scaled(robot, k: float):
    """The robot's arm model with every link k times as long (a small arm like an SO-101)."""
    from types import SimpleNamespace

    import pinocchio as pin

    model = pin.Model(robot.model)
    for i in range(1, model.njoints):
        p = model.jointPlacements[i]
        model.jointPlacements[i] = pin.SE3(p.rotation, k * p.translation)
    for f in model.frames:
        f.placement = pin.SE3(f.placement.rotation, k * f.placement.translation)
    return SimpleNamespace(model=model, ee_id=robot.ee_id)


def test_gizmos_scale_with_the_arms():
    from types import SimpleNamespace

    from dualarm_qp.web.scene import RELATIVE_GIZMO_SCALE, gizmo_scale

    system = dq.load_system()
    assert abs(gizmo_scale(system) - RELATIVE_GIZMO_SCALE) < 1e-3  # set for the UR5
    small = SimpleNamespace(
        robot_a=_scaled(system.robot_a, 0.4), robot_b=_scaled(system.robot_b, 0.4)
    )
    assert abs(gizmo_scale(small) - 0.4 * RELATIVE_GIZMO_SCALE) < 1e-3
    tiny = SimpleNamespace(
        robot_a=_scaled(system.robot_a, 0.01), robot_b=_scaled(system.robot_b, 0.01)
    )
    assert gizmo_scale(tiny) == 0.25 * RELATIVE_GIZMO_SCALE  # never too small to grab
