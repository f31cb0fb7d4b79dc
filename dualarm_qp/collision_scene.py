"""The two-robot collision scene: one Pinocchio model and one coal geometry model that place every
collision geometry of both robots in the world ([`dualarm_qp.collision`][dualarm_qp.collision]
builds its pairs, distances and rows on it).

Per robot ([`robot_scene`][dualarm_qp.collision_scene.robot_scene]): a planar base joint (or, for a
fixed base, a fixed frame at its placement), the base's box from the preset's ``base_urdf``, then
the arm's own model appended at the mount, every joint and frame prefixed ``A.``/``B.``. Each
geometry carries a [`GeomInfo`][dualarm_qp.collision_scene.GeomInfo] (its robot, the arm joint that
moves it, base or not), and a base's upright box gets its four vertical edges as extra segment
geometries ([`box_edges`][dualarm_qp.collision_scene.box_edges] says why).
[`shape_of`][dualarm_qp.collision_scene.shape_of] gives each geometry's kind, size and bounding
sphere for the broad phase and for viewers.

Frames: world {0}; a placement is a 4x4 or ``pin.SE3`` pose in the world unless its name says
otherwise (``placement`` of a [`GeomInfo`][dualarm_qp.collision_scene.GeomInfo]'s object is in its
parent frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import ConfigError
from dualarm_qp.geometry import collision_geometry, merge_bodies
from dualarm_qp.urdf import Urdf


def shape_of(geom) -> tuple[str, tuple[float, ...], float, np.ndarray]:
    """(kind, size, bounding radius, bounding centre in the geometry frame)."""
    import coal

    zero = np.zeros(3)
    if isinstance(geom, coal.Cylinder):
        r, h = geom.radius, geom.halfLength
        return "cylinder", (r, 2 * h), math.hypot(r, h), zero
    if isinstance(geom, coal.Capsule):
        r, h = geom.radius, geom.halfLength
        return "capsule", (r, 2 * h), r + h, zero
    if isinstance(geom, coal.Box):
        half = np.asarray(geom.halfSide, float)
        return "box", tuple(2 * half), float(np.linalg.norm(half)), zero
    if isinstance(geom, coal.Sphere):
        return "sphere", (geom.radius,), geom.radius, zero
    geom.computeLocalAABB()
    kind = "mesh" if "BVH" in type(geom).__name__ or "Convex" in type(geom).__name__ else "other"
    return kind, (), float(geom.aabb_radius), np.array(geom.aabb_center, float)


def _load_geometry(model: pin.Model, urdf) -> pin.GeometryModel:
    """The URDF's collision geometry on ``model``, meshes as hulls
    ([`dualarm_qp.geometry`][dualarm_qp.geometry]); a problem is a ConfigError naming the URDF and
    the key ``collision``."""
    try:
        return collision_geometry(model, urdf if isinstance(urdf, Urdf) else Urdf(urdf))[0]
    except ConfigError as exc:
        raise ConfigError(exc.file, "collision", f"cannot load collision geometry: {exc}") from None


@dataclass
class GeomInfo:
    """What the collision model knows of one scene geometry: its link-level name, its robot,
    the joint of that robot's own arm model that carries it, and whether it is base geometry."""

    name: str  # link-level name
    robot: int  # 0 = A, 1 = B
    joint: int  # joint of the robot's own arm model; 0 = rigid with the base
    on_base: bool  # a base geometry (from base_urdf)
    edge: bool = False  # a vertical edge of a base's box (see box_edges)
    edged: bool = False  # a base's box with edge geometries of its own


