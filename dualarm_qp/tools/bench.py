"""``dualarm-qp bench``: the controller's tick against pink on the same work, and the floor.

One fixed teleoperation workload (:class:`Workload`): the default 18-DoF system, a relative
target drawing a circle in A's end-effector frame {2} while rocking about the tool axis, and a
reference target (A's end-effector in the world) drawing a slower circle, both with
feed-forward; posture, base regularisation and damping; joint position, joint velocity and
base velocity limits. Every row runs that workload in closed loop (``q <- integrate(q, v, dt)``)
and times one *tick*: setting both targets and computing ``v`` from ``q``.

Rows:

- ``ours <hierarchy> <solver>``: :class:`~dualarm_qp.control.controller.Controller` for each solver
  (proxsuite, daqp, osqp) and hierarchy (weighted, strict), with collision avoidance off
  (``collision=False``: pink's problem has none); one more row, ``... +collision``, is the
  default controller with it on, to show what it costs;
- ``pink <solver>``: pink's ``solve_ik`` (daqp and proxqp) on ONE Pinocchio model holding both
  robots (:func:`combined_model`), with the same tasks, weights and limits
  (:class:`PinkRunner`; the mapping is written there);
- ``floor ...``: Pinocchio kinematics and Jacobians of both arms only, and the QP solve only
  (the weighted controller's own QPs replayed into a warm-started dense proxsuite QP, and
  into daqp); and a fixed piece of numpy work about as long as our tick, whose p99 / median
  is the machine's own jitter (:class:`JitterFloor`).

Timing is ``time.perf_counter_ns`` around each tick (and, for ours and pink, around the part
after the targets are set: the "step"), after a warm-up; the rows are run in
interleaved rounds so that a load change on a shared machine hits every row alike. The
garbage collector stays on (a real control loop has it too); p99 and max show its cost.

"Same work, shown" (:func:`agreement`): our weighted controller and pink, from the same state,
with the same targets (no feed-forward: pink's tasks have none), must give the same velocity
and the same task errors after N ticks.
"""

from __future__ import annotations

import gc
import inspect
import json
import math
import os
import platform
import sys
import tempfile
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.control.controller import Controller
from dualarm_qp.control.tasks import (
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
)
from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.preset import load_system
from dualarm_qp.robot import Robot, make_base
from dualarm_qp.system import DualArmSystem

DT = 1e-3
SOLVERS = ("proxsuite", "daqp", "osqp")
HIERARCHIES = ("weighted", "strict")
PINK_SOLVERS = ("daqp", "proxqp")
DEFAULT_TICKS = 3000
WARMUP = 300
ROUNDS = 10
# Agreement of our weighted solution and pink's (see :func:`agreement`).
AGREE_TICKS = 500
AGREE_TOL_V = 1e-6  # max |v_ours - v_pink| on any tick, rad/s or m/s
AGREE_TOL_ERR = 1e-7  # |task error ours - task error pink| after AGREE_TICKS, m or rad
MEMORY_TOL_BYTES = 64 * 1024  # traced change over the --memory run that still counts as none
# The circle's tracking (see :func:`circle_tracking`): one turn of the reference circle.
CIRCLE_TICKS = 4000


# -- the workload --------------------------------------------------------------------------
@dataclass
class Workload:
    """The teleop targets, a function of the tick index ``k`` (so 100k ticks need no table).

    Relative target (B's tool in A's end-effector frame {2}): the start pose moved on a circle
    of ``rel_radius`` in {2}'s x-y plane (perpendicular to A's tool axis) at ``rel_hz``, rocking
    about its own z axis (B's tool axis) by ``rel_rock`` rad at the same frequency. Reference
    target (A's end-effector in the world): the start pose moved on a circle of ``ref_radius``
    in the world x-z plane at ``ref_hz``. Feed-forward twists are the exact derivatives.
    """

    T23_0: pin.SE3
    T02_0: pin.SE3
    dt: float = DT
    rel_radius: float = 0.05
    rel_hz: float = 0.5
    rel_rock: float = 0.2
    ref_radius: float = 0.03
    ref_hz: float = 0.25
    feedforward: bool = True
    _tw23: np.ndarray = field(default_factory=lambda: np.zeros(6))
    _tw02: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @classmethod
    def for_system(cls, system: DualArmSystem, **kw) -> Workload:
        q0 = system.neutral()
        return cls(system.relative_pose(q0), system.reference_pose(q0), **kw)

    def targets(self, k: int):
        """``(T23, twist23 | None, T02, twist02 | None)`` for tick ``k``."""
        t = k * self.dt
        w1 = 2 * math.pi * self.rel_hz
        c, s = math.cos(w1 * t), math.sin(w1 * t)
        r = self.rel_radius
        R0, p0 = self.T23_0.rotation, self.T23_0.translation
        ang = self.rel_rock * s
        dang = self.rel_rock * w1 * c
        ca, sa = math.cos(ang), math.sin(ang)
        Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
        T23 = pin.SE3(R0 @ Rz, p0 + np.array([r * (c - 1.0), r * s, 0.0]))
        w2 = 2 * math.pi * self.ref_hz
        c2, s2 = math.cos(w2 * t), math.sin(w2 * t)
        rr = self.ref_radius
        T02 = pin.SE3(
            self.T02_0.rotation, self.T02_0.translation + np.array([rr * (c2 - 1.0), 0.0, rr * s2])
        )
        if not self.feedforward:
            return T23, None, T02, None
        tw23, tw02 = self._tw23, self._tw02
        tw23[:3] = (-r * w1 * s, r * w1 * c, 0.0)
        tw23[3:] = R0[:, 2] * dang  # d/dt R0 Rz(ang): angular velocity R0 e_z dang, in {2}
        tw02[:3] = (-rr * w2 * s2, 0.0, rr * w2 * c2)
        return T23, tw23, T02, tw02


