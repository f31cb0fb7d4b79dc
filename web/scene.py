"""The 3D scene: ground grid, both robots from their URDFs, end-effector frames, base trails
and the teleoperation gizmos.

Scene tree (viser names; poses are parent-from-child, metres and ``wxyz`` quaternions):

- ``/robot_a`` (``/robot_b``): the base frame on the ground, moved to the base's ``(x, y, yaw)``;
  under it ``base`` (the base URDF) and ``mount`` (the arm root {1} / {4}, at the preset's
  mount pose) holding the arm URDF.
- ``/ee_a``: A's end-effector {2}; ``/ee_b``: B's tool {3}, both in the world.
- ``/ee_a/relative_target``: the gizmo of ``2T3*``, parented under {2}, so its local pose *is*
  the relative target and it rides along when A moves.
- ``/reference_target``: the gizmo of ``0T2*`` (A's end-effector in the world, the secondary).
- ``/base_target_a`` (``_b``): planar gizmos (x, y, yaw) for commanding the bases.
- ``/trail_a`` (``_b``): the fading path of each base.

The robots get one colour each (teal A, orange B), so they are told apart at a glance (and a
test can find both by pixel colour).
"""

from __future__ import annotations

import itertools
import math
import threading
from functools import partial
from pathlib import Path

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from dualarm_qp.web.shared_state import BASE_KINDS, Mirror

ARM_COLORS = ((0.10, 0.62, 0.70), (0.95, 0.50, 0.10))  # A teal, B orange
BASE_COLORS = ((0.06, 0.36, 0.42), (0.60, 0.30, 0.05))
TRAIL_COLORS = ((60, 70, 200), (200, 50, 130))  # distinct from the robots' own hues
BACKGROUND = np.array([245, 245, 245], dtype=float)
TRAIL_POINTS = 240  # samples kept per trail
TRAIL_SPACING = 0.01  # m between samples
RELATIVE_GIZMO_SCALE = 0.22  # m, the arrows' length for a UR5-sized arm (see gizmo_scale)
REFERENCE_GIZMO_SCALE = 0.16
UR5_CHAIN_LENGTH = 1.1925  # m, chain_length() of the bundled UR5: the scales above were set there
BASE_GIZMO_SCALE = 0.45


def load_urdf(path, source=None, links=None) -> yourdfpy.URDF:
    """A URDF with its visual scene, as ViserUrdf would load it; kept here so the scene can ask it
    for its bounds (the camera framing). ``source`` (a
    [`dualarm_qp.urdf.Urdf`][dualarm_qp.urdf.Urdf]) resolves ``package://`` meshes as the
    controller's models do; ``links``, if given, are the only links drawn (one robot with two arms:
    each arm in its own colour)."""
    path = Path(path)
    handler = (
        source.filename_handler
        if source is not None
        else partial(yourdfpy.filename_handler_magic, dir=path.parent)
    )
    if links is None:
        return yourdfpy.URDF.load(
            path, build_scene_graph=True, load_meshes=True, filename_handler=handler
        )
    bare = yourdfpy.URDF.load(path, build_scene_graph=False, load_meshes=False)
    for link in bare.robot.links:
        if link.name not in links:
            link.visuals = []
    return yourdfpy.URDF(
        robot=bare.robot, build_scene_graph=True, load_meshes=True, filename_handler=handler
    )


