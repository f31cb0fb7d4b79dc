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
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import ConfigError
from dualarm_qp.jit import kernel
from dualarm_qp.lie import mul, rotate_column

BASE_TYPES = ("fixed", "omni", "diff_drive")


class Base:
    """A planar base. Subclasses fix the velocity coordinates."""

    kind = "fixed"
    code = 0  # the kind, for the compiled kernels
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
        base_columns(self.code, out, c, s, lever[0], lever[1])


@kernel
def base_columns(code: int, out: np.ndarray, c: float, s: float, lx: float, ly: float) -> None:
    """A mobile base's columns of a point's world twist (see
    [`Base.jacobian_into`][dualarm_qp.robot.Base.jacobian_into]).

    Only these entries are ever non-zero; the rest stay as allocated (zeros). Turning the base
    moves the point on its lever arm ``(lx, ly)``: ``z x lever``.
    """
    if code == 1:  # omni: (vx, vy) in the base frame, then w_yaw
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1] = -s, c
        out[0, 2], out[1, 2], out[5, 2] = -ly, lx, 1.0
    elif code == 2:  # diff_drive: v_forward, then w_yaw
        out[0, 0], out[1, 0] = c, s
        out[0, 1], out[1, 1], out[5, 1] = -ly, lx, 1.0


@kernel
def scatter_columns(src: np.ndarray, cols: np.ndarray, dst: np.ndarray, row: int) -> None:
    """``dst[row:row + 6, cols] = src``: a chain's whole-body Jacobian (6 rows) into its
    columns of a system-wide one (the system's kinematics and the collision model both)."""
    for k in range(cols.shape[0]):
        c = cols[k]
        for i in range(6):
            dst[row + i, c] = src[i, k]


