"""Scripted scenarios: a TOML file -> plain dataclasses -> a closed-loop run -> log and metrics.

``Scenario.load(path).run()`` plays a scenario and returns a :class:`ScenarioResult`: one
:class:`RunResult` (per-tick :class:`TickLog` and a metrics dict) per variant. Every key of the
file is checked before anything runs; a bad file raises :class:`~dualarm_qp.errors.ConfigError`
naming the file, the key and what was expected. The format (every key optional unless noted)::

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
    [[reference.segments]]          # hold | line | circle | square | waypoints
    type = "square"; start = 1.0; end = 10.0; side = 0.2; plane = "yz"

    [[base_a]]                      # impose base A's velocity in a window; absent: QP decides
    type = "drive"                  # drive | hold
    start = 2.0; end = 8.0; velocity = [0.0, -0.1, 0.4]; ramp_in = 0.5; ramp_out = 0.5
    [[base_b]]                      # same for base B

    [[spin]]                        # impose a joint speed, as the paper spins A's joint six
    joint = "A.joint6"; rev_s = 3.0; start = 0.0; end = 10.0; ramp_in = 1.0

    [[variant]]                     # optional: run the scenario once per variant
    name = "with_psi"
    controller = { form = "exact" } # merged over [controller]

Imposed velocities (spins, base drives and holds) go through
:meth:`~dualarm_qp.control.controller.Controller.set_joint_velocity`; they are excluded from the
limit violation counts. Trajectory targets are continuous, so by default the tasks follow them
exactly (``max_target_speed`` unset) with their feed-forward twist.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.config_file import load_toml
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
    imposed_velocities,
)
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.preset import load_system
from dualarm_qp.resources import scenarios_dir
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.system import FORMS, DualArmSystem

LIMIT_NAMES = ("joint_velocity", "base_velocity", "joint_position")
# Caps on what a file may ask for, so that no file allocates beyond them: a run keeps a
# per-tick log (TickLog, about 0.8 kB a tick for dual_ur5_omni), so its ticks are capped.
DT_RANGE = (1e-4, 1.0)  # s: 10 kHz to 1 Hz, the control rates the loops accept
MAX_DURATION = 3600.0  # s
MAX_TICKS = 600_000  # duration / dt: 10 min at 1 kHz (a long exported session); 771 B a tick
# of log for dual_ur5_omni (nq = nv = 18): ~460 MB at the cap
MAX_MAGNITUDE = 1e9  # |x| of any number in a scenario (gains, times, lengths, speeds)
STATUSES = (
    "ok", "task_unmet", "solver_failed", "solver_timeout", "hold", "idle", "plant_fault",
    "collision_breach", "deadline_hold",
)  # fmt: skip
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
        """A :class:`Controller` with these options and freshly built tasks and limits."""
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


@dataclass
class TickLog:
    """Every tick of one run, as arrays (row k: the state at ``t[k]`` and the command sent).

    Saved with :meth:`save` as an ``.npz``; quaternions are ``(x, y, z, w)``.
    """

    t: np.ndarray  # (N,)
    q: np.ndarray  # (N, nq) configuration at t
    v: np.ndarray  # (N, nv) velocity commanded for [t, t + dt]
    relative_target: np.ndarray  # (N, 7) 2T3* as xyz + quaternion
    reference_target: np.ndarray  # (N, 7) 0T2* (NaN when no reference task)
    relative_position_error: np.ndarray  # (N,) m, |2p3 - 2p3*|
    relative_rotation_error: np.ndarray  # (N,) rad, |log3(2R3*^T 2R3)|
    reference_position_error: np.ndarray  # (N,) m (NaN when no reference task)
    reference_rotation_error: np.ndarray  # (N,) rad, over the axes the task weighs
    status: np.ndarray  # (N,) int index into STATUSES
    solve_time: np.ndarray  # (N,) s
    tick_time: np.ndarray  # (N,) s
    imposed: np.ndarray  # (N, nv) bool: component imposed (spin, base drive/hold)
    base_a: np.ndarray  # (N, 3) base A (x, y, yaw) in the world
    base_b: np.ndarray  # (N, 3)
    ee_a: np.ndarray  # (N, 3) A's end-effector in the world
    tool_b: np.ndarray  # (N, 3) B's tool in the world
    velocity_names: list[str]
    v_lower: np.ndarray
    v_upper: np.ndarray
    v_measured: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (N, nv) plant's
    saturations: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (N,) so far
    internal_wrench: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # (N, 6) N, Nm
    # (N,) m, the closest collision pair's distance (inf: none within reach, or no avoidance)
    min_distance: np.ndarray = field(default_factory=lambda: np.zeros(0))
    security_distance: float = math.nan  # m, the collision limit's d_s (NaN: no avoidance)

    def save(self, path: str | Path) -> None:
        """Write the log to ``path`` as a compressed ``.npz`` (with ``statuses``, the names of
        the ``status`` indices)."""
        arrays = {k: v for k, v in dataclasses.asdict(self).items() if k != "velocity_names"}
        np.savez_compressed(
            path,
            velocity_names=np.array(self.velocity_names),
            statuses=np.array(STATUSES),
            **arrays,
        )


@dataclass
class RunResult:
    name: str
    log: TickLog
    metrics: dict[str, Any]


@dataclass
class ScenarioResult:
    scenario: Scenario
    runs: dict[str, RunResult]

    def __getitem__(self, variant: str) -> RunResult:
        return self.runs[variant]

    @property
    def log(self) -> TickLog:
        """The first (or only) variant's log."""
        return next(iter(self.runs.values())).log

    @property
    def metrics(self) -> dict[str, Any]:
        """``{"scenario": name, "runs": {variant: metrics}}``, what metrics.json holds."""
        return {
            "scenario": self.scenario.name,
            "file": str(self.scenario.file),
            "runs": {k: r.metrics for k, r in self.runs.items()},
        }