def box_corners(bounds: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box ``[[min xyz], [max xyz]]``."""
    lo, hi = np.asarray(bounds, dtype=float)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # fmt: skip


def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def wxyz_yaw(wxyz) -> float:
    w, x, y, z = (float(c) for c in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def se3_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    import pinocchio as pin

    q = pin.Quaternion(R)
    return (q.w, q.x, q.y, q.z)


class Trail:
    """A fading polyline of the last ``TRAIL_POINTS`` base positions, newest brightest."""

    def __init__(self, server: viser.ViserServer, name: str, color, start_xy):
        self.pts = np.tile(np.array([start_xy[0], start_xy[1], 0.005]), (TRAIL_POINTS, 1))
        fade = np.linspace(0.0, 1.0, TRAIL_POINTS - 1)[:, None]  # oldest 0 .. newest 1
        c = BACKGROUND + (np.array(color, dtype=float) - BACKGROUND) * fade
        self.colors = np.repeat(c[:, None, :], 2, axis=1).astype(np.uint8)
        self.handle = server.scene.add_line_segments(
            name, self._segments(), self.colors, thickness=0.012
        )

    def _segments(self) -> np.ndarray:
        return np.stack([self.pts[:-1], self.pts[1:]], axis=1).astype(np.float32)

    def push(self, xy) -> bool:
        """Add the base position if it moved; True if the trail changed."""
        if math.hypot(xy[0] - self.pts[-1, 0], xy[1] - self.pts[-1, 1]) < TRAIL_SPACING:
            return False
        self.pts[:-1] = self.pts[1:]
        self.pts[-1, :2] = xy
        self.handle.points = self._segments()
        return True

    def reset(self, xy) -> None:
        self.pts[:, 0], self.pts[:, 1] = xy[0], xy[1]
        self.handle.points = self._segments()


class RobotView:
    """One robot: base frame, base URDF, mount frame, arm URDF; updated from q.

    ``joint_names``: the joints it takes from q, in q's order (default: ``robot``'s chain);
    ``links``: the links it draws (default: all); ``base_frame``: whether it draws the base's
    URDF. With one robot and two arms, two views share the base pose and take all the joints,
    each drawing its own links in its own colour."""

    def __init__(
        self, server: viser.ViserServer, tag: str, robot, index: int, joint_names=None,
        links=None, base_frame: bool = True,
    ):  # fmt: skip
        self.tag = tag
        self.index = index
        self.robot = robot
        root = f"/robot_{tag}"
        x, y, yaw = robot.base.placement
        self.frame = server.scene.add_frame(
            root, show_axes=False, position=(x, y, 0.0), wxyz=yaw_wxyz(yaw)
        )
        self.pose = (float(x), float(y), float(yaw))
        self.base_urdf = None
        self.base_model = None
        if robot.base_urdf is not None and base_frame:  # a shared base: drawn by A's view
            server.scene.add_frame(f"{root}/base", show_axes=False)
            self.base_model = load_urdf(robot.base_urdf)
            self.base_urdf = ViserUrdf(
                server,
                self.base_model,
                root_node_name=f"{root}/base",
                mesh_color_override=BASE_COLORS[index],
            )
        # The URDF's root sits at the mount composed with the root link's pose inverted: with
        # a root_link inside the URDF, {1} is that link, and the links above it are drawn too.
        m = robot.mount * robot.T_root.inverse()
        server.scene.add_frame(
            f"{root}/mount",
            show_axes=False,
            position=tuple(m.translation),
            wxyz=se3_wxyz(m.rotation),
        )
        self.arm_model = load_urdf(robot.urdf, robot.source, links)
        self.arm = ViserUrdf(
            server,
            self.arm_model,
            root_node_name=f"{root}/mount",
            mesh_color_override=ARM_COLORS[index],
        )
        # The URDF's actuated joints, in the order update_cfg wants: the controlled ones from
        # q (Pinocchio's order), every other one (fingers, head, wheels) at its locked value.
        names = list(self.arm.get_actuated_joint_names())
        joints = list(joint_names) if joint_names is not None else list(robot.joint_names)
        self.cfg = np.array([robot.locked.get(n, 0.0) for n in names], dtype=float)
        self.slots = np.array([i for i, n in enumerate(names) if n in joints], int)
        self.order = np.array([joints.index(names[i]) for i in self.slots], int)
        self.n_arm = len(joints)
        # The gripper's finger joints (mimics too) among them, moved by the published value.
        self.gripper = getattr(robot, "gripper", None)
        finger_names = self.gripper.all_joints if self.gripper is not None else ()
        self.finger_slots = {n: names.index(n) for n in finger_names if n in names}
        self._last_gripper = math.nan
        self._last_q = None
        self._last_pose = None
        # Until the first state arrives (and for the camera framing before it), the start pose
        # rather than every joint at zero.
        start = robot.q_arm_neutral if joint_names is None else np.zeros(len(joints))
        self._set_cfg(np.asarray(start, dtype=float))

    def _set_cfg(self, q_arm: np.ndarray) -> None:
        self.cfg[self.slots] = q_arm[self.order]
        self.arm.update_cfg(self.cfg)

    def finger_is_prismatic(self, joint: str) -> bool:
        """Whether finger ``joint`` slides (its value in m) rather than turns (rad)."""
        j = self.arm_model.joint_map.get(joint)
        return j is not None and j.type == "prismatic"

    def _set_fingers(self, value: float) -> bool:
        """Put the finger joints at gripper value ``value``; False when there is nothing to
        move (no gripper, not a finite value in [0, 1], or within 1e-4 of the last one)."""
        if not self.finger_slots or not 0.0 <= value <= 1.0:  # (NaN fails it too)
            return False
        if abs(value - self._last_gripper) <= 1e-4:
            return False
        for name, x in self.gripper.joint_values(value).items():
            slot = self.finger_slots.get(name)
            if slot is not None:
                self.cfg[slot] = x
        self._last_gripper = value
        return True

    def update(self, pose_xy_yaw, q_arm: np.ndarray, gripper: float = math.nan) -> None:
        x, y, yaw = (float(c) for c in pose_xy_yaw)
        self.pose = (x, y, yaw)
        pose = (round(x, 5), round(y, 5), round(yaw, 5))
        if pose != self._last_pose:
            self.frame.position = (x, y, 0.0)
            self.frame.wxyz = yaw_wxyz(yaw)
            self._last_pose = pose
        # update_cfg costs ~2 ms: only when the joints or the fingers moved.
        fingers = self._set_fingers(float(gripper))
        if fingers or self._last_q is None or np.max(np.abs(q_arm - self._last_q)) > 1e-5:
            self._set_cfg(q_arm)
            self._last_q = q_arm.copy()

    def world_points(self) -> np.ndarray:
        """Corners of the base's and the arm's bounding boxes (at the joints drawn now), and
        the reach of the base's gizmo, in the world (N, 3)."""
        x, y, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = np.array([x, y, 0.0])
        m = self.robot.mount * self.robot.T_root.inverse()  # the URDF root, as drawn
        arm = box_corners(self.arm_model.scene.bounds) @ m.rotation.T + m.translation
        pts = [arm]
        if self.base_model is not None:
            pts.append(box_corners(self.base_model.scene.bounds))
        if self.robot.base.nq:
            g = BASE_GIZMO_SCALE
            pts.append(np.array([[g, 0, 0], [-g, 0, 0], [0, g, 0], [0, -g, 0]]))
        return np.concatenate(pts) @ R.T + p


