"""Playing a scenario: a checked scenario file -> a closed-loop run -> per-tick log and metrics.

``Scenario.load(path).run()`` plays a scenario (the file format and its checks:
[`dualarm_qp.tools.scenario_file`][dualarm_qp.tools.scenario_file]) and returns a `ScenarioResult`:
one `RunResult` (per-tick [`TickLog`][dualarm_qp.tools.scenario.TickLog] and a metrics dict,
[`compute_metrics`][dualarm_qp.tools.scenario.compute_metrics]) per variant, each on a fresh plant
(`dualarm_qp.plants.registry.PLANTS`) from the same start
([`Scenario.start_configuration`][dualarm_qp.tools.scenario.Scenario.start_configuration]; with
``[initial] settle``, first converged onto the t = 0 targets by
[`settle`][dualarm_qp.tools.scenario.settle]).

Imposed velocities (spins, base drives and holds) go through
[`set_joint_velocity`][dualarm_qp.control.controller.Controller.set_joint_velocity]; they are
excluded from the limit violation counts. Trajectory targets are continuous, so by default the tasks
follow them exactly (``max_target_speed`` unset) with their feed-forward twist.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.control.trajectory import PoseTrajectory, imposed_velocities
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.system import DualArmSystem
from dualarm_qp.tools.scenario_file import (
    LIMIT_NAMES,
    MAX_TICKS,
    ControllerOptions,
    ScenarioFile,
    Variant,
    gripper_command,
)

STATUSES = (
    "ok", "task_unmet", "solver_failed", "solver_timeout", "hold", "idle", "plant_fault",
    "collision_breach", "deadline_hold",
)  # fmt: skip


# -- the record of a run ------------------------------------------------------------------------
@dataclass
class TickLog:
    """Every tick of one run, as arrays (row k: the state at ``t[k]`` and the command sent).

    Saved with [`save`][dualarm_qp.tools.scenario.TickLog.save] as an ``.npz``; quaternions are
    ``(x, y, z, w)``.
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
    # (N, 2) the grippers (A, B), 0 open .. 1 closed, NaN for an arm without one: the command
    # the controller sent the plant (ctrl.last.gripper_command) and the plant's measured value
    # (plant.read_gripper(), NaN where the plant measures none), both at t
    gripper_command: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    gripper_value: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # Free boxes ([[box]], mujoco), (N, n_boxes, ...) at t: centre in the world (m); held, bits
    # 1 = A's jaws, 2 = B's jaws on it; its centre in A's end-effector / B's tool frame (m);
    # the net contact force of each hand's fingers on it (N, world axes)
    object_position: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    object_held: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int8))
    object_in_hand: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2, 3)))
    object_force: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2, 3)))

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


SEED_SHIFT = 0.02  # m: a seed moves a box's start up to this in x and y
SEED_YAW = math.radians(15.0)  # and turns it up to this about world z


def _displace(p: np.ndarray, c: np.ndarray, d: np.ndarray, yaw: float) -> np.ndarray:
    """``p`` turned by ``yaw`` about the vertical through ``c``, then moved by ``(d, 0)``."""
    R = pin.utils.rotate("z", yaw)
    return c + R @ (p - c) + np.r_[d, 0.0]


class FollowedTrajectory:
    """A world-frame pose channel that follows a box's seeded displacement: each sample turned
    by ``s * yaw`` about the vertical through the box's file position ``c`` and moved by
    ``s * (d, 0)``, with ``s`` the min-jerk blend from 0 at ``t0`` to 1 at ``t1`` (the twist
    carries the blend's own motion)."""

    def __init__(self, inner: PoseTrajectory, c, d, yaw: float, t0: float, t1: float):
        self.inner, self.c, self.d, self.yaw = inner, np.asarray(c, float), np.r_[d, 0.0], yaw
        self.t0, self.t1 = t0, t1

    def sample(self, t: float) -> tuple[pin.SE3, np.ndarray]:
        """``(target pose, feed-forward twist [d/dt p; w])`` at time ``t``."""
        from dualarm_qp.control.trajectory import time_scaling

        T, tw = self.inner.sample(t)
        u = min(1.0, max(0.0, (t - self.t0) / (self.t1 - self.t0)))
        s, ds = time_scaling(u)
        ds = ds / (self.t1 - self.t0) if 0.0 < u < 1.0 else 0.0
        R = pin.utils.rotate("z", s * self.yaw)
        r = R @ (T.translation - self.c)
        z = np.array([0.0, 0.0, 1.0])
        v = R @ tw[:3] + ds * (self.yaw * np.cross(z, r) + self.d)
        w = R @ tw[3:] + ds * self.yaw * z
        return pin.SE3(R @ T.rotation, self.c + r + s * self.d), np.r_[v, w]