@dataclass
class Scenario:
    """A parsed scenario. Build with :meth:`load`; change ``dt``, ``duration``,
    ``metrics_window`` or ``variants`` with :func:`dataclasses.replace` (the system, preset and
    base are loaded once by :meth:`load`: edit the file to change them)."""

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

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Parse and check a scenario file (a path, or the name of a shipped scenario)."""
        return load_scenario(path)

    # -- playback ----------------------------------------------------------------------------
    @property
    def ticks(self) -> int:
        """The number of control ticks in the run, ``duration / dt``."""
        return round(self.duration / self.dt)

    def start_configuration(self) -> tuple[np.ndarray, PoseTrajectory, PoseTrajectory | None]:
        """The start q and both pose channels with their origins filled in."""
        system = self.system
        q0 = system.neutral() if self.initial_q is None else self.initial_q.copy()
        rel = self.relative.with_origin(system.relative_pose(q0))
        ref = self.reference.with_origin(system.reference_pose(q0)) if self.reference else None
        if self.settle:
            q0 = settle(system, q0, rel, ref, self.variants[0].controller, self.file)
        return q0, rel, ref

    def run(
        self,
        variants: list[str] | None = None,
        progress: Callable[[str, int, int], None] | None = None,
        plant: str | None = None,
        plant_options: dict | None = None,
    ) -> ScenarioResult:
        """Play every variant (or the named ones); ``progress(variant, tick, ticks)`` is called
        every 100 ticks. ``plant`` overrides the file's
        (:data:`dualarm_qp.plants.registry.PLANTS`; the file's ``[plant_options]`` then no
        longer apply), ``plant_options`` are merged over them."""
        if plant is not None or plant_options is not None:
            return self.with_plant(plant, plant_options).run(variants, progress)
        if not self.ticks <= MAX_TICKS:  # also for a dt or duration changed after load()
            raise DualArmError(
                f"scenario {self.name!r}: at most {MAX_TICKS} ticks (duration / dt; each keeps "
                f"a log row), got {self.duration:g} / {self.dt:g} = {self.ticks}"
            )
        chosen = self.variants
        if variants is not None:
            names = [v.name for v in self.variants]
            unknown = [v for v in variants if v not in names]
            if unknown:
                raise DualArmError(f"argument 'variants': unknown {unknown}; expected {names}")
            chosen = [v for v in self.variants if v.name in variants]
        if self.plant == "network" and len(chosen) > 1:
            # Each variant starts from the scenario's start pose, and a real robot cannot be
            # put back there between runs.
            raise ConfigError(
                self.file,
                "variant",
                f"the network plant plays one variant per run, got {[v.name for v in chosen]}; "
                "choose one (dualarm-qp run --variant NAME)",
            )
        q0, rel, ref = self.start_configuration()
        runs = {}
        for var in chosen:
            runs[var.name] = self._run_variant(var, q0, rel, ref, progress)
        return ScenarioResult(self, runs)

    def with_plant(self, plant: str | None = None, options: dict | None = None) -> Scenario:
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

    def _run_variant(self, var, q0, rel, ref, progress) -> RunResult:
        system, dt, n = self.system, self.dt, self.ticks
        ctrl = var.controller.build(system, dt, with_reference=ref is not None)
        nv, nq = system.nv, system.nq
        vlo, vhi = system.velocity_limits()
        names = system.velocity_names
        windows = self.velocity_windows()
        ref_mask = np.asarray(var.controller.reference.axis_weights[3:]) > 0
        log = _empty_log(n, nq, nv, names, vlo, vhi)
        if ctrl.collision is not None:
            log.security_distance = ctrl.collision.config.d_s
        plant = self.make_plant()
        wall0 = time.perf_counter()
        try:
            plant.reset(q0)
            fault = self._loop(ctrl, plant, log, windows, ref_mask, rel, ref, var, progress)
        finally:
            plant.close()
        metrics = compute_metrics(self, var, log, system, time.perf_counter() - wall0)
        metrics["plant_fault"] = fault
        return RunResult(var.name, log, metrics)

    def make_plant(self):
        """A fresh plant of this scenario's kind (and its held object, if any)."""
        from dualarm_qp.plants.registry import make_plant

        options = dict(self.plant_options)
        if self.held_object is not None:
            options["held_object"] = self.held_object
        try:
            return make_plant(self.plant, self.system, self.dt, **options)
        except TypeError as exc:  # an option the plant does not take
            raise ConfigError(self.file, "plant_options", str(exc)) from None
        except ConfigError:
            raise
        except DualArmError as exc:  # a bad option value
            raise ConfigError(self.file, "plant_options", str(exc)) from None

    def _loop(self, ctrl, plant, log, windows, ref_mask, rel, ref, var, progress) -> str | None:
        """The closed loop; returns the plant's first fault message, if any (its ticks are
        logged as plant_fault)."""
        system, dt, n = self.system, self.dt, self.ticks
        fault = None
        nv = system.nv
        kin = ctrl.kin
        imposed_now: dict[int, float] = {}
        for k in range(n):
            t = k * dt
            q, v_meas, _ = plant.read()
            T23, tw23 = rel.sample(t)
            ctrl.set_relative_target(T23, tw23)
            if ref is not None:
                T02, tw02 = ref.sample(t)
                ctrl.set_reference_target(T02, tw02)
            new = imposed_velocities(windows, t, nv)
            for i in imposed_now.keys() - new.keys():
                ctrl.set_joint_velocity(i, None)
            for i, val in new.items():
                ctrl.set_joint_velocity(i, val)
            imposed_now = new
            if plant.fault is None:
                v = ctrl.step(q)
            else:
                fault = fault or plant.fault
                v = ctrl.stop(q, plant.fault)
            info = ctrl.last
            # Errors against the scenario's own target, from the kinematics step() computed at q.
            log.t[k] = t
            log.q[k] = q
            log.v[k] = v
            log.relative_target[k] = pin.SE3ToXYZQUAT(T23)
            log.relative_position_error[k] = np.linalg.norm(kin.p23 - T23.translation)
            log.relative_rotation_error[k] = np.linalg.norm(pin.log3(T23.rotation.T @ kin.R23))
            if ref is not None:
                log.reference_target[k] = pin.SE3ToXYZQUAT(T02)
                log.reference_position_error[k] = np.linalg.norm(kin.a.p_we - T02.translation)
                e = pin.log3(T02.rotation.T @ kin.a.R_we)
                log.reference_rotation_error[k] = np.linalg.norm(e[ref_mask])
            # A status this table does not know is no "ok": it is logged as a failed solve.
            log.status[k] = STATUSES.index(info.status) if info.status in STATUSES else 2
            log.min_distance[k] = info.min_distance
            log.solve_time[k] = info.solve_time
            log.tick_time[k] = info.tick_time
            for i in new:
                log.imposed[k, i] = True
            log.base_a[k] = _base_pose(system, kin.a)
            log.base_b[k] = _base_pose(system, kin.b)
            log.ee_a[k] = kin.a.p_we
            log.tool_b[k] = kin.b.p_we
            log.v_measured[k] = v_meas
            log.saturations[k] = plant.saturations
            if plant.internal_wrench is not None:
                log.internal_wrench[k] = plant.internal_wrench
            plant.send(v)
            plant.advance(dt)
            if progress is not None and (k % 100 == 0 or k == n - 1):
                progress(var.name, k + 1, n)
        return fault


