"""The input stream's arbiter: who moves what, and how a device's motion becomes a goal.

[`InputArbiter`][dualarm_qp.teleop.arbiter.InputArbiter] is pure logic, no sockets. It takes the
accepted messages of the server ([`InputServer`][dualarm_qp.teleop.input_server.InputServer]) and,
per target, decides who has control, anchors a device to the target's goal on engage (no jump),
holds the goal when the deadman is released or the stream goes stale, integrates twists,
rate-limits, and calls the controller's setters (``set_relative_target``, ``set_reference_target``,
``set_base_goal``, ``set_gripper``) on whatever object it is given (the controller, or a recording
proxy with the same methods). [`compose_pose`][dualarm_qp.teleop.arbiter.compose_pose] and
[`compose_base`][dualarm_qp.teleop.arbiter.compose_base] are the geometry of following a device;
[`available_targets`][dualarm_qp.teleop.arbiter.available_targets],
[`speed_limits`][dualarm_qp.teleop.arbiter.speed_limits] and
[`controller_goals`][dualarm_qp.teleop.arbiter.controller_goals] wire an arbiter to a system and its
controller.

Frames: the targets and their parent frames are those of
[`dualarm_qp.teleop.messages`][dualarm_qp.teleop.messages] (the relative target {2}T{3}, the
reference target world T{2}, a base's ``(x, y, yaw)`` in the world). ``frame="parent"`` applies a
device's pose increments and twists in the target's parent axes, ``frame="target"`` in the target's
own axes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.messages import (
    GRIPPER_ARM,
    POSE_TARGETS,
    STALE_RANGE,
    TARGETS,
    InputMessage,
    check_range,
    se3_from7,
)


def available_targets(system) -> tuple[str, ...]:
    """The targets ``system`` has: the two pose targets, and a base target per mobile base
    (one robot with two arms has one base, ``base_a``)."""
    out = list(POSE_TARGETS)
    if system.robot_a.base.nq:
        out.append("base_a")
    if system.robot_b.base.nq and not system.one_robot:
        out.append("base_b")
    return tuple(out)


def gripper_targets(system) -> tuple[str, ...]:
    """The pose targets whose arm (`dualarm_qp.teleop.messages.GRIPPER_ARM`) has
    a gripper in ``system``'s preset."""
    from dualarm_qp.gripper import arm_index, grippers

    have = grippers(system)
    return tuple(t for t, arm in GRIPPER_ARM.items() if have[arm_index(arm)] is not None)


def speed_limits(system, targets, linear: float, angular: float) -> dict[str, tuple[float, float]]:
    """The caps on the devices' twists, per target: ``(linear, angular)`` (m/s, rad/s; the
    pose targets' rate limit) for the pose targets, each base's own velocity limits for its
    target, for the ``targets`` ``system`` has."""
    out = {t: (float(linear), float(angular)) for t in POSE_TARGETS if t in targets}
    for name, (base, _, _) in zip(("base_a", "base_b"), system.bases, strict=False):
        if name in targets:
            out[name] = (base.max_linear, base.max_angular)
    return out


