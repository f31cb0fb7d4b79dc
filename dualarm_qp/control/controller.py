"""The whole-body controller: q -> kinematics -> task rows -> QP -> v, once per tick.

This module is the tick (targets, rows, the safe stop, the deadline hold, the status);
[`dualarm_qp.control.hierarchy`][dualarm_qp.control.hierarchy] solves its rows. Hierarchies:

- ``"weighted"``: one QP, every task weighted in one cost. The fast default.
- ``"strict"``: lexicographic levels. Level 1, the relative task, is solved first; level 2,
  the reference task, is solved keeping level 1's optimum (``A1 v = A1 v1``); level 3 (posture,
  base regularisation, damping) last, keeping both. Every level keeps all limits. With
  ``secondary="projected"`` (default) level 2 minimises ``||v - A2^+ b2||``, so with no limit
  active the result is eq. (18), ``v = JR^+ xR + (I - JR^+ JR) [JA 0]^+ xA``, and with limits
  active it is its constrained generalisation; level 2 then fixes v uniquely, as eq. (18)
  does, and level 3 only acts when there is no reference task. ``secondary="lexicographic"``
  minimises the task-space error ``||A2 v - b2||`` instead (the optimal secondary, as in
  Siciliano and Slotine), and leaves the remaining freedom to level 3.
- ``"eq18"``: eq. (18) itself, the unconstrained pseudo-inverse controller of the paper's
  simulation. No limits: use it to reproduce the paper, not to drive a robot.

The controller never raises from a solver failure: it commands a safe stop (zero velocity, or
the fastest deceleration an acceleration limit allows), reports it in ``ctrl.last`` and tries
again on the next tick.

Bounded tick. Every QP is feasible (the box is never empty and inequality rows that zero velocity
cannot meet get slacks, [`dualarm_qp.control.qp`][dualarm_qp.control.qp]), every backend has an
iteration cap, and a tick has a deadline, ``tick_budget`` (0.8 dt by default): before each solve
attempt the controller checks the time left, gives it to the backends that take a time limit (DAQP,
OSQP), and starts ProxSuite only when its ``min_budget`` is left. The budget counts the control
thread's CPU time (``time.thread_time``): it bounds the controller's own work. Time the OS takes the
CPU away is not the controller's to save, and a safe stop for it would only jerk the robot (a
real-time loop is not preempted; see the viewer's control process). A miss, or an answer the backend
did not certify (its iteration or time limit), is a safe stop reported as ``solver_timeout``. A QP
the backend proved infeasible is final; only a numerical failure gets a second backend.
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from dualarm_qp.control.hierarchy import HierarchySolver
from dualarm_qp.control.limits import (
    AccelerationLimit,
    BaseVelocityLimit,
    CollisionLimit,
    JointPositionLimit,
    JointVelocityLimit,
    Limit,
)
from dualarm_qp.control.qp import Problem, clip_into, residual
from dualarm_qp.control.solvers import FAILED, TIMEOUT, make_solver
from dualarm_qp.control.tasks import (
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
    Task,
)
from dualarm_qp.control.tick_motion import SCHEMES, TickMotion
from dualarm_qp.errors import DualArmError, check_vector
from dualarm_qp.gripper import FROZEN, GripperPair
from dualarm_qp.system import FORMS, DualArmSystem

HIERARCHIES = ("weighted", "strict", "eq18")
# m: a pair closer than d_s by more than this is a breach the tick reports (collision_breach).
# The damper's rows are first order, so a pair settles on d_s to within microns; a millimetre
# is a geometry the rows do not describe (see dualarm_qp.control.limits.collision).
BREACH_TOLERANCE = 1e-3
# A tick whose solve misses the deadline holds the last command, scaled by HOLD_DECAY per held
# tick, for at most HOLD_TICKS ticks in a row; then it stops (see Controller._deadline_hold).
HOLD_DECAY = 0.8
HOLD_TICKS = 10


def _error(task, k: int) -> float:
    """Part k of a pose task's (position, rotation) error, 0 without the task."""
    return task.error_norms()[k] if task is not None else 0.0