def _base_pose(system: DualArmSystem, st) -> np.ndarray:
    """(x, y, yaw) of a robot's base, from its arm root {1} (mount offsets are vertical)."""
    R = st.R_w1
    return np.array([st.p_w1[0], st.p_w1[1], math.atan2(R[1, 0], R[0, 0])])


def _empty_log(n, nq, nv, names, vlo, vhi) -> TickLog:
    nan = np.full
    return TickLog(
        t=np.zeros(n),
        q=np.zeros((n, nq)),
        v=np.zeros((n, nv)),
        relative_target=np.zeros((n, 7)),
        reference_target=nan((n, 7), np.nan),
        relative_position_error=np.zeros(n),
        relative_rotation_error=np.zeros(n),
        reference_position_error=nan(n, np.nan),
        reference_rotation_error=nan(n, np.nan),
        status=np.zeros(n, dtype=np.int8),
        solve_time=np.zeros(n),
        tick_time=np.zeros(n),
        imposed=np.zeros((n, nv), dtype=bool),
        base_a=np.zeros((n, 3)),
        base_b=np.zeros((n, 3)),
        ee_a=np.zeros((n, 3)),
        tool_b=np.zeros((n, 3)),
        velocity_names=list(names),
        v_lower=vlo,
        v_upper=vhi,
        v_measured=np.zeros((n, nv)),
        saturations=np.zeros(n, dtype=np.int64),
        internal_wrench=np.full((n, 6), np.nan),
        min_distance=np.full(n, np.inf),
    )