# -- runners: one closed loop each, ``tick`` is what gets timed ------------------------------
class OursRunner:
    """Our controller in closed loop. ``record`` keeps copies of the tick's QP for the floor."""

    def __init__(
        self,
        system: DualArmSystem,
        workload: Workload,
        hierarchy: str = "weighted",
        solver: str | None = "proxsuite",
        tasks=None,
        name: str | None = None,
        record: int = 0,
        collision: bool | None = False,
        **options,
    ):
        params = inspect.signature(Controller).parameters
        if solver is None:  # the controller's default
            solver = params["solver"].default
        kw = {}
        if "collision" in params:
            if collision is None:  # the controller's default
                collision = params["collision"].default
            kw["collision"] = collision
        self.collision = bool(kw.get("collision", False))
        self.solver = solver
        suffix = " +collision" if self.collision else ""
        self.name = name or f"ours {hierarchy} {solver}{suffix}"
        self.kind = "ours"
        self.system = system
        self.workload = workload
        self.ctrl = Controller(
            system, dt=workload.dt, tasks=tasks, hierarchy=hierarchy, solver=solver, **kw,
            **options,
        )  # fmt: skip
        self.has_ref = self.ctrl.reference_task is not None
        self.has_rel = self.ctrl.relative_task is not None
        self.plant = KinematicPlant(system)  # the loop's other side: q <- integrate(q, v, dt)
        self.v = np.zeros(system.nv)
        self.k = 0
        self.record = record
        self.qps: list[tuple[np.ndarray, ...]] = []

    def tick(self, tg) -> None:
        T23, tw23, T02, tw02 = tg
        c = self.ctrl
        if self.has_rel:
            c.set_relative_target(T23, tw23)
        if self.has_ref:
            c.set_reference_target(T02, tw02)
        self.mark = time.perf_counter_ns()  # targets set: the rest is the step
        self.v = c.step(self.q)

    def advance(self) -> None:
        if len(self.qps) < self.record:
            p = self.ctrl.problem
            self.qps.append((p.H.copy(), p.g.copy(), p.lo.copy(), p.hi.copy(), self.q.copy()))
        self.plant.send(self.v)
        self.plant.advance(self.workload.dt)
        self.k += 1

    @property
    def q(self) -> np.ndarray:
        return self.plant.q

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self.plant.reset(value)


def _prefixed(model: pin.Model, prefix: str) -> pin.Model:
    m = pin.Model(model)
    for i in range(1, m.njoints):
        m.names[i] = prefix + m.names[i]
    for i in range(m.nframes):
        f = m.frames[i]
        f.name = prefix + f.name
        m.frames[i] = f
    return m


@dataclass
class CombinedModel:
    """Both robots in one Pinocchio tree, and the maps between its (q, v) and ours.

    A mobile base is a planar joint (q = x, y, cos yaw, sin yaw; v = body vx, vy, w, the same
    coordinates as our omni base); a fixed base places the arm at ``placement * mount``.
    ``v_index[i]`` is the combined model's velocity index of our ``v[i]``.
    """

    model: pin.Model
    v_index: np.ndarray
    q_arm: list[tuple[int, int]]  # (our q index, combined q index) for arm joints
    bases: list[tuple[slice, int]]  # (our q slice x,y,yaw, combined idx_q) for mobile bases
    ee_a: str
    ee_b: str

    def to_q(self, q: np.ndarray) -> np.ndarray:
        qc = np.zeros(self.model.nq)
        for ours, theirs in self.q_arm:
            qc[theirs] = q[ours]
        for sl, iq in self.bases:
            x, y, yaw = q[sl]
            qc[iq : iq + 4] = (x, y, math.cos(yaw), math.sin(yaw))
        return qc

    def from_q(self, qc: np.ndarray, like: np.ndarray) -> np.ndarray:
        """Our q from the combined model's; arm joints and yaw windings not stored there come
        from ``like``."""
        q = like.copy()
        for ours, theirs in self.q_arm:
            q[ours] = qc[theirs]
        for sl, iq in self.bases:
            # The yaw angle nearest ``like``'s: both mean the same heading.
            yaw = math.atan2(qc[iq + 3], qc[iq + 2])
            ref = like[sl.start + 2]
            yaw = ref + math.remainder(yaw - ref, 2 * math.pi)
            q[sl] = (qc[iq], qc[iq + 1], yaw)
        return q

    def to_v(self, v: np.ndarray) -> np.ndarray:
        vc = np.zeros(self.model.nv)
        vc[self.v_index] = v
        return vc

    def from_v(self, vc: np.ndarray) -> np.ndarray:
        return vc[self.v_index]


def combined_model(system: DualArmSystem) -> CombinedModel:
    """One tree from the same URDFs, built with ``pin.appendModel`` (fixed and omni bases)."""
    model = pin.Model()
    for tag, robot in (("A_", system.robot_a), ("B_", system.robot_b)):
        if robot.base.kind == "omni":
            jid = model.addJoint(0, pin.JointModelPlanar(), pin.SE3.Identity(), tag + "base")
            frame = model.addFrame(
                pin.Frame(tag + "mount", jid, 0, robot.mount, pin.FrameType.OP_FRAME)
            )
            model = pin.appendModel(model, _prefixed(robot.model, tag), frame, pin.SE3.Identity())
        elif robot.base.kind == "fixed":
            x, y, yaw = robot.base.placement
            world_base = pin.SE3(pin.utils.rpyToMatrix(0, 0, yaw), np.array([x, y, 0.0]))
            model = pin.appendModel(model, _prefixed(robot.model, tag), 0, world_base * robot.mount)
        else:
            kind = robot.base.kind
            raise DualArmError(
                f"combined model: base '{kind}' has no Pinocchio joint (omni, fixed)"
            )
    v_index = np.zeros(system.nv, dtype=int)
    q_arm, bases = [], []
    parts = (
        ("A_", system.robot_a, system.q_slice_a.start, 0),
        ("B_", system.robot_b, system.q_slice_b.start, system.robot_a.nv),
    )
    for tag, robot, q0, v0 in parts:
        if robot.base.nv:
            j = model.joints[model.getJointId(tag + "base")]
            bases.append((slice(q0, q0 + 3), j.idx_q))
            v_index[v0 : v0 + 3] = range(j.idx_v, j.idx_v + 3)
            model.velocityLimit[j.idx_v : j.idx_v + 3] = robot.base.velocity_limits()
        for k, name in enumerate(robot.joint_names):
            j = model.joints[model.getJointId(tag + name)]
            q_arm.append((q0 + robot.base.nq + k, j.idx_q))
            v_index[v0 + robot.base.nv + k] = j.idx_v
    return CombinedModel(
        model, v_index, q_arm, bases, "A_" + system.robot_a.ee_frame, "B_" + system.robot_b.ee_frame
    )


