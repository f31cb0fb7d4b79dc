"""Scenario files: the TOML format, read and checked into plain dataclasses.

[`ScenarioFile.load`][dualarm_qp.tools.scenario_file.ScenarioFile.load] reads a file (a path, or the
name of a shipped scenario) into a [`ScenarioFile`][dualarm_qp.tools.scenario_file.ScenarioFile]:
the system, the pose channels, the imposed velocities and each variant's `ControllerOptions`.
Nothing runs here: [`Scenario`][dualarm_qp.tools.scenario.Scenario] is the ``ScenarioFile`` that
plays (``Scenario.load(path).run()``). Every key of the file is checked before anything runs; a bad
file raises [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file, the key and what was
expected. The format (every key optional unless noted)::

    name = "paper_spin3"            # default: the file's stem
    description = "..."
    system = "dual_ur5_omni"        # preset name, or a path relative to this file
    base = "fixed"                  # optional override of both bases: fixed | omni | diff_drive
    dt = 0.001                      # s, control period (required)
    duration = 10.0                 # s (required)

    plant = "kinematic"             # kinematic | mujoco | network (dualarm_qp.plants.registry)
    [plant_options]                 # keyword arguments of the plant, e.g. servo_hz = 20.0
    [object]                        # a box both hands hold (plant = "mujoco" only)
    mass = 1.0                      # kg
    size = [0.1, 0.06, 0.06]        # m, along A's end-effector axes
    grasp = "compliant"             # compliant (pads on springs) | rigid (welded to the hands)
    grasp_stiffness = [2e4, 200.0]  # N/m, N m/rad of each compliant pad

    [table]                         # a static table (plant = "mujoco" only)
    size = [0.4, 0.6, 0.04]         # m
    position = [0.55, 0.0, 0.725]   # m, the centre of its top face in the world
    friction = 0.5
    [[box]]                         # a free box to grasp (plant = "mujoco" only; any number)
    name = "cube"                   # an identifier (its MuJoCo body is box/<name>)
    size = [0.05, 0.05, 0.05]       # m
    mass = 0.1                      # kg
    position = [0.55, 0.0, 0.75]    # m, its centre in the world at the start
    yaw = 0.0                       # rad, about world z
    friction = 1.0
    goal = [0.55, 0.2, 0.75]        # optional, m: where it should end (object_success)

    [initial]
    q = [...]                       # start configuration (nq); default system.neutral()
    settle = false                  # first converge (weighted QP, limits on) onto the t = 0
                                    # targets, then start from rest there

    [metrics]
    start = 0.0                     # window of the error metrics (default: the whole run)
    end = 10.0

    [controller]                    # Controller options, see dualarm_qp.control.controller
    hierarchy = "weighted"          # weighted | strict | eq18
    solver = "daqp"                 # daqp | proxsuite | osqp | any qpsolvers name
    form = "exact"                  # exact | paper | no_wrench
    secondary = "projected"         # projected | lexicographic (strict only)
    acceleration_limit = false
    solve_timeout = 0.01            # s, optional
    tick_budget = 0.0008            # s of CPU time per tick, optional; default none: offline
                                    # playback is reproducible, the solvers' caps bound a tick
    tick_motion = "extrapolated"    # extrapolated (second order) | first_order
                                    # (dualarm_qp.control.tick_motion)
    limits = ["joint_velocity", "base_velocity", "joint_position"]
    [controller.relative]           # RelativePoseTask
    gain = 20.0; weight = 1.0; axis_weights = [1, 1, 1, 1, 1, 1]; hard = true
    max_target_speed = [1.0, 3.0]   # optional (m/s, rad/s); default: follow the target exactly
    [controller.reference]          # FramePoseTask: gain = 10.0, weight, axis_weights, ...
    [controller.posture]            # gain = 1.0, weight = 0.01
    [controller.base_regularization]  # linear = 1.0, angular = 0.5
    [controller.damping]            # weight = 1e-4

    [relative]                      # B's tool in A's end-effector frame {2}; origin: start pose
    offset = [0, 0, 0]              # m, shifts the origin
    [[relative.segments]]           # hold | line | circle | waypoints (control.trajectory)
    type = "circle"; start = 1.0; end = 10.0; radius = 0.1; plane = "xy"; turns = 1

    [reference]                     # A's end-effector in the world; absent: no reference task
    follow = "cube"                 # optional: a [[box]] whose seeded displacement (run --seed)
    follow_start = 0.5              # the channel follows, blended in over [follow_start,
    follow_end = 2.0                # follow_end] s (min-jerk); the default is not to follow
    [[reference.segments]]          # hold | line | circle | square | waypoints
    type = "square"; start = 1.0; end = 10.0; side = 0.2; plane = "yz"

    [[base_a]]                      # impose base A's velocity in a window; absent: QP decides
    type = "drive"                  # drive | hold
    start = 2.0; end = 8.0; velocity = [0.0, -0.1, 0.4]; ramp_in = 0.5; ramp_out = 0.5
    [[base_b]]                      # same for base B

    [[spin]]                        # impose a joint speed, as the paper spins A's joint six
    joint = "A.joint6"; rev_s = 3.0; start = 0.0; end = 10.0; ramp_in = 1.0

    [[gripper_a.segments]]          # A's gripper command (0 open .. 1 closed); B: gripper_b
    type = "close"                  # open | close | to (then value = 0.5)
    start = 2.0; end = 2.5          # s: the command moves linearly from the one held before to
                                    # the segment's over [start, end], then is held; before the
                                    # first segment it is the preset's gripper start. Segments
                                    # are in time order and do not overlap; the controller still
                                    # limits the fingers to the gripper's speed. An arm whose
                                    # preset has no gripper table cannot have segments.

    [[variant]]                     # optional: run the scenario once per variant
    name = "with_psi"
    controller = { form = "exact" } # merged over [controller]
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from dualarm_qp.config_file import TableReader, load_toml
from dualarm_qp.control.controller import HIERARCHIES, Controller
from dualarm_qp.control.limits import (
    AccelerationLimit,
    BaseVelocityLimit,
    JointPositionLimit,
    JointVelocityLimit,
)
from dualarm_qp.control.solvers import available_solvers
from dualarm_qp.control.tasks import (
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
)
from dualarm_qp.control.tick_motion import SCHEMES
from dualarm_qp.control.trajectory import (
    Circle,
    Hold,
    Line,
    PoseTrajectory,
    Segment,
    Square,
    VelocityWindow,
    Waypoints,
)
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.preset import load_system
from dualarm_qp.resources import scenarios_dir
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.system import FORMS, DualArmSystem

LIMIT_NAMES = ("joint_velocity", "base_velocity", "joint_position")
# Caps on what a file may ask for, so that no file allocates beyond them: a run keeps a
# per-tick log (scenario.TickLog, about 0.8 kB a tick for dual_ur5_omni), so its ticks are capped.
DT_RANGE = (1e-4, 1.0)  # s: 10 kHz to 1 Hz, the control rates the loops accept
MAX_DURATION = 3600.0  # s
MAX_TICKS = 600_000  # duration / dt: 10 min at 1 kHz (a long exported session); 771 B a tick
# of log for dual_ur5_omni (nq = nv = 18): ~460 MB at the cap
_SEGMENTS: dict[str, type[Segment]] = {
    "hold": Hold,
    "line": Line,
    "circle": Circle,
    "square": Square,
    "waypoints": Waypoints,
}
_RELATIVE_TYPES = ("hold", "line", "circle", "waypoints")


# -- the dataclasses ----------------------------------------------------------------------------
@dataclass
class TaskOptions:
    """Gain (1/s), weight, per-axis weights ``[linear xyz, angular xyz]`` of a pose task."""

    gain: float
    weight: float = 1.0
    axis_weights: tuple[float, ...] = (1.0,) * 6
    max_target_speed: tuple[float, float] | None = None
    hard: bool = True  # relative task only


@dataclass
class ControllerOptions:
    hierarchy: str = "weighted"
    solver: str = "daqp"
    form: str = "exact"
    secondary: str = "projected"
    acceleration_limit: bool = False
    solve_timeout: float | None = None
    # Offline playback runs without a wall-clock deadline, so that a run does not depend on
    # what else the machine is doing; the solvers' iteration caps still bound every tick.
    tick_budget: float | None = None
    tick_motion: str = "extrapolated"
    limits: tuple[str, ...] = LIMIT_NAMES
    relative: TaskOptions = field(default_factory=lambda: TaskOptions(gain=20.0))
    reference: TaskOptions = field(default_factory=lambda: TaskOptions(gain=10.0))
    posture_gain: float = 1.0
    posture_weight: float = 1e-2
    base_linear: float = 1.0
    base_angular: float = 0.5
    damping: float = 1e-4

    def build(self, system: DualArmSystem, dt: float, with_reference: bool) -> Controller:
        """A [`Controller`][dualarm_qp.control.controller.Controller] with these options and freshly
        built tasks and limits."""
        r, f = self.relative, self.reference
        tasks = [
            RelativePoseTask(
                gain=r.gain,
                weight=r.weight,
                axis_weights=r.axis_weights,
                hard=r.hard,
                form=self.form,
                max_target_speed=r.max_target_speed,
            )
        ]
        if with_reference:
            tasks.append(
                FramePoseTask(
                    gain=f.gain,
                    weight=f.weight,
                    axis_weights=f.axis_weights,
                    max_target_speed=f.max_target_speed,
                )
            )
        tasks += [
            PostureTask(gain=self.posture_gain, weight=self.posture_weight),
            BaseRegularizationTask(linear=self.base_linear, angular=self.base_angular),
            DampingTask(weight=self.damping),
        ]
        makers = {
            "joint_velocity": JointVelocityLimit,
            "base_velocity": BaseVelocityLimit,
            "joint_position": JointPositionLimit,
        }
        limits = [makers[n]() for n in self.limits]
        return Controller(
            system,
            dt=dt,
            tasks=tasks,
            limits=limits,
            hierarchy=self.hierarchy,
            solver=self.solver,
            form=self.form,
            secondary=self.secondary,
            acceleration_limit=AccelerationLimit() if self.acceleration_limit else False,
            solve_timeout=self.solve_timeout,
            tick_budget=self.tick_budget,
            tick_motion=self.tick_motion,
        )


@dataclass(frozen=True)
class GripperSegment:
    """One gripper segment: over [start, end] (s) the command moves linearly from the one held
    before to ``value`` (0 open .. 1 closed), then stays there."""

    kind: str  # open | close | to
    start: float
    end: float
    value: float


GRIPPER_TYPES = ("open", "close", "to")


def gripper_command(segments: list[GripperSegment], t: float, initial: float) -> float:
    """The command of a gripper channel at time ``t``: ``initial`` before its first segment,
    a linear ramp inside a segment, held between and after them."""
    held = initial
    for s in segments:
        if t < s.start:
            break
        if t >= s.end:
            held = s.value
            continue
        return held + (s.value - held) * (t - s.start) / (s.end - s.start)
    return held


@dataclass
class Variant:
    name: str
    controller: ControllerOptions


@dataclass
class Spin:
    """Impose ``rev_s`` revolutions per second on the v component ``joint`` (e.g. A.joint6)."""

    joint: str
    rev_s: float
    start: float
    end: float
    ramp_in: float = 0.0
    ramp_out: float = 0.0


_F = TypeVar("_F", bound="ScenarioFile")


# -- the file -----------------------------------------------------------------------------------
@dataclass
class ScenarioFile:
    """A parsed, checked scenario file: what it asks for, nothing run yet. Build with
    [`load`][dualarm_qp.tools.scenario_file.ScenarioFile.load]; change ``dt``, ``duration``,
    ``metrics_window`` or ``variants`` with `dataclasses.replace` (the system, preset and base are
    loaded once by [`load`][dualarm_qp.tools.scenario_file.ScenarioFile.load]: edit the file to
    change them)."""

    name: str
    file: Path
    system: DualArmSystem = field(repr=False)
    preset: str
    base: str | None
    dt: float
    duration: float
    relative: PoseTrajectory
    reference: PoseTrajectory | None
    base_windows: list[VelocityWindow]
    spins: list[Spin]
    variants: list[Variant]
    description: str = ""
    initial_q: np.ndarray | None = None
    settle: bool = False
    metrics_window: tuple[float, float] | None = None
    plant: str = "kinematic"  # kinematic | mujoco | network (dualarm_qp.plants.registry)
    plant_options: dict = field(default_factory=dict)
    held_object: dict | None = None  # {"mass", "size"}: a box both hands hold (mujoco)
    # Per arm (A, B), the gripper segments ([[gripper_a.segments]]); empty: never commanded.
    gripper_segments: tuple[list[GripperSegment], list[GripperSegment]] = ([], [])
    # [[box]]: free boxes to grasp ({name, size, mass, position, yaw, friction}, and goal:
    # an (3,) array or None), and the static [table] (mujoco)
    boxes: list[dict] = field(default_factory=list)
    table: dict | None = None
    # [reference] follow: (box name, blend start, blend end), or None
    follow: tuple[str, float, float] | None = None
    seed: int | None = None  # run --seed: moves each box's start (Scenario.boxes_now)

    @classmethod
    def load(cls: type[_F], path: str | Path) -> _F:
        """Parse and check a scenario file (a path, or the name of a shipped scenario); a bad file
        is a [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file and the key. Called on a
        subclass ([`Scenario`][dualarm_qp.tools.scenario.Scenario]), it returns one of those."""
        return cls(**_read(path))

    # -- what a run will do (dualarm_qp.tools.scenario plays it) -----------------------------
    @property
    def ticks(self) -> int:
        """The number of control ticks in the run, ``duration / dt``."""
        return round(self.duration / self.dt)

    def with_plant(self: _F, plant: str | None = None, options: dict | None = None) -> _F:
        """This scenario on another plant (its ``[plant_options]`` dropped) and/or with
        ``options`` merged over the plant options."""
        from dualarm_qp.plants.registry import PLANTS

        new = self.plant if plant is None else plant
        if new not in PLANTS:
            raise DualArmError(f"argument 'plant' must be one of {PLANTS}, got {new!r}")
        merged = dict(self.plant_options) if new == self.plant else {}
        merged.update(options or {})
        if self.held_object is not None and new != "mujoco":
            raise ConfigError(
                self.file, "object", f'a held object needs plant = "mujoco", not {new!r}'
            )
        if (self.boxes or self.table is not None) and new != "mujoco":
            key = "box" if self.boxes else "table"
            raise ConfigError(
                self.file, key, f'boxes and a table need plant = "mujoco", not {new!r}'
            )
        return dataclasses.replace(self, plant=new, plant_options=merged)

    def velocity_windows(self) -> list[VelocityWindow]:
        """Every imposed velocity of the run: the base drives, then the joint spins (rev/s)."""
        names = self.system.velocity_names
        spins = [
            VelocityWindow(
                s.start,
                s.end,
                (names.index(s.joint),),
                np.array([2.0 * math.pi * s.rev_s]),
                s.ramp_in,
                s.ramp_out,
                kind="spin",
            )
            for s in self.spins
        ]
        return list(self.base_windows) + spins


# -- the loader ---------------------------------------------------------------------------------
def resolve_scenario(path: str | Path) -> Path:
    """A scenario file path, or the name of a shipped one (``"paper_spin3"``)."""
    p = Path(path)
    if p.is_file():
        return p
    if p.suffix != ".toml" and "/" not in str(path):
        candidate = scenarios_dir() / f"{path}.toml"
        if candidate.is_file():
            return candidate
        shipped = ", ".join(sorted(x.stem for x in scenarios_dir().glob("*.toml")))
        raise ConfigError(
            f"scenario '{path}'",
            None,
            f"unknown scenario: neither a shipped one ({shipped}; dualarm-qp scenarios "
            "describes them) nor a scenario file",
        )
    raise ConfigError(p, None, "scenario file not found")


def _read(path: str | Path) -> dict[str, Any]:
    """The fields of a [`ScenarioFile`][dualarm_qp.tools.scenario_file.ScenarioFile], from the file
    at ``path`` (checked key by key)."""
    file = resolve_scenario(path)
    data = load_toml(file, "scenario file")  # size, UTF-8, syntax, depth, 64-bit integers
    top = TableReader(file, data)
    name = top.string("name", file.stem)
    description = top.string("description", "")
    preset = top.string("system", "dual_ur5_omni")
    base = top.string("base", None, choices=BASE_TYPES)
    dt = top.number("dt", positive=True, required=True)
    if not DT_RANGE[0] <= dt <= DT_RANGE[1]:
        raise top.error(
            "dt", f"expected a period in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s, got {dt}"
        )
    duration = top.number("duration", positive=True, required=True)
    if dt > duration:
        raise top.error("dt", f"expected dt <= duration ({duration}), got {dt}")
    if duration > MAX_DURATION:
        raise top.error("duration", f"expected at most {MAX_DURATION:g} s, got {duration:g}")
    if duration / dt > MAX_TICKS + 0.5:
        raise top.error(
            "duration",
            f"expected at most {MAX_TICKS} ticks (duration / dt; each keeps a log row), got "
            f"{duration:g} / {dt:g} = {duration / dt:.0f}",
        )
    preset_arg: str | Path = preset
    if preset.endswith(".toml") or "/" in preset:
        preset_arg = (file.parent / preset).resolve()
    try:
        system = load_system(preset_arg, base=base)
    except DualArmError as exc:
        raise ConfigError(file, "system", f"cannot load preset {preset!r}: {exc}") from None

    initial_q, settle_flag = None, False
    ini = top.sub("initial")
    if ini is not None:
        initial_q = ini.vector("q", system.nq)
        if initial_q is not None:
            lo, hi = system.position_limits()
            if np.any(initial_q < lo) or np.any(initial_q > hi):
                raise ini.error("q", "expected a configuration within the joint limits")
        settle_flag = ini.boolean("settle", False)
        ini.done()

    window = None
    met = top.sub("metrics")
    if met is not None:
        a = met.number("start", 0.0, nonneg=True)
        b = met.number("end", duration, positive=True)
        if not a < b <= duration + 1e-9:
            raise met.error("end", f"expected start < end <= duration ({duration}), got [{a}, {b}]")
        window = (a, b)
        met.done()

    ctrl_table = top.raw("controller", {})
    if not isinstance(ctrl_table, dict):
        raise top.error("controller", "expected a table")
    base_opts = _controller(file, ctrl_table, "controller.", system, dt)
    variants = []
    for vr in top.tables("variant"):
        vname = vr.string("name", required=True)
        over = vr.raw("controller", {})
        if not isinstance(over, dict):
            raise vr.error("controller", "expected a table")
        merged = _merge(ctrl_table, over)
        variants.append(
            Variant(vname, _controller(file, merged, f"{vr.prefix}controller.", system, dt))
        )
        vr.done()
    if not variants:
        variants = [Variant("default", base_opts)]
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise top.error("variant", f"expected unique variant names, got {names}")

    relative = _pose_channel(top, "relative", _RELATIVE_TYPES, duration, required=False)
    if relative is None:
        relative = PoseTrajectory([])
    follow = None
    ref_table = top.table.get("reference")
    if isinstance(ref_table, dict) and "follow" in ref_table:
        fr = TableReader(
            file,
            {k: ref_table.pop(k) for k in list(ref_table) if k.startswith("follow")},
            "reference.",
        )
        name_ = fr.string("follow", required=True)
        fa = fr.number("follow_start", required=True, nonneg=True)
        fb = fr.number("follow_end", required=True, positive=True)
        fr.done()
        if not fa < fb <= duration:
            raise fr.error(
                "follow_end",
                f"expected follow_start < follow_end <= duration ({duration}), got [{fa}, {fb}]",
            )
        follow = (name_, fa, fb)
    reference = _pose_channel(top, "reference", tuple(_SEGMENTS), duration, required=False)

    base_windows = []
    for tag, robot, sl in (
        ("base_a", system.robot_a, system.v_base_a),
        ("base_b", system.robot_b, system.v_base_b),
    ):
        for br in top.tables(tag):
            kind = br.string("type", required=True, choices=("drive", "hold"))
            if robot.base.nv == 0:
                raise br.error(
                    "type",
                    f"robot {tag[-1].upper()}'s base is fixed; expected a mobile base "
                    f"(omni or diff_drive) to {kind}",
                )
            start, end = _window(br, duration)
            nb = robot.base.nv
            if kind == "drive":
                vel = br.vector("velocity", nb)
                if vel is None:
                    raise br.error(
                        "velocity", f"missing; expected {nb} numbers {robot.base.velocity_names}"
                    )
                lim = robot.base.velocity_limits()
                if np.any(np.abs(vel) > lim + 1e-12):
                    raise br.error(
                        "velocity",
                        f"expected |velocity| <= the base limits {lim.tolist()} "
                        f"({robot.base.velocity_names}), got {vel.tolist()}",
                    )
            else:
                vel = np.zeros(nb)
            ramp_in = br.number("ramp_in", 0.0, nonneg=True)
            ramp_out = br.number("ramp_out", 0.0, nonneg=True)
            br.done()
            try:
                base_windows.append(
                    VelocityWindow(
                        start, end, tuple(range(sl.start, sl.stop)), vel, ramp_in, ramp_out, kind
                    )
                )
            except DualArmError as exc:
                raise br.error(None, str(exc)) from None

    from dualarm_qp.plants.plant import GRASP_STIFFNESS, GRASPS
    from dualarm_qp.plants.registry import PLANTS

    plant = top.string("plant", "kinematic", choices=PLANTS)
    plant_options = top.raw("plant_options", {})
    if not isinstance(plant_options, dict):
        raise top.error("plant_options", "expected a table of the plant's options")
    held = None
    obj = top.sub("object")
    if obj is not None:
        held = {
            "mass": obj.number("mass", 1.0, positive=True),
            "size": tuple(obj.vector("size", 3, default=np.array([0.1, 0.06, 0.06]))),
            "grasp": obj.string("grasp", "compliant", choices=GRASPS),
            "grasp_stiffness": tuple(
                obj.vector("grasp_stiffness", 2, default=np.array(GRASP_STIFFNESS))
            ),
        }
        obj.done()
        if min(held["grasp_stiffness"]) <= 0:
            raise ConfigError(
                file,
                "object.grasp_stiffness",
                f"expected 2 positive numbers (N/m, N m/rad), got {held['grasp_stiffness']}",
            )
        if min(held["size"]) <= 0:
            raise ConfigError(
                file, "object.size", f"expected 3 positive lengths, got {held['size']}"
            )
        if plant != "mujoco":
            raise ConfigError(
                file, "object", f'a held object needs plant = "mujoco", not {plant!r}'
            )

    table = None
    tr = top.sub("table")
    if tr is not None:
        table = {
            "size": tr.vector("size", 3, default=np.array([0.6, 0.8, 0.04])),
            "position": tr.vector("position", 3, default=np.array([0.6, 0.0, 0.4])),
            "friction": tr.number("friction", 0.5, positive=True),
        }
        tr.done()
        if np.any(table["size"] <= 0):
            raise tr.error("size", f"expected 3 positive lengths, got {table['size'].tolist()}")
    boxes = []
    for br in top.tables("box"):
        box = {
            "name": br.string("name", f"box{len(boxes)}"),
            "size": br.vector("size", 3, default=np.array([0.05, 0.05, 0.05])),
            "mass": br.number("mass", 0.1, positive=True),
            "position": br.vector("position", 3),
            "yaw": br.number("yaw", 0.0),
            "friction": br.number("friction", 1.0, positive=True),
            "goal": br.vector("goal", 3),
        }
        br.done()
        if not box["name"].isidentifier():
            raise br.error("name", f"expected an identifier, got {box['name']!r}")
        if box["name"] in [b["name"] for b in boxes]:
            raise br.error("name", f"expected a name no other box has, got {box['name']!r}")
        if box["position"] is None:
            raise br.error("position", "missing; expected [x, y, z] (m, its centre)")
        if np.any(box["size"] <= 0):
            raise br.error("size", f"expected 3 positive lengths, got {box['size'].tolist()}")
        if box["mass"] > 1e3 or box["friction"] > 10:
            raise br.error("mass", "expected mass <= 1000 kg and friction <= 10")
        boxes.append(box)
    if follow is not None and follow[0] not in [b["name"] for b in boxes]:
        raise ConfigError(
            file, "reference.follow",
            f"expected the name of a [[box]] ({[b['name'] for b in boxes]}), got {follow[0]!r}",
        )  # fmt: skip
    if (boxes or table is not None) and plant != "mujoco":
        raise top.error(
            "box" if boxes else "table", f'boxes and a table need plant = "mujoco", not {plant!r}'
        )

    gripper_segments = tuple(
        _gripper_channel(top, f"gripper_{arm}", robot, duration)
        for arm, robot in (("a", system.robot_a), ("b", system.robot_b))
    )

    spins = []
    for sr in top.tables("spin"):
        joint = sr.string("joint", required=True)
        if joint not in system.velocity_names:
            raise sr.error("joint", f"expected one of {system.velocity_names}, got {joint!r}")
        rev_s = sr.number("rev_s", required=True)
        start, end = _window(sr, duration)
        ramp_in = sr.number("ramp_in", 0.0, nonneg=True)
        ramp_out = sr.number("ramp_out", 0.0, nonneg=True)
        sr.done()
        if ramp_in + ramp_out > end - start + 1e-12:
            raise sr.error(
                "ramp_in", f"expected ramp_in + ramp_out <= the window ({end - start} s)"
            )
        spins.append(Spin(joint, rev_s, start, end, ramp_in, ramp_out))
    top.done()
    return dict(
        name=name,
        file=file,
        system=system,
        preset=preset,
        base=base,
        dt=dt,
        duration=duration,
        relative=relative,
        reference=reference,
        base_windows=base_windows,
        spins=spins,
        variants=variants,
        description=description,
        initial_q=initial_q,
        settle=settle_flag,
        metrics_window=window,
        plant=plant,
        plant_options=plant_options,
        held_object=held,
        gripper_segments=gripper_segments,
        boxes=boxes,
        table=table,
        follow=follow,
    )


def _gripper_channel(top: TableReader, key: str, robot, duration: float) -> list[GripperSegment]:
    """The segments of ``[[gripper_a.segments]]`` / ``[[gripper_b.segments]]``."""
    ch = top.sub(key)
    if ch is None:
        return []
    arm = key[-1].upper()
    if getattr(robot, "gripper", None) is None:
        raise ch.error(
            None,
            f"arm {arm} has no gripper (its preset has no gripper table); expected no "
            f"[[{key}.segments]]",
        )
    segments: list[GripperSegment] = []
    for sr in ch.tables("segments"):
        kind = sr.string("type", required=True, choices=GRIPPER_TYPES)
        start, end = _window(sr, duration)
        if kind == "to":
            value = sr.number("value", required=True)
            if not 0.0 <= value <= 1.0:
                raise sr.error(
                    "value", f"expected a number in [0, 1] (0 open, 1 closed), got {value}"
                )
        else:
            value = 1.0 if kind == "close" else 0.0
        sr.done()
        if segments and start < segments[-1].end - 1e-12:
            raise sr.error(
                "start",
                f"expected segments in time order, not overlapping: start >= the previous "
                f"segment's end ({segments[-1].end}), got {start}",
            )
        segments.append(GripperSegment(kind, start, end, value))
    ch.done()
    return segments


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _window(r: TableReader, duration: float) -> tuple[float, float]:
    start = r.number("start", 0.0, nonneg=True)
    end = r.number("end", duration, positive=True)
    if end <= start:
        raise r.error("end", f"expected end > start ({start}), got {end}")
    if end > duration + 1e-9:
        raise r.error("end", f"expected end <= the scenario's duration ({duration}), got {end}")
    return start, end


def _pose_channel(top: TableReader, key: str, types, duration, required) -> PoseTrajectory | None:
    ch = top.sub(key, required=required)
    if ch is None:
        return None
    offset = ch.vector("offset", 3, np.zeros(3))
    segments = []
    for sr in ch.tables("segments"):
        kind = sr.string("type", required=True, choices=types)
        start, end = _window(sr, duration)
        kw: dict[str, Any] = {}
        if kind == "line":
            kw["to"] = sr.vector("to", 3, np.zeros(3))
            kw["rotate"] = sr.vector("rotate", 3, np.zeros(3))
            kw["profile"] = sr.string("profile", "smooth")
        elif kind == "circle":
            kw["radius"] = sr.number("radius", required=True, positive=True)
            kw["plane"] = sr.string("plane", "xy")
            kw["turns"] = sr.number("turns", 1.0, positive=True)
            kw["direction"] = sr.integer("direction", 1)
            kw["profile"] = sr.string("profile", "smooth")
        elif kind == "square":
            kw["side"] = sr.number("side", required=True, positive=True)
            kw["plane"] = sr.string("plane", "yz")
            kw["direction"] = sr.integer("direction", 1)
            kw["profile"] = sr.string("profile", "smooth")
        elif kind == "waypoints":
            pts = sr.matrix("points", 3)
            if pts is None:
                raise sr.error("points", "missing; expected a list of [x, y, z]")
            kw["points"] = pts
            kw["rotations"] = sr.matrix("rotations", 3)
            kw["times"] = sr.vector("times")
        sr.done()
        try:
            segments.append(_SEGMENTS[kind](start, end, **kw))
        except DualArmError as exc:
            raise sr.error(None, str(exc)) from None
    ch.done()
    return PoseTrajectory(segments, None, offset)


def _task(r: TableReader | None, gain: float, relative: bool, dt: float) -> TaskOptions:
    if r is None:
        return TaskOptions(gain=gain)
    g = r.number("gain", gain, positive=True)
    if g * dt >= 2.0:
        raise r.error("gain", f"expected gain * dt < 2 (a stable discrete loop), got {g} * {dt}")
    w = r.number("weight", 1.0, nonneg=True)
    aw = r.vector("axis_weights", 6, np.ones(6), nonneg=True)
    mts = r.vector("max_target_speed", 2, None)
    if mts is not None and np.any(mts <= 0):
        raise r.error("max_target_speed", f"expected two numbers > 0, got {mts.tolist()}")
    hard = r.boolean("hard", True) if relative else True
    r.done()
    return TaskOptions(
        gain=g,
        weight=w,
        axis_weights=tuple(float(x) for x in aw),
        max_target_speed=None if mts is None else (float(mts[0]), float(mts[1])),
        hard=hard,
    )


def _controller(file: Path, table: dict, prefix: str, system, dt) -> ControllerOptions:
    r = TableReader(file, table, prefix)
    hierarchy = r.string("hierarchy", "weighted", choices=HIERARCHIES)
    solver = r.string("solver", "daqp")
    if solver not in available_solvers():
        raise r.error("solver", f"expected one of {available_solvers()}, got {solver!r}")
    form = r.string("form", "exact", choices=FORMS)
    secondary = r.string("secondary", "projected", choices=("projected", "lexicographic"))
    accel = r.boolean("acceleration_limit", False)
    timeout = r.number("solve_timeout", None, positive=True)
    budget = r.number("tick_budget", None, positive=True)
    motion = r.string("tick_motion", "extrapolated", choices=SCHEMES)
    limits = r.raw("limits", list(LIMIT_NAMES))
    if not isinstance(limits, list) or any(x not in LIMIT_NAMES for x in limits):
        raise r.error(
            "limits", f"expected a list of names from {list(LIMIT_NAMES)}, got {limits!r}"
        )
    rel = _task(r.sub("relative"), 20.0, True, dt)
    ref = _task(r.sub("reference"), 10.0, False, dt)
    post = r.sub("posture")
    pg, pw = 1.0, 1e-2
    if post is not None:
        pg = post.number("gain", pg, nonneg=True)
        pw = post.number("weight", pw, nonneg=True)
        post.done()
    breg = r.sub("base_regularization")
    bl, ba = 1.0, 0.5
    if breg is not None:
        bl = breg.number("linear", bl, nonneg=True)
        ba = breg.number("angular", ba, nonneg=True)
        breg.done()
    damp = r.sub("damping")
    dw = 1e-4
    if damp is not None:
        dw = damp.number("weight", dw, nonneg=True)
        damp.done()
    r.done()
    return ControllerOptions(
        hierarchy=hierarchy,
        solver=solver,
        form=form,
        secondary=secondary,
        acceleration_limit=accel,
        solve_timeout=timeout,
        tick_budget=budget,
        tick_motion=motion,
        limits=tuple(limits),
        relative=rel,
        reference=ref,
        posture_gain=pg,
        posture_weight=pw,
        base_linear=bl,
        base_angular=ba,
        damping=dw,
    )
