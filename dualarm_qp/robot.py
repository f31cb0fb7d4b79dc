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
from dataclasses import dataclass, field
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

    def jacobian_into(self, out: np.ndarray, yaw: float, mount_world: np.ndarray) -> None:
        """Write ``Jb`` (6 x nv): base velocity -> twist of the arm root in the world."""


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

    def jacobian_into(self, out, yaw, mount_world):
        # Only these entries are ever non-zero; the rest stay as allocated (zeros).
        c, s = math.cos(yaw), math.sin(yaw)
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1] = -s, c
        # Turning the base moves the arm root on its lever arm: z x m.
        out[0, 2], out[1, 2], out[5, 2] = -mount_world[1], mount_world[0], 1.0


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

    def jacobian_into(self, out, yaw, mount_world):
        c, s = math.cos(yaw), math.sin(yaw)
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1], out[5, 1] = -mount_world[1], mount_world[0], 1.0


def make_base(kind: str, placement, linear: float = 0.5, angular: float = 1.0) -> Base:
    classes = {"fixed": Base, "omni": OmniBase, "diff_drive": DiffDriveBase}
    if kind not in classes:
        raise ValueError(f"unknown base type '{kind}': expected one of {', '.join(BASE_TYPES)}")
    return classes[kind](placement, linear, angular)


@dataclass
class RobotState:
    """One robot's kinematics at one configuration; arrays are reused tick after tick."""

    R_w1: np.ndarray = field(default_factory=lambda: np.eye(3))  # arm root {1} in world
    p_w1: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_1e: np.ndarray = field(default_factory=lambda: np.eye(3))  # end-effector in {1}
    p_1e: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_we: np.ndarray = field(default_factory=lambda: np.eye(3))  # end-effector in world
    p_we: np.ndarray = field(default_factory=lambda: np.zeros(3))
    J_arm: np.ndarray | None = None  # 6 x nv_arm, in {1} (JA)
    J_base: np.ndarray | None = None  # 6 x nv_base, world (JbA)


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
        self.mount_R = mount.rotation.copy()
        self.mount_p = mount.translation.copy()
        self._R_wb = np.eye(3)
        self._mount_xyz = tuple(float(v) for v in self.mount_p)
        self._mount_turns = not np.allclose(self.mount_R, np.eye(3), atol=0.0)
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
    def new_state(
        self, J_arm: np.ndarray | None = None, J_base: np.ndarray | None = None
    ) -> RobotState:
        """A state to fill; ``J_arm``/``J_base`` may be views into a larger matrix."""
        return RobotState(
            J_arm=np.zeros((6, self.nv_arm)) if J_arm is None else J_arm,
            J_base=np.zeros((6, self.base.nv)) if J_base is None else J_base,
        )

    def update(self, q_robot: np.ndarray, st: RobotState) -> RobotState:
        """Fill ``st`` from this robot's slice ``[base, arm]`` of q. One Pinocchio pass."""
        nb = self.base.nq
        q_arm = q_robot[nb:]
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q_arm)
        oMf = pin.updateFramePlacement(model, data, self.ee_id)
        st.R_1e[:] = oMf.rotation
        st.p_1e[:] = oMf.translation
        st.J_arm[:] = pin.getFrameJacobian(model, data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)
        if nb:
            x, y, yaw = q_robot[0], q_robot[1], q_robot[2]
        else:
            x, y, yaw = self._placement
        c, s = math.cos(yaw), math.sin(yaw)
        R_wb = self._R_wb
        R_wb[0, 0], R_wb[0, 1], R_wb[1, 0], R_wb[1, 1] = c, -s, s, c
        mx, my, mz = self._mount_xyz  # the mount offset, turned with the base (scalars: cheap)
        mount_world = (c * mx - s * my, s * mx + c * my, mz)
        if self._mount_turns:
            np.matmul(R_wb, self.mount_R, out=st.R_w1)
        else:
            st.R_w1[:] = R_wb
        st.p_w1[0] = x + mount_world[0]
        st.p_w1[1] = y + mount_world[1]
        st.p_w1[2] = mz
        np.matmul(st.R_w1, st.R_1e, out=st.R_we)
        np.matmul(st.R_w1, st.p_1e, out=st.p_we)
        st.p_we += st.p_w1
        if self.base.nv:
            self.base.jacobian_into(st.J_base, yaw, mount_world)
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