class PinkRunner:
    """pink's ``solve_ik`` on the combined model, posed as the same QP as our weighted mode.

    pink minimises ``sum_i 1/2 ||W_i (J_i dq + alpha_i e_i)||^2 + 1/2 damping ||dq||^2`` over
    ``dq = v dt``, i.e. ``dt^2/2 [sum_i ||W_i (J_i v + (alpha_i/dt) e_i)||^2 + damping ||v||^2]``.
    Ours minimises ``1/2 sum_i w_i ||A_i v - b_i||^2`` with ``b_i = -K_i e_i (+ feed-forward)``.
    Both pose errors are ``log6(T*^-1 T)`` with ``A = Jlog6 * body Jacobian`` (pink's FrameTask
    uses the opposite sign for e and J, which cancels). So the problems are the same with

    - task cost (pink, per axis) = sqrt(w_i) = our ``task.sqrt_weight`` (relative: weight 1 x
      slack penalty 1e4 -> cost 100 per axis; reference: 1; posture: sqrt(1e-2) = 0.1 on arm
      joints, 0 on the bases, which our posture leaves out);
    - task gain (pink) alpha_i = K_i dt (relative 20/s -> 0.02, reference 10/s -> 0.01,
      posture 1/s -> 0.001);
    - base regularisation -> pink ``DampingTask`` with cost sqrt(w) on the base coordinates
      (1, 1, sqrt(0.5)) and 0 on the arms;
    - our damping weight (1e-4) -> ``solve_ik(damping=1e-4)``;
    - joint position limit gain 0.5 -> ``ConfigurationLimit(config_limit_gain=0.5)``; joint and
      base velocity limits -> ``VelocityLimit`` (base limits written into the model's
      ``velocityLimit``).

    The gains and weights are read from ``ctrl``'s own tasks, not typed twice. Not the same:
    pink's tasks take no feed-forward twist (it runs without), and its limits are inequality
    rows ``G dq <= h`` rather than a box.
    """

    def __init__(self, system: DualArmSystem, workload: Workload, solver: str, ctrl: Controller):
        import pink
        from pink import tasks as pt
        from pink.limits import ConfigurationLimit, VelocityLimit

        self._pink = pink
        self.name = f"pink {solver}"
        self.kind = "pink"
        self.solver = solver
        self.system = system
        self.workload = workload
        cm = self.cm = combined_model(system)
        model = cm.model
        dt = workload.dt
        rel, ref, post = ctrl.relative_task, ctrl.reference_task, ctrl.posture_task
        basereg = next(t for t in ctrl.tasks if isinstance(t, BaseRegularizationTask))
        damp = next(t for t in ctrl.tasks if isinstance(t, DampingTask))
        self.rel = pt.RelativeFrameTask(
            cm.ee_b,
            cm.ee_a,
            position_cost=rel.sqrt_weight[:3].copy(),
            orientation_cost=rel.sqrt_weight[3:].copy(),
            gain=rel.gain * dt,
        )
        self.ref = pt.FrameTask(
            cm.ee_a,
            position_cost=ref.sqrt_weight[:3].copy(),
            orientation_cost=ref.sqrt_weight[3:].copy(),
            gain=ref.gain * dt,
        )
        post_cost = np.zeros(model.nv)
        arm_cols = np.r_[np.arange(system.nv)[system.v_arm_a], np.arange(system.nv)[system.v_arm_b]]
        post_cost[cm.v_index[arm_cols]] = post.sqrt_weight
        self.post = pt.PostureTask(cost=post_cost, gain=post.gain * dt)
        q0 = system.neutral()
        self.post.set_target(cm.to_q(post.q_ref if hasattr(post, "q_ref") else q0))
        base_cost = np.zeros(model.nv)
        base_cols = np.r_[
            np.arange(system.nv)[system.v_base_a], np.arange(system.nv)[system.v_base_b]
        ]
        base_cost[cm.v_index[base_cols]] = basereg.sqrt_weight
        self.basereg = pt.DampingTask(cost=base_cost)
        self.damping = float(damp.sqrt_weight[0] ** 2)
        jpl = next(lim for lim in ctrl.limits if type(lim).__name__ == "JointPositionLimit")
        self.limits = [ConfigurationLimit(model, config_limit_gain=jpl.gain), VelocityLimit(model)]
        self.tasks = [self.rel, self.ref, self.post, self.basereg]
        self.q = cm.to_q(q0)
        self.config = pink.Configuration(model, model.createData(), self.q)
        self.v = np.zeros(model.nv)
        self.k = 0

    def tick(self, tg) -> None:
        T23, _, T02, _ = tg
        self.rel.set_target(T23)
        self.ref.set_target(T02)
        self.mark = time.perf_counter_ns()
        self.config.update(self.q)
        self.v = self._pink.solve_ik(
            self.config,
            self.tasks,
            self.workload.dt,
            solver=self.solver,
            damping=self.damping,
            limits=self.limits,
        )

    def advance(self) -> None:
        self.q = pin.integrate(self.cm.model, self.q, self.v * self.workload.dt)
        self.k += 1


class KinematicsFloor:
    """Pinocchio only: one ``computeJointJacobians`` per arm, the end-effector placement and
    its Jacobian. No composition, no tasks, no QP."""

    def __init__(self, system: DualArmSystem, qps: list, arms: int = 2):
        self.name = "floor kinematics only" + ("" if arms == 2 else " (one arm)")
        self.kind = "floor"
        self.qs = [rec[4] for rec in qps]  # the configurations the controller visited
        robots = (system.robot_a, system.robot_b)[:arms]
        slices = (system.q_arm_a, system.q_arm_b)[:arms]
        self.parts = [
            (r.model, r.model.createData(), r.ee_id, s) for r, s in zip(robots, slices, strict=True)
        ]
        self.k = 0

    def tick(self, tg) -> None:
        q = self.qs[self.k % len(self.qs)]
        for model, data, fid, sl in self.parts:
            qa = q[sl]
            pin.computeJointJacobians(model, data, qa)
            pin.updateFramePlacement(model, data, fid)
            pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)

    def advance(self) -> None:
        self.k += 1


class JitterFloor:
    """The machine's own jitter: a fixed piece of numpy work (a few small matrix products,
    about as long as our weighted tick), timed like a tick. Its p99 / median is what this
    machine does to any computation of that length (interrupts, a shared VM's steal), so it
    is the floor for ours."""

    def __init__(self, products: int = 12):
        self.name = "floor fixed work (machine jitter)"
        self.kind = "floor"
        self.k = 0
        self.products = products
        self._a = np.random.default_rng(0).random((40, 40))

    def tick(self, tg) -> None:
        a = self._a
        for _ in range(self.products):
            a.dot(a)

    def advance(self) -> None:
        self.k += 1


