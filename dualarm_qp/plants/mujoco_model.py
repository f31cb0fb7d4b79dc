"""The MuJoCo model of a [`DualArmSystem`][dualarm_qp.system.DualArmSystem]: bodies, joints, the
held box and its grasp, built into a ``mujoco.MjSpec`` (what
[`MujocoPlant`][dualarm_qp.plants.mujoco.MujocoPlant] compiles and steps).

The model is the URDF's, read through the controller's Pinocchio models (the plant module's
docstring says why, and where each number comes from): each robot's base as a body on slide
x, slide y and hinge yaw joints (a fixed base: a body at its placement), the arm root {1} at
the mount, then one body per joint of the arm's (reduced, re-rooted) model with its inertia,
limits and gravity compensation. Frames: MuJoCo's world is the system's world {0}; body
poses are in the parent body's frame; quaternions are MuJoCo's (w, x, y, z).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import DualArmError

try:
    import mujoco
except ImportError:  # pragma: no cover - the sim extra is optional
    mujoco = None


def tree_model(chains, fingers=()) -> pin.Model:
    """One Pinocchio model for the chains on one tree: a robot's arm model itself, or (for one
    robot with two arms, or an arm with finger joints ``fingers``) the URDF with every joint
    locked that neither a chain nor a finger moves, re-rooted like the chains (so a trunk is one
    set of bodies, each inertia counted once, and a finger's mass is its own body's, not folded
    into the wrist)."""
    r0 = chains[0]
    if len(chains) == 1 and not fingers:
        return r0.model
    from dualarm_qp.robot import _reduced, _reroot

    keep = set().union(*(c.joint_names for c in chains)) | set(fingers)
    full = pin.buildModelFromXML(r0.source.kinematic_text())
    values = {}
    for c in chains:
        values.update(c.locked)
    q_ref = pin.neutral(full)
    to_lock = []
    for j in range(1, full.njoints):
        if full.names[j] in keep:
            continue
        to_lock.append(j)
        if full.nqs[j] == 1:
            q_ref[full.idx_qs[j]] = values.get(full.names[j], 0.0)
    model = _reduced(full, to_lock, q_ref) if to_lock else pin.Model(full)
    if r0.root_link != r0.source.root:
        _reroot(model, r0.T_root.inverse())
    return model


# The finger pads' contact (docs/plants.md says why these numbers): rubber on a printed or
# wooden part (sliding friction 1.0), torsional friction so that a cube held between two pads
# does not spin about the grasp axis (condim 4), rolling friction off; a contact time constant
# of 2 ms (four physics steps at 2 kHz, twice MuJoCo's stability floor of 2 h) with a hard
# impedance, so that a 0.1 kg cube squeezed with tens of N sinks into the pad by well under a
# millimetre.
PAD_FRICTION = (1.0, 0.005, 0.0)
PAD_CONDIM = 4
PAD_SOLREF = (0.002, 1.0)
PAD_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
# contype / conaffinity bits: fingers touch objects only (not each other, not the table);
# objects, the table and the ground touch each other and the fingers.
FINGER_BITS = (2, 0)
WORLD_BITS = (1, 3)


def link_boxes(urdf, link: str) -> list[tuple[pin.SE3, np.ndarray]]:
    """The box primitives of ``link`` in its URDF (its collision boxes, else its visual ones),
    as (placement in the link frame, full size): a finger's pads."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf.kinematic_text())
    node = next((e for e in root.findall("link") if e.get("name") == link), None)
    if node is None:
        return []
    out = []
    for tag in ("collision", "visual"):
        for el in node.findall(tag):
            box = el.find("geometry/box")
            if box is None:
                continue
            size = np.array([float(x) for x in box.get("size", "0 0 0").split()])
            origin = el.find("origin")
            xyz = (
                np.zeros(3)
                if origin is None
                else np.array([float(x) for x in origin.get("xyz", "0 0 0").split()])
            )
            rpy = (
                np.zeros(3)
                if origin is None
                else np.array([float(x) for x in origin.get("rpy", "0 0 0").split()])
            )
            out.append((pin.SE3(pin.rpy.rpyToMatrix(*rpy), xyz), size))
        if out:
            break
    return out


def add_pads(spec, body_name: str, boxes) -> None:
    """The finger's pads: its boxes as contact geoms on its MuJoCo body."""
    body = spec.body(body_name)
    for k, (M, size) in enumerate(boxes):
        g = body.add_geom(name=f"{body_name}/pad{k}", type=mujoco.mjtGeom.mjGEOM_BOX)
        g.size = 0.5 * size
        g.pos = M.translation
        g.quat = quat(M.rotation)
        g.friction = list(PAD_FRICTION)
        g.condim = PAD_CONDIM
        g.solref = list(PAD_SOLREF)
        g.solimp = list(PAD_SOLIMP)
        g.contype, g.conaffinity = FINGER_BITS