def box_edges(geom, placement: pin.SE3) -> list[tuple[pin.SE3, object]]:
    """The four vertical edges of a base's box as segments (coal capsules of radius 0), or
    none if the geometry is not a box standing upright in its base frame.

    Why: two bases' boxes facing each other flat are at their closest along a whole face, and
    coal's one witness point on it is a corner one tick and the other corner the next. One
    damper row linearised there sees a base's yaw as free (it swings the witness corner away)
    while it swings the other corner in: the QP took that yaw, the witness switched, the QP
    yawed back, and the pair closed 2 cm a second through a row that was met every tick. The
    distance between two disjoint convex footprints is always reached at a corner of one of
    them, so one row per edge of each box against the other box bounds every corner's
    approach, each a smooth distance; their minimum is the boxes' distance.
    """
    import coal

    if not isinstance(geom, coal.Box):
        return []
    if abs(placement.rotation[2, 2]) < 1.0 - 1e-9:
        return []
    hx, hy, hz = (float(h) for h in geom.halfSide)
    return [
        (placement * pin.SE3(np.eye(3), np.array([sx * hx, sy * hy, 0.0])), coal.Capsule(0.0, hz))
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]


def _planar_pose(x: float, y: float, yaw: float) -> pin.SE3:
    return pin.SE3(pin.utils.rotate("z", yaw), np.array([x, y, 0.0]))


def robot_scene(
    robot,
    prefix: str,
    info: dict[str, GeomInfo],
    index: int,
    merge: bool,
    base_geometry: bool = True,
):
    """(model, geometry) of one robot: planar base joint (or fixed frame), arm at the mount.
    ``base_geometry``: False for robot B's chain of a one-robot system (the base is A's)."""
    base = pin.Model()
    if robot.base.nq:
        jb = base.addJoint(0, pin.JointModelPlanar(), pin.SE3.Identity(), f"{prefix}.base")
        place = pin.SE3.Identity()
    else:
        jb, place = 0, _planar_pose(*robot.base.placement)
    fid = base.addFrame(pin.Frame(f"{prefix}.base_frame", jb, 0, place, pin.FrameType.OP_FRAME))
    base_geom = pin.GeometryModel()
    if robot.base_urdf is not None and base_geometry:
        bmodel = pin.buildModelFromUrdf(str(robot.base_urdf))
        for g in _load_geometry(bmodel, robot.base_urdf).geometryObjects:
            name = f"{prefix}.base/{g.name}"
            info[name] = GeomInfo(f"{prefix}.base", index, 0, True)
            base_geom.addGeometryObject(
                pin.GeometryObject(name, jb, fid, place * g.placement, g.geometry)
            )
            for e, (pose, seg) in enumerate(box_edges(g.geometry, g.placement)):
                info[name].edged = True
                ename = f"{name}#edge{e}"
                info[ename] = GeomInfo(f"{prefix}.base", index, 0, True, edge=True)
                base_geom.addGeometryObject(pin.GeometryObject(ename, jb, fid, place * pose, seg))
    arm = pin.Model(robot.model)
    for i in range(1, arm.njoints):
        arm.names[i] = f"{prefix}.{arm.names[i]}"
    seen = set()
    for i, f in enumerate(arm.frames):
        if f.name != "universe":
            # appendModel looks frames up by name: a joint and a link of the same name would
            # be two frames matching one name. The link (BODY) frame keeps it.
            tag = "" if f.type == pin.BODY or f.name not in _dup_names(robot.model) else "#joint"
            f.name = f"{prefix}.{f.name}{tag}"
            if f.name in seen:
                f.name = f"{f.name}#{i}"
            seen.add(f.name)
            arm.frames[i] = f
    arm_geom = pin.GeometryModel()
    for g in _robot_geometry(robot, merge).geometryObjects:
        name = f"{prefix}.{g.name}"
        link = robot.model.frames[g.parentFrame].name
        info[name] = GeomInfo(f"{prefix}.{link}", index, int(g.parentJoint), False)
        arm_geom.addGeometryObject(
            pin.GeometryObject(name, g.parentJoint, g.parentFrame, g.placement, g.geometry)
        )
    return pin.appendModel(base, arm, base_geom, arm_geom, fid, robot.mount)


def _dup_names(model: pin.Model) -> set[str]:
    names = [f.name for f in model.frames]
    return {n for n in names if names.count(n) > 1}


def _robot_geometry(robot, merge: bool) -> pin.GeometryModel:
    try:
        gm = robot.collision_geometry()[0]
    except ConfigError as exc:
        raise ConfigError(exc.file, "collision", f"cannot load collision geometry: {exc}") from None
    return merge_bodies(gm, robot.model) if merge else gm