# -- geometry of the targets -------------------------------------------------------------------
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _rot2(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


def compose_pose(goal0: pin.SE3, dev0: pin.SE3, dev: pin.SE3, frame: str) -> pin.SE3:
    """The goal after the device moved from ``dev0`` (at the anchor, when the goal was
    ``goal0``) to ``dev``. ``"parent"``: the device's fixed frame is taken as the parent's axes,
    so its displacement ``p - p0`` and rotation ``R R0^T`` are applied in them;
    ``"target"``: the device's motion in its own frame at the anchor, ``dev0^-1 dev``, is
    applied in the goal's own frame."""
    if frame == "target":
        return goal0 * (dev0.actInv(dev))
    R = dev.rotation @ dev0.rotation.T @ goal0.rotation
    return pin.SE3(R, goal0.translation + (dev.translation - dev0.translation))


def compose_base(goal0: np.ndarray, dev0: np.ndarray, dev: np.ndarray, frame: str) -> np.ndarray:
    """The planar goal ``(x, y, yaw)`` after a base device moved from ``dev0`` to ``dev``; the
    frames as in [`compose_pose`][dualarm_qp.teleop.arbiter.compose_pose] (``"target"``: the
    displacement in the device's frame at the anchor, applied in the goal's frame)."""
    dyaw = _wrap(dev[2] - dev0[2])
    dx, dy = dev[0] - dev0[0], dev[1] - dev0[1]
    if frame == "target":
        dx, dy = _rot2(-dev0[2], dx, dy)
        dx, dy = _rot2(goal0[2], dx, dy)
    return np.array([goal0[0] + dx, goal0[1] + dy, _wrap(goal0[2] + dyaw)])


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x * (limit / n) if n > limit else x


# -- the arbiter ------------------------------------------------------------------------------
@dataclass
class TargetStatus:
    """Who has a target and what it does now.

    ``state``: ``"idle"`` (no one has it), ``"following"`` (a device moves it), ``"hold"`` (its
    goal holds still; ``reason`` says why: disengaged, deadman released, stale input) or
    ``"external"`` (another source, e.g. the browser gizmo, drives it: the arbiter does not
    touch it). ``age``: s since the owner's last message for it (None: no message yet).
    """

    target: str
    owner: str | None
    state: str
    reason: str
    mode: str | None = None
    age: float | None = None

    def short(self) -> str:
        """A few words for a status line."""
        who = self.owner or "-"
        mode = f" {self.mode}" if self.mode and self.state == "following" else ""
        why = f" ({self.reason})" if self.reason and self.state != "following" else ""
        return f"{self.target}: {who} {self.state}{mode}{why}"


class _Target:
    def __init__(self, name: str, pose: bool):
        self.name = name
        self.is_pose = pose
        self.owner: str | None = None
        self.external = False  # owned by a source outside the stream (the gizmo)
        self.following = False
        self.mode: str | None = None
        self.frame = "parent"
        self.hold_reason = "no input yet"
        self.goal0: Any = None  # the target's goal at the anchor
        self.dev0: Any = None  # the device's pose at the anchor
        self.goal: Any = None  # twist mode / base: the goal as integrated or composed
        self.twist: np.ndarray | None = None  # parent axes, rate-limited
        self.interp = GoalInterpolator() if pose else None
        self.last: InputMessage | None = None  # the owner's newest message for it
        self.pending: list[InputMessage] = []  # the owner's messages since the last tick
        self.dirty = False  # base pose mode: a new goal to hand over
        self.release = False  # a hold to hand over (the twist dropped)
        self.ignored = 0  # messages from devices that do not have it
        # The owner's newest gripper command not yet handed over, and the last one handed
        # over (None after an engage, so a device's first command applies even if unchanged).
        self.gripper: float | None = None
        self.gripper_sent: float | None = None


class InputArbiter:
    """Turns accepted input messages into goals for the controller (see
    [the module docstring][dualarm_qp.teleop.arbiter]).

    Args:
        controller: the object whose ``set_relative_target(T, twist)``,
            ``set_reference_target(T, twist)``, ``set_base_goal(i, goal)`` and
            ``set_gripper(arm, value)`` are called (the controller, or a recording proxy of it).
        goal_of: ``goal_of(target)`` -> the target's current goal: a ``pin.SE3`` for the pose
            targets ({2}T{3} for ``relative``, world T{2} for ``reference``), ``(x, y, yaw)`` for a
            base. Read at every engage, so a device anchors to where the target is, whoever moved it
            last ([`controller_goals`][dualarm_qp.teleop.arbiter.controller_goals] reads it off a
            controller).
        dt: the control period (s): twist mode moves a goal by ``twist * dt`` per tick.
        stale: s without a message from a target's owner after which the goal holds.
        speed_limits: per target ``(linear m/s, angular rad/s)``: twists are clipped to it, so a
            goal never runs away from the rate-limited target (poses go through a
            [`GoalInterpolator`][dualarm_qp.control.goal_interpolator.GoalInterpolator] and the
            controller's own ``max_speed``).
        targets: the targets this system has
            ([`available_targets`][dualarm_qp.teleop.arbiter.available_targets]).

    Rules, per target: the last source to engage has it (a device by raising its clutch, the
    viewer's gizmo by [`take`][dualarm_qp.teleop.arbiter.InputArbiter.take]); only the owner's
    messages move it. On every transition into following (engage, deadman pressed, a stream back
    from stale, a change of mode or frame) the device is anchored: its pose then is mapped to the
    target's goal then, and only the motion since is applied, so engaging never jumps. The goal
    holds still (and [`status`][dualarm_qp.teleop.arbiter.InputArbiter.status] says why) while the
    owner is disengaged, its deadman released or its stream silent for ``stale`` s.

    Not thread-safe: call [`offer`][dualarm_qp.teleop.arbiter.InputArbiter.offer],
    [`update`][dualarm_qp.teleop.arbiter.InputArbiter.update] and
    [`take`][dualarm_qp.teleop.arbiter.InputArbiter.take] from the loop's thread.
    """

    def __init__(
        self,
        controller,
        goal_of: Callable[[str], Any],
        dt: float,
        stale: float = 0.2,
        speed_limits: dict[str, tuple[float, float]] | None = None,
        targets: Iterable[str] = TARGETS,
    ):
        self.controller = controller
        self.goal_of = goal_of
        self.dt = _positive(dt, "dt")
        self.stale = check_range(stale, "argument 'stale'", STALE_RANGE)
        self.targets = {t: _Target(t, t in POSE_TARGETS) for t in targets}
        unknown = [t for t in self.targets if t not in TARGETS]
        if unknown:
            raise DualArmError(f"argument 'targets': unknown {unknown}; known: {TARGETS}")
        self.speed_limits = {t: (math.inf, math.inf) for t in self.targets}
        for t, lim in (speed_limits or {}).items():
            if t not in self.targets:
                raise DualArmError(f"argument 'speed_limits': unknown target {t!r}")
            lin, ang = lim
            if not (lin > 0 and ang > 0):
                raise DualArmError(f"argument 'speed_limits': {t!r} needs two positive speeds")
            self.speed_limits[t] = (float(lin), float(ang))
        # (device, target) -> (session, clutch, received) of its last message
        self._clutch: dict[tuple[str, str], tuple[int, bool, float]] = {}
        self.superseded = 0  # owner messages a newer one replaced before any tick used them
        self.unused = 0  # owner messages that moved nothing (holding, disengaged)
        self.errors = 0  # setter calls the controller refused
        self.gripper_calls = 0  # gripper commands handed to the controller
        self.last_error = ""
        self.clock: Callable[[], float] = time.monotonic

    # -- sources ------------------------------------------------------------------------------
    def take(self, target: str, source: str = "gizmo") -> None:
        """``source`` (not a device of the stream: the browser's gizmo when a drag starts)
        takes ``target``: from now on the arbiter leaves it alone, until a device engages."""
        t = self._target(target)
        self._stop(t)
        t.owner, t.external = source, True
        t.release = False  # the new owner commands it now: no hold to hand over
        t.hold_reason = f"{source} has it"

    def owner(self, target: str) -> str | None:
        """Who has ``target`` (a device id, a [`take`][dualarm_qp.teleop.arbiter.InputArbiter.take]
        source, or None)."""
        return self._target(target).owner

    def _target(self, target: str) -> _Target:
        t = self.targets.get(target)
        if t is None:
            raise DualArmError(f"argument 'target' must be one of {tuple(self.targets)}")
        return t

    # -- messages -----------------------------------------------------------------------------
    def offer(self, msg: InputMessage) -> None:
        """An accepted message (from
        [`poll`][dualarm_qp.teleop.input_server.InputServer.poll]), in arrival order."""
        t = self.targets.get(msg.target)
        if t is None:
            return  # the server was told other targets; nothing to do with it here
        key = (msg.device, msg.target)
        prev = self._clutch.get(key)
        # A rising clutch edge, per device and target; a restarted device (new session) starts
        # with its clutch released, so its first engaged message is an engage.
        engage = msg.clutch and (prev is None or prev[0] != msg.session or not prev[1])
        if prev is None and len(self._clutch) >= 4096:
            # Bounded over a long run of devices coming and going: forget the ones silent for
            # a minute (one back after that is treated as a new device).
            old = msg.received - 60.0
            self._clutch = {k: v for k, v in self._clutch.items() if v[2] > old}
        self._clutch[key] = (msg.session, msg.clutch, msg.received)
        if engage and t.owner != msg.device:
            if t.following:  # from another device: its goal holds unless this one moves it
                self._hold(t, msg.received, f"taken by {msg.device}")
            self._stop(t)
            t.owner, t.external = msg.device, False
        if t.owner != msg.device:
            t.ignored += 1
            return
        t.last = msg
        want = msg.clutch and msg.deadman
        now = msg.received
        # An engage edge anchors again even while following: a restarted device's poses may
        # come from another origin (a VR tracker that re-centred).
        if want and (engage or not t.following or t.mode != msg.mode or t.frame != msg.frame):
            self._anchor(t, msg)
        elif not want:
            if t.following:
                self._hold(t, now, "disengaged" if not msg.clutch else "deadman released")
            else:
                t.hold_reason = "disengaged" if not msg.clutch else "deadman released"
            self.unused += 1
            return
        if msg.gripper is not None:
            # Owned with the target: only its owner's engaged messages move the gripper; the
            # newest one wins at the next tick.
            t.gripper = msg.gripper
        if len(t.pending) >= 64:  # bounded: a tick that never comes must not grow it
            del t.pending[0]
            self.superseded += 1
        t.pending.append(msg)
        if msg.pose is not None:
            if t.is_pose:
                goal = compose_pose(t.goal0, t.dev0, se3_from7(msg.pose), msg.frame)
                t.interp.push(goal, now)
            else:
                t.goal = compose_base(t.goal0, t.dev0, np.array(msg.pose), msg.frame)
                t.dirty = True
        else:
            t.twist = self._clip_twist(t, np.array(msg.twist))

    def _anchor(self, t: _Target, msg: InputMessage) -> None:
        """Start following: the device's pose now maps to the target's goal now."""
        goal = self.goal_of(t.name)
        t.goal0 = pin.SE3(goal) if t.is_pose else np.array(goal, dtype=float)
        t.goal = pin.SE3(t.goal0) if t.is_pose else t.goal0.copy()
        t.mode, t.frame = msg.mode, msg.frame
        t.following, t.release, t.dirty = True, False, False
        t.twist = None
        if msg.pose is not None:
            t.dev0 = se3_from7(msg.pose) if t.is_pose else np.array(msg.pose)
        if t.is_pose:
            t.interp.reset(t.goal0)
        t.gripper_sent = None

    def _clip_twist(self, t: _Target, tw: np.ndarray) -> np.ndarray:
        """The message's twist (in its own frame's axes) clipped to the target's speed limits
        (norms, so the frame does not matter)."""
        lin, ang = self.speed_limits[t.name]
        if t.is_pose:
            return np.concatenate([_clip_norm(tw[:3], lin), _clip_norm(tw[3:], ang)])
        return np.array([*_clip_norm(tw[:2], lin), max(-ang, min(ang, tw[2]))])

    def _hold(self, t: _Target, now: float, reason: str) -> None:
        """Stop following: freeze the goal where the output is now, and hand that over once."""
        if t.is_pose and t.mode == "pose":
            T, _ = t.interp.sample(now)
            if T is not None:
                t.goal = T
            t.interp.reset(t.goal)
        t.following = False
        t.twist = None
        t.release = True
        t.hold_reason = reason
        self.unused += len(t.pending)
        t.pending.clear()

    def _stop(self, t: _Target) -> None:
        """Forget the current owner's following state (a new owner takes over)."""
        t.following = False
        t.twist = None
        t.pending.clear()
        t.dirty = False
        t.gripper = None
        if t.interp is not None:
            t.interp.reset(None)

    # -- the tick -----------------------------------------------------------------------------
    def update(self, now: float | None = None) -> list[InputMessage]:
        """Once per tick, before the controller's step: hold the targets whose owner went
        stale, move the others, and call the controller's setters. Returns the messages whose
        derived goal reaches the controller in this tick (the newest per target), for the
        latency stages; a setter the controller refuses is counted in `errors`, and the
        target holds."""
        now = self.clock() if now is None else now
        used: list[InputMessage] = []
        for t in self.targets.values():
            if t.following and now - t.last.received > self.stale:
                age = now - t.last.received
                self._hold(t, now, f"stale: nothing from {t.owner} for {age:.2f} s")
            try:
                if t.following:
                    if self._follow(t, now) and t.pending:
                        used.append(t.pending[-1])
                        self.superseded += len(t.pending) - 1
                    t.pending.clear()
                elif t.release:
                    t.release = False
                    self._set(t, t.goal, None)
            except DualArmError as exc:
                self.errors += 1
                self.last_error = f"{t.name}: {exc}"
                self._stop(t)
                t.hold_reason = f"the controller refused a goal: {exc}"
            if t.gripper is not None:
                self._set_gripper(t)
        return used

    def _set_gripper(self, t: _Target) -> None:
        """Hand the owner's newest gripper command to the controller, if it changed."""
        value, t.gripper = t.gripper, None
        if value == t.gripper_sent:
            return
        try:
            self.controller.set_gripper(GRIPPER_ARM[t.name], value)
        except DualArmError as exc:  # e.g. an arm without a gripper: the arm goes on
            self.errors += 1
            self.last_error = f"{t.name} gripper: {exc}"
            return
        t.gripper_sent = value
        self.gripper_calls += 1

    def _follow(self, t: _Target, now: float) -> bool:
        """One tick of following; True if a goal went to the controller."""
        if t.mode == "twist":
            tw = t.twist
            if tw is None:
                return False
            dt = self.dt
            g = t.goal
            if t.is_pose:
                if t.frame == "target":  # the goal's own axes, as they are this tick
                    R = g.rotation
                    tw = np.concatenate([R @ tw[:3], R @ tw[3:]])
                R = pin.exp3(tw[3:] * dt) @ g.rotation
                t.goal = pin.SE3(R, g.translation + tw[:3] * dt)
                self._set(t, t.goal, tw)  # the feed-forward: [d/dt p; w] in the parent axes
            else:
                vx, vy = (tw[0], tw[1]) if t.frame == "parent" else _rot2(g[2], tw[0], tw[1])
                t.goal = np.array([g[0] + vx * dt, g[1] + vy * dt, _wrap(g[2] + tw[2] * dt)])
                self._set(t, t.goal, None)
            return True
        if not t.is_pose:
            if not t.dirty:
                return False
            t.dirty = False
            self._set(t, t.goal, None)
            return True
        interp = t.interp
        if not interp.pending:
            return False
        T, twist = interp.sample(now)
        t.goal = T
        self._set(t, T, twist)
        if twist is None:
            interp.finish()  # arrived: nothing more to hand over until a new sample
        return True

    def _set(self, t: _Target, goal, twist) -> None:
        c = self.controller
        if t.name == "relative":
            c.set_relative_target(goal, twist)
        elif t.name == "reference":
            c.set_reference_target(goal, twist)
        else:
            c.set_base_goal(0 if t.name == "base_a" else 1, np.asarray(goal, dtype=float))

    # -- status -------------------------------------------------------------------------------
    def status(self, now: float | None = None) -> dict[str, TargetStatus]:
        """Per target: owner, state and why (see
        [`TargetStatus`][dualarm_qp.teleop.arbiter.TargetStatus])."""
        now = self.clock() if now is None else now
        out = {}
        for name, t in self.targets.items():
            age = None if t.last is None or t.external else now - t.last.received
            if t.owner is None:
                state, reason = "idle", "no one has engaged it"
            elif t.external:
                state, reason = "external", t.hold_reason
            elif t.following:
                state, reason = "following", ""
                if age is not None and age > self.stale:  # between the message and the tick
                    state, reason = "hold", f"stale: nothing from {t.owner} for {age:.2f} s"
            else:
                state, reason = "hold", t.hold_reason
                if age is not None and age > self.stale and "stale" not in reason:
                    reason = f"{reason}; stale: nothing from {t.owner} for {age:.2f} s"
            out[name] = TargetStatus(name, t.owner, state, reason, t.mode, age)
        return out

    def counters(self) -> dict[str, Any]:
        """Messages that moved nothing, were superseded, or came from a device without
        control (per target); setter calls refused."""
        return {
            "superseded": self.superseded,
            "unused": self.unused,
            "ignored": {n: t.ignored for n, t in self.targets.items()},
            "errors": self.errors,
            "gripper_calls": self.gripper_calls,
        }


def controller_goals(ctrl, system, read_q: Callable[[], np.ndarray]) -> Callable[[str], Any]:
    """``goal_of`` for [`InputArbiter`][dualarm_qp.teleop.arbiter.InputArbiter] from a
    [`Controller`][dualarm_qp.control.controller.Controller]:
    the pose tasks' goals (the measured pose while a task has none yet, before its first tick)
    and the base task's goals (the measured base pose while none is set). ``read_q`` gives the
    measured configuration."""
    from dualarm_qp.teleop.options import base_task

    def goal_of(target: str):
        if target == "relative":
            g = ctrl.relative_task.target.goal if ctrl.relative_task is not None else None
            return g if g is not None else system.relative_pose(read_q())
        if target == "reference":
            task = ctrl.reference_task
            g = task.target.goal if task is not None and task.active else None
            return g if g is not None else system.reference_pose(read_q())
        i = 0 if target == "base_a" else 1
        task = base_task(ctrl)
        g = task.goals[i] if task is not None else None
        if g is not None:
            return np.array(g, dtype=float)
        base, qs, _ = system.bases[i]
        return np.array(base.xy_yaw(read_q()[qs]))

    return goal_of


def _positive(value: object, name: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
        raise DualArmError(f"argument '{name}' must be a positive number of seconds, got {value!r}")
    if not math.isfinite(value):
        raise DualArmError(f"argument '{name}' must be finite, got {value!r}")
    return float(value)