# -- metrics ------------------------------------------------------------------------------------
def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else None


def _max(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _scaled(x: float | None, k: float) -> float | None:
    return None if x is None else x * k


def compute_metrics(
    scenario: Scenario, var: Variant, log: TickLog, system: DualArmSystem, wall: float
) -> dict[str, Any]:
    """The metrics of one run. Errors run over the metrics window; RMS is over ticks of the
    instantaneous error norm. Limit violations count (tick, component) pairs outside the
    velocity or position limits by more than 1e-9, excluding imposed components."""
    t = log.t
    lo_t, hi_t = scenario.metrics_window or (0.0, scenario.duration)
    win = (t >= lo_t - 1e-12) & (t <= hi_t + 1e-12)
    deg = 180.0 / math.pi
    rp, rr = log.relative_position_error[win], log.relative_rotation_error[win]
    fp, fr = log.reference_position_error[win], log.reference_rotation_error[win]
    tol = 1e-9
    free_v = ~log.imposed
    v_bad = ((log.v > log.v_upper + tol) | (log.v < log.v_lower - tol)) & free_v
    qlo, qhi = system.position_limits()
    # A joint whose velocity was ever imposed may leave its position range: it is excluded.
    ever = log.imposed.any(axis=0)
    q_names = system.position_names
    q_excl = np.array([q_names[i] in _imposed_names(log, ever) for i in range(system.nq)])
    q_bad = ((log.q > qhi + tol) | (log.q < qlo - tol)) & ~q_excl
    bad_names = sorted(
        {log.velocity_names[i] for i in np.flatnonzero(v_bad.any(axis=0))}
        | {q_names[i] for i in np.flatnonzero(q_bad.any(axis=0))}
    )
    counts = {s: int(np.sum(log.status == i)) for i, s in enumerate(STATUSES)}
    counts = {s: c for s, c in counts.items() if c}
    opts = var.controller
    solve_ms = log.solve_time * 1e3
    # Under a plant with dynamics: how far the measured velocity was from the command the
    # tick before (the kinematic plant: 0), and what a held object felt.
    dv = log.v_measured[1:] - log.v[:-1]
    w = log.internal_wrench[win]
    held = bool(w.size) and bool(np.isfinite(w).all())
    dmin = log.min_distance[np.isfinite(log.min_distance)] if log.min_distance.size else None
    d_s = log.security_distance
    f_int = np.linalg.norm(w[:, :3], axis=1) if held else None
    tau_int = np.linalg.norm(w[:, 3:], axis=1) if held else None
    return {
        "variant": var.name,
        "hierarchy": opts.hierarchy,
        "form": opts.form,
        "solver": opts.solver if opts.hierarchy != "eq18" else "pinv",
        "dt": scenario.dt,
        "duration": scenario.duration,
        "ticks": len(t),
        "metrics_window": [lo_t, hi_t],
        "relative_position_rms_mm": _scaled(_rms(rp), 1e3),
        "relative_position_max_mm": _scaled(_max(rp), 1e3),
        "relative_rotation_rms_deg": _scaled(_rms(rr), deg),
        "relative_rotation_max_deg": _scaled(_max(rr), deg),
        "reference_position_rms_mm": _scaled(_rms(fp), 1e3),
        "reference_position_max_mm": _scaled(_max(fp), 1e3),
        "reference_rotation_rms_deg": _scaled(_rms(fr), deg),
        "reference_rotation_max_deg": _scaled(_max(fr), deg),
        "final_relative_position_mm": float(log.relative_position_error[-1] * 1e3),
        "limit_violations": int(v_bad.sum() + q_bad.sum()),
        "velocity_limit_violations": int(v_bad.sum()),
        "position_limit_violations": int(q_bad.sum()),
        "violating_components": bad_names,
        "imposed_components": [log.velocity_names[i] for i in np.flatnonzero(ever)],
        "max_velocity_fraction": _max_fraction(log, free_v),
        "solve_time_median_ms": float(np.median(solve_ms)),
        "solve_time_p99_ms": float(np.percentile(solve_ms, 99)),
        "tick_time_median_ms": float(np.median(log.tick_time) * 1e3),
        "status_counts": counts,
        "task_unmet": counts.get("task_unmet", 0) > 0,
        "task_unmet_ticks": counts.get("task_unmet", 0),
        "solver_failures": counts.get("solver_failed", 0) + counts.get("solver_timeout", 0),
        "deadline_holds": counts.get("deadline_hold", 0),
        # The closest any collision pair came (None: none within d_i all run, or avoidance
        # off), the ticks it was inside d_s by more than 0.1 mm (the damper settles on d_s to
        # microns), and the ticks the controller reported as a breach (more than 1 mm).
        "min_distance_mm": float(dmin.min() * 1e3) if dmin is not None and dmin.size else None,
        "ticks_inside_d_s": int(np.sum(log.min_distance < d_s - 1e-4)) if d_s == d_s else 0,
        "collision_breach_ticks": counts.get("collision_breach", 0),
        "base_a_travel_m": _travel(log.base_a),
        "base_b_travel_m": _travel(log.base_b),
        "base_a_yaw_change_deg": float(np.ptp(np.unwrap(log.base_a[:, 2])) * deg),
        "base_b_yaw_change_deg": float(np.ptp(np.unwrap(log.base_b[:, 2])) * deg),
        "plant": scenario.plant,
        "velocity_tracking_rms": float(np.sqrt(np.mean(dv**2))) if dv.size else 0.0,
        "torque_saturations": int(log.saturations[-1]) if log.saturations.size else 0,
        "internal_force_rms_n": _rms(f_int) if held else None,
        "internal_force_max_n": _max(f_int) if held else None,
        "internal_torque_rms_nm": _rms(tau_int) if held else None,
        "internal_torque_max_nm": _max(tau_int) if held else None,
        "wall_time_s": wall,
    }


def _travel(xy_yaw: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(xy_yaw[:, :2], axis=0), axis=1)))