def _budget_from_env(dt: float):
    """``DUALARM_TICK_BUDGET``: a number of seconds, ``none``, or unset ("auto")."""
    import os

    raw = os.environ.get("DUALARM_TICK_BUDGET", "").strip().lower()
    if not raw or raw == "auto":
        return "auto"
    if raw == "none":
        return None
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not 0 < value < math.inf:
        raise DualArmError(
            f"environment variable DUALARM_TICK_BUDGET must be seconds, 'none' or 'auto', "
            f"got {raw!r}"
        )
    return value


@dataclass
class StepInfo:
    """What the last ``step()`` did. Updated in place every tick."""

    # ok | task_unmet | collision_breach | deadline_hold | solver_failed | solver_timeout |
    # plant_fault | hold | idle
    status: str = "idle"
    message: str = ""
    solver_ok: bool = True
    relative_task_met: bool = True
    relative_residual: float = 0.0  # max |A1 v - b1| over the relative task's rows
    solve_time: float = 0.0  # s, QP solve(s) only
    tick_time: float = 0.0  # s, the whole step
    velocity_names: list = field(default_factory=list)
    ticks: int = 0
    failures: int = 0  # safe stops for a failed or timed-out solve, since the start
    timeouts: int = 0  # of which the tick's budget or a backend's cap ran out
    iterations: int = 0  # solver iterations this tick, every QP and backend
    iteration_fraction: float = 0.0  # the most any QP this tick used of its backend's cap
    soft_rows: int = 0  # inequality rows with a slack this tick (not met by zero velocity)
    row_slack: float = 0.0  # their largest shortfall in the solution (row units: m/s)
    # The last command and the box it was solved in; active limits are derived on demand.
    v: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(0))
    free: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    box_valid: bool = False
    min_distance: float = math.inf  # m, closest collision pair the broad phase kept
    # Ticks that found a pair closer than d_s by more than BREACH_TOLERANCE (collision_breach)
    breaches: int = 0
    # Ticks whose solve missed the deadline and held the last command, decaying (deadline_hold);
    # not in ``failures``: the ones that stopped instead are (solver_timeout).
    deadline_holds: int = 0
    collision: object = field(default=None, repr=False)  # the CollisionLimit, if any
    # The grippers of arms A and B (dualarm_qp.gripper): the command, 0 open .. 1 closed, and
    # its value moving toward it at the gripper's speed; NaN for an arm without a gripper.
    gripper_command: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    gripper_value: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    # The pose tasks: their errors are read from them on demand (they change only in a step).
    relative_task: object = field(default=None, repr=False)
    reference_task: object = field(default=None, repr=False)

    relative_position_error = property(
        lambda self: _error(self.relative_task, 0), doc="m, |2p3 - 2p3*| to the tracked target"
    )
    relative_rotation_error = property(
        lambda self: _error(self.relative_task, 1), doc="rad, |log3(2R3*^T 2R3)|"
    )
    reference_position_error = property(
        lambda self: _error(self.reference_task, 0), doc="m, |0p2 - 0p2*|"
    )
    reference_rotation_error = property(lambda self: _error(self.reference_task, 1), doc="rad")

    @property
    def collision_pairs(self) -> list[tuple[str, str]]:
        """Link-name pairs that got a collision row in the last tick, closest first."""
        return self.collision.active_pairs if self.collision is not None else []

    @property
    def active_mask(self) -> np.ndarray:
        """True where a limit held the last command at a bound (imposed velocities excluded)."""
        if not self.box_valid:
            return np.zeros(len(self.v), dtype=bool)
        tol = 1e-6 * (1.0 + np.abs(self.v))
        at = (self.v >= self.hi - tol) & np.isfinite(self.hi)
        at |= (self.v <= self.lo + tol) & np.isfinite(self.lo)
        return at & self.free

    @property
    def active_limits(self) -> list[str]:
        """Velocity components held at a bound by a limit in the last solution."""
        return [n for n, a in zip(self.velocity_names, self.active_mask, strict=True) if a]


