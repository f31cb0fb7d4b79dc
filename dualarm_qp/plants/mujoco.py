"""MuJoCo physics behind the controller: inertia, gravity, servo lag and torque limits.

[`MujocoPlant`][dualarm_qp.plants.mujoco.MujocoPlant] builds one MuJoCo model for a
[`DualArmSystem`][dualarm_qp.system.DualArmSystem] and steps it at 1-2 kHz under the controller's
velocity commands. It needs the ``sim`` extra (``pip install dualarm-qp[sim]``, PyPI ``mujoco``).

**Where the model comes from** (built by
[`dualarm_qp.plants.mujoco_model`][dualarm_qp.plants.mujoco_model]; this module compiles and steps
it). The bodies, joints, inertias and limits are the URDF's, read through the same Pinocchio model
the controller uses (one per arm, or one tree for one robot with two arms): the chain the preset
controls, every other joint locked at its preset value and folded into its parent body's inertia
(``buildReducedModel``), re-rooted at ``root_link``. MuJoCo's own URDF importer would read the same
file, but it cannot lock joints at non-zero values, re-root a tree or share a trunk between two
chains, and it wants every mesh loadable (DAE is not). Contacts are off in this plant (unless it has
objects: below), so no mesh is needed at all: every preset works, DAE meshes included (the bundled
UR5 pair, panda_ur5_omni, tiago_pair, mobile_bimanual, tiago_dual, pr2, baxter). A body without an
inertial gets MuJoCo's minimum mass.

**The world.** Gravity (-9.81 m/s^2 along world z), a ground plane (drawn, never touched). Each
mobile base is a body with three joints (slide x, slide y, hinge yaw about world z, so its
qpos *is* the system's ``(x, y, yaw)``), a mass (``base_mass``, default 40 kg) and a yaw inertia
of a 0.6 m square; the arm root {1} hangs on it at the preset's mount.

**The actuators, and why these gains.** Real arms take velocity commands through a position
loop on the integrated command (UR ``speedj``, ros2_control velocity interfaces over position
drives, Franka's joint velocity interface); the drive compensates gravity. So each arm joint
gets

    tau = kp (q_cmd - q) + kv (v_cmd - qdot) + g(q),    q_cmd = integral of v_cmd,
    |tau| <= effort (URDF <limit effort>),

as an ``intvelocity`` actuator (its activation *is* q_cmd, clamped to the joint range) plus a
``velocity`` actuator on the same joint (the feed-forward term: no steady lag at constant
speed), with gravity compensation through the actuators (``actuatorgravcomp``) so the torque
limit clips it too. Gains are per joint from its own inertia ``M_ii`` at the reset
configuration: ``kp = M_ii w^2``, ``kv = 2 zeta M_ii w`` with ``w = 2 pi servo_hz``; every
joint then has the same bandwidth, light wrist joints as stiff (in time) as heavy shoulders.
The default ``servo_hz = 40`` (``zeta = 1``) is the joint position-loop bandwidth of an
industrial arm's drive (tens of Hz); at 20 Hz the servos' own lag, not the controller, set
the error of the held box at 3 rev/s (4x larger), and ``servo_hz = 75`` is the "stiff
servos" case of the tests. An explicit integrator is stable for ``w h`` well below 1: 0.13 at
40 Hz and 2 kHz, 0.24 at 75 Hz (the option's bound is 0.25). The velocity
terms are integrated implicitly (``implicitfast``).

Each base gets the same law in its own frame (``base_servo_hz``, default 5 Hz: bases are
heavier and slower): ``velocity`` actuators on a site at the base origin along the base's
forward and lateral axes and about yaw, commanded ``v_cmd + (kp/kv) e`` with ``e`` the error to
the integrated command pose. A **diff-drive** base cannot move sideways: its lateral actuator
is commanded zero with a damping of ``base_mass / h`` (the wheels' grip; implicit, so stiff
without instability), and its lateral error is not corrected. It slips less than 1 mm/s
sideways when the arms swing (tested).

**Substeps.** The physics step is ``dt / n`` with ``n = ceil(dt * physics_hz)`` (default
``physics_hz = 2000``); one `advance` runs ``n`` steps.

**Measured back.** ``read()`` returns the system's q and v from MuJoCo's state: bases' pose
``(x, y, yaw)`` in the world and their body-frame velocity (a diff-drive's lateral slip is in
`lateral_slip`, m/s), arm joint angles and rates.

**Saturation.** `saturations` counts joint-ticks in which a
joint's actuator torque (servo plus gravity compensation) sat at its effort limit.

**A held object.** ``held_object = {"mass": kg, "size": (x, y, z) m}`` adds a box with a free
joint, centred between A's end-effector and B's tool at reset, oriented like A's
end-effector, and welded to both (the paper's cooperative setting). Each weld exerts a wrench
``w_A``, ``w_B`` on the box (force and torque about its centre, box axes). Their sum moves the
box; the rest, ``w_int = (w_A - w_B) / 2``, squeezes or twists it without moving it
(Uchiyama's decomposition for two grasps). `internal_wrench` is ``w_int`` after each
tick, ``[f (N); tau (N m)]`` in the box's frame. The box's weight is carried by the arms'
servos (no payload in the gravity compensation), as it would be on a robot that was not told
about the box.

**Fingers and objects.** ``objects=[{name, size, mass, position, yaw, friction}]`` adds free boxes
(bodies ``box/<name>``, placed at each reset), ``table={size, position, friction}`` a static box
whose top face is centred at ``position``; with objects, contacts are on. The finger joints of each
arm with a gripper are simulated when there are objects (or ``fingers=True``): each its own body
with its URDF inertia, a position servo toward the gripper's moving value (rate-limited to its
``speed``; [`send_gripper`][dualarm_qp.plants.mujoco.MujocoPlant.send_gripper]) with its force
clipped at the gripper's ``force``, and pads from the finger links' URDF boxes with friction
contacts (the parameters and why:
[`dualarm_qp.plants.mujoco_model`][dualarm_qp.plants.mujoco_model], docs/plants.md).
[`read_gripper`][dualarm_qp.plants.mujoco.MujocoPlant.read_gripper] is the measured finger position
as 0 open .. 1 closed.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import DualArmError
from dualarm_qp.gripper import GripperPair
from dualarm_qp.plants.mujoco_model import (
    WORLD_BITS,
    add_base,
    add_box,
    add_object,
    add_pads,
    add_table,
    add_tree,
    arm_joints,
    link_boxes,
    quat,
    tree_model,
    yaw_quat,
)
from dualarm_qp.plants.mujoco_objects import check_box, check_held_object, check_table, positive
from dualarm_qp.plants.plant import Plant

try:
    import mujoco
except ImportError:  # pragma: no cover - the sim extra is optional
    mujoco = None

log = logging.getLogger(__name__)
if mujoco is not None:
    # MuJoCo's warnings (an unstable simulation) go to this module's log, not to stderr and a
    # MUJOCO_LOG.TXT in the working directory: the plant turns them into its fault itself.
    mujoco.set_mju_user_warning(lambda text: log.warning("MuJoCo: %s", text))


_INSTABILITY = (
    ()
    if mujoco is None
    else (
        mujoco.mjtWarning.mjWARN_BADQACC,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQPOS,
    )
)


def _require_mujoco():
    if mujoco is None:
        raise DualArmError(
            "the mujoco plant needs MuJoCo: pip install 'dualarm-qp[sim]' (PyPI package mujoco)"
        )


class MujocoPlant(Plant):
    """MuJoCo physics of ``system`` under velocity commands (see
    [the module docstring][dualarm_qp.plants.mujoco]).

    ``dt`` is the control period (s); ``physics_hz`` the physics rate; ``servo_hz``,
    ``damping_ratio`` the arm joints' servo bandwidth (Hz) and damping; ``base_servo_hz`` the
    bases'; ``base_mass`` (kg); ``armature`` (kg m^2, added rotor inertia on every arm
    joint; URDFs carry none); ``gravity`` (False: none); ``held_object`` a box held by both
    hands, ``{"mass": kg, "size": (x, y, z)}``; ``weld_timeconst`` (s) the welds' stiffness
    as MuJoCo's constraint time constant (default: two physics steps, the stiffest stable).
    """

    name = "mujoco"

    def __init__(
        self,
        system,
        dt: float,
        physics_hz: float = 2000.0,
        servo_hz: float = 40.0,
        damping_ratio: float = 1.0,
        base_servo_hz: float = 5.0,
        base_mass: float = 40.0,
        armature: float = 0.0,
        gravity: bool = True,
        held_object: dict | None = None,
        weld_timeconst: float | None = None,
        unlimited_joints: list[str] | tuple[str, ...] = (),
        joint_limits: bool = True,
        effort_scale: float = 1.0,
        fingers: bool | None = None,
        objects: list[dict] | tuple[dict, ...] = (),
        table: dict | None = None,
    ):
        _require_mujoco()
        super().__init__(system)
        self.dt = positive("dt", dt)
        physics_hz = positive("physics_hz", physics_hz, 1e5)
        self.substeps = max(1, math.ceil(self.dt * physics_hz - 1e-9))
        self.h = self.dt / self.substeps
        # Stable explicit servo springs: w h <= 0.25 (module docstring).
        self.servo_hz = positive("servo_hz", servo_hz, 0.25 / (2 * math.pi * self.h))
        self.damping_ratio = positive("damping_ratio", damping_ratio, 100.0)
        self.base_servo_hz = positive("base_servo_hz", base_servo_hz, self.servo_hz + 1e-9)
        self.base_mass = positive("base_mass", base_mass)
        self.effort_scale = positive("effort_scale", effort_scale)
        if not (isinstance(armature, (int, float)) and 0.0 <= armature < math.inf):
            raise DualArmError(f"argument 'armature' must be >= 0, got {armature!r}")
        self.armature = float(armature)
        if not isinstance(gravity, bool):
            raise DualArmError(f"argument 'gravity' must be true or false, got {gravity!r}")
        self.held = check_held_object(held_object)
        if weld_timeconst is None:
            weld_timeconst = 2.0 * self.h
        self.weld_timeconst = positive("weld_timeconst", weld_timeconst)
        if self.weld_timeconst < 2.0 * self.h - 1e-12:
            raise DualArmError(
                f"argument 'weld_timeconst' must be >= two physics steps ({2 * self.h:g} s), "
                f"got {weld_timeconst!r}"
            )
        if isinstance(unlimited_joints, str) or not all(
            isinstance(n, str) for n in unlimited_joints
        ):
            raise DualArmError(
                "argument 'unlimited_joints' must be a list of joint names, "
                f"got {unlimited_joints!r}"
            )
        if not isinstance(joint_limits, bool):
            raise DualArmError(
                f"argument 'joint_limits' must be true or false, got {joint_limits!r}"
            )
        self.objects = [check_box(f"objects[{k}]", o) for k, o in enumerate(objects)]
        self.table = None if table is None else check_table(table)
        if fingers is not None and not isinstance(fingers, bool):
            raise DualArmError(f"argument 'fingers' must be true, false or None, got {fingers!r}")
        # Simulated fingers cost four DOFs per pair of hands (about 15 % of a tick); they are
        # built when there is something to grasp, or when asked for.
        self.fingers = bool(self.objects) if fingers is None else fingers
        # The fingers' commands, moved at each gripper's speed as the kinematic plant moves its
        # own (dualarm_qp.gripper); the servos track the joint values of the moving value.
        self.gripper = GripperPair(system)
        self._build(gravity, list(unlimited_joints), joint_limits)
        self.t = 0.0
        self.lateral_slip = np.zeros(len(self._bases))  # m/s, diff-drive bases (else 0)
        self.reset(system.neutral())

    # -- the model -----------------------------------------------------------------------
    def _build(self, gravity: bool, unlimited: list[str], joint_limits: bool) -> None:
        system = self.system
        spec = mujoco.MjSpec()
        spec.modelname = f"dualarm_{system.name}"
        opt = spec.option
        opt.timestep = self.h
        opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        opt.gravity = [0.0, 0.0, -9.81 if gravity else 0.0]
        # No contacts (module docstring); no silent reset to qpos0 when the physics blows up:
        # that is a fault to report (advance()), not a state to hand the controller.
        contacts = bool(self.objects)
        if not contacts:
            opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        else:
            # Elliptic friction cones with a high impedance ratio: the MuJoCo documentation's
            # recipe against the slow creep of an object held by friction.
            opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
            opt.impratio = 10.0
        opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
        spec.compiler.degree = False  # joint ranges in radians, as the URDF
        spec.compiler.boundmass = 1e-4
        spec.compiler.boundinertia = 1e-8
        ground = spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_PLANE, size=[10.0, 10.0, 0.05], rgba=[0.8, 0.8, 0.8, 1]
        )
        ground.contype, ground.conaffinity = WORLD_BITS
        if self.table is not None:
            add_table(spec, self.table)
        for o in self.objects:
            add_box(spec, o)
        ra, rb = system.robot_a, system.robot_b
        trees = [("R", [ra, rb])] if system.one_robot else [("A", [ra]), ("B", [rb])]
        if system.one_robot and not np.allclose(ra.mount_H, rb.mount_H):
            raise DualArmError("one robot with two arms: the two chains' mounts differ")
        self._bases = []  # (prefix, base, q slice, v slice)
        self._ee_sites = []  # (site name, body name, placement of the site in the body)
        bases = [(ra.base, system.q_base_a, system.v_base_a)]
        if not system.one_robot:
            bases.append((rb.base, system.q_base_b, system.v_base_b))
        # Per arm with a gripper: (arm index, gripper, MuJoCo names of its finger joints).
        self._fingers: list[tuple[int, object, list[str]]] = []
        for (prefix, chains), (base, qs, vs) in zip(trees, bases, strict=True):
            root = add_base(spec, prefix, base, chains[0].mount, self.base_mass)
            hands = [c.gripper for c in chains if c.gripper is not None and self.fingers]
            model = tree_model(chains, [j for g in hands for j in g.all_joints])
            bodies = add_tree(spec, root, prefix, model, self.effort_scale, self.armature)
            for i, (c, chain) in enumerate(zip(("A", "B"), (ra, rb), strict=True)):
                if chain not in chains:
                    continue
                fid = chain.ee_id if model is chain.model else model.getFrameId(chain.ee_frame)
                f = model.frames[fid]
                self._ee_sites.append((c, bodies[f.parentJoint], f.placement))
                g = chain.gripper
                if g is None or not self.fingers:
                    continue
                names = [f"{prefix}/{j}" for j in g.all_joints]
                urdf = chain.source
                for j, name in zip(g.all_joints, names, strict=True):
                    joint = spec.joint(name)
                    joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
                    joint.actfrcrange = [-g.force, g.force]
                    add_pads(spec, name, link_boxes(urdf, urdf.joints[j].child))
                self._fingers.append((i, g, names))
            self._bases.append((prefix, base, qs, vs))
        self._arm_joints = arm_joints(system, self.effort_scale)
        names = system.velocity_names
        by_name = {names[iv]: n for n, _, iv, *_ in self._arm_joints}
        for n in unlimited:
            if n not in by_name:
                raise DualArmError(
                    f"argument 'unlimited_joints': unknown joint '{n}'; joints: {list(by_name)}"
                )
            spec.joint(by_name[n]).limited = mujoco.mjtLimited.mjLIMITED_FALSE
        if not joint_limits:
            for n in by_name.values():
                spec.joint(n).limited = mujoco.mjtLimited.mjLIMITED_FALSE
        if self.held is not None:
            self._holders = add_object(spec, self.held, self._ee_sites, self.weld_timeconst)
        self.spec = spec
        try:
            self.model = spec.compile()
        except ValueError as exc:  # MuJoCo's compiler error, as text
            raise DualArmError(f"MuJoCo could not compile {system.name}: {exc}") from None
        self.data = mujoco.MjData(self.model)
        self._index()

    def _index(self) -> None:
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        aid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
        self._arm_qadr = np.array([m.jnt_qposadr[jid(n)] for n, *_ in self._arm_joints], int)
        self._arm_dadr = np.array([m.jnt_dofadr[jid(n)] for n, *_ in self._arm_joints], int)
        self._arm_q = np.array([iq for _, iq, *_ in self._arm_joints], int)
        self._arm_v = np.array([iv for _, _, iv, *_ in self._arm_joints], int)
        effort = np.array([e for *_, e in self._arm_joints])
        self._limited = np.flatnonzero((effort > 0) & np.isfinite(effort))
        self._effort = effort[self._limited] * (1.0 - 1e-9)
        self._sat_dofs = self._arm_dadr[self._limited]
        self._pos_act = np.array([aid(n + "/pos") for n, *_ in self._arm_joints], int)
        self._vel_act = np.array([aid(n + "/vel") for n, *_ in self._arm_joints], int)
        self._base_idx = []
        for prefix, base, _, _ in self._bases:
            if not base.nq:
                self._base_idx.append(None)
                continue
            qadr = np.array([m.jnt_qposadr[jid(f"{prefix}/base_{a}")] for a in "x y yaw".split()])
            dadr = np.array([m.jnt_dofadr[jid(f"{prefix}/base_{a}")] for a in "x y yaw".split()])
            acts = np.array([aid(f"{prefix}/base_{a}") for a in ("forward", "lateral", "yaw")])
            self._base_idx.append((qadr, dadr, acts))
        self._box_qadr_list = [m.jnt_qposadr[jid(f"box/{o['name']}")] for o in self.objects]
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self._box_bodies = [body(f"box/{o['name']}") for o in self.objects]
        self._box_of = {b: k for k, b in enumerate(self._box_bodies)}
        # Finger body -> arm index (0 A, 1 B), for the contacts of object_states().
        self._finger_of = {body(n): i for i, _, names in self._fingers for n in names}
        self._is_box = np.zeros(m.nbody, bool)
        self._is_box[list(self._box_of)] = True
        self._is_finger = np.zeros(m.nbody, bool)
        self._is_finger[list(self._finger_of)] = True
        self._box_index = np.zeros(m.nbody, int)
        self._box_index[list(self._box_of)] = list(self._box_of.values())
        self._finger_arm = np.zeros(m.nbody, int)
        self._finger_arm[list(self._finger_of)] = list(self._finger_of.values())
        # Per gripper: (arm index, gripper, qpos addresses of its joints (listed, then the
        # followers), its servos, the open and closed values of every joint in that order).
        self._finger_idx = []
        for i, g, names in self._fingers:
            q_open = np.array(list(g.joint_values(0.0).values()))
            q_closed = np.array(list(g.joint_values(1.0).values()))
            self._finger_idx.append(
                (
                    i,
                    g,
                    np.array([m.jnt_qposadr[jid(n)] for n in names], int),
                    np.array([aid(n + "/finger") for n in names], int),
                    q_open,
                    q_closed,
                )
            )
        if self.held is not None:
            self._box_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
            self._box_qadr = m.jnt_qposadr[jid("object")]
            self._box_dadr = m.jnt_dofadr[jid("object")]
            self._welds = [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"hold_{c}") for c in "AB"
            ]

    # -- actuators (their gains depend on the configuration: added after a first compile) --
    def _add_actuators(self, q: np.ndarray) -> None:
        """Arm servos with gains from ``M_ii`` at ``q``; base servos from the base mass."""
        m, d = self.model, self.data
        self._set_qpos(q)
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        w = 2.0 * math.pi * self.servo_hz
        spec = self.spec
        for a in list(spec.actuators):
            spec.delete(a)
        for (name, *_), dof in zip(self._arm_joints, self._arm_dadr, strict=True):
            Mii = M[dof, dof]
            kp, kv = Mii * w * w, 2.0 * self.damping_ratio * Mii * w
            joint = spec.joint(name)
            pos = spec.add_actuator(name=name + "/pos", target=name)
            pos.trntype = mujoco.mjtTrn.mjTRN_JOINT
            pos.set_to_intvelocity(kp=kp)
            if joint.limited == mujoco.mjtLimited.mjLIMITED_TRUE:
                pos.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
                pos.actrange = list(joint.range)
            vel = spec.add_actuator(name=name + "/vel", target=name)
            vel.trntype = mujoco.mjtTrn.mjTRN_JOINT
            vel.set_to_velocity(kv=kv)
        # Finger servos: position loops at the arms' bandwidth on the finger's own inertia, their
        # force clipped at the gripper's force limit: the grip force on an object the fingers
        # close on is kp times the gap to the closed value, at most ``force``.
        for _, g, names in self._fingers:
            for name in names:
                dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
                Mii = M[dof, dof]
                a = spec.add_actuator(name=name + "/finger", target=name)
                a.trntype = mujoco.mjtTrn.mjTRN_JOINT
                a.set_to_position(kp=Mii * w * w, kv=2.0 * self.damping_ratio * Mii * w)
                a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
                a.forcerange = [-g.force, g.force]
        wb = 2.0 * math.pi * self.base_servo_hz
        self._base_gain = []
        for prefix, base, _, _ in self._bases:
            if not base.nq:
                self._base_gain.append(None)
                continue
            mb = self.base_mass
            izz = mb * (0.6**2 + 0.6**2) / 12.0
            # Body mass of the arm on top moves with the base too: include its share.
            kv_lin, kv_yaw = 2.0 * mb * wb, 2.0 * izz * wb
            kv_lat = mb / self.h if base.kind == "diff_drive" else kv_lin
            for axis, gear, kv in (
                ("forward", [1, 0, 0, 0, 0, 0], kv_lin),
                ("lateral", [0, 1, 0, 0, 0, 0], kv_lat),
                ("yaw", [0, 0, 0, 0, 0, 1], kv_yaw),
            ):
                a = spec.add_actuator(name=f"{prefix}/base_{axis}", target=f"{prefix}/base_site")
                a.trntype = mujoco.mjtTrn.mjTRN_SITE
                a.gear = gear
                a.set_to_velocity(kv=kv)
            self._base_gain.append(wb / 2.0)  # kp / kv of a critically damped servo
        state = self._get_state()
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._index()
        self._put_state(state)

    # -- state -----------------------------------------------------------------------------
    def _set_qpos(self, q: np.ndarray) -> None:
        d = self.data
        d.qpos[self._arm_qadr] = q[self._arm_q]
        for (_, _, qs, _), idx in zip(self._bases, self._base_idx, strict=True):
            if idx is not None:
                d.qpos[idx[0]] = q[qs]
        for i, _, qadr, _, q_open, q_closed in self._finger_idx:
            d.qpos[qadr] = q_open + self.gripper.value[i] * (q_closed - q_open)

    def _command_fingers(self) -> None:
        """Each finger servo's target: the joint values at the gripper's moving value."""
        d = self.data
        for i, _, _, acts, q_open, q_closed in self._finger_idx:
            d.ctrl[acts] = q_open + self.gripper.value[i] * (q_closed - q_open)

    def send_gripper(self, command) -> None:
        """The gripper commands (A, B), 0 open .. 1 closed, NaN: leave that arm's as it is
        ([`dualarm_qp.gripper.GripperPair.set_all`][dualarm_qp.gripper.GripperPair.set_all]);
        `advance` moves each command's value at the gripper's speed and the finger servos follow
        it."""
        self.gripper.set_all(command)

    def read_gripper(self) -> np.ndarray:
        """The measured finger positions as gripper values (A, B): each gripper's listed joints'
        mean position mapped onto 0 open .. 1 closed, clipped into [0, 1]; NaN for an arm
        without a gripper. On an object, the value where the fingers stopped."""
        if not self.fingers:
            return self.gripper.value.copy()  # ideal fingers, as the kinematic plant's
        out = np.full(2, np.nan)
        d = self.data
        for i, g, qadr, _, q_open, q_closed in self._finger_idx:
            n = len(g.joints)
            x = (d.qpos[qadr[:n]] - q_open[:n]) / (q_closed[:n] - q_open[:n])
            out[i] = min(1.0, max(0.0, float(np.mean(x))))
        return out

    def object_states(self) -> dict[str, np.ndarray]:
        """The free boxes now (``objects``, in their order), for metrics: ``position`` (n, 3)
        world; ``held`` (n,) bits 1 = A's jaws, 2 = B's jaws each touch it with at least two
        finger bodies (both jaws); ``in_hand`` (n, 2, 3) its centre in A's end-effector and
        B's tool frame; ``force`` (n, 2, 3) the net contact force each hand's fingers exert on
        it (N, world axes)."""
        m, d = self.model, self.data
        n = len(self.objects)
        pos = np.array([d.xpos[b] for b in self._box_bodies]).reshape(n, 3)
        force = np.zeros((n, 2, 3))
        touched = [[set(), set()] for _ in range(n)]
        held = np.zeros(n, int)
        nc = d.ncon
        if nc:
            # Only the contacts between a finger and a box, picked and rotated as arrays.
            b1 = m.geom_bodyid[d.contact.geom1[:nc]]
            b2 = m.geom_bodyid[d.contact.geom2[:nc]]
            box_first = self._is_box[b1] & self._is_finger[b2]
            pick = np.flatnonzero(box_first | (self._is_box[b2] & self._is_finger[b1]))
            if pick.size:
                flip = box_first[pick]
                box_b = np.where(flip, b1[pick], b2[pick])
                finger_b = np.where(flip, b2[pick], b1[pick])
                f = np.zeros((pick.size, 6))
                for j, i in enumerate(pick):
                    mujoco.mj_contactForce(m, d, int(i), f[j])
                # The contact frame's rows are its axes (normal first); the force acts from
                # geom1 on geom2 along the normal: on the box, minus it if the box is geom1.
                frames = d.contact.frame[pick].reshape(-1, 3, 3)
                fw = np.einsum("cij,ci->cj", frames, f[:, :3])
                fw[flip] *= -1.0
                k = self._box_index[box_b]
                arm = self._finger_arm[finger_b]
                np.add.at(force, (k, arm), fw)
                for kk, aa, bb in set(
                    zip(k.tolist(), arm.tolist(), finger_b.tolist(), strict=True)
                ):
                    touched[kk][aa].add(bb)
        held[:] = [(len(t[0]) >= 2) | (len(t[1]) >= 2) << 1 for t in touched]
        in_hand = np.zeros((n, 2, 3))
        for arm, c in enumerate("AB"):
            T, _, _ = self._site_pose(c)
            in_hand[:, arm] = (pos - T.translation) @ T.rotation
        return {"position": pos, "held": held, "in_hand": in_hand, "force": force}

    def _get_state(self):
        d = self.data
        return d.qpos.copy(), d.qvel.copy(), d.act.copy() if d.act is not None else None

    def _put_state(self, state) -> None:
        d = self.data
        d.qpos[:], d.qvel[:] = state[0], state[1]
        mujoco.mj_forward(self.model, d)

    def reset(self, q: np.ndarray) -> None:
        q = self.system.check_q(q).copy()
        if self.model.nu == 0:
            self._add_actuators(q)  # gains from the inertia at the first reset
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.gripper.reset()
        self._set_qpos(q)
        self._command_fingers()
        d.act[self._act_adr(self._pos_act)] = q[self._arm_q]  # q_cmd starts where q is
        self._base_cmd = [
            None if idx is None else q[qs].copy()
            for (_, _, qs, _), idx in zip(self._bases, self._base_idx, strict=True)
        ]
        self.v_cmd = np.zeros(self.system.nv)
        for k, o in enumerate(self.objects):
            a = self._box_qadr_list[k]
            d.qpos[a : a + 3] = o["position"]
            d.qpos[a + 3 : a + 7] = yaw_quat(o["yaw"])
        mujoco.mj_forward(m, d)
        if self.held is not None:
            self._place_object()
        self.t = 0.0
        self.saturations = 0
        # Per arm joint (the order of joint_names), the ticks it spent at its torque limit.
        self.saturation_counts = np.zeros(len(self._arm_joints), np.int64)
        self.fault = None
        self.lateral_slip[:] = 0.0
        self._q = q
        self._v = np.zeros(self.system.nv)
        self.internal_wrench = np.zeros(6) if self.held is not None else None
        self._measure()

    @property
    def joint_names(self) -> list[str]:
        """The arm joints as the system names them (``saturation_counts`` follows this)."""
        names = self.system.velocity_names
        return [names[iv] for _, _, iv, *_ in self._arm_joints]

    def _act_adr(self, actuators: np.ndarray) -> np.ndarray:
        return self.model.actuator_actadr[actuators]

    def _site_pose(self, c: str) -> pin.SE3:
        d = self.data
        _, body, placement = next(s for s in self._ee_sites if s[0] == c)
        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        T_wb = pin.SE3(d.xmat[b].reshape(3, 3).copy(), d.xpos[b].copy())
        return T_wb * placement, b, T_wb

    def _place_object(self) -> None:
        """The box between the two hands, A's orientation; each weld's relative pose is the
        hand's pose in the box frame now, so the welds start unstrained."""
        m, d = self.model, self.data
        T_a, _, _ = self._site_pose("A")
        T_b, _, _ = self._site_pose("B")
        T_box = pin.SE3(T_a.rotation, 0.5 * (T_a.translation + T_b.translation))
        d.qpos[self._box_qadr : self._box_qadr + 3] = T_box.translation
        d.qpos[self._box_qadr + 3 : self._box_qadr + 7] = quat(T_box.rotation)
        for c, eq in zip("AB", self._welds, strict=True):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self._holders[c])
            T_wb = pin.SE3(d.xmat[b].reshape(3, 3).copy(), d.xpos[b].copy())
            T_rel = T_box.actInv(T_wb)
            # eq_data of a weld: anchor (3), the pose of body2 (the hand) in body1 (the box)
            # (pos 3, quat 4), torque scale. Checked: the welds' residuals are 0 after this.
            m.eq_data[eq, 0:3] = 0.0
            m.eq_data[eq, 3:6] = T_rel.translation
            m.eq_data[eq, 6:10] = quat(T_rel.rotation)
            m.eq_data[eq, 10] = 1.0
        mujoco.mj_forward(m, d)

    def _measure(self) -> None:
        """q, v (the system's layout) from MuJoCo's state; the lateral slip of diff drives."""
        d = self.data
        q, v = self._q, self._v
        q[self._arm_q] = d.qpos[self._arm_qadr]
        v[self._arm_v] = d.qvel[self._arm_dadr]
        for i, ((_, base, qs, vs), idx) in enumerate(zip(self._bases, self._base_idx, strict=True)):
            if idx is None:
                continue
            q[qs] = d.qpos[idx[0]]
            xd, yd, wd = d.qvel[idx[1]]
            c, s = math.cos(q[qs][2]), math.sin(q[qs][2])
            fwd, lat = c * xd + s * yd, -s * xd + c * yd
            if base.kind == "diff_drive":
                v[vs] = (fwd, wd)
                self.lateral_slip[i] = lat
            else:
                v[vs] = (fwd, lat, wd)

    # -- the loop --------------------------------------------------------------------------
    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self._q.copy(), self._v.copy(), self.t

    def send(self, v: np.ndarray) -> None:
        v = self.system.check_v(v, "v")
        self.v_cmd = v.copy()
        d = self.data
        d.ctrl[self._pos_act] = v[self._arm_v]
        d.ctrl[self._vel_act] = v[self._arm_v]

    def advance(self, dt: float) -> None:
        if abs(dt - self.dt) > 1e-12:
            raise DualArmError(
                f"argument 'dt': this MuJoCo plant was built for dt = {self.dt}, got {dt}"
            )
        m, d = self.model, self.data
        self._command_bases()
        # Fingers at rest on their command cost nothing here (the servo targets stand).
        if any(mo is not None and mo.target != mo.value for mo in self.gripper.motions):
            self.gripper.step(dt)
            self._command_fingers()
        saturated = np.zeros(self._limited.size, bool)
        for _ in range(self.substeps):
            mujoco.mj_step(m, d)
            if self._limited.size:
                saturated |= np.abs(d.qfrc_actuator[self._sat_dofs]) >= self._effort
        self.saturations += int(saturated.sum())
        self.saturation_counts[self._limited] += saturated
        self.t += dt
        bad = sum(d.warning[int(w)].number for w in _INSTABILITY)
        if bad or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            self.fault = f"MuJoCo: the simulation diverged at t = {self.t:.3f} s"
            # Back to the last good configuration at rest, so read() stays finite.
            mujoco.mj_resetData(m, d)
            self._set_qpos(self._q)
            self._command_fingers()
            d.act[self._act_adr(self._pos_act)] = self._q[self._arm_q]
            mujoco.mj_forward(m, d)
            self._v[:] = 0.0
            return
        self._measure()
        if self.held is not None:
            self._object_wrench()

    def _command_bases(self) -> None:
        """Each base's velocity servo: the command plus the integrated-pose error in the base
        frame (a diff drive corrects along its forward axis and in yaw only)."""
        d, dt = self.data, self.dt
        for i, ((_, base, qs, vs), idx) in enumerate(zip(self._bases, self._base_idx, strict=True)):
            if idx is None:
                continue
            vb = self.v_cmd[vs]
            cmd = self._base_cmd[i]
            x, y, yaw = self._q[qs]
            ex, ey = cmd[0] - x, cmd[1] - y
            c, s = math.cos(yaw), math.sin(yaw)
            e_fwd, e_lat = c * ex + s * ey, -s * ex + c * ey
            e_yaw = math.remainder(cmd[2] - yaw, 2 * math.pi)
            k = self._base_gain[i]
            if base.kind == "diff_drive":
                u = (vb[0] + k * e_fwd, 0.0, vb[1] + k * e_yaw)
            else:
                u = (vb[0] + k * e_fwd, vb[1] + k * e_lat, vb[2] + k * e_yaw)
            d.ctrl[idx[2]] = u
            self._base_cmd[i] = base.integrate(cmd, vb, dt)

    def _object_wrench(self) -> None:
        """``w_int = (w_A - w_B) / 2`` from the two welds' constraint forces on the box."""
        m, d = self.model, self.data
        # MuJoCo puts equality rows first, in equality order: the two welds' 6 rows each (the
        # only equalities of this model; the tests check the layout).
        J = d.efc_J[: 12 * m.nv].reshape(12, m.nv)[:, self._box_dadr : self._box_dadr + 6]
        f = d.efc_force[:12]
        R = d.xmat[self._box_body].reshape(3, 3)
        w = []
        for r in (slice(0, 6), slice(6, 12)):
            g = J[r].T @ f[r]  # on the free joint: force (world axes), torque (box axes)
            w.append(np.r_[R.T @ g[:3], g[3:]])
        self.internal_wrench = 0.5 * (w[0] - w[1])
        self.object_wrenches = w

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.h

    def describe(self) -> str:
        hz = 1.0 / self.h
        text = f"mujoco {hz:.0f} Hz ({self.substeps} substeps), servos {self.servo_hz:g} Hz"
        if self.held is not None:
            text += f", box {self.held['mass']:g} kg held"
        return text