def add_table(spec, table: dict) -> None:
    """A static box whose top face is centred at ``table["position"]`` (world)."""
    sx, sy, sz = table["size"]
    x, y, z = table["position"]
    g = spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX)
    g.size = [sx / 2, sy / 2, sz / 2]
    g.pos = [x, y, z - sz / 2]
    g.friction = [table["friction"], 0.005, 0.0]
    g.contype, g.conaffinity = WORLD_BITS
    g.rgba = [0.55, 0.4, 0.3, 1.0]


def add_box(spec, box: dict) -> None:
    """A free box (``box/<name>``, its free joint of the same name), placed by the plant's reset."""
    sx, sy, sz = box["size"]
    m = box["mass"]
    body = spec.worldbody.add_body(name=f"box/{box['name']}")
    body.add_freejoint(name=f"box/{box['name']}")
    body.mass = m
    body.inertia = [m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12]
    body.explicitinertial = True
    g = body.add_geom(name=f"box/{box['name']}", type=mujoco.mjtGeom.mjGEOM_BOX)
    g.size = [sx / 2, sy / 2, sz / 2]
    g.friction = [box["friction"], 0.005, 0.0]
    g.condim = PAD_CONDIM
    g.solref = list(PAD_SOLREF)
    g.solimp = list(PAD_SOLIMP)
    g.contype, g.conaffinity = WORLD_BITS
    g.rgba = [0.2, 0.5, 0.9, 1.0]


def quat(R: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) of a rotation matrix."""
    q = pin.Quaternion(R)
    return np.array([q.w, q.x, q.y, q.z])


def yaw_quat(yaw: float) -> np.ndarray:
    """MuJoCo's (w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def add_base(spec, prefix: str, base, mount: pin.SE3, base_mass: float):
    """A base body under the world: a mobile one on slide x, slide y and hinge yaw joints
    (its qpos is the system's ``(x, y, yaw)``) with a site for its servos, a fixed one at its
    placement; returns the body of the arm root {1} on it, at ``mount``."""
    x, y, yaw = base.placement
    body = spec.worldbody.add_body(name=f"{prefix}/base")
    if base.nq:
        body.mass = base_mass
        izz = base_mass * (0.6**2 + 0.6**2) / 12.0
        body.inertia = [izz / 2, izz / 2, izz]
        for axis, kind, name in (
            ([1, 0, 0], mujoco.mjtJoint.mjJNT_SLIDE, "x"),
            ([0, 1, 0], mujoco.mjtJoint.mjJNT_SLIDE, "y"),
            ([0, 0, 1], mujoco.mjtJoint.mjJNT_HINGE, "yaw"),
        ):
            body.add_joint(name=f"{prefix}/base_{name}", type=kind, axis=axis)
        body.add_site(name=f"{prefix}/base_site")
    else:
        body.pos = [x, y, 0.0]
        body.quat = yaw_quat(yaw)
        body.mass = base_mass
        body.inertia = [1.0, 1.0, 1.0]
    root = body.add_body(name=f"{prefix}/mount")
    root.pos = mount.translation
    root.quat = quat(mount.rotation)
    root.mass = 1e-4
    root.inertia = [1e-8, 1e-8, 1e-8]
    return root


def add_tree(
    spec, root, prefix: str, model: pin.Model, effort_scale: float, armature: float
) -> dict[int, str]:
    """The model's joints as bodies under ``root`` ({1}); returns joint id -> body name."""
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    bodies = {0: root.name}
    handles = {0: root}
    for j in range(1, model.njoints):
        if model.nqs[j] != 1 or model.nvs[j] != 1:
            raise DualArmError(
                f"MuJoCo plant: joint '{model.names[j]}' is {model.joints[j].shortname()}; "
                "only 1-DoF revolute and prismatic joints are supported"
            )
        M = model.jointPlacements[j]
        body = handles[model.parents[j]].add_body(name=f"{prefix}/{model.names[j]}")
        body.pos = M.translation
        body.quat = quat(M.rotation)
        inertia = model.inertias[j]
        body.mass = max(inertia.mass, 1e-4)
        body.ipos = inertia.lever
        I = inertia.inertia
        body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        body.explicitinertial = True
        body.gravcomp = 1.0
        S = np.asarray(data.joints[j].S).reshape(6)  # motion subspace, joint frame [v; w]
        revolute = np.linalg.norm(S[3:]) > 0.5
        axis = S[3:] if revolute else S[:3]
        kind = mujoco.mjtJoint.mjJNT_HINGE if revolute else mujoco.mjtJoint.mjJNT_SLIDE
        iq = model.idx_qs[j]
        lo, hi = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
        joint = body.add_joint(name=f"{prefix}/{model.names[j]}", type=kind, axis=axis)
        if np.isfinite(lo) and np.isfinite(hi):
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.range = [lo, hi]
        else:
            joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        effort = model.effortLimit[model.idx_vs[j]] * effort_scale
        if 0.0 < effort < np.inf:
            joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.actfrcrange = [-effort, effort]
        joint.actgravcomp = True
        joint.armature = armature
        bodies[j] = body.name
        handles[j] = body
    return bodies