class QPFloor:
    """The weighted controller's own QPs (recorded), replayed into one solver call per tick."""

    def __init__(self, qps: list, solver: str):
        if not qps:
            raise DualArmError("QP floor: no recorded QPs")
        self.qps = qps
        self.solver = solver
        self.kind = "floor"
        n = qps[0][0].shape[0]
        self.k = 0
        if solver == "proxsuite":
            import proxsuite

            from dualarm_qp.control.solvers import ProxsuiteSolver

            px = proxsuite.proxqp
            try:  # the controller's own settings (tolerance, rho, duality-gap test)
                qp = ProxsuiteSolver(n)._new()
            except AttributeError:
                qp = px.dense.QP(n, 0, 0, box_constraints=True)
                qp.settings.eps_abs = 1e-9
                qp.settings.eps_rel = 0.0
                qp.settings.verbose = False
            H, g, lo, hi, _ = qps[0]
            qp.init(H, g, None, None, None, None, None, lo, hi)
            qp.solve()
            qp.settings.initial_guess = px.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp = qp
            self.name = "floor QP only (proxsuite, warm)"
        elif solver == "daqp":
            import ctypes

            import daqp

            self._daqp = daqp
            self._A = np.zeros((0, n))
            self._sense = np.zeros(n, dtype=ctypes.c_int)
            self._bu = np.empty(n)
            self._bl = np.empty(n)
            self.name = "floor QP only (daqp)"
        else:
            raise DualArmError(f"QP floor: unknown solver '{solver}'")

    def tick(self, tg) -> None:
        H, g, lo, hi, _ = self.qps[self.k % len(self.qps)]
        if self.solver == "proxsuite":
            self._qp.update(H, g, None, None, None, None, None, lo, hi, update_preconditioner=False)
            self._qp.solve()
        else:
            np.clip(hi, -1e30, 1e30, out=self._bu)
            np.clip(lo, -1e30, 1e30, out=self._bl)
            self._daqp.solve(H, g, self._A, self._bu, self._bl, self._sense)

    def advance(self) -> None:
        self.k += 1


# -- timing --------------------------------------------------------------------------------
def _run(
    runner, workload: Workload, ticks: int, out: list[int], timed: bool = True, step=None
) -> None:
    """Run ``ticks`` ticks of ``runner``; append each tick's ns to ``out`` when timed, and the
    part after the targets were set (``runner.mark``, if the runner sets one) to ``step``."""
    clock = time.perf_counter_ns
    targets = workload.targets
    tick, advance = runner.tick, runner.advance
    for _ in range(ticks):
        tg = targets(runner.k)
        t0 = runner.mark = clock()
        tick(tg)
        t1 = clock()
        if timed:
            out.append(t1 - t0)
            if step is not None:
                step.append(t1 - runner.mark)
        advance()


