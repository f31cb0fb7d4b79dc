"""One arm on one base: the arm's own Pinocchio model, its mount, and a planar base.

Frames of one robot (robot A's numbers in brackets, robot B's are {4} and {3}):

- the *base frame*: the mobile base on the ground, placed in the world by ``(x, y, yaw)``;
- the *arm root* [{1}]: the universe frame of the arm's URDF, fixed to the base by ``mount``;
- the *end-effector* [{2}]: the arm's ``ee_frame``.

``JA`` is the arm's Jacobian in its own root frame {1} (Pinocchio ``LOCAL_WORLD_ALIGNED`` on the
arm-only model). The base Jacobian ``Jb`` maps the base's own velocity coordinates to the twist
``[0p1_dot; 0w1]`` of the arm root {1}, in world coordinates, as EQUATIONS.md defines it.

Base velocity coordinates:

- ``fixed``: none.
- ``omni``: ``(vx, vy, w_yaw)``, with ``vx, vy`` expressed **in the base frame** (forward, left),
  as an omnidirectional base's wheel controller takes them.
- ``diff_drive``: ``(v_forward, w_yaw)``; no lateral motion, the no-slip constraint.

A mobile base's configuration is ``(x, y, yaw)`` in the world. ``integrate`` holds the body
velocity constant over ``dt`` and follows the exact arc (the SE(2) exponential).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import ConfigError

BASE_TYPES = ("fixed", "omni", "diff_drive")


class Base:
    """A planar base. Subclasses fix the velocity coordinates."""

    kind = "fixed"
    nq = 0
    nv = 0
    velocity_names: tuple[str, ...] = ()

    def __init__(self, placement: tuple[float, float, float], linear: float, angular: float):
        self.placement = np.array(placement, dtype=float)
        self.max_linear = float(linear)
        self.max_angular = float(angular)

    def xy_yaw(self, qb: np.ndarray) -> tuple[float, float, float]:
        if self.nq == 0:
            return float(self.placement[0]), float(self.placement[1]), float(self.placement[2])
        return float(qb[0]), float(qb[1]), float(qb[2])

    def neutral(self) -> np.ndarray:
        return self.placement.copy() if self.nq else np.zeros(0)

    def velocity_limits(self) -> np.ndarray:
        return np.zeros(0)

    def integrate(self, qb: np.ndarray, vb: np.ndarray, dt: float) -> np.ndarray:
        return qb.copy()

    def body_displacement(self, vb: np.ndarray, dt: float) -> tuple[float, float, float]:
        return 0.0, 0.0, 0.0

    def jacobian_into(self, out: np.ndarray, c: float, s: float, lever) -> None:
        """Write the base's columns (6 x nv) at a point carried by the base, ``lever`` (x, y)
        from the base's turning axis, world axes; ``c, s`` are the cosine and sine of its yaw.

        At the arm root {1} (``lever`` = the mount, turned) this is ``Jb``: base velocity ->
        twist of {1} in the world."""


def _planar_step(qb: np.ndarray, dx: float, dy: float, dyaw: float) -> np.ndarray:
    c, s = math.cos(qb[2]), math.sin(qb[2])
    return np.array([qb[0] + c * dx - s * dy, qb[1] + s * dx + c * dy, qb[2] + dyaw])


def _se2_exp(vx: float, vy: float, w: float, dt: float) -> tuple[float, float, float]:
    """Body-frame displacement after moving with constant body twist (vx, vy, w) for dt."""
    th = w * dt
    if abs(th) < 1e-9:
        # Second-order series: exact to rounding for such small turns.
        return (vx * dt - 0.5 * vy * dt * th, vy * dt + 0.5 * vx * dt * th, th)
    s, c = math.sin(th), math.cos(th)
    return ((s * vx - (1 - c) * vy) / w, ((1 - c) * vx + s * vy) / w, th)


class OmniBase(Base):
    kind = "omni"
    nq = 3
    nv = 3
    velocity_names = ("vx", "vy", "w_yaw")

    def velocity_limits(self) -> np.ndarray:
        return np.array([self.max_linear, self.max_linear, self.max_angular])

    def body_displacement(self, vb, dt):
        return _se2_exp(vb[0], vb[1], vb[2], dt)

    def integrate(self, qb, vb, dt):
        return _planar_step(qb, *self.body_displacement(vb, dt))

    def jacobian_into(self, out, c, s, lever):
        # Only these entries are ever non-zero; the rest stay as allocated (zeros).
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1] = -s, c
        # Turning the base moves the point on its lever arm: z x lever.
        out[0, 2], out[1, 2], out[5, 2] = -lever[1], lever[0], 1.0


class DiffDriveBase(Base):
    kind = "diff_drive"
    nq = 3
    nv = 2
    velocity_names = ("v_forward", "w_yaw")

    def velocity_limits(self) -> np.ndarray:
        return np.array([self.max_linear, self.max_angular])

    def body_displacement(self, vb, dt):
        return _se2_exp(vb[0], 0.0, vb[1], dt)

    def integrate(self, qb, vb, dt):
        return _planar_step(qb, *self.body_displacement(vb, dt))

    def jacobian_into(self, out, c, s, lever):
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1], out[5, 1] = -lever[1], lever[0], 1.0


def make_base(kind: str, placement, linear: float = 0.5, angular: float = 1.0) -> Base:
    classes = {"fixed": Base, "omni": OmniBase, "diff_drive": DiffDriveBase}
    if kind not in classes:
        raise ValueError(f"unknown base type '{kind}': expected one of {', '.join(BASE_TYPES)}")
    return classes[kind](placement, linear, angular)


class RobotState:
    """One robot's kinematics at one configuration, refreshed in place by :meth:`Robot.update`.

    Poses are Pinocchio ``SE3`` (``T_w1``: arm root {1} in the world, ``T_1e``: end-effector in
    {1}, ``T_we``: end-effector in the world); the ``R_*``/``p_*`` properties return copies of
    their parts. ``W`` is the robot's whole-body Jacobian at its end-effector point, world axes:
    ``v_robot -> [0p_e_dot; 0w_e]`` (``[X(0p_e - 0p1) Jb, 0Omega1 JA]``, the per-robot half of
    eq. 13). ``J_arm`` is ``JA`` (Pinocchio ``LOCAL_WORLD_ALIGNED`` in {1}), ``J_joints`` every
    joint's column in {1} with {1}'s origin as reference (Pinocchio ``WORLD`` of the arm model),
    and ``J_base`` is ``Jb``: base velocity -> twist ``[0p1_dot; 0w1]`` of {1}, world axes.
    """

    __slots__ = ("J_arm", "J_joints", "T_w1", "T_we", "W", "_robot", "arm_view", "xy", "yaw")

    def __init__(self, robot: Robot, W: np.ndarray | None = None):
        self._robot = robot
        self.T_w1 = pin.SE3.Identity()
        self.T_we = pin.SE3.Identity()
        self.J_arm = np.zeros((6, robot.nv_arm))
        self.J_joints = np.zeros((6, robot.nv_arm))
        self.W = np.zeros((6, robot.nv)) if W is None else W
        # The arm block's rows as (linear, angular) x 3, so one batched product rotates both.
        self.arm_view = self.W[:, robot.base.nv :].reshape(2, 3, robot.nv_arm)
        if not np.shares_memory(self.arm_view, self.W):
            raise ValueError("argument 'W' must be a view whose rows can be split in place")
        self.yaw = 0.0
        self.xy = (0.0, 0.0)

    @property
    def T_1e(self) -> pin.SE3:
        """The end-effector in the arm root {1}: ``1T2``."""
        return self.T_w1.actInv(self.T_we)

    R_w1 = property(lambda self: self.T_w1.rotation, doc="arm root {1} in the world")
    p_w1 = property(lambda self: self.T_w1.translation)
    R_1e = property(lambda self: self.T_1e.rotation, doc="end-effector in {1}")
    p_1e = property(lambda self: self.T_1e.translation)
    R_we = property(lambda self: self.T_we.rotation, doc="end-effector in the world")
    p_we = property(lambda self: self.T_we.translation)

    @property
    def J_base(self) -> np.ndarray:
        """``Jb`` (6 x nv_base): base velocity -> twist of the arm root {1}, world axes."""
        base = self._robot.base
        out = np.zeros((6, base.nv))
        if base.nv:
            p = self.T_w1.translation
            lever = (p[0] - self.xy[0], p[1] - self.xy[1])
            base.jacobian_into(out, math.cos(self.yaw), math.sin(self.yaw), lever)
        return out


class Robot:
    """One arm (its own Pinocchio model) mounted on one base.

    Swapping the URDF changes nothing else: every size is read from the model.
    """

    def __init__(
        self,
        name: str,
        urdf: str | Path,
        ee_frame: str,
        base: Base,
        mount: pin.SE3,
        q_neutral: np.ndarray | None = None,
        base_urdf: str | Path | None = None,
    ):
        self.name = name
        self.urdf = Path(urdf)
        self.base_urdf = Path(base_urdf) if base_urdf else None
        self.model = load_arm_model(self.urdf)
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            frames = [f.name for f in self.model.frames]
            raise ConfigError(
                self.urdf, "ee_frame", f"unknown end-effector frame '{ee_frame}'; frames: {frames}"
            )
        self.ee_frame = ee_frame
        self.ee_id = self.model.getFrameId(ee_frame)
        self.base = base
        self.mount = mount
        self._xyzquat = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        self.mount_R = mount.rotation.copy()
        self.mount_p = mount.translation.copy()
        self._placement = tuple(float(v) for v in base.placement)
        self.nq_arm = self.model.nq
        self.nv_arm = self.model.nv
        self.nq = base.nq + self.nq_arm
        self.nv = base.nv + self.nv_arm
        self.joint_names = [self.model.names[i] for i in range(1, self.model.njoints)]
        self.arm_lower = self.model.lowerPositionLimit.copy()
        self.arm_upper = self.model.upperPositionLimit.copy()
        self.arm_velocity = self.model.velocityLimit.copy()
        if q_neutral is None:
            q_neutral = np.clip(np.zeros(self.nq_arm), self.arm_lower, self.arm_upper)
        self.q_arm_neutral = np.asarray(q_neutral, dtype=float)
        if self.q_arm_neutral.shape != (self.nq_arm,):
            raise ConfigError(
                self.urdf,
                "q_neutral",
                f"needs {self.nq_arm} entries, got {self.q_arm_neutral.size}",
            )

    # -- kinematics ------------------------------------------------------------------------
    def new_state(self, W: np.ndarray | None = None) -> RobotState:
        """A state to fill; ``W`` may be a (6, nv) view into a larger matrix."""
        st = RobotState(self, W)
        st.xy, st.yaw = self._placement[:2], self._placement[2]
        if self.base.nq == 0:
            st.T_w1 = self._base_to_world(*self._placement)
        return st

    def _base_to_world(self, x: float, y: float, yaw: float) -> pin.SE3:
        """``0T1``: the arm root in the world, for a base at ``(x, y, yaw)``."""
        return self._yaw_to_world(x, y, math.sin(0.5 * yaw), math.cos(0.5 * yaw))

    def _yaw_to_world(self, x: float, y: float, sh: float, ch: float) -> pin.SE3:
        # A yaw-only quaternion (sin, cos of half the yaw) written in place: cheaper than
        # building a rotation matrix.
        xyzquat = self._xyzquat
        xyzquat[0], xyzquat[1], xyzquat[5], xyzquat[6] = x, y, sh, ch
        return pin.XYZQUATToSE3(xyzquat) * self.mount

    def update(self, q_robot: np.ndarray, st: RobotState) -> RobotState:
        """Fill ``st`` from this robot's slice ``[base, arm]`` of q. One Pinocchio pass."""
        nb = self.base.nq
        model, data = self.model, self.data
        # Every joint's Jacobian (Pinocchio WORLD frame of the arm model, i.e. {1} with its
        # origin as reference); a copy, which the collision rows reuse.
        st.J_joints = pin.computeJointJacobians(model, data, q_robot[nb:])
        T_1e = pin.updateFramePlacement(model, data, self.ee_id)  # a view into data: used once
        J = st.J_arm = pin.getFrameJacobian(model, data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)
        if nb:
            x, y, yaw = q_robot[:3].tolist()
            st.xy, st.yaw = (x, y), yaw
            sh, ch = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
            st.T_w1 = self._yaw_to_world(x, y, sh, ch)
        T_we = st.T_we = st.T_w1 * T_1e
        # Arm columns of W: 0Omega1 JA, both 3-row halves in one batched product.
        np.matmul(st.T_w1.rotation, J.reshape(2, 3, -1), out=st.arm_view)
        if self.base.nv:
            # Base columns at the end-effector point: the base's lever arm is p_e - (x, y).
            px, py, _ = T_we.translation.tolist()
            c, s = 1.0 - 2.0 * sh * sh, 2.0 * sh * ch  # cos and sin of the yaw
            self.base.jacobian_into(st.W, c, s, (px - x, py - y))
        return st

    def integrate(self, q_robot: np.ndarray, v_robot: np.ndarray, dt: float) -> np.ndarray:
        nb, nvb = self.base.nq, self.base.nv
        out = np.empty(self.nq)
        out[:nb] = self.base.integrate(q_robot[:nb], v_robot[:nvb], dt)
        out[nb:] = pin.integrate(self.model, q_robot[nb:], v_robot[nvb:] * dt)
        return out


