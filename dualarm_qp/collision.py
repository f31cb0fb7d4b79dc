"""Collision geometry of the two robots, pair selection, distances and witness-point Jacobians.

Geometry comes from the URDFs' ``<collision>`` elements, loaded with Pinocchio into coal (hpp-fcl)
objects: every link of both arms, and each mobile base's box (from the preset's ``base_urdf``).
Distances and witness points are coal's; nothing here computes a distance by hand.

Scene. One *scene* model places every geometry in the world in one Pinocchio call: robot A's
base (a planar joint, or a fixed frame), its arm appended at the mount, then robot B likewise.
It is used only to place geometry. The Jacobians of the witness points come from each robot's
own arm model, mapped through its base into the world, as the rest of the package does.

Pairs (fixed when the model is built, see [`select_pairs`][dualarm_qp.collision.select_pairs]):

- arm A x arm B, link by link;
- each arm x the other robot's base, and base x base;
- each arm x itself and x its own base, for links that are not adjacent in the kinematic tree
  and do not touch (distance below ``d_s``) at the zero or the preset's neutral configuration:
  a joint housing overlapping its neighbour would otherwise be "in collision" for ever;
- minus the pairs whose bodies never move relative to each other (both on fixed bases);
- minus the preset's ``allowed_pairs`` (fnmatch patterns on link names such as ``"A.link6"``,
  ``"B.base"``, ``"A.*"``).

Each tick ([`CollisionModel.compute`][dualarm_qp.collision.CollisionModel.compute]): a broad phase
with one bounding sphere per geometry keeps the pairs whose spheres are closer than the influence
distance ``d_i``; coal computes the exact distance and witness points of those only; the
``max_pairs`` closest pairs under ``d_i`` become rows.

Rows. With ``p1``, ``p2`` the witness points on geometry 1 and 2 (world) and ``n`` the unit normal
from 1 to 2, ``d_dot = n^T (J_p2 - J_p1) v``. A point ``p`` on a body of robot r moves with ``J_p v
= R_w1 (Jv_j - S(p_1) Jw_j) v_arm + (Jb_v - S(p - p_w1) Jb_w) v_base``: ``Jv_j, Jw_j`` are the
columns of the arm's own Jacobian (Pinocchio ``WORLD`` frame of the arm model, i.e. the arm root
{1}) up to the body's joint, ``p_1`` the point in {1}, and ``Jb`` the base Jacobian of
[`dualarm_qp.robot`][dualarm_qp.robot] (twist of {1} in the world). Base geometry moves with its
base only.

Frames: world {0}; everything returned is in world coordinates unless a name says otherwise.

Three modules: this one (the configuration, the pair selection, the model's tick and the helpers
viewers call), [`dualarm_qp.collision_scene`][dualarm_qp.collision_scene] (the scene model and its
geometry's bookkeeping) and [`dualarm_qp.collision_kernels`][dualarm_qp.collision_kernels] (the
tick's compiled arithmetic).
"""

from __future__ import annotations

import fnmatch
import math
import threading
import weakref
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from dualarm_qp.collision_kernels import (
    closest_under,
    damper_rows,
    robot_world_jacobian,
    scene_configuration,
    sphere_candidates,
    sphere_gaps,
)
from dualarm_qp.collision_scene import GeomInfo, robot_scene, shape_of
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.robot import scatter_columns

PREFIXES = ("A", "B")
MAX_PAIRS = 1000  # collision rows a QP may have (a pair's row costs nv floats per tick)
MAX_DISTANCE = 10.0  # m, the largest d_s / d_i: farther, every pair of links has a row
CONFIG_KEYS = {"d_s", "d_i", "xi", "max_pairs", "self_collision", "allowed_pairs", "merge_bodies"}