# -- the closed loop ---------------------------------------------------------------------------
@dataclass
class Scenario(ScenarioFile):
    """A scenario that plays: a [`ScenarioFile`][dualarm_qp.tools.scenario_file.ScenarioFile] (every
    field and [`load`][dualarm_qp.tools.scenario_file.ScenarioFile.load] are that class's) with the
    closed loop. Build with ``Scenario.load(path)``; change ``dt``, ``duration``, ``metrics_window``
    or ``variants`` with `dataclasses.replace`."""

    # -- playback ----------------------------------------------------------------------------
    def start_configuration(self) -> tuple[np.ndarray, PoseTrajectory, PoseTrajectory | None]:
        """The start q and both pose channels with their origins filled in."""
        system = self.system
        q0 = system.neutral() if self.initial_q is None else self.initial_q.copy()
        rel = self.relative.with_origin(system.relative_pose(q0))
        ref = self.reference.with_origin(system.reference_pose(q0)) if self.reference else None
        if self.settle:
            q0 = settle(system, q0, rel, ref, self.variants[0].controller, self.file)
        if ref is not None and self.follow is not None:
            name, t0, t1 = self.follow
            k = [b["name"] for b in self.boxes].index(name)
            d, yaw = self.box_displacements()[k]
            ref = FollowedTrajectory(ref, self.boxes[k]["position"], d, yaw, t0, t1)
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
        (`dualarm_qp.plants.registry.PLANTS`; the file's ``[plant_options]`` then no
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

    def _run_variant(self, var, q0, rel, ref, progress) -> RunResult:
        system, dt, n = self.system, self.dt, self.ticks
        ctrl = var.controller.build(system, dt, with_reference=ref is not None)
        nv, nq = system.nv, system.nq
        vlo, vhi = system.velocity_limits()
        names = system.velocity_names
        windows = self.velocity_windows()
        ref_mask = np.asarray(var.controller.reference.axis_weights[3:]) > 0
        log = _empty_log(n, nq, nv, names, vlo, vhi, len(self.boxes))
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

    def with_seed(self, seed: int | None) -> Scenario:
        """This scenario with its boxes' starts moved by ``seed``
        ([`boxes_now`][dualarm_qp.tools.scenario.Scenario.boxes_now])."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise DualArmError(f"argument 'seed' must be an integer >= 0, got {seed!r}")
        return dataclasses.replace(self, seed=seed)

    def box_displacements(self) -> list[tuple[np.ndarray, float]]:
        """Per box, the seed's move of its start: ``(dxy (m), dyaw (rad))``, up to
        +-SEED_SHIFT in x and y and +-SEED_YAW about world z (zero without a seed)."""
        if self.seed is None:
            return [(np.zeros(2), 0.0) for _ in self.boxes]
        rng = np.random.default_rng(self.seed)
        out = []
        for _ in self.boxes:
            d = rng.uniform(-SEED_SHIFT, SEED_SHIFT, 2)
            out.append((d, float(rng.uniform(-SEED_YAW, SEED_YAW))))
        return out

    def boxes_now(self) -> list[dict]:
        """The boxes as this run places them: the file's, each moved by the seed's displacement
        (its centre by dxy, its yaw by dyaw); a box's goal moves with it, rigidly about the
        box's file position, so the task keeps its shape (its goal stays as far away)."""
        out = []
        for box, (d, yaw) in zip(self.boxes, self.box_displacements(), strict=True):
            b = dict(box)
            c = np.asarray(box["position"], float)
            b["position"] = c + np.r_[d, 0.0]
            b["yaw"] = box["yaw"] + yaw
            if box["goal"] is not None:
                b["goal"] = _displace(np.asarray(box["goal"], float), c, d, yaw)
            out.append(b)
        return out

    def make_plant(self):
        """A fresh plant of this scenario's kind (and its held object, if any)."""
        from dualarm_qp.plants.registry import make_plant

        options = dict(self.plant_options)
        if self.held_object is not None:
            options["held_object"] = self.held_object
        if self.boxes:
            options["objects"] = [
                {k: v for k, v in b.items() if k != "goal"} for b in self.boxes_now()
            ]
        if self.table is not None:
            options["table"] = self.table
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
        channels = [
            (arm, segs, ctrl.grippers.motions[i].gripper.start)
            for i, (arm, segs) in enumerate(zip("ab", self.gripper_segments, strict=True))
            if segs
        ]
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
            for arm, segs, initial in channels:
                ctrl.set_gripper(arm, gripper_command(segs, t, initial))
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
            log.gripper_command[k] = info.gripper_command
            log.gripper_value[k] = plant.read_gripper()
            if self.boxes:
                ob = plant.object_states()
                log.object_position[k] = ob["position"]
                log.object_held[k] = ob["held"]
                log.object_in_hand[k] = ob["in_hand"]
                log.object_force[k] = ob["force"]
            plant.send(v)
            plant.send_gripper(info.gripper_command)
            plant.advance(dt)
            if progress is not None and (k % 100 == 0 or k == n - 1):
                progress(var.name, k + 1, n)
        return fault


def load_scenario(path: str | Path) -> Scenario:
    """``Scenario.load(path)``: parse and check a scenario file (a path, or a shipped
    scenario's name); a bad file is a [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file
    and the key."""
    return Scenario.load(path)


def _base_pose(system: DualArmSystem, st) -> np.ndarray:
    """(x, y, yaw) of a robot's base, from its arm root {1} (mount offsets are vertical)."""
    R = st.R_w1
    return np.array([st.p_w1[0], st.p_w1[1], math.atan2(R[1, 0], R[0, 0])])


def _empty_log(n, nq, nv, names, vlo, vhi, n_boxes=0) -> TickLog:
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
        gripper_command=np.full((n, 2), np.nan),
        gripper_value=np.full((n, 2), np.nan),
        object_position=np.full((n, n_boxes, 3), np.nan),
        object_held=np.zeros((n, n_boxes), np.int8),
        object_in_hand=np.full((n, n_boxes, 2, 3), np.nan),
        object_force=np.full((n, n_boxes, 2, 3), np.nan),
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
        **object_metrics(scenario, log),
    }