class Controller:
    """Whole-body differential IK for a [`DualArmSystem`][dualarm_qp.system.DualArmSystem].

    Args:
        system: the two robots.
        dt: control period in seconds.
        tasks: list of [`Task`][dualarm_qp.control.tasks.base.Task]; default: relative pose
            (level 1, hard), reference pose (level 2), posture, base regularisation and damping
            (level 3).
        limits: list of [`Limit`][dualarm_qp.control.limits.base.Limit]; default: joint velocity,
            base velocity and joint position limits.
        hierarchy: ``"weighted"``, ``"strict"`` or ``"eq18"`` (see
            [the module docstring][dualarm_qp.control.controller]).
        solver: ``"daqp"`` (default), ``"proxsuite"``, ``"osqp"`` or any qpsolvers name, or a
            [`QPSolver`][dualarm_qp.control.solvers.QPSolver] factory ``f(n, n_eq, n_in)``.
        form: Jacobian form of the default relative task: ``exact``, ``paper`` or ``no_wrench``.
        secondary: ``"projected"`` (eq. 18) or ``"lexicographic"``, for ``hierarchy="strict"``.
        acceleration_limit: add an
            [`AccelerationLimit`][dualarm_qp.control.limits.joint.AccelerationLimit] (or pass one).
        collision: avoid collisions between the arms, the bases and each arm itself (a
            [`CollisionLimit`][dualarm_qp.control.limits.collision.CollisionLimit] with the preset's
            ``[collision]`` settings, or the one you pass). ``False`` turns avoidance off, for
            comparison.
        solve_timeout: seconds; a solve slower than this is discarded for a safe stop.
        tick_budget: seconds of CPU time a tick may take, checked before each solve attempt (see
            [the module docstring][dualarm_qp.control.controller]); ``"auto"`` is 0.8 dt, None turns
            the deadline off (iteration caps still bound every solve), as offline playback does for
            reproducible runs. The environment variable ``DUALARM_TICK_BUDGET`` (seconds, or
            ``none``) replaces ``"auto"``: for a debugger, a profiler or a test suite, where ticks
            are slow for reasons that are not the controller's.
        soft_rows: give the inequality rows that zero velocity cannot meet an exactly penalised
            slack, so the QP is always feasible (default). False keeps them hard, for comparison.
        tick_motion: how the pose tasks' rows account for the motion over the tick
            ([`dualarm_qp.control.tick_motion`][dualarm_qp.control.tick_motion]): ``"extrapolated"``
            (default: second order in dt; the body Jacobians and target twists carried to the tick's
            midpoint from the previous tick's) or ``"first_order"`` (the tangent at the tick's
            start, for comparison). Every hierarchy, eq. (18) included, solves the same rows.

    When a named backend fails numerically on a QP, the QP is solved again with a second
    backend of another kind (ProxSuite's augmented Lagrangian for DAQP, DAQP's exact active set
    for the others) before the controller gives up and commands a safe stop. A QP proven
    infeasible, or a solve stopped by its cap or the deadline, is not retried. A solver factory
    you pass is used as it is, without that fallback.
    """

    def __init__(
        self,
        system: DualArmSystem,
        dt: float = 1e-3,
        tasks: list[Task] | None = None,
        limits: list[Limit] | None = None,
        hierarchy: str = "weighted",
        solver="daqp",
        form: str = "exact",
        secondary: str = "projected",
        acceleration_limit: bool | AccelerationLimit = False,
        collision: bool | Limit = True,
        solve_timeout: float | None = None,
        strict_epsilon: float = 1e-10,
        tick_budget: float | str | None = "auto",
        soft_rows: bool = True,
        tick_motion: str = "extrapolated",
    ):
        if not (np.isfinite(dt) and dt > 0):
            raise DualArmError(f"argument 'dt' must be a positive number, got {dt}")
        if hierarchy not in HIERARCHIES:
            raise DualArmError(
                f"argument 'hierarchy' must be one of {HIERARCHIES}, got {hierarchy!r}"
            )
        if form not in FORMS:
            raise DualArmError(f"argument 'form' must be one of {FORMS}, got {form!r}")
        if secondary not in ("projected", "lexicographic"):
            raise DualArmError(
                f"argument 'secondary' must be 'projected' or 'lexicographic', got {secondary!r}"
            )
        if tick_motion not in SCHEMES:
            raise DualArmError(
                f"argument 'tick_motion' must be one of {SCHEMES}, got {tick_motion!r}"
            )
        if tick_budget == "auto":
            tick_budget = _budget_from_env(dt)
        if tick_budget == "auto":
            tick_budget = 0.8 * float(dt)
        elif tick_budget is not None and not (
            isinstance(tick_budget, (int, float)) and 0 < tick_budget < math.inf
        ):
            raise DualArmError(
                f"argument 'tick_budget' must be a positive number, 'auto' or None, "
                f"got {tick_budget!r}"
            )
        self.tick_budget = None if tick_budget is None else float(tick_budget)
        self.system = system
        self.dt = float(dt)
        self.hierarchy = hierarchy
        self.secondary = secondary
        self.solve_timeout = solve_timeout
        self.strict_epsilon = strict_epsilon
        if tasks is None:
            tasks = [
                RelativePoseTask(form=form),
                FramePoseTask(),
                PostureTask(),
                BaseRegularizationTask(),
                DampingTask(),
            ]
        if limits is None:
            limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]
        limits = list(limits)
        if acceleration_limit:
            limits.append(
                acceleration_limit if isinstance(acceleration_limit, Limit) else AccelerationLimit()
            )
        if collision and not any(isinstance(lim, CollisionLimit) for lim in limits):
            limits.append(collision if isinstance(collision, Limit) else CollisionLimit())
        self.relative_task = next((t for t in tasks if isinstance(t, RelativePoseTask)), None)
        self.reference_task = next((t for t in tasks if isinstance(t, FramePoseTask)), None)
        self.posture_task = next((t for t in tasks if isinstance(t, PostureTask)), None)
        kin_form = self.relative_task.form if self.relative_task else "exact"
        self.kin = system.new_kinematics(kin_form)
        self.motion = TickMotion(tick_motion)
        for t in tasks:
            if hasattr(t, "motion"):  # the pose tasks
                t.motion = self.motion
        self.problem = Problem(system, tasks, limits)
        self.tasks = self.problem.tasks
        self.limits = self.problem.limits
        self.collision = next((lim for lim in self.limits if isinstance(lim, CollisionLimit)), None)
        self.acceleration = next(
            (lim for lim in self.limits if isinstance(lim, AccelerationLimit)), None
        )
        self._solver_arg = solver
        self.problem.soft.enabled = bool(soft_rows)
        nv = system.nv
        self.v = np.zeros(nv)
        self.v_prev = np.zeros(nv)
        self._imposed: dict[int, float] = {}
        self._hold = False
        self._held = 0  # ticks in a row that held the last command for a missed deadline
        self._vlo, self._vhi = system.velocity_limits()
        self.grippers = GripperPair(system)
        # ``last`` reads the command and the box in place: they describe the last tick until
        # the next one overwrites them, and copying them would cost every tick.
        self.last = StepInfo(
            velocity_names=system.velocity_names,
            v=self.v,
            lo=self.problem.lo,
            hi=self.problem.hi,
            free=np.ones(nv, dtype=bool),
            collision=self.collision,
            relative_task=self.relative_task,
            reference_task=self.reference_task,
            gripper_command=self.grippers.target,
            gripper_value=self.grippers.value,
        )
        self.qp_solver = HierarchySolver(
            self.problem, nv, hierarchy, solver, secondary, strict_epsilon, self.last
        )
        self._l1 = self.problem.levels.get(1)
        self._no_box = (np.full(nv, -np.inf), np.full(nv, np.inf))
        if self.relative_task is not None:
            sl = self._rel_rows = self.problem.task_rows[self.tasks.index(self.relative_task)]
            # Views of the relative task's rows, for the residual check every tick.
            self._rel_view = (self.problem.M[sl], self.problem.r[sl], self.problem.s[sl])
        if isinstance(solver, str):
            make_solver(solver, nv)  # fail now, with a clear message, on an unknown name
        self._warm_up()

    def _warm_up(self) -> None:
        """One tick at the neutral pose without a deadline, then forget it.

        The first call of each compiled kernel in a process loads it (tens of ms in all): paid
        here, so that the first real tick is as fast as the others and meets its budget.
        """
        budget, self.tick_budget = self.tick_budget, None
        try:
            self.step(self.system.neutral())
            if self.hierarchy == "strict":
                # And the level-by-level QPs, which the one-QP shortcut skipped: setting up a
                # backend's workspace for a new shape costs up to a ms.
                self.qp_solver.skip_shortcut()
                self.step(self.system.neutral())
        finally:
            self.tick_budget = budget
        if self.collision is not None:
            self.collision.model.warm(self.kin)
        self.reset()
        info = self.last
        info.ticks = info.failures = info.timeouts = info.breaches = info.deadline_holds = 0
        info.status, info.message = "idle", ""
        if self.collision is not None:
            self.collision.forget()

    # -- commands ----------------------------------------------------------------------------
    def set_relative_target(self, T23: pin.SE3, twist=None) -> None:
        """Target pose of B's tool {3} in A's end-effector frame {2}; ``twist`` is the optional
        feed-forward ``[d/dt 2p3*; 2w3*]`` in {2}. A rejected target leaves the last one."""
        if self.relative_task is None:
            raise DualArmError("this controller has no RelativePoseTask")
        if T23 is None:
            raise DualArmError("argument 'T23' must be a pinocchio.SE3, got None")
        self.relative_task.set_target(T23, twist, "T23")

    def jump_relative_target(self, T23: pin.SE3) -> None:
        """Like
        [`set_relative_target`][dualarm_qp.control.controller.Controller.set_relative_target] with
        no twist, but the tracked target is put at ``T23`` at once instead of walking there at
        ``max_speed`` (e.g. an unreachable goal pulled back to where the robot is: there is nothing
        to walk)."""
        self.set_relative_target(T23)
        self.relative_task.target.current = pin.SE3(T23)

    def set_reference_target(self, T02: pin.SE3 | None, twist=None) -> None:
        """Target of A's end-effector {2} in the world, or None to drop the reference task."""
        if self.reference_task is None:
            raise DualArmError("this controller has no FramePoseTask")
        self.reference_task.set_target(T02, twist, "T02")

    def set_joint_velocity(self, index: int | str, value: float | None) -> None:
        """Impose a velocity on one component of v, as the paper spins joint six; None frees it.

        ``index`` is a position in v or a name from ``system.velocity_names`` (e.g. "A.joint6").
        The imposed value overrides that component's limits: it is an experiment, not a command.
        """
        if isinstance(index, str):
            if index not in self.system.velocity_names:
                names = self.system.velocity_names
                raise DualArmError(
                    f"argument 'index': unknown velocity '{index}'; expected one of {names}"
                )
            index = self.system.velocity_names.index(index)
        if not 0 <= int(index) < self.system.nv:
            raise DualArmError(f"argument 'index' must be in [0, {self.system.nv}), got {index}")
        if value is None:
            self._imposed.pop(int(index), None)
        else:
            if not np.isfinite(value):
                raise DualArmError(f"argument 'value' must be finite, got {value}")
            self._imposed[int(index)] = float(value)
        self.last.free[:] = True
        self.last.free[list(self._imposed)] = False

    def set_base_goal(self, robot: int, goal) -> None:
        """Planar goal ``(x, y, yaw)`` (m, m, rad; world) for robot 0 (A) or 1 (B)'s mobile base,
        through this controller's [`BasePoseTask`][dualarm_qp.control.tasks.base_pose.BasePoseTask];
        None leaves the base to the QP."""
        from dualarm_qp.control.tasks.base_pose import BasePoseTask

        task = next((t for t in self.tasks if isinstance(t, BasePoseTask)), None)
        if task is None:
            raise DualArmError("this controller has no BasePoseTask (fixed bases?)")
        if robot not in (0, 1):
            raise DualArmError(f"argument 'robot' must be 0 (A) or 1 (B), got {robot!r}")
        if goal is not None:
            goal = np.asarray(goal, dtype=float)
            if goal.shape != (3,) or not np.all(np.isfinite(goal)):
                raise DualArmError(
                    f"argument 'goal' must be 3 finite numbers (x, y, yaw), got {goal}"
                )
        task.set_goal(robot, goal)

    def set_gripper(self, arm: str, value: float) -> None:
        """Command arm ``"a"`` or ``"b"``'s gripper: 0 = open .. 1 = closed
        ([`dualarm_qp.gripper`][dualarm_qp.gripper]). Each tick moves ``last.gripper_value`` toward
        it at the gripper's speed; a hold or a safe stop freezes it. NaN, a value outside [0, 1] or
        an arm without a gripper is a DualArmError naming the argument.
        [`reset`][dualarm_qp.control.controller.Controller.reset] keeps it."""
        self.grippers.set(arm, value)

    def hold(self, on: bool = True) -> None:
        """E-stop: while on, every step commands zero velocity at once."""
        self._hold = bool(on)

    def reset(self) -> None:
        """Forget targets, warm starts and the previous command."""
        for t in (self.relative_task, self.reference_task):
            if t is not None:
                t.target.current = t.target.goal = None
                t.active = True
                t.forget()
        self.qp_solver.reset(shortcut=True)
        self.v_prev[:] = 0.0
        self._hold = False
        self._held = 0

    def stop(self, q: np.ndarray, reason: str) -> np.ndarray:
        """A tick that commands the safe stop without solving, for a reason outside the
        controller (a plant gone quiet, a fault upstream): zero velocity, or the fastest
        deceleration the acceleration limit allows. Reported as ``plant_fault`` with
        ``reason`` in ``ctrl.last``, and counted in ``last.failures``."""
        t0 = time.perf_counter()
        q = check_vector("q", q, self.system.nq)
        info = self.last
        info.ticks += 1
        info.iterations, info.iteration_fraction = 0, 0.0
        self.system.update(q, self.kin)
        self._safe_stop()
        info.failures += 1
        self._finish(info, "plant_fault", f"{reason}; safe stop commanded", t0, 0.0, False)
        return self.v.copy()

    # -- the tick ----------------------------------------------------------------------------
    def step(self, q: np.ndarray) -> np.ndarray:
        """One control tick: the velocity (nv,) to apply for the next ``dt``.

        The garbage collector is held off for the tick: a collection it would start here runs
        at the caller's next allocation instead, between ticks. (Measured in a process with a
        large heap: collections of 2 ms, and of 95 ms for the oldest generation, inside ticks
        of 0.1 ms. A real-time loop should also ``gc.freeze()`` after start-up, as the viewer's
        control process does.)
        """
        if not gc.isenabled():
            return self._step(q)
        gc.disable()
        try:
            return self._step(q)
        finally:
            gc.enable()

    def _step(self, q: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        qp = self.qp_solver
        budget = self.tick_budget
        qp.begin(math.inf if budget is None else time.thread_time() + budget, budget)
        q = check_vector("q", q, self.system.nq)
        info = self.last
        info.ticks += 1
        info.iterations, info.iteration_fraction = 0, 0.0
        kin = self.system.update(q, self.kin)
        if self._hold:
            self.v[:] = 0.0
            self._finish(info, "hold", "hold: zero velocity commanded", t0, 0.0, solved=False)
            return self.v.copy()
        prob = self.problem
        prob.compute_rows(kin, self.dt)
        if self.hierarchy != "weighted":
            prob.scale_rows()  # the levels work on the weighted rows themselves
        if self.hierarchy == "eq18":
            ts = time.perf_counter()
            v, status = qp.solve_eq18(self._imposed)
        else:
            prob.compute_bounds(kin, self.dt, self.v_prev)
            for i, val in self._imposed.items():
                prob.lo[i] = prob.hi[i] = val
            prob.compute_inequalities(kin, self.dt)
            ts = time.perf_counter()  # solve time: the QP(s) alone, not the rows
            v, status = qp.solve()
        solve_time = time.perf_counter() - ts
        if v is not None and self.solve_timeout is not None and solve_time > self.solve_timeout:
            took, budget = solve_time * 1e3, self.solve_timeout * 1e3
            v, status = None, f"{TIMEOUT}: solve took {took:.2f} ms > {budget:.2f} ms"
        if v is not None:
            # Solver tolerances can overshoot a bound by ~1e-9: clip so limits hold exactly
            # (eq. 18 has no limits, and no box).
            lo, hi = self._no_box if self.hierarchy == "eq18" else (prob.lo, prob.hi)
            if not clip_into(v, lo, hi, self.v):
                v, status = None, f"{FAILED}: non-finite velocities"
        if v is None and status.startswith(TIMEOUT):
            note = self._deadline_hold()
            qp.reset()
            if note is None:
                info.deadline_holds += 1
                k = self._held
                msg = (
                    f"{status}; holding the last command x{HOLD_DECAY}^{k} "
                    f"({k} of {HOLD_TICKS} ticks)"
                )
                self._finish(info, "deadline_hold", msg, t0, solve_time, solved=False)
                return self.v.copy()
            status = f"{status}; {note}"
        if v is not None:
            self._held = 0
        if v is None:
            self._safe_stop()
            timeout = status.startswith(TIMEOUT)
            info.failures += 1
            info.timeouts += timeout
            qp.reset()
            kind = "solver_timeout" if timeout else "solver_failed"
            self._finish(info, kind, f"{status}; safe stop commanded", t0, solve_time, solved=False)
            return self.v.copy()
        self._finish(info, "ok", qp.note, t0, solve_time, solved=True)
        return self.v.copy()

    def _deadline_hold(self) -> str | None:
        """A tick out of time holds the last command instead of stopping: ``v = HOLD_DECAY *
        v_prev``, into ``self.v``; None if held, else why not (the caller stops).

        A stop at 1 kHz is a velocity step, a jerk on a real arm, for what is mostly one late
        tick; so a miss first decays the last command geometrically. Bounds: at most HOLD_TICKS
        ticks in a row (then the safe stop, from a command already down to 0.8^10 = 11 %), and
        over any number of held ticks the robot travels at most ``HOLD_DECAY / (1 -
        HOLD_DECAY) = 4`` ticks' worth of the last command. Safety, re-checked on this tick's
        own limits (computed before the solve): the held command is clipped into this tick's
        box (joint position limits as velocity bounds at the current q, velocity and, if any,
        acceleration limits), and it is held only if every inequality row (the collision
        dampers) it meets no worse than zero velocity would; a row it would break means a stop.
        With an acceleration limit the decay is at most ``a_max dt`` per tick.
        """
        if self.hierarchy == "eq18" or self._held >= HOLD_TICKS:
            return f"deadline missed {HOLD_TICKS + 1} ticks in a row"
        p = self.problem
        v = self.v
        np.multiply(self.v_prev, HOLD_DECAY, out=v)
        if self.acceleration is not None:
            step = self.acceleration.max_change(self.dt)
            np.clip(v, self.v_prev - step, self.v_prev + step, out=v)
        imposed = list(self._imposed)
        kept = v[imposed].copy()
        np.clip(v, p.lo, p.hi, out=v)
        # An imposed velocity (an experiment, e.g. a spinning joint) decays with the rest
        # rather than jumping back to its value; within the velocity limits.
        v[imposed] = np.clip(kept, self._vlo[imposed], self._vhi[imposed])
        if p.n_in:
            Cv = p.C @ v
            tol = 1e-9
            lo, hi = np.minimum(p.cl, 0.0) - tol, np.maximum(p.cu, 0.0) + tol
            bad = np.flatnonzero((Cv < lo) | (Cv > hi))
            if bad.size:
                v[:] = self.v_prev  # the stop decelerates from the command sent last
                return f"the held command would break {bad.size} limit row(s)"
        self._held += 1
        return None

    def _safe_stop(self) -> None:
        """Zero velocity, or as close to it as the acceleration limit allows this tick."""
        if self.acceleration is None:
            self.v[:] = 0.0
        else:
            step = self.acceleration.max_change(self.dt)
            np.clip(0.0, self.v_prev - step, self.v_prev + step, out=self.v)
            np.clip(self.v, self._vlo, self._vhi, out=self.v)

    def _finish(self, info: StepInfo, status, message, t0, solve_time, solved) -> None:
        rel = self.relative_task
        info.solver_ok = status not in (
            "solver_failed", "solver_timeout", "plant_fault", "deadline_hold"
        )  # fmt: skip
        info.solve_time = solve_time
        if solved and rel is not None and rel.active and self._l1 is not None:
            M, r, s = self._rel_view
            info.relative_residual, bmax = residual(M, r, s, self.v)
            # Met when the residual would leave less than 0.1 mm of steady-state error
            # (residual / K), or is within 1% of what the task asks.
            info.relative_task_met = info.relative_residual <= max(rel.gain * 1e-4, 1e-2 * bmax)
            if not info.relative_task_met and status == "ok":
                status = "task_unmet"
                unmet = (
                    f"relative task not met: residual {info.relative_residual:.2e} "
                    "(limits or an unreachable target); moving as close as the limits allow"
                )
                message = "; ".join(m for m in (unmet, message) if m)
        elif not solved:
            info.relative_task_met = False
        soft = self.problem.soft
        info.soft_rows = soft.k
        info.row_slack = float(soft.slack.max()) if solved and soft.k else 0.0
        if info.row_slack > 1e-6:
            note = (
                f"{soft.k} inequality row(s) relaxed, the largest by {info.row_slack:.3g} "
                "(e.g. a pair in penetration pushed apart as fast as the limits allow)"
            )
            message = "; ".join(m for m in (message, note) if m)
        info.box_valid = solved and self.hierarchy != "eq18"
        col = self.collision
        if col is not None:
            info.min_distance = col.min_distance
            if solved and col.min_distance < col.config.d_s - BREACH_TOLERANCE:
                # The solution's rows push the pair apart; the status says it is inside.
                info.breaches += 1
                pair = " - ".join(col.min_pair or ())
                note = (
                    f"collision breach: {pair} {col.min_distance * 1e3:.1f} mm apart, inside "
                    f"d_s = {col.config.d_s * 1e3:.0f} mm; pushing apart"
                )
                message = "; ".join(m for m in (note, message) if m)
                if status in ("ok", "task_unmet"):
                    status = "collision_breach"
        info.status = status
        info.message = message
        if status not in FROZEN:
            self.grippers.step(self.dt)
        self.v_prev[:] = self.v
        info.tick_time = time.perf_counter() - t0