# -- configuration -------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollisionConfig:
    """Margins and pair filters: the preset's optional ``[collision]`` table.

    ``d_s``: security distance (m), the closest any pair may come. ``d_i``: influence distance (m),
    pairs farther apart get no row. ``xi``: damper speed (m/s), the fastest approach allowed at
    ``d_i``. ``max_pairs``: rows in the QP (fixed size). ``allowed_pairs``: pairs of fnmatch
    patterns on link names that are never checked.
    """

    d_s: float = 0.02
    d_i: float = 0.10
    xi: float = 0.5
    max_pairs: int = 20
    self_collision: bool = True
    allowed_pairs: tuple[tuple[str, str], ...] = ()
    merge_bodies: bool = True

    def validated(self, file: object = "<argument>", prefix: str = "collision.") -> CollisionConfig:
        def bad(key: str, msg: str):
            raise ConfigError(file, f"{prefix}{key}", msg)

        for key in ("d_s", "d_i", "xi"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(key, f"expected a number, got {v!r}")
        if not 0 <= self.d_s <= MAX_DISTANCE:
            bad("d_s", f"expected a distance in [0, {MAX_DISTANCE:g}] m, got {self.d_s}")
        if self.d_i > MAX_DISTANCE:
            bad("d_i", f"expected at most {MAX_DISTANCE:g} m, got {self.d_i}")
        if not self.d_i > self.d_s:
            bad("d_i", f"must be greater than d_s = {self.d_s}, got {self.d_i}")
        if not self.xi > 0:
            bad("xi", f"expected > 0, got {self.xi}")
        if isinstance(self.max_pairs, bool) or not isinstance(self.max_pairs, int):
            bad("max_pairs", f"expected an integer, got {self.max_pairs!r}")
        if not 1 <= self.max_pairs <= MAX_PAIRS:  # each is a QP row: the cap bounds memory
            bad("max_pairs", f"expected an integer in [1, {MAX_PAIRS}], got {self.max_pairs}")
        if not isinstance(self.self_collision, bool):
            bad("self_collision", f"expected true or false, got {self.self_collision!r}")
        if not isinstance(self.merge_bodies, bool):
            bad("merge_bodies", f"expected true or false, got {self.merge_bodies!r}")
        pairs = self.allowed_pairs
        ok = isinstance(pairs, (list, tuple)) and all(
            isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(s, str) for s in p)
            for p in pairs
        )
        if not ok:
            bad("allowed_pairs", f"expected a list of [name, name] pairs, got {pairs!r}")
        return replace(
            self,
            d_s=float(self.d_s),
            d_i=float(self.d_i),
            xi=float(self.xi),
            allowed_pairs=tuple((str(a), str(b)) for a, b in pairs),
        )


def read_config(system) -> CollisionConfig:
    """The preset's ``[collision]`` table, validated (errors name the file and the key)."""
    cfg = getattr(system, "config", None) or {}
    file = getattr(system, "source", None) or "<preset>"
    table = cfg.get("collision", {})
    if not isinstance(table, dict):
        raise ConfigError(file, "collision", "expected a table")
    unknown = set(table) - CONFIG_KEYS
    if unknown:
        key, known = sorted(unknown)[0], sorted(CONFIG_KEYS)
        raise ConfigError(file, f"collision.{key}", f"unknown key; expected one of {known}")
    return CollisionConfig(**table).validated(file)


# -- geometry ------------------------------------------------------------------------------------
@dataclass
class Shape:
    """One collision geometry placed in the world, for viewers and reports.

    ``kind``: ``cylinder`` (size = radius, length; axis z), ``box`` (size = x, y, z lengths),
    ``sphere`` (radius,), ``capsule`` (radius, length of the segment), ``mesh`` or ``other``
    (size empty). ``placement``: 4x4 pose of the geometry in the world.
    """

    index: int
    name: str  # link-level name, e.g. "A.link3" or "B.base"
    kind: str
    size: tuple[float, ...]
    placement: np.ndarray


def _ancestors(model: pin.Model, j: int) -> set[int]:
    out = set()
    while j > 0:
        out.add(j)
        j = model.parents[j]
    return out


# -- the model -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pair:
    """A geometry pair: indices into the scene's geometry and the two link-level names."""

    g1: int
    g2: int
    name1: str
    name2: str


