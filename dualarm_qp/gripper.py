"""Grippers: a preset's finger joints, the one-number command that drives them, and the fingers'
link placements at any command.

The command. One number per gripper, **0 = open .. 1 = closed**, whatever the hand: each finger
joint goes linearly from its ``open`` value (at 0) to its ``closed`` value (at 1). A width in
metres would suit parallel jaws only; the PR2's fingers turn, and a hand's "closed" is where it
meets itself, not a width. A value outside [0, 1] or NaN is an error, never clipped.

A preset's table (two robots: ``[robot_a.gripper]`` / ``[robot_b.gripper]``; one robot with two
arms: ``[robot.a.gripper]`` / ``[robot.b.gripper]``)::

    [robot_a.gripper]
    joints = ["finger_joint"]      # the URDF's driven finger joints (not their mimics)
    open = [0.04]                  # joint values at command 0 (m or rad), one per joint
    closed = [0.0]                 # joint values at command 1
    speed = 1.0                    # command units per second: 1.0 closes a gripper in 1 s
    force = 70.0                   # N, the grip force limit (for plants that simulate contact)
    start = 0.0                    # optional: the command at start-up (default 0, open)

Mimic joints whose master is a listed joint follow it (``value = multiplier * master +
offset``); naming a mimic joint itself is an error (name its master). A listed joint must be a
movable joint off the arm's chain, and not in ``locked_joints``: the gripper sets it.

Finger joints are not QP velocities. The arm model the QP sees ([`Robot`][dualarm_qp.robot.Robot])
keeps them locked at the ``start`` command;
[`FingerKinematics`][dualarm_qp.gripper.FingerKinematics] evaluates the finger links' placements at
any other command, on a second Pinocchio model of the whole URDF.
[`GripperMotion`][dualarm_qp.gripper.GripperMotion] moves a value toward the command at the
gripper's ``speed``: the controller steps one per arm each tick (``ctrl.set_gripper``,
``ctrl.last.gripper_value``), and
[`KinematicPlant`][dualarm_qp.plants.kinematic.KinematicPlant] moves its fingers the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import ConfigError, DualArmError

GRIPPER_KEYS = ("joints", "open", "closed", "speed", "force", "start")
ARMS = ("a", "b")
MAX_SPEED = 100.0  # command units per second: faster is a typo (0.01 s from open to closed)
MAX_FORCE = 1.0e4  # N
MAX_JOINT_VALUE = 1.0e3  # |m| or |rad| of an open/closed value: larger is a typo
MOVABLE = ("revolute", "prismatic", "continuous")
# The controller's statuses in which the fingers do not move: an e-stop and the safe stops.
FROZEN = ("hold", "plant_fault", "solver_failed", "solver_timeout")


@dataclass(frozen=True)
class Gripper:
    """One arm's gripper, as its preset table describes it (see
    [the module docstring][dualarm_qp.gripper]).

    ``followers`` are the mimic joints that follow the listed ones: ``(joint, master,
    multiplier, offset)``.
    """

    joints: tuple[str, ...]
    open: np.ndarray
    closed: np.ndarray
    speed: float
    force: float
    start: float = 0.0
    followers: tuple[tuple[str, str, float, float], ...] = ()
    source: str = ""  # the preset file and key, for messages

    @property
    def all_joints(self) -> tuple[str, ...]:
        """The listed joints, then their mimic followers."""
        return self.joints + tuple(f[0] for f in self.followers)

    def joint_values(self, value: float) -> dict[str, float]:
        """Every finger joint's value (followers too) at command ``value`` (0 open .. 1 closed)."""
        value = check_value(value)
        q = self.open + value * (self.closed - self.open)
        out = {name: float(x) for name, x in zip(self.joints, q, strict=True)}
        for name, master, mult, off in self.followers:
            out[name] = mult * out[master] + off
        return out


def check_value(value: object, name: str = "value") -> float:
    """``value`` as a gripper command in [0, 1], or a DualArmError naming ``name``."""
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    if not ok or not 0.0 <= float(value) <= 1.0:  # NaN fails the comparison too
        raise DualArmError(
            f"argument '{name}' must be a number in [0, 1] (0 = open, 1 = closed), got {value!r}"
        )
    return float(value)