def chain_length(robot) -> float:
    """Sum of the distances between consecutive joint origins from the arm root to the
    end-effector (m): an upper bound of the arm's reach, the same at every configuration
    (each pair sits on one rigid link)."""
    import pinocchio as pin

    model = robot.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    pts = [data.oMi[i].translation for i in range(1, model.njoints)]
    pts.append(data.oMf[robot.ee_id].translation)
    return float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(pts)))


def gizmo_scale(system, base: float = RELATIVE_GIZMO_SCALE) -> float:
    """A gizmo's arrow length for ``system``'s arms: ``base`` for a UR5, in proportion for
    others (two SO-101s were dwarfed by UR5-sized gizmos), within [0.25, 2] x ``base``."""
    reach = max(chain_length(system.robot_a), chain_length(system.robot_b))
    return base * float(np.clip(reach / UR5_CHAIN_LENGTH, 0.25, 2.0))


class Scene:
    """Everything in the 3D view, and the gizmos' handles for the GUI to wire up."""

    def __init__(self, server: viser.ViserServer, system):
        self.server = server
        self.system = system
        self.lock = threading.Lock()  # the publisher moves what framing_points() reads
        self._tool_b: np.ndarray | None = None
        sc = server.scene
        sc.set_up_direction("+z")
        sc.add_grid(
            "/grid",
            width=12.0,
            height=12.0,
            cell_size=0.25,
            section_size=1.0,
            position=(0.6, 0.0, 0.0),
        )
        if system.one_robot:
            # One URDF, drawn in two parts on the same base: A's chain with the base and the
            # trunk in A's colour, B's own arm in B's; both take the trunk and both arms.
            nt = len(system.shared)
            joints = system.robot_a.joint_names + system.robot_b.joint_names[nt:]
            ra, rb = system.robot_a, system.robot_b
            self.robots = [
                RobotView(server, "a", ra, 0, joints, ra.geometry_links),
                RobotView(server, "b", rb, 1, joints, rb.geometry_links, base_frame=False),
            ]
            for view in self.robots:
                view._set_cfg(system.neutral()[system.joint_q])
        else:
            self.robots = [
                RobotView(server, "a", system.robot_a, 0),
                RobotView(server, "b", system.robot_b, 1),
            ]
        self.ee_a = sc.add_frame("/ee_a", axes_length=0.08, axes_radius=0.006)
        self.ee_b = sc.add_frame("/ee_b", axes_length=0.08, axes_radius=0.006)
        self.relative_scale = gizmo_scale(system)
        self.relative_gizmo = sc.add_transform_controls(
            "/ee_a/relative_target", scale=self.relative_scale, line_width=3.0, depth_test=False
        )
        self.reference_gizmo = sc.add_transform_controls(
            "/reference_target",
            scale=gizmo_scale(system, REFERENCE_GIZMO_SCALE),
            line_width=2.0,
            opacity=0.7,
            depth_test=False,
        )
        self.base_gizmos = []
        for tag, r in (("a", system.robot_a), ("b", system.robot_b)):
            x, y, yaw = r.base.placement
            self.base_gizmos.append(
                sc.add_transform_controls(
                    f"/base_target_{tag}",
                    scale=BASE_GIZMO_SCALE,
                    active_axes=(True, True, False),
                    disable_sliders=True,
                    depth_test=False,
                    opacity=0.8,
                    position=(x, y, 0.02),
                    wxyz=yaw_wxyz(yaw),
                    visible=bool(r.base.nq) and not (tag == "b" and system.one_robot),
                )
            )
        self.trails = [
            Trail(server, f"/trail_{tag}", TRAIL_COLORS[i], r.base.placement[:2])
            for i, (tag, r) in enumerate((("a", system.robot_a), ("b", system.robot_b)))
        ][: 1 if system.one_robot else 2]
        # The camera: see .camera (framed per browser from these robots' extent).

    def arm_slices(self, m: Mirror) -> tuple[list[slice], list[int]]:
        """Where each view's joints sit in the published q, and each base's q size, for the
        base kinds in force."""
        kinds = [BASE_KINDS[int(k)] for k in m.f.base_kind]
        nb = [0 if k == "fixed" else 3 for k in kinds]
        if self.system.one_robot:  # q = [base, trunk, A's own, B's own]: both views, all of it
            sl = slice(nb[0], nb[0] + self.robots[0].n_arm)
            return [sl, sl], [nb[0], 0]
        na, nb_arm = self.robots[0].n_arm, self.robots[1].n_arm
        sa = slice(nb[0], nb[0] + na)
        start_b = nb[0] + na + nb[1]
        return [sa, slice(start_b, start_b + nb_arm)], nb

    def update(self, m: Mirror) -> None:
        """Move everything to the published state (call inside ``server.atomic()``)."""
        f = m.f
        slices, nb = self.arm_slices(m)
        q = f.q
        with self.lock:
            for i, (robot, sl) in enumerate(zip(self.robots, slices, strict=True)):
                robot.update(f.base_pose[i], q[sl], float(f.gripper_value[i]))
            for i, trail in enumerate(self.trails):
                trail.push(f.base_pose[i][:2])
            for i, gizmo in enumerate(self.base_gizmos):
                gizmo.visible = bool(nb[i])
            self._tool_b = f.ee_b[:3].copy()
        self.ee_a.position = tuple(f.ee_a[:3])
        self.ee_a.wxyz = tuple(f.ee_a[3:])
        self.ee_b.position = tuple(f.ee_b[:3])
        self.ee_b.wxyz = tuple(f.ee_b[3:])

    def framing_points(self) -> np.ndarray:
        """What the start-up camera must show (N, 3): both robots as drawn now, and the
        relative gizmo's arrows round B's tool."""
        with self.lock:
            pts = [r.world_points() for r in self.robots]
            if self._tool_b is not None:
                arrows = self.relative_scale * np.vstack([np.eye(3), -np.eye(3)])
                pts.append(self._tool_b + arrows)
        return np.concatenate(pts)

    def reset_trails(self, m: Mirror) -> None:
        for i, trail in enumerate(self.trails):
            trail.reset(m.f.base_pose[i][:2])