class CollisionModel:
    """Collision geometry of a [`DualArmSystem`][dualarm_qp.system.DualArmSystem], with its pairs.

    Not thread-safe: one instance per controller (build a second one for another thread).
    """

    def __init__(self, system, config: CollisionConfig | None = None):
        self.system = system
        self.config = read_config(system) if config is None else config
        robots = (system.robot_a, system.robot_b)
        info: dict[str, GeomInfo] = {}
        merge = self.config.merge_bodies
        sa, ga = robot_scene(robots[0], "A", info, 0, merge)
        sb, gb = robot_scene(robots[1], "B", info, 1, merge, not system.one_robot)
        self.scene, self.geom = pin.appendModel(sa, sb, ga, gb, 0, pin.SE3.Identity())
        self.scene_data = self.scene.createData()
        objs = self.geom.geometryObjects
        self.n_geom = n = len(objs)
        self.geoms = [info[o.name] for o in objs]
        self.names = [g.name for g in self.geoms]
        shapes = [shape_of(o.geometry) for o in objs]
        # A box's edge rows (see box_edges) are no shape to draw.
        self.kinds = ["edge" if g.edge else s[0] for g, s in zip(self.geoms, shapes, strict=True)]
        self.sizes = [s[1] for s in shapes]
        self.radius = np.array([s[2] for s in shapes])
        self.center_local = np.array([s[3] for s in shapes]).reshape(n, 3)
        self._offset = np.flatnonzero(np.abs(self.center_local).sum(axis=1) > 0).tolist()
        mobile = [r.base.nv > 0 for r in robots]
        self.static = np.array([g.joint == 0 and not mobile[g.robot] for g in self.geoms], bool)

        # Scene q: [A planar (x, y, cos, sin) | A chain | B planar | B chain], from the system's
        # q (with one robot, both chains read the shared base and trunk entries).
        self.q_scene = pin.neutral(self.scene)
        src, dst, yaw_src, yaw_dst = [], [], [], []
        q_index = (system.q_index_a, system.q_index_b)
        v_index = (system.v_index_a, system.v_index_b)
        for r, prefix in enumerate(PREFIXES):
            nbq = robots[r].base.nq
            if nbq:
                iq = self.scene.idx_qs[self.scene.getJointId(f"{prefix}.base")]
                b0 = q_index[r][0]
                src += [b0, b0 + 1]
                dst += [iq, iq + 1]
                yaw_src.append(b0 + 2)
                yaw_dst.append(iq + 2)
            model = robots[r].model
            for j in range(1, model.njoints):
                jid = self.scene.getJointId(f"{prefix}.{model.names[j]}")
                src.append(q_index[r][nbq + model.idx_qs[j]])
                dst.append(self.scene.idx_qs[jid])
        self._src, self._dst = np.array(src, int), np.array(dst, int)
        self._yaw_src, self._yaw_dst = np.array(yaw_src, int), np.array(yaw_dst, int)

        # Velocity masks: the columns of v that move each geometry (its robot's base, and the
        # chain's joints from the root up to the geometry's joint).
        self.vmask = np.zeros((n, system.nv))
        for g, gi in enumerate(self.geoms):
            robot = robots[gi.robot]
            model, nbv = robot.model, robot.base.nv
            self.vmask[g, v_index[gi.robot][:nbv]] = 1.0
            if gi.joint:
                for k in _ancestors(model, gi.joint):
                    self.vmask[g, v_index[gi.robot][nbv + model.idx_vs[k]]] = 1.0
        self.J = np.zeros((6, system.nv))  # world twist [v_O; w] of each robot, origin reference
        self._J_robot = (np.zeros((6, robots[0].nv)), np.zeros((6, robots[1].nv)))
        self._v_index = v_index

        cand, self_pairs, counts = select_pairs(self)
        self._register(cand + self_pairs)
        touching = set()
        # Drop self pairs (with one robot: every pair) that touch (closer than d_s) at the zero
        # and at the neutral configuration: a housing that overlaps a neighbour's (hulls are
        # larger than their meshes) would otherwise be "in collision" for ever.
        first = 0 if system.one_robot else len(cand)
        if len(self.pairs) > first:
            for q in _reference_configurations(system):
                self.place(q)
                for k in range(first, len(self.pairs)):
                    if self.exact(k) < self.config.d_s:
                        touching.add(k)
            self._register([p for k, p in enumerate(self.pairs) if k not in touching])
        counts["touching_at_rest"] = len(touching)
        counts["checked"] = len(self.pairs)
        self.counts = counts  # how the pairs were chosen (system.describe() shows them)
        # Results of the last compute().
        self.active = np.zeros(0, int)  # indices into self.pairs, closest first
        self.active_distance = np.zeros(0)
        self.active_p1 = np.zeros((0, 3))  # witness points on geometry 1 (world)
        self.active_normal = np.zeros((0, 3))  # unit normals from geometry 1 to 2
        self.min_distance = math.inf
        self.min_pair: tuple[str, str] | None = None
        self.n_exact = 0

    def _register(self, pairs: list[Pair]) -> None:
        self.pairs = pairs
        self._names = [(p.name1, p.name2) for p in pairs]
        self.i1 = np.array([p.g1 for p in pairs], int)
        self.i2 = np.array([p.g2 for p in pairs], int)
        self.rsum = self.radius[self.i1] + self.radius[self.i2]
        self._gaps = np.zeros(len(pairs))
        self._cand = np.zeros(len(pairs), dtype=np.int64)
        self.mask_diff = self.vmask[self.i2] - self.vmask[self.i1]
        self.geom.removeAllCollisionPairs()
        for p in pairs:
            self.geom.addCollisionPair(pin.CollisionPair(p.g1, p.g2))
        gd = self.geom_data = pin.GeometryData(self.geom)
        gd.deactivateAllCollisionPairs()
        self._flagged: set[int] = set()
        # Views into the C++ results: they track every update without a Python call.
        self._t_views = [gd.oMg[g].translation for g in range(self.n_geom)]
        self._R_views = {g: gd.oMg[g].rotation for g in self._offset}
        self._results = [gd.distanceResults[k] for k in range(len(pairs))]
        self._normals = [r.normal for r in self._results]

    # -- placement -------------------------------------------------------------------------------
    def place(self, q: np.ndarray) -> np.ndarray:
        """Place every geometry in the world at the system configuration ``q``; returns the
        bounding-sphere centres (n_geom, 3)."""
        qs = self.q_scene
        scene_configuration(q, self._src, self._dst, self._yaw_src, self._yaw_dst, qs)
        pin.updateGeometryPlacements(self.scene, self.scene_data, self.geom, self.geom_data, qs)
        centers = self._centers = np.array(self._t_views).reshape(self.n_geom, 3)
        for g, R in self._R_views.items():
            centers[g] += R @ self.center_local[g]
        return centers

    def lower_bounds(self) -> np.ndarray:
        """Bounding-sphere lower bound of every pair's distance (after
        [`place`][dualarm_qp.collision.CollisionModel.place])."""
        sphere_gaps(self._centers, self.i1, self.i2, self.rsum, self._gaps)
        return self._gaps.copy()

    def broad_phase(self) -> np.ndarray:
        """Pairs whose bounding spheres are closer than ``d_i`` (after
        [`place`][dualarm_qp.collision.CollisionModel.place])."""
        sphere_gaps(self._centers, self.i1, self.i2, self.rsum, self._gaps)
        n = sphere_candidates(self._gaps, self.config.d_i, self._cand)
        return self._cand[:n]

    def exact(self, k: int) -> float:
        """coal's distance of pair k (after [`place`][dualarm_qp.collision.CollisionModel.place]);
        witness points in the result."""
        k = int(k)
        pin.computeDistance(self.geom, self.geom_data, k)
        return self._results[k].min_distance

    def witness_points(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(p1, p2) of pair k's last [`exact`][dualarm_qp.collision.CollisionModel.exact], world
        coordinates."""
        res = self._results[k]
        return res.getNearestPoint1(), res.getNearestPoint2()

    # -- a tick ----------------------------------------------------------------------------------
    def compute(self, q: np.ndarray) -> np.ndarray:
        """Broad phase, then exact distances of the pairs it keeps; returns ``self.active``,
        the pairs closer than ``d_i`` (at most ``max_pairs``, closest first)."""
        cfg = self.config
        self.place(q)
        cand = self.broad_phase()
        limit = 3 * cfg.max_pairs
        if cand.size > limit:  # many candidates: bound the exact work, closest bounds first
            cand = cand[np.argsort(self._gaps[cand])[:limit]]
        self.n_exact = int(cand.size)
        if cand.size == 0:
            self.active = cand
            self.active_distance = np.zeros(0)
            self.min_distance, self.min_pair = math.inf, None
            return self.active
        gd, results = self.geom_data, self._results
        ks = cand.tolist()
        # Flag exactly the candidates in the geometry data, then one C++ call computes them
        # all; the candidate set changes slowly, so few flags change per tick.
        now = set(ks)
        for k in self._flagged - now:
            gd.deactivateCollisionPair(k)
        for k in now - self._flagged:
            gd.activateCollisionPair(k)
        self._flagged = now
        pin.computeDistances(self.geom, gd)
        ds = np.array([results[k].min_distance for k in ks])
        sel = closest_under(ds, cfg.d_i, cfg.max_pairs)
        # The closest pair among the candidates, whether or not it is under d_i.
        best = int(sel[0]) if sel.size else int(ds.argmin())
        self.min_distance = float(ds[best])
        p = self.pairs[ks[best]]
        self.min_pair = (p.name1, p.name2)
        self.active = act = cand[sel]
        self.active_distance = ds[sel]
        if sel.size:
            act = act.tolist()
            self.active_p1 = np.array([results[k].getNearestPoint1() for k in act])
            self.active_normal = np.array([self._normals[k] for k in act])
        return self.active

    def closest(self, q: np.ndarray) -> tuple[float, tuple[str, str] | None]:
        """Exact minimum distance over every pair, and its link names.

        Pairs are visited in order of their bounding-sphere lower bound and the search stops
        when the next bound exceeds the best distance found: exact, and cheap.
        """
        self.place(q)
        lb = self.lower_bounds()
        best, best_k = math.inf, -1
        for k in np.argsort(lb).tolist():
            if lb[k] >= best:
                break
            d = self.exact(k)
            if d < best:
                best, best_k = d, k
        if best_k < 0:
            return math.inf, None
        return best, (self.pairs[best_k].name1, self.pairs[best_k].name2)

    # -- Jacobians -------------------------------------------------------------------------------
    def spatial_jacobian(self, kin) -> np.ndarray:
        """(6, nv): each robot's world twist ``[v_O; w]`` in its own columns, with the world
        origin as reference point, so a point p carried by all of a robot's joints moves with
        ``(Jv - S(p) Jw) v``; masking columns (``vmask``) restricts it to a geometry's joints.

        Arm columns: ``Ad(T_w1) Ja``, the arm's own joint Jacobian (Pinocchio ``WORLD`` frame of
        the arm model: a twist in {1} with {1}'s origin as reference) moved into the world.
        Base columns: ``Ad((I, p_w1)) Jb``, the base Jacobian (twist of {1} with {1}'s origin as
        reference, world axes) moved to the world origin.
        """
        system = self.system
        J = self.J
        for st, robot, Jr, cols in (
            (kin.a, system.robot_a, self._J_robot[0], self._v_index[0]),
            (kin.b, system.robot_b, self._J_robot[1], self._v_index[1]),
        ):
            x, y = st.xy
            robot_world_jacobian(robot.base.code, st.H_w1, x, y, st.yaw, st.J_joints, Jr)
            # A shared column gets the same twist from both chains (one rigid motion).
            scatter_columns(Jr, cols, J, 0)
        return J

    def warm(self, kin) -> None:
        """Call the kernels that only pairs within ``d_i`` reach, on dummy pairs, so that the
        first tick with a pair does not pay for loading them (a few ms in a fresh process)."""
        closest_under(np.zeros(1), self.config.d_i, 1)
        J = self.spatial_jacobian(kin)
        out = np.zeros((1, J.shape[1]))
        damper_rows(np.zeros((1, 3)), np.zeros((1, 3)), J, self.mask_diff, np.zeros(1, int), out)

    def rows(self, kin, out: np.ndarray) -> np.ndarray:
        """``d_dot = n^T (J_p2 - J_p1) v`` of the active pairs into ``out[:len(active)]``;
        returns their distances.

        With the world-origin reference, ``n^T J_p v = [n; p x n]^T [Jv; Jw] v`` on the point's
        columns; ``p2 x n = p1 x n`` because ``p2 - p1`` is parallel to ``n``, so one weight row
        serves both points and the difference is in the column masks alone.
        """
        if self.active.size:
            J = self.spatial_jacobian(kin)
            damper_rows(self.active_normal, self.active_p1, J, self.mask_diff, self.active, out)
        return self.active_distance

    # -- for viewers -----------------------------------------------------------------------------
    def shapes(self, q: np.ndarray | None = None) -> list[Shape]:
        """Every collision geometry with its world placement (at ``q``, or the last placed)."""
        if q is not None:
            self.place(q)
        oMg = self.geom_data.oMg
        return [
            Shape(g, self.names[g], self.kinds[g], self.sizes[g], oMg[g].homogeneous.copy())
            for g in range(self.n_geom)
        ]

    def pair_names(self, ks) -> list[tuple[str, str]]:
        names = self._names
        return [names[k] for k in np.asarray(ks).tolist()]


def _pair_allowed(n1: str, n2: str, allowed) -> bool:
    for a, b in allowed:
        if (fnmatch.fnmatchcase(n1, a) and fnmatch.fnmatchcase(n2, b)) or (
            fnmatch.fnmatchcase(n1, b) and fnmatch.fnmatchcase(n2, a)
        ):
            return True
    return False


def select_pairs(cm: CollisionModel) -> tuple[list[Pair], list[Pair], dict[str, int]]:
    """(inter-robot pairs, self pairs, counts) to check, before the touching-at-rest filter (rules
    in [the module docstring][dualarm_qp.collision]). ``counts``: every geometry pair, and those
    dropped as rigid together, by ``allowed_pairs``, as adjacent, and by the robot's SRDF."""
    cfg = cm.config
    system = cm.system
    robots = (system.robot_a, system.robot_b)
    geoms = cm.geoms
    cand: list[tuple[int, int]] = []
    self_pairs: list[tuple[int, int]] = []
    counts = {
        "all": 0, "rigid": 0, "allowed_pairs": 0, "adjacent": 0, "srdf": 0, "no_self": 0,
        "edges": 0,
    }  # fmt: skip
    for i in range(cm.n_geom):
        for j in range(i + 1, cm.n_geom):
            gi, gj = geoms[i], geoms[j]
            if gi.edge or gj.edge:
                # A base box's edges stand in for it against the other robot's base box only,
                # and that box-box pair is replaced by them (see box_edges); an edge is no
                # pair with anything else, not even a counted one.
                other = gj if gi.edge else gi
                if gi.robot == gj.robot or system.one_robot or other.edge or not other.on_base:
                    continue
                counts["all"] += 1
                if cm.static[i] and cm.static[j]:
                    counts["rigid"] += 1
                else:
                    cand.append((i, j))
                continue
            counts["all"] += 1
            if gi.edged and gj.edged and gi.robot != gj.robot and not system.one_robot:
                counts["rigid" if cm.static[i] and cm.static[j] else "edges"] += 1
                continue
            if cm.static[i] and cm.static[j]:
                counts["rigid"] += 1  # never move relative to each other
                continue
            if _pair_allowed(gi.name, gj.name, cfg.allowed_pairs):
                counts["allowed_pairs"] += 1
                continue
            if gi.robot != gj.robot and not system.one_robot:
                if gi.on_base and gj.on_base and not (robots[0].base.nv or robots[1].base.nv):
                    counts["rigid"] += 1
                    continue
                cand.append((i, j))
                continue
            if gi.robot != gj.robot:
                # One robot, two chains: B's arm against A's chain (its arm, the trunk and the
                # base). Adjacent across the chains where B's first link hangs on the trunk.
                pi, pj = (
                    _physical(robots[gi.robot], gi.joint),
                    _physical(robots[gj.robot], gj.joint),
                )
                if pi[0] == pj[0] or pi[1] == pj[0] or pj[1] == pi[0]:
                    counts["adjacent" if pi[0] != pj[0] else "rigid"] += 1
                    continue
                srdf = robots[0].srdf
                if srdf is not None and not srdf.allows(gi.name[2:], gj.name[2:]):
                    counts["srdf"] += 1
                    continue
                cand.append((i, j))
                continue
            if gi.joint == gj.joint:
                counts["rigid"] += 1  # one body
                continue
            if not cfg.self_collision:
                counts["no_self"] += 1
                continue
            robot = robots[gi.robot]
            model = robot.model
            if model.parents[gi.joint] == gj.joint or model.parents[gj.joint] == gi.joint:
                counts["adjacent"] += 1  # adjacent links share a joint housing
                continue
            srdf = robot.srdf
            if srdf is not None and not srdf.allows(gi.name[2:], gj.name[2:]):
                counts["srdf"] += 1  # the vendor says they never touch, or always do
                continue
            self_pairs.append((i, j))

    def mk(ij):
        return [Pair(i, j, geoms[i].name, geoms[j].name) for i, j in ij]

    return mk(cand), mk(self_pairs), counts


def _physical(robot, joint: int) -> tuple[str, str]:
    """(the joint a body hangs on, that joint's parent), by name: the same in both chains of one
    robot. The root body is ``""``."""
    model = robot.model
    name = model.names[joint] if joint else ""
    parent = model.names[model.parents[joint]] if joint else None
    return name, ("" if parent == "universe" else parent)


def _reference_configurations(system) -> list[np.ndarray]:
    """The zero joint configuration (clipped into the limits) and the preset's neutral one."""
    q_neutral = system.neutral()
    q_zero = q_neutral.copy()
    lo, hi = system.position_limits()
    j = system.joint_q
    q_zero[j] = np.clip(0.0, lo[j], hi[j])
    return [q_zero, q_neutral]


# -- the public helpers ----------------------------------------------------------------------------
_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


@dataclass
class NearPair:
    """A pair within the influence distance, for viewers: names, shape indices (into
    [`collision_shapes`][dualarm_qp.collision.collision_shapes]), distance (m) and witness points
    (world)."""

    name1: str
    name2: str
    shape1: int
    shape2: int
    distance: float
    p1: np.ndarray
    p2: np.ndarray


def collision_model(system) -> CollisionModel:
    """The system's collision model with the preset's configuration (built once, then cached).

    The helpers below share it under a lock; a controller's
    [`CollisionLimit`][dualarm_qp.control.limits.collision.CollisionLimit] has its own.
    """
    with _LOCK:
        cm = _MODELS.get(system)
        if cm is None:
            cm = _MODELS[system] = CollisionModel(system)
        return cm


def min_distance(system, q) -> tuple[float, tuple[str, str] | None]:
    """Smallest distance between any checked pair at ``q`` (m, negative when penetrating) and
    the link names of that pair; ``(inf, None)`` when there is no pair. Backs
    ``DualArmSystem.min_distance``."""
    q = system.check_q(q)
    cm = collision_model(system)
    with _LOCK:
        return cm.closest(q)


def collision_shapes(system, q) -> list[Shape]:
    """Every collision geometry of the system with its world placement at ``q``, for viewers."""
    q = system.check_q(q)
    cm = collision_model(system)
    with _LOCK:
        return cm.shapes(q)


def near_pairs(system, q) -> list[NearPair]:
    """The pairs closer than the influence distance ``d_i`` at ``q``, closest first (at most
    ``max_pairs``): what a controller's collision rows see, for highlighting in a viewer."""
    q = system.check_q(q)
    cm = collision_model(system)
    with _LOCK:
        act = cm.compute(q).tolist()
        out = []
        for k, d in zip(act, cm.active_distance.tolist(), strict=True):
            p = cm.pairs[k]
            p1, p2 = cm.witness_points(k)
            out.append(NearPair(p.name1, p.name2, p.g1, p.g2, d, p1, p2))
        return out


def check_config_override(name: str, value, kind=float):
    if value is None:
        return None
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DualArmError(f"argument '{name}' must be an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DualArmError(f"argument '{name}' must be a finite number, got {value!r}")
    return float(value)