def _max_fraction(log: TickLog, free_v: np.ndarray) -> float:
    """Largest |v_i| / limit_i over free components (1.0: at the limit)."""
    lim = np.maximum(np.abs(log.v_upper), 1e-12)
    frac = np.where(free_v, np.abs(log.v) / lim, 0.0)
    return float(frac.max()) if frac.size else 0.0


def _imposed_names(log: TickLog, ever: np.ndarray) -> set[str]:
    return {log.velocity_names[i] for i in np.flatnonzero(ever)}


# -- settling onto the t = 0 targets ------------------------------------------------------------
def settle(
    system: DualArmSystem,
    q: np.ndarray,
    rel: PoseTrajectory,
    ref: PoseTrajectory | None,
    options: ControllerOptions,
    file: Path,
    dt: float = 0.01,
    max_ticks: int = 3000,
) -> np.ndarray:
    """Converge from ``q`` onto the targets at t = 0 with a weighted QP (limits on): the
    configuration the robots start from, at rest."""
    opts = dataclasses.replace(
        options,
        hierarchy="weighted",
        form="exact",
        solver="daqp",  # deterministic to the last bit: the start is reproducible
        acceleration_limit=False,
        solve_timeout=None,
        tick_budget=None,
        limits=LIMIT_NAMES,
        posture_weight=0.0,  # no pull toward neutral: the tasks alone decide, and v -> 0
        relative=dataclasses.replace(options.relative, gain=20.0, max_target_speed=(0.5, 1.0)),
        reference=dataclasses.replace(options.reference, gain=20.0, max_target_speed=(0.5, 1.0)),
    )
    ctrl = opts.build(system, dt, with_reference=ref is not None)
    T23, _ = rel.sample(0.0)
    T02 = ref.sample(0.0)[0] if ref is not None else None
    ctrl.set_relative_target(T23)
    if T02 is not None:
        ctrl.set_reference_target(T02)
    mask = np.asarray(options.reference.axis_weights) > 0
    for _ in range(max_ticks):
        v = ctrl.step(q)
        q = system.integrate(q, v, dt)
        kin = ctrl.kin
        E = pin.log6(T23.actInv(pin.SE3(kin.R23, kin.p23))).vector
        err = np.abs(E).max()
        if T02 is not None:
            e2 = pin.log6(T02.actInv(pin.SE3(kin.a.R_we, kin.a.p_we))).vector
            err = max(err, np.abs(e2[mask]).max())
        if err < 1e-9 and np.abs(v).max() < 1e-7:
            return q
    raise ConfigError(
        file,
        "initial.settle",
        f"could not settle onto the t = 0 targets (error {err:.2e} after {max_ticks * dt:.0f} s); "
        "expected a reachable start",
    )