@kernel
def arm_root_pose(x: float, y: float, yaw: float, mount: np.ndarray, out: np.ndarray) -> None:
    """``0T1 = (x, y, yaw) * mount``: the arm root in the world for a base at ``(x, y, yaw)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    for j in range(4):
        out[0, j] = c * mount[0, j] - s * mount[1, j]
        out[1, j] = s * mount[0, j] + c * mount[1, j]
        out[2, j] = mount[2, j]
        out[3, j] = mount[3, j]
    out[0, 3] += x
    out[1, 3] += y


@kernel
def place(
    code: int, x: float, y: float, yaw: float, mount: np.ndarray, H_1e: np.ndarray,
    J_arm: np.ndarray, H_w1: np.ndarray, H_we: np.ndarray, W: np.ndarray,
) -> None:  # fmt: skip
    """One robot's world poses and whole-body Jacobian, from its arm's own kinematics.

    ``0T1 = (x, y, yaw) * mount`` (mobile bases; a fixed base's ``H_w1`` is left as given),
    ``0T2 = 0T1 1T2``, and ``W = [X(0p2 - (x, y)) Jb, 0Omega1 JA]``: the per-robot half of
    eq. (13), end-effector point, world axes.
    """
    if code != 0:
        arm_root_pose(x, y, yaw, mount, H_w1)
    mul(H_w1, H_1e, H_we)
    nb = W.shape[1] - J_arm.shape[1]
    for k in range(J_arm.shape[1]):
        W[0, nb + k], W[1, nb + k], W[2, nb + k] = rotate_column(H_w1, J_arm, 0, k)
        W[3, nb + k], W[4, nb + k], W[5, nb + k] = rotate_column(H_w1, J_arm, 3, k)
    if code != 0:
        base_columns(code, W, math.cos(yaw), math.sin(yaw), H_we[0, 3] - x, H_we[1, 3] - y)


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
    code = 1
    nq = 3
    nv = 3
    velocity_names = ("vx", "vy", "w_yaw")

    def velocity_limits(self) -> np.ndarray:
        return np.array([self.max_linear, self.max_linear, self.max_angular])

    def body_displacement(self, vb, dt):
        return _se2_exp(vb[0], vb[1], vb[2], dt)

    def integrate(self, qb, vb, dt):
        return _planar_step(qb, *self.body_displacement(vb, dt))


class DiffDriveBase(Base):
    kind = "diff_drive"
    code = 2
    nq = 3
    nv = 2
    velocity_names = ("v_forward", "w_yaw")

    def velocity_limits(self) -> np.ndarray:
        return np.array([self.max_linear, self.max_angular])

    def body_displacement(self, vb, dt):
        return _se2_exp(vb[0], 0.0, vb[1], dt)

    def integrate(self, qb, vb, dt):
        return _planar_step(qb, *self.body_displacement(vb, dt))


def make_base(kind: str, placement, linear: float = 0.5, angular: float = 1.0) -> Base:
    classes = {"fixed": Base, "omni": OmniBase, "diff_drive": DiffDriveBase}
    if kind not in classes:
        raise ValueError(f"unknown base type '{kind}': expected one of {', '.join(BASE_TYPES)}")
    return classes[kind](placement, linear, angular)


class RobotState:
    """One robot's kinematics at one configuration, refreshed in place by
    [`Robot.update`][dualarm_qp.robot.Robot.update].

    Poses are 4x4 homogeneous arrays, filled in place (``H_w1``: arm root {1} in the world,
    ``H_we``: end-effector in the world); ``T_w1``, ``T_we`` and ``T_1e`` give them as Pinocchio
    ``SE3`` copies, and the ``R_*``/``p_*`` properties copies of their parts. ``W`` is the
    robot's whole-body Jacobian at its end-effector point, world axes: ``v_robot ->
    [0p_e_dot; 0w_e]`` (``[X(0p_e - 0p1) Jb, 0Omega1 JA]``, the per-robot half of eq. 13).
    ``J_arm`` is ``JA`` (Pinocchio ``LOCAL_WORLD_ALIGNED`` in {1}), ``J_joints`` every joint's
    column in {1} with {1}'s origin as reference (Pinocchio ``WORLD`` of the arm model), and
    ``J_base`` is ``Jb``: base velocity -> twist ``[0p1_dot; 0w1]`` of {1}, world axes.
    """

    __slots__ = ("H_w1", "H_we", "J_arm", "J_joints", "W", "_robot", "xy", "yaw")

    def __init__(self, robot: Robot, W: np.ndarray | None = None):
        self._robot = robot
        self.H_w1 = np.eye(4)
        self.H_we = np.eye(4)
        self.J_arm = np.zeros((6, robot.nv_arm))
        self.J_joints = np.zeros((6, robot.nv_arm))
        self.W = np.zeros((6, robot.nv)) if W is None else W
        self.yaw = 0.0
        self.xy = (0.0, 0.0)

    T_w1 = property(lambda self: pin.SE3(self.H_w1), doc="``0T1``: the arm root in the world")
    T_we = property(lambda self: pin.SE3(self.H_we), doc="``0T2``: the end-effector in the world")

    @property
    def T_1e(self) -> pin.SE3:
        """The end-effector in the arm root {1}: ``1T2``."""
        return self.T_w1.actInv(self.T_we)

    R_w1 = property(lambda self: self.H_w1[:3, :3].copy(), doc="arm root {1} in the world")
    p_w1 = property(lambda self: self.H_w1[:3, 3].copy())
    R_1e = property(lambda self: self.T_1e.rotation, doc="end-effector in {1}")
    p_1e = property(lambda self: self.T_1e.translation)
    R_we = property(lambda self: self.H_we[:3, :3].copy(), doc="end-effector in the world")
    p_we = property(lambda self: self.H_we[:3, 3].copy())

    @property
    def J_base(self) -> np.ndarray:
        """``Jb`` (6 x nv_base): base velocity -> twist of the arm root {1}, world axes."""
        base = self._robot.base
        out = np.zeros((6, base.nv))
        if base.nv:
            lever = (self.H_w1[0, 3] - self.xy[0], self.H_w1[1, 3] - self.xy[1])
            base.jacobian_into(out, math.cos(self.yaw), math.sin(self.yaw), lever)
        return out


class Robot:
    """One arm (its own Pinocchio model) mounted on one base.

    Swapping the URDF changes nothing else: every size is read from the model.

    The arm model is the chain from the arm root {1} to ``ee_frame``, out of whatever the URDF
    holds. ``root_link`` picks {1} (default: the URDF's root link); the joints above it are locked
    and folded into the model's root, so {1} is that link's frame. Every movable joint off the chain
    (fingers, head, wheels, a second arm) is locked at its ``locked_joints`` value, else at the
    start pose's (``q_neutral`` as an SRDF group state), else at 0 clipped into its limits
    (Pinocchio's ``buildReducedModel``); a joint on the chain named in ``locked_joints`` is locked
    too. Mimic joints off the chain follow their master's locked value. A continuous joint is a
    revolute joint without limits ([`dualarm_qp.urdf`][dualarm_qp.urdf]).

    ``ee_frame`` may name a link, a joint or an operational frame; where a joint and a link
    share the name, the link (BODY frame) is meant.
    """

    def __init__(
        self,
        name: str,
        urdf: str | Path,
        ee_frame: str,
        base: Base,
        mount: pin.SE3,
        q_neutral: np.ndarray | str | dict | None = None,
        base_urdf: str | Path | None = None,
        root_link: str | None = None,
        locked_joints: dict[str, float] | None = None,
        package_dirs=(),
        srdf: str | Path | None = None,
    ):
        from dualarm_qp.srdf import load_srdf
        from dualarm_qp.urdf import Urdf

        self.name = name
        self.source = urdf if isinstance(urdf, Urdf) else Urdf(urdf, package_dirs)
        self.urdf = self.source.path
        self.package_dirs = tuple(package_dirs)
        self.base_urdf = Path(base_urdf) if base_urdf else None
        self.srdf = load_srdf(srdf) if srdf is not None else None
        self.base = base
        self.mount = mount
        self.mount_H = mount.homogeneous.copy()
        self.mount_R = mount.rotation.copy()
        self.mount_p = mount.translation.copy()
        self._placement = tuple(float(v) for v in base.placement)
        state = {}
        if isinstance(q_neutral, dict):  # joint values by name (one robot with two arms)
            state, q_neutral = dict(q_neutral), None
        elif isinstance(q_neutral, str):
            if self.srdf is None:
                raise ConfigError(
                    self.urdf, "q_neutral", f"'{q_neutral}' names a group_state, but no srdf given"
                )
            state = self.srdf.state(q_neutral)
            q_neutral = None
        self.model, self.locked, self.root_link, self.T_root = _arm_model(
            self.source, ee_frame, root_link, dict(locked_joints or {}), state
        )
        self.data = self.model.createData()
        self.ee_frame = ee_frame
        self.ee_id = frame_id(self.model, ee_frame, self.urdf)
        self.nq_arm = self.model.nq
        self.nv_arm = self.model.nv
        self.nq = base.nq + self.nq_arm
        self.nv = base.nv + self.nv_arm
        self.joint_names = [self.model.names[i] for i in range(1, self.model.njoints)]
        self.arm_lower = self.model.lowerPositionLimit.copy()
        self.arm_upper = self.model.upperPositionLimit.copy()
        self.arm_velocity = self.model.velocityLimit.copy()
        if q_neutral is None:
            q_neutral = np.array([state.get(n, 0.0) for n in self.joint_names])
            q_neutral = np.clip(q_neutral, self.arm_lower, self.arm_upper)
        self.q_arm_neutral = np.asarray(q_neutral, dtype=float)
        if self.q_arm_neutral.shape != (self.nq_arm,):
            raise ConfigError(
                self.urdf,
                "q_neutral",
                f"needs {self.nq_arm} entries (one per controlled joint {self.joint_names}), "
                f"got {self.q_arm_neutral.size}",
            )
        self._geometry = None
        # The arm's gripper (dualarm_qp.gripper.Gripper), set by the preset; its finger joints
        # are locked in ``model`` at its start command.
        self.gripper = None
        # The links whose collision geometry this chain carries (None: all of them). With one
        # robot and two arms, the other arm's links hang on this chain's model, locked: they
        # are the other chain's to carry.
        self.geometry_links: set[str] | None = None

    def collision_geometry(self):
        """``(pin.GeometryModel, GeometryReport)`` of the arm model's links, meshes as convex
        hulls ([`dualarm_qp.geometry`][dualarm_qp.geometry]), built on first use and kept."""
        if self._geometry is None:
            from dualarm_qp.geometry import collision_geometry

            self._geometry = collision_geometry(self.model, self.source, self.geometry_links)
        return self._geometry

    # -- kinematics ------------------------------------------------------------------------
    def new_state(self, W: np.ndarray | None = None) -> RobotState:
        """A state to fill; ``W`` may be a (6, nv) view into a larger matrix."""
        st = RobotState(self, W)
        x, y, yaw = self._placement
        st.xy, st.yaw = (x, y), yaw
        # The arm root's pose for the placement: constant for a fixed base.
        arm_root_pose(x, y, yaw, self.mount_H, st.H_w1)
        st.H_we[:] = st.H_w1
        return st

    def update(self, q_robot: np.ndarray, st: RobotState) -> RobotState:
        """Fill ``st`` from this robot's slice ``[base, arm]`` of q. One Pinocchio pass."""
        nb = self.base.nq
        model, data = self.model, self.data
        # Every joint's Jacobian (Pinocchio WORLD frame of the arm model, i.e. {1} with its
        # origin as reference); a copy, which the collision rows reuse.
        st.J_joints = pin.computeJointJacobians(model, data, q_robot[nb:])
        H_1e = pin.updateFramePlacement(model, data, self.ee_id).homogeneous
        J = st.J_arm = pin.getFrameJacobian(model, data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)
        if nb:
            x, y, yaw = q_robot[:3].tolist()
            st.xy, st.yaw = (x, y), yaw
        else:
            (x, y), yaw = st.xy, st.yaw
        place(self.base.code, x, y, yaw, self.mount_H, H_1e, J, st.H_w1, st.H_we, st.W)
        return st

    def integrate(self, q_robot: np.ndarray, v_robot: np.ndarray, dt: float) -> np.ndarray:
        """This robot's ``q`` moved by ``v`` for ``dt`` s: the base's exact arc, Pinocchio's
        integrator for the arm."""
        nb, nvb = self.base.nq, self.base.nv
        out = np.empty(self.nq)
        out[:nb] = self.base.integrate(q_robot[:nb], v_robot[:nvb], dt)
        out[nb:] = pin.integrate(self.model, q_robot[nb:], v_robot[nvb:] * dt)
        return out


def frame_id(model: pin.Model, name: str, urdf: Path, key: str = "ee_frame") -> int:
    """The frame called ``name``; where several are (a joint and a link of the same name), the
    link's BODY frame; a clear error if none or several of them."""
    ids = [i for i, f in enumerate(model.frames) if f.name == name]
    if len(ids) > 1:
        ids = [i for i in ids if model.frames[i].type == pin.BODY] or ids
    if len(ids) == 1:
        return ids[0]
    if not ids:
        frames = sorted({f.name for f in model.frames if f.name != "universe"})
        raise ConfigError(urdf, key, f"unknown frame '{name}'; frames: {frames}")
    kinds = [str(model.frames[i].type).split(".")[-1] for i in ids]
    raise ConfigError(urdf, key, f"frame name '{name}' is ambiguous: {len(ids)} frames {kinds}")


def _link_of(urdf, model: pin.Model, name: str, key: str) -> str:
    """The URDF link a frame name stands for (its own link, or the child link of a joint)."""
    if name in urdf.links:
        return name
    if name in urdf.joints:
        return urdf.joints[name].child
    # An operational frame (e.g. a TCP): the link its parent frame belongs to.
    fid = frame_id(model, name, urdf.path, key)
    f = model.frames[fid]
    while f.name not in urdf.links and f.parentFrame != fid:
        fid = f.parentFrame
        f = model.frames[fid]
    return f.name


def _arm_model(urdf, ee_frame: str, root_link: str | None, locked: dict, state: dict):
    """``(model, locked values, root link, T_root)``: the chain from ``root_link`` to ``ee_frame``
    (see [`Robot`][dualarm_qp.robot.Robot]), re-rooted at ``root_link`` (``T_root``: its pose in the
    URDF's root frame, with the locked joints at their values)."""
    path = urdf.path
    try:
        full = pin.buildModelFromXML(urdf.kinematic_text())
    except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError on parse errors
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(path, None, f"malformed URDF: {first}") from None
    for jname in urdf.continuous:  # unbounded, as the module docstring of urdf.py says
        if full.existJointName(jname):
            j = full.getJointId(jname)
            full.lowerPositionLimit[full.idx_qs[j]] = -np.inf
            full.upperPositionLimit[full.idx_qs[j]] = np.inf
    tip = _link_of(urdf, full, ee_frame, "ee_frame")
    root = root_link or urdf.root
    if root not in urdf.links:
        raise ConfigError(path, "root_link", f"unknown link '{root}'; links: {urdf.links}")
    if root not in urdf.ancestors(tip):
        raise ConfigError(
            path, "root_link", f"'{root}' is not an ancestor of ee_frame '{ee_frame}' (link {tip})"
        )
    for name in locked:
        if name not in urdf.joints or urdf.joints[name].kind not in MOVABLE_KINDS:
            movable = [j.name for j in urdf.joints.values() if j.kind in MOVABLE_KINDS]
            raise ConfigError(
                path, "locked_joints", f"unknown movable joint '{name}'; movable: {movable}"
            )
    chain = [j for j in urdf.chain(root, tip) if j.kind != "fixed" and j.name not in locked]
    for j in chain:
        if j.kind not in MOVABLE_KINDS:
            raise ConfigError(
                path, f"joint {j.name}", f"a {j.kind} joint on the arm's chain is not supported"
            )
        if j.mimic is not None:
            raise ConfigError(
                path, f"joint {j.name}", "a mimic joint on the arm's chain is not supported "
                "(lock it, or its master, with locked_joints)",
            )  # fmt: skip
        if not (0 < j.velocity < np.inf):
            raise ConfigError(
                path, f"joint {j.name}", f"<limit velocity> must be > 0, got {j.velocity}"
            )
    if not chain:
        raise ConfigError(path, None, f"URDF has no movable joints from '{root}' to '{ee_frame}'")
    controlled = {j.name for j in chain}
    q_ref = pin.neutral(full)
    to_lock = []
    for j in range(1, full.njoints):
        name = full.names[j]
        if name in controlled:
            continue
        to_lock.append(j)
        if full.nqs[j] != 1:
            continue  # free-flyer/planar roots stay at Pinocchio's neutral
        joint = urdf.joints.get(name)
        value = locked.get(name, state.get(name, 0.0))
        if joint is not None and joint.mimic is not None and name not in locked:
            master, mult, off = joint.mimic
            value = mult * locked.get(master, state.get(master, 0.0)) + off
        i = full.idx_qs[j]
        q_ref[i] = float(np.clip(value, full.lowerPositionLimit[i], full.upperPositionLimit[i]))
    values = {full.names[j]: float(q_ref[full.idx_qs[j]]) for j in to_lock if full.nqs[j] == 1}
    model = _reduced(full, to_lock, q_ref) if to_lock else pin.Model(full)
    T_root = pin.SE3.Identity()
    if root != urdf.root:
        data = model.createData()
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        T_root = data.oMf[frame_id(model, root, path, "root_link")].copy()
        _reroot(model, T_root.inverse())
    return model, values, root, T_root


_TWIN = "\x00joint"  # a joint frame's name suffix while it shares its name with a link


def _reduced(full: pin.Model, to_lock: list[int], q_ref: np.ndarray) -> pin.Model:
    """``pin.buildReducedModel``, also for a URDF where a joint and a link share a name
    (Pinocchio's reduction looks frames up by name and refuses the twins): such joint frames
    carry a suffix during the reduction, and their names back after it."""
    names = [f.name for f in full.frames]
    twins = {n for n in names if names.count(n) > 1}
    renamed = []
    for i, f in enumerate(full.frames):
        if f.name in twins and f.type == pin.JOINT:
            f.name += _TWIN
            full.frames[i] = f
            renamed.append(i)
    try:
        model = pin.buildReducedModel(full, to_lock, q_ref)
    finally:
        for i in renamed:
            f = full.frames[i]
            f.name = f.name[: -len(_TWIN)]
            full.frames[i] = f
    for i, f in enumerate(model.frames):
        if f.name.endswith(_TWIN):
            f.name = f.name[: -len(_TWIN)]
            model.frames[i] = f
    return model


def _reroot(model: pin.Model, T: pin.SE3) -> None:
    """Left-multiply everything hung on the universe by ``T``: the universe becomes the frame
    whose pose was ``T^-1``."""
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = T * model.jointPlacements[j]
    for i in range(len(model.frames)):
        f = model.frames[i]
        if f.parentJoint == 0:
            f.placement = T * f.placement
            model.frames[i] = f


MOVABLE_KINDS = ("revolute", "prismatic", "continuous")