DROP_HEIGHT = 0.01  # m: a box released this far below where a hand let go of it has fallen
GOAL_RADIUS = 0.01  # m: a box within this of its goal at the end has arrived
HOLD_GAP = 0.05  # s: a hand's contacts broken for less than this are still one hold


def object_metrics(scenario: Scenario, log: TickLog) -> dict[str, Any]:
    """The metrics of a run with boxes (none: {}). Per box (``objects``) and over all of them:
    ``object_success`` (it ends within 1 cm of its goal and was never dropped),
    ``object_final_error_mm`` (to its goal), ``object_max_slip_mm`` (the largest motion of its
    centre in the hand that holds it, from where it sat when that hand's jaws closed on it, over
    each hold; a break in the contacts shorter than HOLD_GAP does not end a hold),
    ``object_dropped`` (after a hand held it, it was held by none and more than 1 cm below where
    it was let go), and ``internal_force_rms_n`` /
    ``internal_force_max_n``, ``|f_A - f_B| / 2`` of the two hands' contact forces on it while
    both hold it."""
    if not scenario.boxes:
        return {}
    per = {}
    forces = []
    for k, box in enumerate(scenario.boxes_now()):
        pos, held = log.object_position[:, k], log.object_held[:, k]
        slip = 0.0
        gap = max(1, round(HOLD_GAP / scenario.dt))
        for arm in (0, 1):
            mine = (held >> arm) & 1 == 1
            start, last = None, -gap - 1
            for i in np.flatnonzero(mine):
                # A hold goes on across a break in the contacts shorter than HOLD_GAP (a pad
                # chattering): the slip is measured from where the box sat when it began.
                if i - last > gap:
                    start = i
                last = i
                d = log.object_in_hand[i, k, arm] - log.object_in_hand[start, k, arm]
                slip = max(slip, float(np.linalg.norm(d)))
        dropped, last_z, ever = False, None, False
        for i in range(len(held)):
            if held[i]:
                ever, last_z = True, pos[i, 2]
            elif ever and pos[i, 2] < last_z - DROP_HEIGHT:
                dropped = True
                break
        both = held == 3
        f = log.object_force[both, k]
        f_int = np.linalg.norm(f[:, 0] - f[:, 1], axis=1) / 2 if f.size else np.zeros(0)
        forces.append(f_int)
        goal = box["goal"]
        err = None if goal is None else float(np.linalg.norm(pos[-1] - goal))
        per[box["name"]] = {
            "object_success": None if err is None else bool(err <= GOAL_RADIUS and not dropped),
            "object_final_error_mm": None if err is None else err * 1e3,
            "object_max_slip_mm": slip * 1e3,
            "object_dropped": dropped,
            "held_by_a_s": float(np.sum(held & 1) * scenario.dt),
            "held_by_b_s": float(np.sum(held >> 1 & 1) * scenario.dt),
            "held_by_both_s": float(np.sum(both) * scenario.dt),
        }
    f_all = np.concatenate(forces)
    rows = per.values()
    errs = [r["object_final_error_mm"] for r in rows if r["object_final_error_mm"] is not None]
    out = {
        "object_success": all(r["object_success"] is not False for r in rows) if errs else None,
        "object_final_error_mm": max(errs) if errs else None,
        "object_max_slip_mm": max(r["object_max_slip_mm"] for r in rows),
        "object_dropped": any(r["object_dropped"] for r in rows),
        "objects": per,
    }
    if f_all.size:  # the boxes' contact squeeze replaces the held box's (there is none)
        out["internal_force_rms_n"] = _rms(f_all)
        out["internal_force_max_n"] = _max(f_all)
    return out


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