def validate_urdf(urdf: Path) -> None:
    """Check what Pinocchio's parser would only report on stderr, naming the joint.

    Every revolute or prismatic joint needs a ``<limit>`` with finite ``lower <= upper`` and
    ``velocity > 0``, and a non-zero axis: the controller cannot drive anything else.
    """
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as exc:
        raise ConfigError(urdf, None, f"malformed URDF: XML error: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(urdf, None, "malformed URDF: not UTF-8 text") from None
    if root.tag != "robot":
        raise ConfigError(urdf, None, f"malformed URDF: root element is <{root.tag}>, not <robot>")
    for joint in root.iter("joint"):
        name, kind = joint.get("name", "?"), joint.get("type", "?")
        if kind not in ("revolute", "prismatic"):
            continue
        key = f"joint {name}"
        limit = joint.find("limit")
        if limit is None:
            raise ConfigError(urdf, key, f"{kind} joint has no <limit>")
        values = {}
        for attr in ("lower", "upper", "velocity"):
            try:
                values[attr] = float(limit.get(attr, "nan"))
            except ValueError:
                values[attr] = math.nan
            if not math.isfinite(values[attr]):
                raise ConfigError(
                    urdf, key, f"<limit {attr}> must be a finite number, got {limit.get(attr)!r}"
                )
        if values["lower"] > values["upper"]:
            raise ConfigError(
                urdf, key, f"<limit> lower {values['lower']} > upper {values['upper']}"
            )
        if values["velocity"] <= 0:
            raise ConfigError(urdf, key, f"<limit velocity> must be > 0, got {values['velocity']}")
        axis = joint.find("axis")
        if axis is not None:
            try:
                xyz = [float(x) for x in axis.get("xyz", "1 0 0").split()]
            except ValueError:
                xyz = []
            if len(xyz) != 3 or not any(abs(x) > 1e-12 for x in xyz):
                raise ConfigError(
                    urdf, key, f"<axis xyz> must be a non-zero 3-vector, got {axis.get('xyz')!r}"
                )


def load_arm_model(urdf: Path) -> pin.Model:
    """Build an arm model from a URDF, with errors that name the file (and the joint)."""
    if not urdf.is_file():
        raise ConfigError(urdf, None, "URDF file not found")
    validate_urdf(urdf)
    try:
        model = pin.buildModelFromUrdf(str(urdf))
    except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError on parse errors
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(urdf, None, f"malformed URDF: {first}") from None
    if model.nv == 0:
        raise ConfigError(urdf, None, "URDF has no movable joints")
    if model.nq != model.nv:
        bad = [
            model.names[i]
            for i in range(1, model.njoints)
            if model.joints[i].nq != model.joints[i].nv
        ]
        raise ConfigError(
            urdf, "joint", f"continuous/free joints are not supported (nq != nv): {bad}"
        )
    return model
