"""What one tick of ``dualarm-qp bench`` is, and how it is timed.

The workload ([`Workload`][dualarm_qp.tools.bench_runners.Workload]: the teleop targets as a
function of the tick index), the runners that close the loop on it
([`OursRunner`][dualarm_qp.tools.bench_runners.OursRunner], our controller;
[`PinkRunner`][dualarm_qp.tools.bench_runners.PinkRunner], pink's ``solve_ik`` on
[`combined_model`][dualarm_qp.tools.bench_runners.combined_model], one Pinocchio tree of both
robots) and the floors that time a part of the tick alone
([`KinematicsFloor`][dualarm_qp.tools.bench_runners.KinematicsFloor],
[`QPFloor`][dualarm_qp.tools.bench_runners.QPFloor], and
[`JitterFloor`][dualarm_qp.tools.bench_runners.JitterFloor], the machine's own jitter), with the
harness that times them ([`measure`][dualarm_qp.tools.bench_runners.measure],
[`stats`][dualarm_qp.tools.bench_runners.stats]). Every runner and floor has the same shape:
``tick(targets)`` is what gets timed, ``advance()`` closes the loop after it, ``k`` counts ticks.
The tables built from them, and the report, are [`dualarm_qp.tools.bench`][dualarm_qp.tools.bench].
"""

from __future__ import annotations

import gc
import inspect
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from dualarm_qp.control.controller import Controller
from dualarm_qp.control.tasks import BaseRegularizationTask, DampingTask
from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.system import DualArmSystem

DT = 1e-3  # s, the workload's control period
WARMUP = 300  # untimed ticks of every runner before the timed ones
ROUNDS = 10  # interleaved rounds the timed ticks are split into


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
def run_ticks(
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
        run_ticks(r, wl, warmup, [], timed=False)
    rounds = max(1, min(rounds, ticks))
    per = [ticks // rounds + (1 if i < ticks % rounds else 0) for i in range(rounds)]
    for n in per:
        for r, wl in zip(runners, wls, strict=True):
            gc.collect()
            run_ticks(r, wl, n, times[id(r)], step=steps[id(r)])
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


def pink_missing() -> str | None:
    """Why pink cannot run here (with the install line), or None when it is installed."""
    try:
        import pink  # noqa: F401
    except ImportError as exc:
        return f"pink not installed ({exc}); pip install 'dualarm-qp[bench]'"
    return None
