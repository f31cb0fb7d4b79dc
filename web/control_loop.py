"""The control loop: the simulated robot, its controller, and the 1 kHz tick that connects them
to the viewer through shared memory.

It runs in the control process (`dualarm_qp.web.control_process`), on its own
interpreter. It holds its rate with absolute deadlines (`dualarm_qp.web.realtime`); if it
ever falls more than a few periods behind (a rebuild, a stall) it restarts the schedule from now
instead of bursting to catch up.

Every tick:

1. if the command block's sequence number moved, copy it (seqlock) and apply what changed;
2. feed the targets: scenario playback, the device stream (`dualarm_qp.web.operator_io`), or the
   teleop goals through [`GoalInterpolator`][dualarm_qp.control.goal_interpolator.GoalInterpolator]
   (the watchdog holds the last target when the browser dragging a gizmo is lost);
3. ``q = plant.read()``; ``v = ctrl.step(q)`` (or the safe stop, if the plant reports a fault);
   ``plant.send(v)``; ``plant.advance(dt)``: the plant
   ([`dualarm_qp.plants.plant`][dualarm_qp.plants.plant]) is the kinematic integrator by default,
   MuJoCo physics or a robot's driver with ``--plant``;
4. write the state block (seqlock).

Nothing the viewer sends can crash the loop: every command is validated and clamped here again
(the viewer validates first; the settings in `dualarm_qp.web.settings`), rejected values
are logged and ignored, and an exception in a tick is logged, commands a stop (zero velocity)
and the loop carries on.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import time
import traceback
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.control.tasks.base_pose import BasePoseTask
from dualarm_qp.control.tick_status import TickWindow
from dualarm_qp.web.operator_io import DRAG_TARGETS
from dualarm_qp.web.realtime import set_timer_slack, sleep_until
from dualarm_qp.web.settings import (
    SPIN_RANGE,
    Settings,
    settings_from_commands,
    teleop_options,
)
from dualarm_qp.web.shared_state import (
    BASE_KINDS,
    COMMAND_LAYOUT,
    DRAG_KEYS,
    DRAG_LABELS,
    NMAX,
    RING,
    STATUS_CODES,
    Mirror,
    SharedBlock,
    pose_from7,
    pose_to7,
    set_text,
    valid_pose7,
)

log = logging.getLogger("dualarm_qp.web.control")

STATUS_INDEX = {name: i for i, name in enumerate(STATUS_CODES)}
UNREACHABLE_WINDOW = 0.25  # s: unmet and no progress over this long -> "out of reach"
UNREACHABLE_ERROR = 5e-3  # m: smaller errors are not worth calling out of reach
UNREACHABLE_PROGRESS = 5e-4  # m: less progress per window (or < 2 % of the error) is stuck


def spin_joint_name(system) -> str:
    """A's joint six (the paper's), or A's last joint for an arm without one."""
    names = system.robot_a.joint_names[len(system.shared) :]  # A's own joints
    return "A." + ("joint6" if "joint6" in names else names[-1])