def arm_joints(system, effort_scale: float) -> list[tuple[str, int, int, float, float]]:
    """Every arm joint once (a shared trunk joint once): (MuJoCo joint name, q index, v index,
    velocity limit, effort limit scaled by ``effort_scale``), in the chains' order."""
    out = []
    ra, rb = system.robot_a, system.robot_b
    seen = set()
    for c, chain, qi, vi in (
        ("A", ra, system.q_index_a, system.v_index_a),
        ("B", rb, system.q_index_b, system.v_index_b),
    ):
        prefix = "R" if system.one_robot else c
        nb, nvb = chain.base.nq, chain.base.nv
        for k, name in enumerate(chain.joint_names):
            iq, iv = int(qi[nb + k]), int(vi[nvb + k])
            if iq in seen:
                continue  # a shared trunk joint: once
            seen.add(iq)
            jid = chain.model.getJointId(name)
            out.append(
                (
                    f"{prefix}/{name}",
                    iq,
                    iv,
                    float(chain.model.velocityLimit[chain.model.idx_vs[jid]]),
                    float(chain.model.effortLimit[chain.model.idx_vs[jid]]) * effort_scale,
                )
            )
    return out


def add_object(spec, held: dict, ee_sites: list, weld_timeconst: float) -> dict[str, str]:
    """The box, and what holds it: each hand's pad (a small body on three translational
    springs and a rotational one, at the hand's end point) welded to the box; or, for a
    rigid grasp, welds straight to the hands. ``ee_sites``: (hand, body, placement of its end
    point in the body); returns each hand's holding body (the pad, or the hand's body)."""
    m = held["mass"]
    sx, sy, sz = held["size"]
    box = spec.worldbody.add_body(name="object")
    box.add_freejoint(name="object")
    box.mass = m
    box.inertia = [
        m * (sy**2 + sz**2) / 12,
        m * (sx**2 + sz**2) / 12,
        m * (sx**2 + sy**2) / 12,
    ]
    box.explicitinertial = True
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 2])
    k_lin, k_rot = held["grasp_stiffness"]
    # Critical damping of the box on the two pads' springs (each carries half the box).
    b_lin = 2.0 * math.sqrt(k_lin * m / 2.0)
    b_rot = 2.0 * math.sqrt(k_rot * min(box.inertia) / 2.0)
    holders = {}
    for c, body, placement in ee_sites:
        holder = body
        if held["grasp"] == "compliant":
            pad = spec.body(body).add_body(name=f"pad_{c}")
            pad.pos = placement.translation
            pad.quat = quat(placement.rotation)
            # Gripper-sized: light enough not to matter, heavy enough that its springs stay
            # well below the physics rate (sqrt(k/m) h < 0.2 at 2 kHz).
            pad.mass = 0.2
            pad.inertia = [2e-3, 2e-3, 2e-3]
            pad.gravcomp = 1.0
            for axis, name in (([1, 0, 0], "x"), ([0, 1, 0], "y"), ([0, 0, 1], "z")):
                pad.add_joint(
                    name=f"pad_{c}_{name}",
                    type=mujoco.mjtJoint.mjJNT_SLIDE,
                    axis=axis,
                    stiffness=k_lin,
                    damping=b_lin,
                )
            pad.add_joint(
                name=f"pad_{c}_rot",
                type=mujoco.mjtJoint.mjJNT_BALL,
                stiffness=k_rot,
                damping=b_rot,
            )
            holder = pad.name
        holders[c] = holder
        eq = spec.add_equality(name=f"hold_{c}")
        eq.type = mujoco.mjtEq.mjEQ_WELD
        eq.objtype = mujoco.mjtObj.mjOBJ_BODY
        eq.name1 = "object"
        eq.name2 = holder
        eq.solref = [weld_timeconst, 1.0]
    return holders