# -- the loader ---------------------------------------------------------------------------------
class _Reader:
    """Typed access to one TOML table, with errors naming the file and the dotted key."""

    def __init__(self, file: Path, table: dict, prefix: str = ""):
        self.file, self.table, self.prefix = file, table, prefix
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.prefix}{k}"

    def error(self, k: str | None, message: str) -> ConfigError:
        return ConfigError(
            self.file, self.key(k) if k else (self.prefix.rstrip(".") or None), message
        )

    def has(self, k: str) -> bool:
        return k in self.table

    def raw(self, k: str, default=None):
        self.used.add(k)
        return self.table.get(k, default)

    def number(self, k, default=None, *, positive=False, nonneg=False, required=False) -> float:
        if k not in self.table:
            if required:
                raise self.error(k, "missing; expected a number")
            self.used.add(k)
            return default
        x = self.raw(k)
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise self.error(k, f"expected a finite number, got {x!r}")
        if not abs(x) <= MAX_MAGNITUDE:
            raise self.error(k, f"expected a number within +-{MAX_MAGNITUDE:g}, got {x!r}")
        if positive and not x > 0:
            raise self.error(k, f"expected a number > 0, got {x!r}")
        if nonneg and not x >= 0:
            raise self.error(k, f"expected a number >= 0, got {x!r}")
        return float(x)

    def integer(self, k, default) -> int:
        x = self.raw(k, default)
        if isinstance(x, bool) or not isinstance(x, int):
            raise self.error(k, f"expected an integer, got {x!r}")
        if not abs(x) <= MAX_MAGNITUDE:
            raise self.error(k, f"expected an integer within +-{MAX_MAGNITUDE:g}, got {x!r}")
        return x

    def string(self, k, default=None, choices=None, required=False) -> str:
        if k not in self.table and required:
            raise self.error(k, "missing; expected a string")
        x = self.raw(k, default)
        if x is None:
            return None
        if not isinstance(x, str):
            raise self.error(k, f"expected a string, got {x!r}")
        if choices is not None and x not in choices:
            raise self.error(k, f"expected one of {list(choices)}, got {x!r}")
        return x

    def boolean(self, k, default) -> bool:
        x = self.raw(k, default)
        if not isinstance(x, bool):
            raise self.error(k, f"expected true or false, got {x!r}")
        return x

    def vector(self, k, n=None, default=None, nonneg=False) -> np.ndarray | None:
        if k not in self.table:
            self.used.add(k)
            return default
        x = self.raw(k)
        ok = isinstance(x, (list, tuple)) and all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and abs(e) <= MAX_MAGNITUDE
            for e in x
        )
        if not ok or (n is not None and len(x) != n):
            size = f"{n} " if n is not None else ""
            raise self.error(
                k, f"expected a list of {size}finite numbers within +-{MAX_MAGNITUDE:g}, got {x!r}"
            )
        arr = np.asarray(x, dtype=float)
        if nonneg and np.any(arr < 0):
            raise self.error(k, f"expected numbers >= 0, got {x!r}")
        return arr

    def matrix(self, k, cols, default=None) -> np.ndarray | None:
        if k not in self.table:
            self.used.add(k)
            return default
        x = self.raw(k)
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            arr = None
        bad = arr is None or arr.ndim != 2 or arr.shape[1] != cols
        if bad or not np.all(np.abs(arr) <= MAX_MAGNITUDE):  # NaN and inf fail this too
            raise self.error(k, f"expected a list of [{', '.join('xyz'[:cols])}] rows, got {x!r}")
        return arr

    def sub(self, k, required=False) -> _Reader | None:
        if k not in self.table:
            if required:
                raise self.error(k, "missing; expected a table")
            self.used.add(k)
            return None
        x = self.raw(k)
        if not isinstance(x, dict):
            raise self.error(k, f"expected a table, got {x!r}")
        return _Reader(self.file, x, f"{self.prefix}{k}.")

    def tables(self, k) -> list[_Reader]:
        x = self.raw(k, [])
        if not isinstance(x, list) or not all(isinstance(e, dict) for e in x):
            raise self.error(k, f"expected an array of tables ([[{self.key(k)}]]), got {x!r}")
        return [_Reader(self.file, e, f"{self.prefix}{k}[{i}].") for i, e in enumerate(x)]

    def done(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise self.error(extra[0], f"unknown key; expected one of {sorted(self.used)}")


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


def load_scenario(path: str | Path) -> Scenario:
    """Parse and check a scenario file (a path, or a shipped scenario's name); a bad file is
    a :class:`~dualarm_qp.errors.ConfigError` naming the file and the key."""
    file = resolve_scenario(path)
    data = load_toml(file, "scenario file")  # size, UTF-8, syntax, depth, 64-bit integers
    top = _Reader(file, data)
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
    return Scenario(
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
    )


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _window(r: _Reader, duration: float) -> tuple[float, float]:
    start = r.number("start", 0.0, nonneg=True)
    end = r.number("end", duration, positive=True)
    if end <= start:
        raise r.error("end", f"expected end > start ({start}), got {end}")
    if end > duration + 1e-9:
        raise r.error("end", f"expected end <= the scenario's duration ({duration}), got {end}")
    return start, end


def _pose_channel(top: _Reader, key: str, types, duration, required) -> PoseTrajectory | None:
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


def _task(r: _Reader | None, gain: float, relative: bool, dt: float) -> TaskOptions:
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
    r = _Reader(file, table, prefix)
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