class ControlLoop:
    """The simulated robot, its controller, and the tick that connects them to the blocks."""

    def __init__(
        self,
        preset: str,
        rate: float,
        state: SharedBlock,
        cmd: SharedBlock,
        scenarios: list[str] | None = None,
        plant: str = "kinematic",
        plant_options: dict | None = None,
        io: dict | None = None,
    ):
        import dualarm_qp as dq  # noqa: F401  (imported here: the viewer's import stays light)
        from dualarm_qp.web.operator_io import InputLink, SessionLink

        self.preset = preset
        self.plant_name = plant
        self.plant_options = dict(plant_options or {})
        self.plant = None
        self.rate = float(rate)
        self.dt = 1.0 / self.rate
        self.state = state
        self.cmd = cmd
        self.scenario_specs = list(scenarios or [])  # "path::variant", see .scenarios
        self.cm = Mirror(COMMAND_LAYOUT)  # the last consistent copy of the commands
        self.applied = Mirror(COMMAND_LAYOUT)  # the commands as last applied, for diffs
        self.settings = Settings()
        self.rel = GoalInterpolator()
        self.ref = GoalInterpolator()
        self.sim_time = 0.0
        self.ticks = 0
        self.rel_goal_version = 0
        self.ref_goal_version = 0
        self.clamped = 0
        self.notice_id = 0
        self.notice = ""
        self.error = ""
        self.lost = [False] * len(DRAG_KEYS)  # per gizmo: its drag's input is lost
        self.clock = time.monotonic  # the viewer's liveness stamps use the same clock
        self.unmet_since: float | None = None
        self.unmet_err0 = 0.0
        self.unreachable = False
        self.ref_enabled = True
        self.base_cmd = [False, False]
        self.base_goal = np.zeros((2, 3))
        self.spin = 0.0
        # The panel's gripper commands (A, B), None until the panel sends one: kept across
        # rebuilds and scenarios, applied to whichever controller is the viewer's.
        self.gripper: list[float | None] = [None, None]
        self.hold = False
        self.quit = False
        self.scenario = None  # the ScenarioPlayer loaded (playing, paused or done), if any
        self.scenario_owns = False  # True while a scenario's controller drives the robot
        self.scenario_index = -1
        self.scenario_playing = False
        self._last_log: dict[str, float] = {}
        self.generation = 0
        self.period = 0.0  # s, start-to-start of the last tick (set by run)
        self.rate_hz = 0.0
        self.overruns = 0
        # Ticks counted and safe stops over the last second: the panel's Tick and QP lines.
        self.window = TickWindow()
        self._outcome = "idle"
        self.kin_rel_p = np.zeros(3)
        self.full_every = max(1, int(self.rate // 250))
        self._dirty = True
        io = dict(io or {})
        self.session = SessionLink(io.get("record"))
        self.inputs = None
        if io.get("input_port") is not None:
            try:
                self.inputs = InputLink(
                    io.get("input_host", "127.0.0.1"), io["input_port"], io.get("token")
                )
            except Exception as exc:  # a busy port: the viewer runs on, without devices
                self._warn(f"no device stream: {type(exc).__name__}: {exc}")
        self._io_dirty = True
        self._io_written = 0.0
        if self.cmd.read_into(self.cm, retries=1000, pause=1e-4):
            self.settings, problems = settings_from_commands(self.cm.f, self.settings)
            for p in problems:
                self._warn(p)
        self.build(carry=False)
        # Apply the other commands already there (a restarted process picks up the spin, the
        # hold, the base commands...), except the ones the build just took into account.
        old = self.applied.f
        old.reset[()] = self.cm.f.reset[()]
        old.settings_version[()] = self.cm.f.settings_version[()]
        old.scenario_index[()] = -1
        old.drag_lost[:] = self.cm.f.drag_lost  # a browser lost before this process started
        self.apply_commands(self.cm.f, old)
        np.copyto(self.applied.raw, self.cm.raw)
        if io.get("record_at_start"):
            self._notify(f"recording {self.session.start(self)}")

    # -- building ------------------------------------------------------------------------
    def build(self, carry: bool = True) -> None:
        """(Re)build the system and controller from the settings; keep the robot where it is
        (joints and base poses) when ``carry``, else start from the preset's neutral pose."""
        import dualarm_qp as dq
        from dualarm_qp.teleop import options as teleop

        s = self.settings
        base = None if s.base == "preset" else s.base
        system = dq.load_system(self.preset, base=base)
        q = system.neutral()
        if carry:
            old, old_q = self.system, self.q
            for (b_old, qs_old, _), (b_new, qs_new, _) in zip(old.bases, system.bases, strict=True):
                pose = np.array(b_old.xy_yaw(old_q[qs_old]))
                if b_new.nq:
                    q[qs_new] = pose
                else:
                    b_new.placement = pose  # a base made fixed stays where it is
            q[system.joint_q] = old_q[old.joint_q]  # the same preset: the same joints
        previous = self.ctrl if carry else None
        if self.session.active and (system.nq, system.nv) != (self.system.nq, self.system.nv):
            self._notify(self.session.stop("a new base type: a session records one system"))
        ctrl = self.session.tape(
            teleop.build_controller(system, self.dt, teleop_options(s)), teleop_options(s)
        )
        self.base_task = teleop.base_task(ctrl) or BasePoseTask()
        self.adopt(system, ctrl, q, scenario=False, carry=carry)
        self._apply_gains()
        self._apply_spin()
        self._apply_gripper(previous)
        if carry:
            if self.rel.end is not None:
                ctrl.set_relative_target(self.rel.end)
            if self.ref_enabled and self.ref.end is not None:
                ctrl.set_reference_target(self.ref.end)
        if not self.ref_enabled:
            ctrl.set_reference_target(None)
        for i in range(2):
            self._apply_base(i)

    def adopt(
        self, system, ctrl, q: np.ndarray, scenario: bool = True, carry: bool = False
    ) -> None:
        """Drive ``system`` with ``ctrl`` from ``q`` (the viewer's own, or a scenario's);
        ``carry``: the robot stays as it is (a rebuild for new settings), the plant too."""
        if system.nq > NMAX or system.nv > NMAX:
            from dualarm_qp.errors import DualArmError

            raise DualArmError(f"the viewer holds at most {NMAX} joints, got nq = {system.nq}")
        self._plant_for(system, q, carry)
        self.system, self.ctrl, self.q = system, ctrl, np.array(q, dtype=float)
        self.scenario_owns = scenario
        self.spin_index = system.velocity_names.index(spin_joint_name(system))
        _, vhi = system.velocity_limits()
        self.v_nominal = vhi
        self.v_limit = vhi.copy()
        self.imposed = np.zeros(system.nv, dtype=bool)
        # With one robot and two arms, there is one base: robot A's.
        self.mobile = [bool(system.robot_a.base.nq),
                       bool(system.robot_b.base.nq) and not system.one_robot]  # fmt: skip
        self.base_kind = [BASE_KINDS.index(system.robot_a.base.kind),
                          BASE_KINDS.index(system.robot_b.base.kind)]  # fmt: skip
        self.generation += 1
        self.unmet_since = None
        self.unreachable = False
        ctrl.hold(self.hold)
        if self.inputs is not None:
            self.inputs.bind(self)

    def _plant_for(self, system, q: np.ndarray, carry: bool) -> None:
        """The plant for ``system``, put at ``q`` unless ``carry``. A system of the same shape
        (a rebuild for a new solver or hierarchy) keeps its plant: the physics, or the
        driver's connection, carry on; another shape (a new base type) gets a new one."""
        from dualarm_qp.plants.registry import make_plant

        shape = (system.name, system.base_types, tuple(system.velocity_names), system.nq)
        old = self.plant
        if old is not None and getattr(self, "_plant_shape", None) == shape:
            old.system = system
            if not carry:
                old.reset(q)
            return
        if old is not None:
            self.plant = None
            old.close()
        self.plant = make_plant(self.plant_name, system, self.dt, **self.plant_options)
        self._plant_shape = shape
        self.plant.reset(q)

    def take_over_from_scenario(self) -> None:
        """The viewer's controller again, from where the scenario left the robot and its
        targets."""
        ctrl = self.ctrl
        rel = ctrl.relative_task.target.goal if ctrl.relative_task is not None else None
        ref = ctrl.reference_task.target.goal if ctrl.reference_task is not None else None
        self.rel.reset(rel if rel is not None else self.system.relative_pose(self.q))
        self.ref.reset(ref if ref is not None else self.system.reference_pose(self.q))
        self.build(carry=True)
        self.rel_goal_version += 1
        self.ref_goal_version += 1

    def _apply_gains(self) -> None:
        from dualarm_qp.teleop.options import apply_options

        apply_options(self.ctrl, teleop_options(self.settings))
        self.v_limit = self.v_nominal * self.settings.velocity_scale
        if self.inputs is not None:
            self.inputs.set_speed(
                self.system, self.settings.max_lin_speed, self.settings.max_ang_speed
            )
        if self.session.active and not self.scenario_owns:
            self.session.recorder.event("options", **teleop_options(self.settings).to_dict())

    def _apply_spin(self) -> None:
        rad_s = self.spin * 2.0 * math.pi
        self.ctrl.set_joint_velocity(self.spin_index, rad_s if self.spin else None)
        self.imposed[:] = False
        if self.spin:
            self.imposed[self.spin_index] = True

    def _apply_gripper(self, previous=None) -> None:
        """Give the viewer's controller the panel's gripper commands. ``previous``: the
        controller it replaces (a rebuild, or a scenario's); its fingers' values and commands
        carry over, so a rebuild does not snap the fingers back to the preset's start."""
        grippers = self.ctrl.grippers
        target = np.full(2, np.nan)
        for i, motion in enumerate(grippers.motions):
            if motion is None:
                continue
            old = previous.grippers.motions[i] if previous is not None else None
            if old is not None:
                motion.reset(old.value)
                target[i] = old.target
            if self.gripper[i] is not None:
                target[i] = self.gripper[i]
        grippers.set_all(target)  # NaN: that arm's command stays

    def _set_gripper(self, i: int, value: float) -> None:
        """The panel's command for arm ``i``, checked again here (the viewer's guard already
        dropped anything else): not a number in [0, 1], or an arm without a gripper, is
        ignored and logged, never applied."""
        from dualarm_qp.errors import DualArmError
        from dualarm_qp.gripper import check_value

        arm = "AB"[i]
        if self.ctrl.grippers.motions[i] is None:
            self._warn(f"ignored a gripper command for arm {arm}: it has no gripper")
            return
        try:
            x = check_value(value, f"gripper {arm}")
        except DualArmError as exc:
            self._warn(f"ignored a bad gripper command: {exc}", key=f"gripper {arm}")
            return
        self.gripper[i] = x
        if not self.scenario_owns:  # a scenario scripts its own; the panel's waits for the end
            self.ctrl.set_gripper("ab"[i], x)

    def _apply_base(self, i: int) -> None:
        if not self.mobile[i]:
            return
        if self.inputs is not None and self.inputs.device_has(("base_a", "base_b")[i]):
            return  # a device drives this base: the gizmo's goal waits until a drag takes it
        if self.base_task in self.ctrl.tasks:  # the viewer's controller (a scenario's has none)
            self.ctrl.set_base_goal(i, self.base_goal[i] if self.base_cmd[i] else None)

    # -- messages --------------------------------------------------------------------------
    def _notify(self, text: str | None) -> None:
        if not text:
            return
        self.notice = text
        self.notice_id += 1
        self._io_dirty = True

    def _warn(self, text: str, key: str | None = None) -> None:
        """Log (at most once a second per key) and show it to the user."""
        now = time.monotonic()
        k = key or text
        if now - self._last_log.get(k, -1e9) >= 1.0:
            log.warning(text)
            self._last_log[k] = now
        self._notify(text)

    # -- commands --------------------------------------------------------------------------
    def poll_commands(self) -> None:
        if self.cmd.seq == self.cm.seq:
            return
        if not self.cmd.read_into(self.cm, retries=3):
            return  # the viewer is mid-write: try again next tick
        self._dirty = True  # publish the effect of these commands at once
        try:
            self.apply_commands(self.cm.f, self.applied.f)
        finally:
            np.copyto(self.applied.raw, self.cm.raw)

    def apply_commands(self, f, old) -> None:
        if f.quit[()]:
            self.quit = True
            return
        if f.settings_version[()] != old.settings_version[()]:
            new, problems = settings_from_commands(f, self.settings)
            for p in problems:
                self._warn(f"ignored bad setting: {p}", key=p.split(":")[0])
            rebuild = new.structural() != self.settings.structural()
            self.settings = new
            if self.scenario_owns:
                pass  # applied when the viewer's controller takes over again
            elif rebuild:
                self.build(carry=True)
                self._notify(f"rebuilt: {new.hierarchy}, {new.form}, {new.solver}, base {new.base}")
            else:
                self._apply_gains()
        if f.reset[()] != old.reset[()]:
            self.do_reset()
        if f.hold[()] != old.hold[()]:
            self.hold = bool(f.hold[()])
            self.ctrl.hold(self.hold)
        if f.spin[()] != old.spin[()]:
            x = float(f.spin[()])
            if math.isfinite(x):
                lo, hi = SPIN_RANGE
                if not lo <= x <= hi:
                    self._warn(f"spin {x:g} rev/s outside [{lo:g}, {hi:g}], clamped")
                self.spin = min(max(x, lo), hi)
                if not self.scenario_owns:
                    self._apply_spin()
            else:
                self._warn(f"ignored bad spin value {x}")
        for i in range(2):
            if f.gripper_version[i] != old.gripper_version[i]:
                self._set_gripper(i, float(f.gripper[i]))
        if f.ref_enabled[()] != old.ref_enabled[()]:
            self.ref_enabled = bool(f.ref_enabled[()])
            if self.scenario_owns:
                pass
            elif not self.ref_enabled:
                self.ctrl.set_reference_target(None)
            else:
                T = self.ref.end
                if T is None:
                    T = self.system.reference_pose(self.q)
                self.ref.reset(T)
                self.ctrl.set_reference_target(T)
                self.ref_goal_version += 1
        if f.rel_version[()] != old.rel_version[()]:
            self._push_goal(self.rel, f.rel_goal, "relative")
        if f.ref_version[()] != old.ref_version[()] and self.ref_enabled:
            self._push_goal(self.ref, f.ref_goal, "reference")
        for i in range(len(DRAG_KEYS)):
            if f.drag_lost[i] != old.drag_lost[i]:
                self._hold_lost_input(i, "the browser dragging it disconnected mid-drag")
            if f.drag[i] != old.drag[i] and self.lost[i]:
                self.lost[i] = False  # a drag ended or a new one began: its own input now
            if f.drag[i] and not old.drag[i] and self.inputs is not None:
                self.inputs.take(DRAG_TARGETS[i])  # the gizmo takes its target from a device
        if f.base_version[()] != old.base_version[()] or np.any(f.base_cmd != old.base_cmd):
            for i in range(2):
                g = np.array(f.base_goal[i], dtype=float)
                if not np.all(np.isfinite(g)):
                    self._warn(f"ignored a non-finite goal for base {'AB'[i]}")
                    continue
                self.base_goal[i] = g
                self.base_cmd[i] = bool(f.base_cmd[i])
                moved = f.base_version[()] != old.base_version[()] or f.base_cmd[i]
                if self.inputs is not None and self.base_cmd[i] and moved:
                    self.inputs.take(DRAG_TARGETS[2 + i])
                if not self.scenario_owns:
                    self._apply_base(i)
        if (
            f.scenario_index[()] != old.scenario_index[()]
            or f.scenario_play[()] != old.scenario_play[()]
            or f.scenario_restart[()] != old.scenario_restart[()]
        ):
            self._scenario_command(f, old)
        if f.record[()] != old.record[()]:
            self.toggle_recording()

    def toggle_recording(self) -> None:
        """The panel's Record button: start a session, or stop the one under way."""
        if self.session.active:
            self._notify(self.session.stop())
            return
        if self.scenario_owns:
            self._warn("recording records teleoperation: stop the scenario first")
            return
        try:
            self._notify(f"recording {self.session.start(self)}")
        except Exception as exc:  # a folder we cannot write: say so, keep running
            self.session.recorder = None
            self._warn(f"cannot record: {type(exc).__name__}: {exc}")

    def _push_goal(self, interp: GoalInterpolator, x: np.ndarray, which: str) -> None:
        if not valid_pose7(x):
            self._warn(f"ignored a malformed {which} target {np.round(x, 3).tolist()}")
            return
        if self.scenario_owns:
            self.stop_scenario()  # grabbing a gizmo takes the robot back from a scenario
            self._notify("scenario stopped: teleoperation took over")
        T = pose_from7(x)
        if np.linalg.norm(T.translation) > 100.0:
            self._warn(f"ignored a {which} target {np.linalg.norm(T.translation):.0f} m away")
            return
        if self.inputs is not None:
            self.inputs.take(which)  # "relative" or "reference": the gizmo has it now
        interp.push(T, self.sim_time)

    def do_reset(self) -> None:
        """The preset's start pose, targets dropped (latched again at the first tick)."""
        self.stop_scenario()
        if self.session.active:  # the robot jumps back: no replay could follow
            self._notify(self.session.stop("reset to the start pose"))
        self.rel.reset(None)
        self.ref.reset(None)
        self.base_cmd = [False, False]  # the bases go back to the QP
        self.gripper = [None, None]  # the grippers go back to the preset's start
        self.hold = bool(self.cm.f.hold[()])
        self.build(carry=False)
        self.ctrl.reset()
        self.ctrl.hold(self.hold)
        self.lost = [False] * len(DRAG_KEYS)
        self.unmet_since = None
        self.unreachable = False
        self.sim_time = 0.0
        self._notify("reset to the start pose")

    # -- scenarios -------------------------------------------------------------------------
    def _scenario_command(self, f, old) -> None:
        from dualarm_qp.web.scenarios import ScenarioPlayer

        idx = int(f.scenario_index[()])
        play = bool(f.scenario_play[()])
        restart = f.scenario_restart[()] != old.scenario_restart[()]
        if not 0 <= idx < len(self.scenario_specs):
            if idx != -1:
                self._warn(f"ignored scenario index {idx}")
            self.stop_scenario()
            return
        sc = self.scenario
        if idx != self.scenario_index or restart or sc is None or sc.done:
            if not play:
                return  # nothing to pause
            self.stop_scenario()
            spec = self.scenario_specs[idx]
            try:
                self.scenario = ScenarioPlayer.load(spec)
            except Exception as exc:  # a bad file is reported, never fatal
                self._warn(f"cannot play {Path(spec.split('::')[0]).name}: {exc}")
                return
            self.scenario_index = idx
            if self.session.active:
                self._notify(self.session.stop("a scenario took the robot"))
            self.scenario.start(self)
            self._notify(f"scenario {self.scenario.name}: started")
        self.scenario_playing = play and not self.scenario.done
        if not self.scenario_playing:
            self.scenario.pause(self)

    def stop_scenario(self) -> None:
        if self.scenario is not None and self.scenario_owns:
            self.scenario.stop(self)
        self.scenario = None
        self.scenario_index = -1
        self.scenario_playing = False

    # -- the tick --------------------------------------------------------------------------
    def feed_targets(self) -> None:
        t = self.sim_time
        ctrl = self.ctrl
        if self.scenario_playing:
            if not self.hold:
                self.scenario.advance(self, self.dt)
                if self.scenario.done:
                    self.scenario_playing = False
                    self._notify(f"scenario {self.scenario.name}: finished")
            return
        if self.scenario_owns:
            return  # paused: the scenario's last targets stay
        self.watch_inputs()
        pairs = (
            (self.rel, ctrl.set_relative_target, "relative"),
            (self.ref, ctrl.set_reference_target, "reference"),
        )
        for interp, setter, target in pairs:
            if interp.end is None:
                continue
            if self.inputs is not None and self.inputs.device_has(target):
                continue  # a device drives it (the arbiter sets it)
            if setter is ctrl.set_reference_target and not self.ref_enabled:
                continue
            if interp.pending:
                T, twist = interp.sample(t)
                setter(T, twist)
                if twist is None:
                    interp.finish()  # arrived: nothing more to hand over until a new sample

    def watch_inputs(self) -> None:
        """The watchdog: hold a drag's target when the browser dragging it is lost.

        A drag sends no update while the pointer is held still, and a slow client sends them
        late, so a gap in updates means nothing. What counts is the viewer's liveness stamp
        for that browser (its messages and its answers to websocket pings): when it is older
        than ``stale_timeout`` the browser is gone (network lost, machine asleep, tab killed
        without closing the socket) and the target holds where it was last sent.
        """
        f = self.cm.f
        if not f.drag.any() and not any(self.lost):
            return
        now = self.clock()
        timeout = self.settings.stale_timeout
        for i in range(len(DRAG_KEYS)):
            lost = bool(f.drag[i]) and now - float(f.drag_alive[i]) > timeout
            if lost and not self.lost[i]:
                self._hold_lost_input(
                    i, f"no sign of life from the browser dragging it for {timeout:g} s"
                )
            elif self.lost[i] and not lost:
                self._dirty = True
            self.lost[i] = lost

    def _hold_lost_input(self, i: int, why: str) -> None:
        """Hold gizmo ``i``'s target where it was last sent, and say why."""
        key = DRAG_KEYS[i]
        # A base's goal is a pose, not a stream: it already stays where it was last sent.
        interp, setter = {
            "rel": (self.rel, self.ctrl.set_relative_target),
            "ref": (self.ref, self.ctrl.set_reference_target),
        }.get(key, (None, None))
        usable = not self.scenario_owns and (key != "ref" or self.ref_enabled)
        if interp is not None and interp.end is not None and usable:
            interp.finish()
            setter(interp.end)
        self.lost[i] = bool(self.cm.f.drag[i])
        self._dirty = True
        self._warn(f"teleop input lost ({why}): holding {DRAG_LABELS[i]}", key=f"lost {key}")

    def check_reach(self, info) -> None:
        """Flag a relative target the robot cannot reach; once the user let go, pull the goal
        back to the closest pose the robot reached, so the gizmo shows what is reachable."""
        t = self.sim_time
        if info.status != "task_unmet" or self.scenario_owns:
            self.unmet_since = None
            self.unreachable = False
            return
        err = self._goal_distance()
        if self.unmet_since is None:
            self.unmet_since, self.unmet_err0 = t, err
            return
        if t - self.unmet_since < UNREACHABLE_WINDOW:
            return
        # Stuck: the rate-limited target has arrived at the goal, and at the robot's rate of
        # progress the error would take more than ~12 s to close.
        stuck = (
            err > UNREACHABLE_ERROR
            and self.ctrl.relative_task.target.settled
            and self.unmet_err0 - err < max(UNREACHABLE_PROGRESS, 0.02 * err)
        )
        self.unmet_since, self.unmet_err0 = t, err
        self.unreachable = stuck
        dragging = bool(self.cm.f.drag[0])
        if stuck and not dragging:
            T = self.system.relative_pose(self.q)
            self.rel.reset(T)
            self.ctrl.jump_relative_target(T)  # no slow walk back
            self.rel_goal_version += 1
            self.clamped += 1
            self._notify(
                f"relative target out of reach: moved it to the closest reachable pose, "
                f"{err * 1e3:.0f} mm from the request"
            )
            self.unmet_since = None
            self.unreachable = False

    def _goal_distance(self) -> float:
        goal = self.ctrl.relative_task.target.goal
        if goal is None:
            return 0.0
        return float(np.linalg.norm(self.kin_rel_p - goal.translation))

    def tick(self) -> None:
        start = time.monotonic()
        self.poll_commands()
        if self.quit:
            return
        used = []
        if self.inputs is not None:
            used = self.inputs.tick_inputs(self, start, apply=not self.scenario_owns)
        self.feed_targets()
        ctrl, plant = self.ctrl, self.plant
        q, v_measured, _ = plant.read()
        self.q = q
        stepped = time.monotonic()  # the controller takes this tick's targets now
        v = ctrl.step(q) if plant.fault is None else ctrl.stop(q, plant.fault)
        info = ctrl.last
        self._outcome = info.status
        kin = ctrl.kin
        self.kin_rel_p = kin.p23
        self.check_reach(info)
        if self.inputs is not None:
            self.inputs.follow_gizmos(self, start)
        self.write_state(q, v, info, kin)
        plant.send(v)
        # Whichever controller drives (the viewer's or a scenario's), its gripper commands
        # (NaN for an arm without a gripper: the plant leaves that arm alone).
        plant.send_gripper(info.gripper_command)
        if self.inputs is not None and used:
            self.inputs.after_send(used, stepped, time.monotonic())
        if self.session.active and not self.scenario_owns:
            self.session.recorder.tick(self.sim_time, q, v, v_measured)
        plant.advance(self.dt)
        self.sim_time += self.dt
        self.ticks += 1

    def safe_tick(self) -> None:
        """A tick that never raises: an exception stops the robot and is reported."""
        try:
            self.tick()
        except Exception as exc:
            msg = f"{type(exc).__name__}: {exc}"
            if msg != self.error:
                log.error("control tick failed: %s\n%s", msg, traceback.format_exc())
            self.error = msg
            self._outcome = "error"
            with self.state.write() as s:
                s.v[:] = 0.0
                s.status[()] = STATUS_INDEX["error"]
                set_text(s.error, msg)
                s.heartbeat[()] = time.monotonic()
            self.sim_time += self.dt
            self.ticks += 1

    def write_state(self, q, v, info, kin) -> None:
        """Every tick: the timing rings, tick count and heartbeat. Every ``full_every`` ticks
        (and on events): everything else, at >= 200 Hz, far above the viewer's 30 Hz."""
        if self.ticks % self.full_every and not self.hold and not self._dirty:
            with self.state.write() as s:
                self._write_rings(s, info)
            return
        self._write_full(q, v, info, kin)

    def _write_rings(self, s, info) -> None:
        k = self.ticks % RING
        s.period_ring[k] = self.period
        s.solve_ring[k] = info.solve_time
        s.tick_ring[k] = info.tick_time
        s.ring_index[()] = self.ticks + 1
        s.tick[()] = self.ticks
        s.sim_time[()] = self.sim_time
        s.heartbeat[()] = time.monotonic()

    def _write_full(self, q, v, info, kin) -> None:
        self._dirty = False
        nq, nv = self.system.nq, self.system.nv
        ctrl = self.ctrl
        ratio = np.abs(v) / self.v_limit
        ratio[self.imposed] = 0.0
        j = int(np.argmax(ratio)) if nv else 0
        rel_goal = ctrl.relative_task.target.goal
        rel_cur = ctrl.relative_task.target.current
        ref_task = ctrl.reference_task
        ref_goal = ref_task.target.goal if ref_task is not None and ref_task.active else None
        if rel_goal is not None and self.rel.end is None:
            # The controller latched its first target at the current pose: adopt it.
            self.rel.reset(rel_goal)
            self.rel_goal_version += 1
        if ref_goal is not None and self.ref.end is None and self.ref_enabled:
            self.ref.reset(ref_goal)
            self.ref_goal_version += 1
        with self.state.write() as s:
            self._write_rings(s, info)
            s.generation[()] = self.generation
            s.nq[()], s.nv[()] = nq, nv
            s.base_kind[:] = self.base_kind
            s.q[:nq] = q
            s.v[:nv] = v
            s.v_limit[:nv] = self.v_limit
            s.active[:nv] = info.active_mask
            s.status[()] = STATUS_INDEX.get(info.status, 0)
            set_text(s.message, info.message)
            s.failures[()] = info.failures
            s.rel_pos_err[()] = info.relative_position_error
            s.rel_rot_err[()] = info.relative_rotation_error
            s.ref_pos_err[()] = info.reference_position_error
            s.ref_rot_err[()] = info.reference_rotation_error
            s.solve_time[()] = info.solve_time
            s.tick_time[()] = info.tick_time
            s.min_distance[()] = getattr(info, "min_distance", math.inf)
            has_collision = getattr(info, "collision", None) is not None
            s.collision_rows[()] = len(info.collision_pairs) if has_collision else -1
            s.vel_ratio[()] = ratio[j] if nv else 0.0
            s.vel_ratio_index[()] = j
            a, b = kin.a, kin.b
            _pose7(a.R_we, a.p_we, s.ee_a)
            _pose7(b.R_we, b.p_we, s.ee_b)
            _pose7(kin.R23, kin.p23, s.rel_pose)
            if rel_goal is not None:
                pose_to7(rel_goal, s.rel_goal)
                pose_to7(rel_cur, s.rel_tracked)
            s.rel_goal_version[()] = self.rel_goal_version
            if ref_goal is not None:
                pose_to7(ref_goal, s.ref_goal)
            s.ref_goal_version[()] = self.ref_goal_version
            s.ref_enabled[()] = int(ref_goal is not None)
            for i, (r, qs) in enumerate(((self.system.robot_a, self.system.q_base_a),
                                         (self.system.robot_b, self.system.q_base_b))):  # fmt: skip
                s.base_pose[i] = r.base.xy_yaw(q[qs])
            s.base_goal[:] = self.base_goal
            s.base_cmd[:] = self.base_cmd
            s.hold[()] = int(self.hold)
            s.stale[()] = int(any(self.lost))
            s.stale_mask[()] = sum(1 << i for i, lost in enumerate(self.lost) if lost)
            s.unreachable[()] = int(self.unreachable)
            s.clamped[()] = self.clamped
            s.spin[()] = self.spin
            s.gripper_command[:] = info.gripper_command
            measured = self.plant.read_gripper()
            s.gripper_value[:] = np.where(np.isnan(measured), info.gripper_value, measured)
            sc = self.scenario
            s.scenario_index[()] = self.scenario_index
            s.scenario_playing[()] = int(self.scenario_playing)
            s.scenario_time[()] = sc.time if sc else 0.0
            s.scenario_duration[()] = sc.duration if sc else 0.0
            s.scenario_done[()] = int(bool(sc and sc.done))
            s.settings_version[()] = self.cm.f.settings_version[()]
            if self.notice_id != s.notice_id[()]:
                set_text(s.notice, self.notice)
                s.notice_id[()] = self.notice_id
            if self.error:
                set_text(s.error, self.error)
            s.rate_hz[()] = self.rate_hz
            s.overruns[()] = self.overruns
            now = time.perf_counter()
            # True stops first; the DEGRADED kinds (held or breached, not stopped) show only
            # when no stop happened in the window.
            stops = self.window.stops(now) or self.window.degraded(now)
            s.stops_window[()] = sum(stops.values())
            s.stops_total[()] = self.window.total_stops
            s.timeouts_total[()] = self.window.totals.get("solver_timeout", 0)
            worst = max(stops, key=stops.get) if stops else "ok"
            s.stop_kind[()] = STATUS_INDEX.get(worst, STATUS_INDEX["error"])
            plant = self.plant
            set_text(s.plant, plant.describe())
            s.plant_rate[()] = plant.rate_hz
            s.saturations[()] = plant.saturations
            set_text(s.plant_fault, plant.fault or "")
            now = time.monotonic()
            if now - self._io_written >= 0.2 or self._io_dirty:  # the panel updates at 5 Hz
                self._io_dirty = False
                self._io_written = now
                lines = [self.inputs.panel_text(now) if self.inputs is not None else "",
                         self.session.panel_text(self)]  # fmt: skip
                set_text(s.io_text, "\n\n".join(x for x in lines if x))
            s.recording[()] = int(self.session.active)
            s.ready[()] = 1

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> None:
        set_timer_slack()
        gc.collect()
        gc.freeze()  # the long-lived objects built so far never need scanning again
        period = self.dt
        self.period = 0.0
        self.rate_hz = 0.0
        self.overruns = 0
        count = 0
        parent = os.getppid()
        deadline = time.perf_counter()
        last_start = None
        while not self.quit:
            start = time.perf_counter()
            if last_start is not None:
                self.period = start - last_start
            last_start = start
            if start - deadline > period:
                self.overruns += 1
            self._outcome = "idle"
            self.safe_tick()
            count += 1
            self.window.add(start, self._outcome)
            self.rate_hz = self.window.rate(start)
            if count % 100 == 0 and os.getppid() != parent:
                # The viewer died without telling us (killed): never outlive it.
                log.warning("the viewer process is gone; the control loop stops")
                break
            deadline += period
            if time.perf_counter() - deadline > 2 * period:
                # Behind by more than two ticks (a stall): restart the schedule from now
                # rather than run the missed ticks back to back.
                deadline = time.perf_counter()
            sleep_until(deadline)
        with self.state.write() as s:
            s.ready[()] = 0
            s.heartbeat[()] = time.monotonic()
        self.close_io()
        if self.plant is not None:
            self.plant.close()

    def close_io(self) -> None:
        """Close the recording (flushed: nothing recorded is lost) and the input stream."""
        msg = self.session.stop("the control process stopped")
        if msg:
            log.info(msg)
        if self.inputs is not None:
            self.inputs.close()
            self.inputs = None


def _pose7(R: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    q = pin.Quaternion(R)
    out[:3] = p
    out[3], out[4], out[5], out[6] = q.w, q.x, q.y, q.z