def _number(path, key: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok:
        v = float(value)
        ok = (lo < v if lo_open else lo <= v) and v <= hi
    if not ok:
        bound = f"({lo:g}, {hi:g}]" if lo_open else f"[{lo:g}, {hi:g}]"
        raise ConfigError(path, key, f"expected a number in {bound}, got {value!r}")
    return float(value)


def _values(path, key: str, value: Any, joints, urdf) -> np.ndarray:
    if not isinstance(value, list) or len(value) != len(joints):
        raise ConfigError(
            path, key, f"expected a list of {len(joints)} numbers (one per joint), got {value!r}"
        )
    out = []
    for k, (name, x) in enumerate(zip(joints, value, strict=True)):
        x = _number(path, f"{key}[{k}]", x, -MAX_JOINT_VALUE, MAX_JOINT_VALUE)
        j = urdf.joints[name]
        if j.kind != "continuous" and not (j.lower - 1e-9 <= x <= j.upper + 1e-9):
            raise ConfigError(
                path, f"{key}[{k}]",
                f"{x:g} is outside joint '{name}''s limits [{j.lower:g}, {j.upper:g}]",
            )  # fmt: skip
        out.append(x)
    return np.array(out)


def parse_gripper(path: str | Path, key: str, table: Any, urdf) -> Gripper:
    """The gripper of preset file ``path``'s table ``key`` (e.g. ``robot_a.gripper``), checked
    against the robot's [`Urdf`][dualarm_qp.urdf.Urdf]. Every problem is a ConfigError naming
    the file and the key."""
    if not isinstance(table, dict):
        raise ConfigError(path, key, f"expected a table with keys {list(GRIPPER_KEYS)}")
    unknown = sorted(set(table) - set(GRIPPER_KEYS))
    if unknown:
        raise ConfigError(
            path, f"{key}.{unknown[0]}", f"unknown key; expected one of {list(GRIPPER_KEYS)}"
        )
    for k in ("joints", "open", "closed", "speed", "force"):
        if k not in table:
            raise ConfigError(path, f"{key}.{k}", "missing")
    joints = table["joints"]
    if (
        not isinstance(joints, list)
        or not joints
        or not all(isinstance(j, str) for j in joints)
        or len(set(joints)) != len(joints)
    ):
        raise ConfigError(
            path, f"{key}.joints", f"expected a list of distinct joint names, got {joints!r}"
        )
    movable = [j.name for j in urdf.joints.values() if j.kind in MOVABLE]
    for k, name in enumerate(joints):
        j = urdf.joints.get(name)
        if j is None or j.kind not in MOVABLE:
            raise ConfigError(
                path, f"{key}.joints[{k}]",
                f"'{name}' is not a movable joint of {urdf.path.name}; movable: {movable}",
            )  # fmt: skip
        if j.mimic is not None:
            raise ConfigError(
                path, f"{key}.joints[{k}]",
                f"'{name}' is a mimic of '{j.mimic[0]}': name its master, the mimic follows",
            )  # fmt: skip
    open_ = _values(path, f"{key}.open", table["open"], joints, urdf)
    closed = _values(path, f"{key}.closed", table["closed"], joints, urdf)
    if np.all(np.abs(open_ - closed) < 1e-12):
        raise ConfigError(
            path, f"{key}.closed", "equals open: a gripper whose fingers never move is no gripper"
        )
    speed = _number(path, f"{key}.speed", table["speed"], 0.0, MAX_SPEED, lo_open=True)
    force = _number(path, f"{key}.force", table["force"], 0.0, MAX_FORCE, lo_open=True)
    start = _number(path, f"{key}.start", table.get("start", 0.0), 0.0, 1.0)
    listed = set(joints)
    followers = tuple(
        (j.name, j.mimic[0], float(j.mimic[1]), float(j.mimic[2]))
        for j in urdf.joints.values()
        if j.mimic is not None and j.mimic[0] in listed and j.kind in MOVABLE
    )
    return Gripper(
        tuple(joints), open_, closed, speed, force, start, followers, f"{Path(path).name}: {key}"
    )


def check_on_robot(path, key: str, gripper: Gripper, robot) -> None:
    """A ConfigError (naming ``key``) if a finger joint is one the QP moves: on the arm's chain
    from its root to its ee_frame."""
    from dualarm_qp.robot import _link_of

    urdf = robot.source
    tip = _link_of(urdf, robot.model, robot.ee_frame, "ee_frame")
    chain = {j.name for j in urdf.chain(robot.root_link, tip)}
    for k, name in enumerate(gripper.joints):
        if name in chain:
            raise ConfigError(
                path, f"{key}.joints[{k}]",
                f"'{name}' is on the arm's chain to '{robot.ee_frame}': a finger joint must be "
                "off it (the QP does not move fingers)",
            )  # fmt: skip


def check_not_locked(path, key: str, gripper: Gripper, locked_key: str, locked: dict) -> None:
    """A ConfigError if ``locked_joints`` also names a finger joint: the gripper sets them."""
    for name in gripper.all_joints:
        if name in locked:
            raise ConfigError(
                path, f"{locked_key}.{name}",
                f"is a finger joint of {key}: drop it here (the gripper's start sets it)",
            )  # fmt: skip


def grippers(system) -> tuple[Gripper | None, Gripper | None]:
    """Arm A's and arm B's grippers (None where the preset gives none)."""
    return (
        getattr(system.robot_a, "gripper", None),
        getattr(system.robot_b, "gripper", None),
    )


def arm_index(arm: object) -> int:
    """0 for ``"a"``, 1 for ``"b"`` (either case), else a DualArmError naming ``arm``."""
    if isinstance(arm, str) and arm.lower() in ARMS:
        return ARMS.index(arm.lower())
    raise DualArmError(f"argument 'arm' must be 'a' or 'b', got {arm!r}")


class GripperMotion:
    """A gripper command and its value moving toward it at the gripper's speed.

    ``target`` is the command (0 open .. 1 closed); [`step`][dualarm_qp.gripper.GripperMotion.step]
    moves ``value`` toward it by at most ``speed * dt`` and lands on it exactly.
    """

    __slots__ = ("gripper", "target", "value")

    def __init__(self, gripper: Gripper):
        self.gripper = gripper
        self.target = self.value = gripper.start

    def set(self, value: object, name: str = "value") -> None:
        """A new command (checked: [`check_value`][dualarm_qp.gripper.check_value])."""
        self.target = check_value(value, name)

    def reset(self, value: float | None = None) -> None:
        """Put value and command at ``value`` (default: the gripper's start), at rest."""
        self.target = self.value = self.gripper.start if value is None else check_value(value)

    def step(self, dt: float) -> float:
        """Move for ``dt`` seconds; returns the new value."""
        gap = self.target - self.value
        reach = self.gripper.speed * dt
        self.value = self.target if abs(gap) <= reach else self.value + math.copysign(reach, gap)
        return self.value


class GripperPair:
    """One [`GripperMotion`][dualarm_qp.gripper.GripperMotion] per arm that has a gripper; the two
    values as arrays (NaN for an arm without one), read in place by whoever reports them."""

    def __init__(self, system):
        self.motions = tuple(None if g is None else GripperMotion(g) for g in grippers(system))
        self.target = np.full(2, np.nan)
        self.value = np.full(2, np.nan)
        self._publish()

    def _publish(self) -> None:
        for i, m in enumerate(self.motions):
            if m is not None:
                self.target[i], self.value[i] = m.target, m.value

    def set(self, arm: object, value: object) -> None:
        """Command arm ``"a"`` or ``"b"``'s gripper (0 open .. 1 closed); an arm without a
        gripper, or a bad value, is a DualArmError naming the argument."""
        i = arm_index(arm)
        m = self.motions[i]
        if m is None:
            raise DualArmError(
                f"argument 'arm': arm {ARMS[i]!r} has no gripper (its preset has no gripper table)"
            )
        m.set(value)
        self.target[i] = m.target

    def set_all(self, values) -> None:
        """Both commands from a length-2 sequence (A, B), as ``ctrl.last.gripper_command``
        holds them; NaN leaves that arm's command as it is (and is what an arm without a
        gripper gets). A DualArmError names the bad entry."""
        if len(values) != 2:
            raise DualArmError(f"argument 'values' must hold 2 commands (A, B), got {values!r}")
        for i, v in enumerate(values):
            if isinstance(v, (float, np.floating)) and math.isnan(v):
                continue
            if self.motions[i] is None:
                raise DualArmError(
                    f"argument 'values[{i}]': arm {ARMS[i]!r} has no gripper; send NaN"
                )
            self.motions[i].set(v, f"values[{i}]")
        self._publish()

    def step(self, dt: float) -> None:
        """Move each gripper for ``dt`` seconds toward its command."""
        for m in self.motions:
            if m is not None:
                m.step(dt)
        self._publish()

    def reset(self) -> None:
        """Every gripper back at its start command, at rest."""
        for m in self.motions:
            if m is not None:
                m.reset()
        self._publish()


class FingerKinematics:
    """The finger links' placements at any gripper command, on a second Pinocchio model: the
    robot's whole URDF, every joint at the value the arm model locks it at, the arm's chain at
    ``q_arm`` and the fingers at the command.

    Placements are in the arm root {1} (the robot's ``root_link``), as the arm model's frames are.
    """

    def __init__(self, robot, gripper: Gripper):
        self.robot = robot
        self.gripper = gripper
        urdf = robot.source
        self.model = pin.buildModelFromXML(urdf.kinematic_text())
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        for name, value in robot.locked.items():
            self._put(name, value)
        self._arm_idx = [self.model.idx_qs[self.model.getJointId(n)] for n in robot.joint_names]
        self._root_inv = robot.T_root.inverse()
        links: set[str] = set()
        for name in gripper.all_joints:
            links |= urdf.descendants(urdf.joints[name].child)
        self.links = sorted(links)
        self._frames = {n: self.model.getFrameId(n, pin.BODY) for n in self.links}

    def _put(self, name: str, value: float) -> None:
        # Clipped into the joint's limits, as the arm model locks it (a vendor's mimic can
        # point out of its follower's range).
        if self.model.existJointName(name):
            j = self.model.getJointId(name)
            if self.model.nqs[j] == 1:
                i = self.model.idx_qs[j]
                lo, hi = self.model.lowerPositionLimit[i], self.model.upperPositionLimit[i]
                self.q[i] = min(max(value, lo), hi)

    def placements(self, q_arm: np.ndarray, value: float) -> dict[str, pin.SE3]:
        """Each finger link (the links below the finger joints) in {1}, with the arm at
        ``q_arm`` (the robot's controlled joints) and the gripper at command ``value``."""
        q_arm = np.asarray(q_arm, dtype=float)
        if q_arm.shape != (len(self._arm_idx),):
            raise DualArmError(
                f"argument 'q_arm' must have {len(self._arm_idx)} entries, got {q_arm.shape}"
            )
        self.q[self._arm_idx] = q_arm
        for name, x in self.gripper.joint_values(value).items():
            self._put(name, x)
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return {n: self._root_inv * self.data.oMf[f] for n, f in self._frames.items()}

    def on_arm_joints(self, value: float) -> dict[str, tuple[int, pin.SE3]]:
        """Each finger link as the arm model carries it: ``(joint, placement)``, the arm
        model's joint the link hangs on (0: the root {1}) and the link's placement in that
        joint's frame at gripper command ``value``. At the start command these are the arm
        model's own frame placements; a collision model that follows the fingers puts its
        finger geometry at these (times each geometry's origin in its link)."""
        arm = self.robot.model
        placed = self.placements(self.robot.q_arm_neutral, value)
        out = {}
        for link, T in placed.items():
            joint = int(arm.frames[arm.getFrameId(link, pin.BODY)].parentJoint)
            if joint:
                # The full model was just evaluated at the arm's neutral configuration.
                j_full = self.model.getJointId(arm.names[joint])
                T = (self._root_inv * self.data.oMi[j_full]).actInv(T)
            out[link] = (joint, T)
        return out
