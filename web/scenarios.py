"""Shipped scenarios played live in the browser, through
[`dualarm_qp.tools.scenario`][dualarm_qp.tools.scenario].

The viewer lists the scenarios whose robots are the ones on screen (same arm and base URDFs),
one entry per variant (e.g. the paper runs "with_psi" and "without_psi"). The control process
plays an entry in real time: it adopts the scenario's system and controller, starts from the
scenario's start configuration, and every tick hands the controller the trajectory's targets
and feed-forward twists and imposes the scenario's spins and base drives, exactly as
``Scenario.run()`` does offline. When it finishes (or is stopped) the viewer's own controller
takes over again where the robot is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class ScenarioEntry:
    """One playable (scenario, variant): what the dropdown shows and the control process loads."""

    path: Path
    variant: str
    label: str
    description: str
    duration: float

    def spec(self) -> str:
        return f"{self.path}::{self.variant}"


def _preset_path(file: Path, name: str) -> Path | None:
    """The preset file a scenario names (as
    [`dualarm_qp.tools.scenario_file`][dualarm_qp.tools.scenario_file] resolves it)."""
    from dualarm_qp.preset import resolve_preset

    try:
        if name.endswith(".toml") or "/" in name:
            return (file.parent / name).resolve()
        return resolve_preset(name).resolve()
    except Exception:
        return None


def list_scenarios(
    system, folder: Path | None = None
) -> tuple[list[ScenarioEntry], list[str], list[str]]:
    """Entries playable on ``system``'s preset, a note per file that could not be read (and
    why), and the names of the files that play on another preset (not a problem: each preset
    lists its own).

    Only the files' headers are read here (a TOML parse each), so the viewer starts fast; a
    file with a mistake further in is reported when it is played, never fatally.
    """
    from dualarm_qp.config_file import load_toml
    from dualarm_qp.resources import scenarios_dir

    folder = folder or scenarios_dir()
    ours = Path(system.source).resolve() if system.source else None
    entries, broken, elsewhere = [], [], []
    for path in sorted(Path(folder).glob("*.toml")):
        try:  # bounded: size, depth and integers checked (dualarm_qp.config_file)
            data = load_toml(path, "scenario file")
        except Exception as exc:  # a broken shipped file must not take the viewer down
            broken.append(f"{path.name}: {exc}")
            continue
        preset = _preset_path(path, str(data.get("system", "dual_ur5_omni")))
        if preset is None or preset != ours:
            elsewhere.append(path.name)
            continue
        name = str(data.get("name", path.stem))
        listed = data.get("variant", [])  # a header only: a wrong type is found when played
        listed = listed if isinstance(listed, list) else []
        variants = [str(v.get("name")) for v in listed if isinstance(v, dict)]
        for var in variants or ["default"]:
            label = name if len(variants) <= 1 else f"{name} · {var}"
            duration = data.get("duration", 0.0)
            entries.append(
                ScenarioEntry(
                    path,
                    var,
                    label,
                    str(data.get("description", "")),
                    float(duration) if isinstance(duration, (int, float)) else 0.0,
                )
            )
    return entries, broken, elsewhere


class ScenarioPlayer:
    """Plays one scenario variant inside the `ControlLoop`."""

    def __init__(self, scenario, variant):
        self.scenario = scenario
        self.variant = variant
        self.name = (
            scenario.name if len(scenario.variants) == 1 else (f"{scenario.name} · {variant.name}")
        )
        self.duration = float(scenario.duration)
        self.time = 0.0
        self.done = False
        self.rel = self.ref = None
        self.windows = []
        self.imposed_now: dict[int, float] = {}

    @classmethod
    def load(cls, spec: str | Path) -> ScenarioPlayer:
        """``"path::variant"`` (or a path: its first variant)."""
        from dualarm_qp.errors import DualArmError
        from dualarm_qp.tools.scenario import Scenario

        path, _, name = str(spec).partition("::")
        sc = Scenario.load(path)
        names = [v.name for v in sc.variants]
        if name and name not in names:
            raise DualArmError(f"{path}: no variant {name!r}; expected one of {names}")
        var = sc.variants[names.index(name) if name else 0]
        return cls(sc, var)

    def start(self, loop) -> None:

        sc = self.scenario
        q0, self.rel, self.ref = sc.start_configuration()
        ctrl = self.variant.controller.build(
            sc.system, loop.dt, with_reference=self.ref is not None
        )
        loop.adopt(sc.system, ctrl, q0)
        self.windows = sc.velocity_windows()
        self.imposed_now = {}
        self.time = 0.0
        self.done = False
        self._apply(loop, 0.0)

    def _apply(self, loop, t: float) -> None:
        from dualarm_qp.control.trajectory import imposed_velocities

        ctrl = loop.ctrl
        T23, tw23 = self.rel.sample(t)
        ctrl.set_relative_target(T23, tw23)
        if self.ref is not None:
            T02, tw02 = self.ref.sample(t)
            ctrl.set_reference_target(T02, tw02)
        new = imposed_velocities(self.windows, t, loop.system.nv)
        self._impose(loop, new)
        loop.rel_goal_version += 1  # the gizmos follow the scenario's targets
        loop.ref_goal_version += 1

    def _impose(self, loop, new: dict[int, float]) -> None:
        for i in self.imposed_now.keys() - new.keys():
            loop.ctrl.set_joint_velocity(i, None)
        for i, val in new.items():
            loop.ctrl.set_joint_velocity(i, val)
        self.imposed_now = new
        loop.imposed[:] = False
        for i in new:
            loop.imposed[i] = True

    def advance(self, loop, dt: float) -> None:
        """One tick of playback (the loop's dt: real time, whatever the file's dt)."""
        if self.done:
            return
        self.time = min(self.time + dt, self.duration)
        if self.time >= self.duration - 1e-12:
            self.done = True
            self.stop(loop)
            return
        self._apply(loop, self.time)

    def pause(self, loop) -> None:
        """Targets stay where they are (without their feed-forward, which would otherwise keep
        pushing the robot off a target that no longer moves); imposed spins and drives stop
        until play resumes."""
        self._impose(loop, {})
        if self.rel is None or self.done:
            return
        loop.ctrl.set_relative_target(self.rel.sample(self.time)[0])
        if self.ref is not None:
            loop.ctrl.set_reference_target(self.ref.sample(self.time)[0])

    def stop(self, loop) -> None:
        """Hand the robot back to the viewer's controller, where it is now."""
        self._impose(loop, {})
        loop.take_over_from_scenario()
