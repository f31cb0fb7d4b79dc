"""The collision geometry the QP's collision rows see, drawn in the scene on request.

Shapes come from [`dualarm_qp.collision.collision_shapes`][dualarm_qp.collision.collision_shapes]
(coal geometry from the URDFs' ``<collision>`` elements and the bases' boxes), placed at the
published q; the pairs within the influence distance come from
[`dualarm_qp.collision.near_pairs`][dualarm_qp.collision.near_pairs]. Both are computed here in the
viewer process, ~10 times a second and only while the checkbox is on, so the control loop never pays
for them. Near pairs are drawn red with a line between their witness points, and the closest
distance goes into the status text.
"""

from __future__ import annotations

import numpy as np
import trimesh
import viser

from dualarm_qp.web.markdown import escape
from dualarm_qp.web.scene import se3_wxyz
from dualarm_qp.web.shared_state import BASE_KINDS, Mirror

COLOR = (120, 140, 170)
NEAR_COLOR = (230, 40, 40)
OPACITY = 0.35
MAX_LINES = 20
PERIOD = 0.1  # s between refreshes


def _mesh(kind: str, size) -> trimesh.Trimesh | None:
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=size[0], height=size[1], sections=24)
    if kind == "capsule":
        return trimesh.creation.capsule(height=size[1], radius=size[0], count=[12, 12])
    if kind == "box":
        return trimesh.creation.box(extents=size)
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    return None  # meshes: not drawn (the visual model shows them)


class CollisionView:
    """Collision shapes as translucent meshes under ``/collision``; call `update`."""

    def __init__(self, server: viser.ViserServer, preset: str):
        self.server = server
        self.preset = preset
        self.visible = False
        self.nodes: list = []
        self.near: set[int] = set()
        self._systems: dict = {}
        self._last = 0.0
        self.summary = ""
        pts = np.zeros((MAX_LINES, 2, 3), dtype=np.float32)
        self.lines = server.scene.add_line_segments(
            "/collision_pairs", pts, NEAR_COLOR, thickness=0.006, visible=False
        )

    def _system(self, m: Mirror):
        """A system with the base kinds (and fixed-base placements) in force, cached."""
        import dualarm_qp as dq

        kinds = tuple(BASE_KINDS[int(k)] for k in m.f.base_kind)
        fixed = tuple(
            tuple(np.round(m.f.base_pose[i], 4)) if kinds[i] == "fixed" else None for i in range(2)
        )
        key = (kinds, fixed)
        sys_ = self._systems.get(key)
        if sys_ is None:
            base = kinds[0] if kinds[0] == kinds[1] else None
            sys_ = dq.load_system(self.preset, base=base)
            if sys_.base_types != kinds:
                return None  # a mix the preset does not have: cannot draw it
            for i, r in enumerate((sys_.robot_a, sys_.robot_b)):
                if fixed[i] is not None:
                    r.base.placement = np.array(fixed[i], dtype=float)
            if len(self._systems) > 8:
                self._systems.clear()
            self._systems[key] = sys_
        return sys_

    def set_visible(self, on: bool) -> None:
        self.visible = bool(on)
        for n in self.nodes:
            n.visible = self.visible
        self.lines.visible = self.visible
        if not on:
            self.summary = ""

    def update(self, m: Mirror, now: float) -> None:
        if not self.visible or now - self._last < PERIOD or not m.f.ready[()]:
            return
        self._last = now
        from dualarm_qp.collision import collision_shapes, near_pairs

        system = self._system(m)
        nq = int(m.f.nq[()])
        if system is None or system.nq != nq:
            return
        q = m.f.q[:nq].copy()
        shapes = collision_shapes(system, q)
        pairs = near_pairs(system, q)
        if len(self.nodes) != len(shapes):
            self._build(shapes)
        near = {p.shape1 for p in pairs} | {p.shape2 for p in pairs}
        with self.server.atomic():
            for s, node in zip(shapes, self.nodes, strict=True):
                if node is None:
                    continue
                node.position = tuple(s.placement[:3, 3])
                node.wxyz = se3_wxyz(s.placement[:3, :3])
                want = NEAR_COLOR if s.index in near else COLOR
                if (s.index in near) != (s.index in self.near):
                    node.color = want
            self.near = near
            pts = np.zeros((MAX_LINES, 2, 3), dtype=np.float32)
            for k, p in enumerate(pairs[:MAX_LINES]):
                pts[k, 0], pts[k, 1] = p.p1, p.p2
            self.lines.points = pts
        if pairs:
            p = pairs[0]
            self.summary = (
                f"**Closest pair** {escape(p.name1)} – {escape(p.name2)}: "
                f"{p.distance * 1e3:.0f} mm "
                f"({len(pairs)} within the influence distance)"
            )
        else:
            self.summary = "**Closest pair** none within the influence distance"

    def _build(self, shapes) -> None:
        for n in self.nodes:
            if n is not None:
                n.remove()
        self.nodes = []
        for s in shapes:
            mesh = _mesh(s.kind, s.size)
            if mesh is None:
                self.nodes.append(None)
                continue
            self.nodes.append(
                self.server.scene.add_mesh_simple(
                    f"/collision/{s.index}_{s.name.replace('/', '_')}",
                    mesh.vertices,
                    mesh.faces,
                    color=COLOR,
                    opacity=OPACITY,
                    visible=self.visible,
                )
            )
        self.near = set()