def measure(
    runners: list, workload: Workload, ticks: int, warmup: int = WARMUP, rounds: int = ROUNDS
):
    """Per-tick nanoseconds of each runner: ``warmup`` untimed ticks, then ``ticks`` timed ticks
    in ``rounds`` interleaved rounds (every runner keeps its own closed loop across rounds).
    ``workload``: one for all runners, or a list with one per runner."""
    wls = workload if isinstance(workload, list) else [workload] * len(runners)
    times: dict[int, list[int]] = {id(r): [] for r in runners}
    steps: dict[int, list[int]] = {id(r): [] for r in runners}
    for r, wl in zip(runners, wls, strict=True):
        _run(r, wl, warmup, [], timed=False)
    rounds = max(1, min(rounds, ticks))
    per = [ticks // rounds + (1 if i < ticks % rounds else 0) for i in range(rounds)]
    for n in per:
        for r, wl in zip(runners, wls, strict=True):
            gc.collect()
            _run(r, wl, n, times[id(r)], step=steps[id(r)])
    return [
        (np.asarray(times[id(r)], dtype=np.int64), np.asarray(steps[id(r)], dtype=np.int64))
        for r in runners
    ]


def stats(name: str, ns, **extra) -> dict:
    """Row statistics from ``(tick ns, step ns)`` (step: the tick without setting targets)."""
    ns, step = ns
    us = ns / 1e3
    row = {
        "name": name,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
        "step_median_us": float(np.median(step / 1e3)),  # same rounding as median_us
        "ticks": int(us.size),
    }
    row.update(extra)
    return row


def _pink_available() -> str | None:
    try:
        import pink  # noqa: F401
    except ImportError as exc:
        return f"pink not installed ({exc}); pip install 'dualarm-qp[bench]'"
    return None


def main_table(ticks: int, warmup: int = WARMUP, rounds: int = ROUNDS, progress=None) -> dict:
    """The rows of the comparison table (ours x solvers x hierarchies, pink, floor)."""
    system = load_system()
    wl = Workload.for_system(system)
    runners = []
    record = max(ticks + warmup, 1)
    for h in HIERARCHIES:
        for s in SOLVERS:
            runners.append(
                OursRunner(
                    system, wl, h, s, record=record if (h, s) == ("weighted", "proxsuite") else 0
                )
            )
    if "collision" in inspect.signature(Controller).parameters:
        # Not in pink's problem: one extra row for what collision avoidance costs.
        runners.append(OursRunner(system, wl, "weighted", None, collision=True))
    missing = _pink_available()
    if missing is None:
        # pink runs without feed-forward (its tasks take none): the same targets otherwise.
        wl_pink = Workload.for_system(system, feedforward=False)
        pink_runners = [PinkRunner(system, wl_pink, s, runners[0].ctrl) for s in PINK_SOLVERS]
    else:
        pink_runners = []
    # Run ours first (the QP floor replays what the weighted proxsuite row solved).
    all_times = measure(runners, wl, ticks, warmup, rounds)
    if progress:
        progress("ours done")
    pink_times = measure(pink_runners, wl_pink, ticks, warmup, rounds) if pink_runners else []
    if progress:
        progress("pink done")
    floors = [
        KinematicsFloor(system, runners[0].qps),
        QPFloor(runners[0].qps, "proxsuite"),
        QPFloor(runners[0].qps, "daqp"),
        JitterFloor(),
    ]
    floor_times = measure(floors, wl, ticks, warmup, rounds)
    rows = []
    for r, ns in zip(runners, all_times, strict=True):
        failures = int(r.ctrl.last.failures)
        rows.append(
            stats(
                r.name, ns, kind="ours", hierarchy=r.ctrl.hierarchy, solver=r.solver,
                collision=r.collision, failures=failures,
            )
        )  # fmt: skip
    for r, ns in zip(pink_runners, pink_times, strict=True):
        rows.append(stats(r.name, ns, kind="pink", solver=r.solver))
    for r, ns in zip(floors, floor_times, strict=True):
        rows.append(stats(r.name, ns, kind="floor"))
    pink_rows = [r for r in rows if r["kind"] == "pink"]
    best_pink = min(pink_rows, key=lambda r: r["median_us"]) if pink_rows else None
    for r in rows:
        r["speedup_vs_pink"] = best_pink["median_us"] / r["median_us"] if best_pink else None
    ours_w = [
        r
        for r in rows
        if r["kind"] == "ours" and r["hierarchy"] == "weighted" and not r["collision"]
    ]
    best_ours = min(ours_w, key=lambda r: r["median_us"])
    return {
        "nv": system.nv,
        "rows": rows,
        "speedup_vs_pink": best_ours["speedup_vs_pink"],
        "speedup_row": best_ours["name"],
        "best_pink": best_pink["name"] if best_pink else None,
        "pink_missing": missing,
    }


_STUB_DIR: tempfile.TemporaryDirectory | None = None  # removed at interpreter exit


def _one_arm_system(base: str = "omni") -> DualArmSystem:
    """Robot A alone, in the dual-arm API: robot B is a two-joint stand-in (the library needs
    two robots; a one-joint arm trips ``Robot.update``, whose 6x1 Jacobian comes back from
    Pinocchio as a (6,) vector), on a fixed base, with no task on it. The stub's URDF stays on
    disk for the life of the process: the system may read it again (collision geometry)."""
    global _STUB_DIR
    full = load_system(base=base)
    if _STUB_DIR is None:
        _STUB_DIR = tempfile.TemporaryDirectory(prefix="dualarm-bench-")
    urdf = Path(_STUB_DIR.name) / "stub.urdf"
    urdf.write_text(
        '<robot name="stub"><link name="root"/><link name="mid"/><link name="tip"/>'
        '<joint name="j1" type="revolute"><parent link="root"/><child link="mid"/>'
        '<origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>'
        '<limit lower="-3" upper="3" velocity="3" effort="1"/></joint>'
        '<joint name="j2" type="revolute"><parent link="mid"/><child link="tip"/>'
        '<origin xyz="0 0 0.1"/><axis xyz="0 1 0"/>'
        '<limit lower="-3" upper="3" velocity="3" effort="1"/></joint></robot>'
    )
    stub = Robot("robot_b", urdf, "tip", make_base("fixed", (5.0, 0.0, 0.0)), pin.SE3.Identity())
    return DualArmSystem(full.robot_a, stub, name="one_arm")


def scaling_table(ticks: int, warmup: int = WARMUP, rounds: int = ROUNDS) -> list[dict]:
    """How the weighted tick (default solver) grows with size, same workload shape on each."""

    def a_only():
        return [FramePoseTask(), PostureTask(), BaseRegularizationTask(), DampingTask()]

    cases = [
        ("two 6-DOF arms, omni bases, all tasks (default)", load_system(), None),
        ("one arm (A on its omni base; B a 2-joint stub)", _one_arm_system(), a_only),
        ("fixed bases", load_system(base="fixed"), None),
        ("diff-drive bases", load_system(base="diff_drive"), None),
        ("6-DOF + 7-DOF arms (ur5_srs7_omni)", load_system("ur5_srs7_omni"), None),
        (
            "relative task only (+1e-4 damping)",
            load_system(),
            lambda: [RelativePoseTask(), DampingTask()],
        ),
        ("one robot, two arms (mobile_bimanual)", load_system("mobile_bimanual"), None),
    ]
    from dualarm_qp.preset import preset_info

    if next(p for p in preset_info() if p["name"] == "pr2")["available"]:  # the robots extra
        cases.append(("one robot, two arms (pr2, vendor URDF)", load_system("pr2"), None))
    runners = []
    for label, system, tasks in cases:
        wl = Workload.for_system(system)
        tasks = tasks() if tasks else None
        runners.append(OursRunner(system, wl, "weighted", None, tasks=tasks, name=label))
    # Each case has its own targets (from its own start pose).
    times = measure(runners, [r.workload for r in runners], ticks, warmup, rounds)
    rows = []
    for r, ns in zip(runners, times, strict=True):
        m = int(r.ctrl.problem.M.shape[0])
        rows.append(stats(r.name, ns, nv=r.system.nv, task_rows=m, solver=r.solver))
    base = rows[0]["median_us"]
    for row in rows:
        row["ratio_vs_default"] = row["median_us"] / base
    return rows


# -- same work, shown --------------------------------------------------------------------------
def _make(cls, **kw):
    """``cls(**kw)`` without the keywords this version of ``cls`` does not take."""
    params = inspect.signature(cls).parameters
    return cls(**{k: v for k, v in kw.items() if k in params})


def agreement(ticks: int = AGREE_TICKS, solver: str = "daqp") -> dict:
    """Our weighted controller and pink from the same state with the same targets, side by side.

    Both run the workload without feed-forward (pink's tasks have none) and with the target
    rate limiter of our pose tasks off (``max_target_speed=None``, so the target each task sees
    is the commanded one on both sides; the workload never moves faster than that limiter
    anyway), and with our pose tasks' Levenberg-Marquardt damping off (``lm_damping=0``): ours
    starts past its thresholds (2 cm, 0.1 rad), pink's (``lm_damping``, 0 by default) has none,
    so the two cannot be made equal; both are zero here (:func:`circle_tracking` shows that the
    default damping leaves this near work undamped). Our controller uses proxsuite; pink
    ``solver`` (daqp by default: an exact active set). Reported: the largest |v_ours - v_pink|
    over all ticks (velocities mapped between the two models), and each task error after
    ``ticks`` ticks on both sides, measured by our kinematics from each side's own final q.
    """
    system = load_system()
    wl = Workload.for_system(system, feedforward=False)
    tasks = [
        _make(RelativePoseTask, max_target_speed=None, lm_damping=0.0),
        _make(FramePoseTask, max_target_speed=None, lm_damping=0.0),
        PostureTask(),
        BaseRegularizationTask(),
        DampingTask(),
    ]
    # pink's rows are the tangent at the tick's start: ours are made the same (first order;
    # the default carries them to the tick's midpoint, dualarm_qp.control.tick_motion).
    ours = OursRunner(system, wl, "weighted", "proxsuite", tasks=tasks, tick_motion="first_order")
    theirs = PinkRunner(system, wl, solver, ours.ctrl)
    cm = theirs.cm
    # pink with proxqp, from the same state each tick: how close its default tolerances get.
    loose = PinkRunner(system, wl, "proxqp", ours.ctrl)
    dv = dv_loose = 0.0
    for _ in range(ticks):
        tg = wl.targets(ours.k)
        ours.tick(tg)
        theirs.tick(tg)
        loose.q = theirs.q
        loose.tick(tg)
        dv = max(dv, float(np.abs(ours.v - cm.from_v(theirs.v)).max()))
        dv_loose = max(dv_loose, float(np.abs(theirs.v - loose.v).max()))
        ours.advance()
        theirs.advance()
    T23, _, T02, _ = wl.targets(ticks)

    def errors(q):
        e_rel = pin.log6(T23.actInv(system.relative_pose(q))).vector
        e_ref = pin.log6(T02.actInv(system.reference_pose(q))).vector
        return {
            "relative_position_m": float(np.linalg.norm(e_rel[:3])),
            "relative_rotation_rad": float(np.linalg.norm(e_rel[3:])),
            "reference_position_m": float(np.linalg.norm(e_ref[:3])),
            "reference_rotation_rad": float(np.linalg.norm(e_ref[3:])),
        }

    q_pink = cm.from_q(theirs.q, ours.q)
    e_ours, e_pink = errors(ours.q), errors(q_pink)
    derr = max(abs(e_ours[k] - e_pink[k]) for k in e_ours)
    dq_ = float(np.abs(ours.q - q_pink).max())
    return {
        "ticks": ticks,
        "pink_solver": f"pink {solver}",
        "ours": e_ours,
        "pink": e_pink,
        "max_error_difference": derr,
        "max_velocity_difference": dv,
        "max_configuration_difference": dq_,
        "pink_proxqp_vs_pink_daqp_max_velocity_difference": dv_loose,
        "tolerance_error": AGREE_TOL_ERR,
        "tolerance_velocity": AGREE_TOL_V,
        "agree": bool(derr <= AGREE_TOL_ERR and dv <= AGREE_TOL_V),
    }


def circle_tracking(ticks: int = CIRCLE_TICKS, solver: str = "daqp") -> dict:
    """How closely A's end-effector follows the circle: the reference task's position error
    ``|0p2 - 0p2*|`` (m) over ``ticks`` ticks (by default one turn of the reference circle),
    RMS and max, each tick's q against the target of the tick it reached.

    Rows, all from the same start on the same targets: our default controller (its tasks as
    they come: target rate limiter, Levenberg-Marquardt damping, midpoint rows) with and
    without feed-forward; the same without feed-forward and with the pose tasks' damping off
    (``lm_damping=0``); and pink ``solver`` (no feed-forward: its tasks take none), when pink
    is installed. The first two without feed-forward should be equal: the circle is near, and
    a near target should not be damped.
    """
    system = load_system()
    rows = []

    def run_one(name, runner, wl):
        errs = np.empty(ticks)
        for k in range(ticks):
            runner.tick(wl.targets(runner.k))
            runner.advance()
            q = runner.q if runner.kind == "ours" else runner.cm.from_q(runner.q, system.neutral())
            p_star = wl.targets(runner.k)[2].translation
            errs[k] = float(np.linalg.norm(system.reference_pose(q).translation - p_star))
        rows.append(
            {
                "name": name,
                "rms_m": float(np.sqrt(np.mean(errs**2))),
                "max_m": float(errs.max()),
                "failures": int(runner.ctrl.last.failures) if runner.kind == "ours" else 0,
            }
        )
        return runner

    wl_ff = Workload.for_system(system)
    wl = Workload.for_system(system, feedforward=False)
    run_one("ours default, feed-forward", OursRunner(system, wl_ff, "weighted", None), wl_ff)
    ours = run_one("ours default", OursRunner(system, wl, "weighted", None), wl)
    no_lm = [
        _make(RelativePoseTask, lm_damping=0.0),
        _make(FramePoseTask, lm_damping=0.0),
        PostureTask(),
        BaseRegularizationTask(),
        DampingTask(),
    ]
    run_one("ours lm_damping=0", OursRunner(system, wl, "weighted", None, tasks=no_lm), wl)
    if _pink_available() is None:
        run_one(f"pink {solver}", PinkRunner(system, wl, solver, ours.ctrl), wl)
    return {"ticks": ticks, "rows": rows}


# -- memory --------------------------------------------------------------------------------
def memory_growth(
    ticks: int = 100_000, warmup: int = 1000, top: int = 5, samples: int = 20
) -> dict:
    """Traced Python memory of the default controller (default solver, collision avoidance as
    the controller has it by default) over ``ticks`` ticks (tracemalloc).

    Untraced warm-up first (solver workspaces, caches), then tracing starts and one tenth of
    ``ticks`` (at least 100) runs before the baseline. Growth is the traced size after
    ``ticks`` more ticks minus the baseline; ``samples`` checkpoints in between give the
    range and the least-squares trend (bytes per 1k ticks), which is what a leak shows as.
    The traced size first fills by ~10-15 kB over the first few thousand traced ticks
    (interpreter free lists and caches, attributed to the lines that first allocated them) and
    then stays flat, so a bounded range, not zero, is "no growth".
    """
    system = load_system()
    wl = Workload.for_system(system)
    # The default controller, without its deadline: tracemalloc slows every allocation, and
    # the run measures memory, not time.
    r = OursRunner(system, wl, solver=None, collision=None, tick_budget=None)
    _run(r, wl, warmup, [], timed=False)
    gc.collect()
    tracemalloc.start(1)
    try:
        _run(r, wl, max(100, ticks // 10), [], timed=False)
        # Preallocated, so that recording the checkpoints allocates nothing that stays.
        marks = np.array([ticks * i // samples for i in range(samples + 1)], dtype=np.int64)
        sizes = np.zeros(samples + 1, dtype=np.int64)
        gc.collect()
        start_snap = tracemalloc.take_snapshot()
        start, _ = tracemalloc.get_traced_memory()
        sizes[0] = start
        t0 = time.perf_counter()
        for i in range(1, samples + 1):
            _run(r, wl, int(marks[i] - marks[i - 1]), [], timed=False)
            gc.collect()
            sizes[i] = tracemalloc.get_traced_memory()[0]
        wall = time.perf_counter() - t0
        end, peak = tracemalloc.get_traced_memory()
        end_snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    diff = end_snap.compare_to(start_snap, "lineno")
    growers = [
        {
            "where": str(d.traceback[0]),
            "size_diff_bytes": int(d.size_diff),
            "count_diff": int(d.count_diff),
        }
        for d in diff[:top]
        if d.size_diff > 0
    ]
    slope = float(np.polyfit(marks, sizes, 1)[0]) if samples else 0.0
    return {
        "ticks": ticks,
        "start_bytes": int(start),
        "end_bytes": int(end),
        "growth_bytes": int(end - start),
        "range_bytes": int(sizes.max() - sizes.min()),
        "trend_per_1k_ticks_bytes": slope * 1000.0,
        "peak_bytes": int(peak),
        "growth_per_1k_ticks_bytes": (end - start) * 1000.0 / ticks,
        "checkpoints": np.column_stack([marks, sizes]).tolist(),
        "top_growth": growers,
        "wall_s": wall,
        "failures": int(r.ctrl.last.failures),
    }


# -- report --------------------------------------------------------------------------------
def machine() -> dict:
    import importlib.metadata as md

    def ver(name):
        try:
            return md.version(name)
        except md.PackageNotFoundError:
            return None

    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    for pkg in ("numpy", "pin", "proxsuite", "daqp", "osqp", "qpsolvers", "pin-pink"):
        info[pkg] = ver(pkg)
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["processor"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def machine_line(m: dict) -> str:
    """``machine()`` as the tables' heading says it: processor, CPUs, load average."""
    load = ", ".join(f"{x:.1f}" for x in m["loadavg"] or [])
    return f"{m['processor']}, {m['cpus']} CPUs, load average {load}"


def goals(table: dict, memory: dict | None) -> dict:
    """The issue's goals, as measured in this run (reported, never asserted)."""
    rows = [r for r in table["rows"] if r["kind"] == "ours" and not r.get("collision")]
    best = {
        h: min((r for r in rows if r["hierarchy"] == h), key=lambda r: r["median_us"])
        for h in HIERARCHIES
    }
    w, st = best["weighted"], best["strict"]
    sp = table["speedup_vs_pink"]
    out = {
        "weighted_median_le_80us": {
            "row": w["name"],
            "value": w["median_us"],
            "ok": w["median_us"] <= 80,
        },
        "strict_median_le_150us": {
            "row": st["name"],
            "value": st["median_us"],
            "ok": st["median_us"] <= 150,
        },
        "speedup_ge_5x": {
            "row": table["speedup_row"],
            "value": sp,
            "ok": sp is not None and sp >= 5,
        },
        "p99_le_3x_median": {
            "value": {r["name"]: r["p99_us"] / r["median_us"] for r in rows},
            "ok": all(r["p99_us"] <= 3 * r["median_us"] for r in best.values()),
            "judged_on": [b["name"] for b in best.values()],
        },
    }
    if memory is not None:
        # "No growth": the traced size stays within MEMORY_TOL_BYTES of the baseline at every
        # checkpoint. One leaked 3-vector (112 B) per tick would be ~11 MB over 100k ticks; one
        # per 100 ticks, ~110 kB.
        worst = max(abs(b - memory["start_bytes"]) for _, b in memory["checkpoints"])
        out["no_memory_growth"] = {"value": memory["growth_bytes"], "ok": worst < MEMORY_TOL_BYTES}
    return out


def run(
    ticks: int = DEFAULT_TICKS,
    warmup: int = WARMUP,
    rounds: int = ROUNDS,
    scaling: bool = True,
    agree_ticks: int = AGREE_TICKS,
    memory_ticks: int | None = None,
    progress=None,
    circle_ticks: int = CIRCLE_TICKS,
) -> dict:
    """Everything ``dualarm-qp bench`` reports, as one dict (the ``--json`` object)."""
    result = main_table(ticks, warmup, rounds, progress)
    result["ticks"] = ticks
    result["warmup"] = warmup
    result["rounds"] = rounds
    if progress:
        progress("scaling")
    result["scaling"] = scaling_table(ticks, warmup, rounds) if scaling else []
    if progress:
        progress("agreement")
    result["agreement"] = agreement(agree_ticks) if result["pink_missing"] is None else None
    if progress:
        progress("circle tracking")
    result["tracking"] = circle_tracking(circle_ticks) if circle_ticks else None
    result["memory"] = None
    if memory_ticks:
        if progress:
            progress("memory")
        result["memory"] = memory_growth(memory_ticks)
    result["goals"] = goals(result, result["memory"])
    result["machine"] = machine()
    return result


def _print(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    # markup=False: the text carries square brackets of its own ("dualarm-qp[bench]", load
    # averages, row names) that rich would otherwise read as style tags and drop. Colour goes
    # through style= and Text spans instead.
    con = Console(markup=False)
    if not con.is_terminal:  # piped: do not wrap the table at 80 columns
        con = Console(width=120, markup=False)
    m = result["machine"]
    t = Table(
        title=f"Tick time, nv = {result['nv']}, {result['ticks']} ticks per row after "
        f"{result['warmup']} warm-up, {result['rounds']} interleaved rounds",
        caption=f"{m['processor']}, {m['cpus']} CPUs, load {m['loadavg']}; "
        "speed-up = best pink median / row median; "
        "step = the tick without setting the two targets",
    )
    cols = ("row", "median µs", "p99 µs", "max µs", "p99/median", "step median µs", "vs pink")
    for col in cols:
        t.add_column(col, justify="left" if col == "row" else "right")
    for r in result["rows"]:
        sp = r["speedup_vs_pink"]
        t.add_row(
            r["name"] + (f" ({r['failures']} failed)" if r.get("failures") else ""),
            f"{r['median_us']:.1f}",
            f"{r['p99_us']:.1f}",
            f"{r['max_us']:.0f}",
            f"{r['p99_us'] / r['median_us']:.2f}",
            f"{r['step_median_us']:.1f}",
            "-" if sp is None else f"{sp:.2f}x",
        )
    con.print(t)
    if result["pink_missing"]:
        con.print(result["pink_missing"], style="yellow")
    if result["scaling"]:
        s = Table(title=f"Scaling: ours, weighted, {result['scaling'][0]['solver']}")
        for col in ("case", "nv", "task rows", "median µs", "p99 µs", "vs default"):
            s.add_column(col, justify="left" if col == "case" else "right")
        for r in result["scaling"]:
            s.add_row(
                r["name"], str(r["nv"]), str(r["task_rows"]), f"{r['median_us']:.1f}",
                f"{r['p99_us']:.1f}", f"{r['ratio_vs_default']:.2f}",
            )  # fmt: skip
        con.print(s)
    a = result["agreement"]
    if a:
        verdict = ("AGREE", "green") if a["agree"] else ("DISAGREE", "red")
        con.print(
            Text.assemble(
                f"Same work: ours (weighted, proxsuite) vs {a['pink_solver']} "
                f"over {a['ticks']} ticks, "
                f"no feed-forward: max |Δv| = {a['max_velocity_difference']:.1e} "
                f"(tol {a['tolerance_velocity']:.0e}), "
                f"max |Δ task error| = {a['max_error_difference']:.1e} "
                f"(tol {a['tolerance_error']:.0e}), "
                f"max |Δq| = {a['max_configuration_difference']:.1e} -> ",
                verdict,
            )
        )
        con.print(
            "  (pink proxqp, at qpsolvers' default tolerances, differs from pink daqp by up to "
            f"{a['pink_proxqp_vs_pink_daqp_max_velocity_difference']:.1e} in v on the same states)"
        )
        e = a["ours"]
        con.print(
            f"  task errors after {a['ticks']} ticks (ours): "
            f"relative {e['relative_position_m'] * 1e3:.3f} mm / "
            f"{e['relative_rotation_rad'] * 1e3:.3f} mrad, "
            f"reference {e['reference_position_m'] * 1e3:.3f} mm / "
            f"{e['reference_rotation_rad'] * 1e3:.3f} mrad"
        )
    tr = result.get("tracking")
    if tr:
        con.print(
            f"Circle tracking, A's end-effector position error over {tr['ticks']} ticks "
            "(no feed-forward unless named): "
            + "; ".join(
                f"{r['name']} {r['rms_m'] * 1e3:.2f} mm RMS, {r['max_m'] * 1e3:.2f} max"
                for r in tr["rows"]
            )
        )
    mem = result["memory"]
    if mem:
        con.print(
            f"Memory over {mem['ticks']} ticks (tracemalloc): {mem['growth_bytes']} B growth, "
            f"range {mem['range_bytes']} B over {len(mem['checkpoints'])} checkpoints, "
            f"trend {mem['trend_per_1k_ticks_bytes']:.1f} B per 1k ticks, "
            f"peak {mem['peak_bytes'] / 1e3:.0f} kB"
        )
        for g in mem["top_growth"]:
            con.print(f"  +{g['size_diff_bytes']} B {g['where']}")
    con.print("Goals (measured in this run, not asserted):")
    for k, g in result["goals"].items():
        val = g["value"]
        if isinstance(val, dict):
            val = ", ".join(f"{n}: {x:.2f}" for n, x in val.items() if n in g.get("judged_on", val))
        elif isinstance(val, float):
            val = f"{val:.2f}"
        mark = ("met", "green") if g["ok"] else ("not met", "red")
        row = f"({g['row']}) " if "row" in g else ""
        con.print(Text.assemble(f"  {k}: {val} {row}", mark))


def markdown(result: dict) -> str:
    """Both tables and the agreement line as Markdown, for a README."""
    out = [
        f"nv = {result['nv']}, {result['ticks']} ticks per row after {result['warmup']} warm-up; "
        + machine_line(result["machine"]),
        "",
        "| row | median µs | p99 µs | max µs | step median µs | speed-up vs best pink |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        sp = "-" if r["speedup_vs_pink"] is None else f"{r['speedup_vs_pink']:.2f}x"
        out.append(
            f"| {r['name']} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {r['max_us']:.0f} | "
            f"{r['step_median_us']:.1f} | {sp} |"
        )
    if result["scaling"]:
        out += [
            "",
            f"| scaling (weighted, {result['scaling'][0]['solver']}) | nv | task rows | "
            "median µs | p99 µs | vs default |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in result["scaling"]:
            out.append(
                f"| {r['name']} | {r['nv']} | {r['task_rows']} | {r['median_us']:.1f} | "
                f"{r['p99_us']:.1f} | {r['ratio_vs_default']:.2f} |"
            )
    a = result["agreement"]
    if a:
        verdict = "agree" if a["agree"] else "DISAGREE"
        out += [
            "",
            f"Same work (ours weighted vs {a['pink_solver']}, {a['ticks']} ticks): "
            f"max |Δv| {a['max_velocity_difference']:.1e} "
            f"(tolerance {a['tolerance_velocity']:.0e}), "
            f"max |Δ task error| {a['max_error_difference']:.1e} "
            f"(tolerance {a['tolerance_error']:.0e}): {verdict}.",
        ]
    tr = result.get("tracking")
    if tr:
        out += [
            "",
            f"| circle tracking, {tr['ticks']} ticks | A's end-effector RMS mm | max mm |",
            "|---|---:|---:|",
        ]
        for r in tr["rows"]:
            out.append(f"| {r['name']} | {r['rms_m'] * 1e3:.2f} | {r['max_m'] * 1e3:.2f} |")
    return "\n".join(out) + "\n"


def main(args) -> int:
    if getattr(args, "worst", False):
        from dualarm_qp.tools.worst_case import main as worst_main

        return worst_main(args)
    ticks = int(getattr(args, "ticks", DEFAULT_TICKS))
    warmup = int(getattr(args, "warmup", WARMUP))
    rounds = int(getattr(args, "rounds", ROUNDS))
    memory_ticks = int(getattr(args, "memory_ticks", 100_000))
    circle_ticks = int(getattr(args, "circle_ticks", CIRCLE_TICKS))
    for name, value, least in (
        ("--ticks", ticks, 1),
        ("--warmup", warmup, 0),
        ("--rounds", rounds, 1),
        ("--memory-ticks", memory_ticks, 1),
        ("--circle-ticks", circle_ticks, 0),
    ):
        if value < least:
            raise DualArmError(f"argument '{name}' must be >= {least}, got {value}")
    if not getattr(args, "memory", False):
        memory_ticks = None
    as_json = bool(getattr(args, "json", False))
    progress = None if as_json else (lambda msg: print(f"... {msg}", file=sys.stderr, flush=True))
    result = run(
        ticks=ticks,
        warmup=warmup,
        rounds=rounds,
        scaling=not getattr(args, "no_scaling", False),
        memory_ticks=memory_ticks,
        progress=progress,
        circle_ticks=circle_ticks,
    )
    if as_json:
        print(json.dumps(result))
    elif getattr(args, "markdown", False):
        print(markdown(result), end="")
    else:
        _print(result)
    return 0
