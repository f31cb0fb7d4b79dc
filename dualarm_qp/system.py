"""The pair of robots and their relative kinematics: ``JR`` (eq. 2) and ``JRT`` (eq. 13).

Frames (EQUATIONS.md): {0} world, {1} robot A's arm root, {2} A's end-effector, {4} robot B's
arm root, {3} B's tool. Robot A is the *reference* robot, robot B the *tool* robot.

Vector layouts:

- ``q = [q_base_A, q_arm_A, q_base_B, q_arm_B]`` (a mobile base's part is ``(x, y, yaw)``);
- ``v = [v_base_A, v_arm_A, v_base_B, v_arm_B]`` (base parts as in
  [`dualarm_qp.robot`][dualarm_qp.robot]).

The relative velocity is ``xR_dot = [d/dt 2p3; 2w3]``: the rate of B's tool-point coordinates
in {2}, and the angular velocity of {3} relative to {2}, both in {2} coordinates. The reference
velocity is ``[d/dt 0p2; 0w2]``, A's end-effector twist in world coordinates.

Each robot keeps its own Pinocchio model; ``JR``/``JRT`` are composed from the individual
Jacobians through Psi, Omega and the twist shift X, never from a combined model.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import DualArmError, check_vector
from dualarm_qp.jit import kernel
from dualarm_qp.lie import inv_mul, rotate_column
from dualarm_qp.robot import Robot, RobotState, scatter_columns
from dualarm_qp.spatial import shift_rotate_matrix

FORMS = ("exact", "paper", "no_wrench")


class Kinematics:
    """Everything a control tick needs, computed once from q and shared by all tasks.

    Attributes after [`DualArmSystem.update`][dualarm_qp.system.DualArmSystem.update]:
        q: the configuration.
        a, b: each robot's [`RobotState`][dualarm_qp.robot.RobotState].
        W: (12, nv) the two robots' whole-body Jacobians at their end points, world axes:
            rows 0-5 map v to A's end-effector twist ``[0p2_dot; 0w2]`` (A's columns only),
            rows 6-11 to B's tool twist ``[0p3_dot; 0w3]`` (B's columns only).
        H23: B's tool {3} in A's end-effector frame {2}, 4x4 homogeneous; ``T23`` gives it as a
            ``pin.SE3``, R23 and p23 its parts (copies).
        J_ref: (6, nv) reference Jacobian, v -> [d/dt 0p2; 0w2]: a view of ``W[0:6]``.
        JR: (6, nv) relative Jacobian in the owner's form, composed on first use each tick.
    """

    def __init__(self, system: DualArmSystem, form: str = "exact"):
        if form not in FORMS:
            raise DualArmError(f"argument 'form' must be one of {FORMS}, got '{form}'")
        self.system = system
        self.form = form
        self.q = np.zeros(system.nq)
        nv, nva = system.nv, system.robot_a.nv
        self.W = np.zeros((12, nv))
        if system.one_robot:
            # Each chain keeps its own W; update() spreads it into its columns of this one.
            self.a: RobotState = system.robot_a.new_state()
            self.b: RobotState = system.robot_b.new_state()
            self.qa = np.zeros(system.q_index_a.size)
            self.qb = np.zeros(system.q_index_b.size)
        else:
            self.a: RobotState = system.robot_a.new_state(self.W[0:6, :nva])
            self.b: RobotState = system.robot_b.new_state(self.W[6:12, nva:])
        self.H23 = np.eye(4)
        self.tick = 0  # bumped by every update: lazily composed quantities key on it
        self._JR = np.zeros((6, nv))
        self._jr_tick = -1

    T23 = property(lambda self: pin.SE3(self.H23), doc="``2T3`` as a ``pin.SE3`` (a copy).")
    R23 = property(lambda self: self.H23[:3, :3].copy(), doc="``2R3`` (a copy).")
    p23 = property(lambda self: self.H23[:3, 3].copy(), doc="``2p3`` (a copy).")
    R02 = property(lambda self: self.a.R_we, doc="``0R2``: A's end-effector rotation, world.")
    p02 = property(lambda self: self.a.p_we, doc="``0p2``: A's end-effector position, world.")
    R03 = property(lambda self: self.b.R_we, doc="``0R3``: B's tool rotation, world.")
    p03 = property(lambda self: self.b.p_we, doc="``0p3``: B's tool position, world.")

    @property
    def R24(self) -> np.ndarray:
        """Robot B's arm root {4} in A's end-effector frame {2}."""
        return self.a.H_we[:3, :3].T @ self.b.H_w1[:3, :3]

    @property
    def J_ref(self) -> np.ndarray:
        """(6, nv) reference Jacobian, v -> ``[d/dt 0p2; 0w2]``: a view of ``W[0:6]``."""
        return self.W[0:6]

    @property
    def JR(self) -> np.ndarray:
        """(6, nv) relative Jacobian in this kinematics' form, composed on first use each tick."""
        if self._jr_tick != self.tick:
            relative_jacobian_into(self.system, self, self.form, self._JR)
            self._jr_tick = self.tick
        return self._JR

    def relative_pose(self) -> pin.SE3:
        """``2T3``: B's tool {3} in A's end-effector frame {2}."""
        return pin.SE3(self.H23)

    def reference_pose(self) -> pin.SE3:
        """``0T2``: A's end-effector {2} in the world."""
        return pin.SE3(self.a.H_we)


def _article(word: str) -> str:
    """``"an omni"``, ``"a fixed"``: the article a base kind takes in
    [`describe`][dualarm_qp.system.DualArmSystem.describe]."""
    return ("an " if word[:1].lower() in "aeiou" else "a ") + word


class DualArmSystem:
    """Robot A (reference) and robot B (tool), each an arm on a base, as one manipulator.

    Two layouts. Two robots (the paper's): each robot its own base and arm,

        q = [q_base_A, q_arm_A, q_base_B, q_arm_B]      (v likewise).

    One robot with two arms (``robot_a.base is robot_b.base``): one base, the trunk joints the
    two chains share (``shared``: the joints from the root to where the chains part, e.g. a
    torso lift), then each arm's own joints,

        q = [q_base, q_trunk, q_arm_A, q_arm_B]         (v likewise; each shared joint once).

    ``robot_a``/``robot_b`` are then the two chains from the common root {1} = {4} to each end
    point, trunk included: each arm's own Jacobian ``JA``/``JB`` still comes from its own chain
    (eq. 2 stays modular), and a shared column appears in both (see ``relative_jacobian_into``).
    ``q_index_a``/``v_index_a`` give each chain's ``[base, chain]`` entries in q and v.
    """

    def __init__(
        self, robot_a: Robot, robot_b: Robot, name: str = "custom", source=None, shared=()
    ):
        self.robot_a = robot_a
        self.robot_b = robot_b
        self.name = name
        self.source = source
        ra, rb = robot_a, robot_b
        self.one_robot = ra.base is rb.base
        self.shared = list(shared)
        nt = len(self.shared)
        if self.one_robot:
            if ra.joint_names[:nt] != self.shared or rb.joint_names[:nt] != self.shared:
                raise DualArmError(
                    f"argument 'shared': {self.shared} must begin both chains, which are "
                    f"{ra.joint_names} and {rb.joint_names}"
                )
        elif nt:
            raise DualArmError("argument 'shared': two robots on two bases share no joints")
        base = ra.base
        nbq, nbv = base.nq, base.nv
        if self.one_robot:
            na, nb = ra.nq_arm - nt, rb.nq_arm - nt
            self.nq = nbq + nt + na + nb
            self.nv = nbv + nt + na + nb
            self.q_slice_a = self.q_slice_b = None  # the chains' entries: q_index_a, q_index_b
            self.q_base_a = self.q_base_b = slice(0, nbq)
            self.v_base_a = self.v_base_b = slice(0, nbv)
            self.q_shared = slice(nbq, nbq + nt)
            self.v_shared = slice(nbv, nbv + nt)
            self.q_arm_a = slice(nbq + nt, nbq + nt + na)
            self.v_arm_a = slice(nbv + nt, nbv + nt + na)
            self.q_arm_b = slice(self.q_arm_a.stop, self.nq)
            self.v_arm_b = slice(self.v_arm_a.stop, self.nv)
            idx_q, idx_v = np.arange(self.nq), np.arange(self.nv)
            self.q_index_a = np.r_[idx_q[self.q_base_a], idx_q[self.q_shared], idx_q[self.q_arm_a]]
            self.q_index_b = np.r_[idx_q[self.q_base_b], idx_q[self.q_shared], idx_q[self.q_arm_b]]
            self.v_index_a = np.r_[idx_v[self.v_base_a], idx_v[self.v_shared], idx_v[self.v_arm_a]]
            self.v_index_b = np.r_[idx_v[self.v_base_b], idx_v[self.v_shared], idx_v[self.v_arm_b]]
            self.velocity_names = (
                [f"base.{n}" for n in base.velocity_names]
                + self.shared
                + [f"A.{n}" for n in ra.joint_names[nt:]]
                + [f"B.{n}" for n in rb.joint_names[nt:]]
            )
        else:
            self.nq = ra.nq + rb.nq
            self.nv = ra.nv + rb.nv
            self.q_base_a = slice(0, ra.base.nq)
            self.v_base_a = slice(0, ra.base.nv)
            self.q_shared = slice(ra.base.nq, ra.base.nq)
            self.v_shared = slice(ra.base.nv, ra.base.nv)
            self.q_arm_a = slice(ra.base.nq, ra.nq)
            self.v_arm_a = slice(ra.base.nv, ra.nv)
            self.q_base_b = slice(ra.nq, ra.nq + rb.base.nq)
            self.v_base_b = slice(ra.nv, ra.nv + rb.base.nv)
            self.q_arm_b = slice(ra.nq + rb.base.nq, self.nq)
            self.v_arm_b = slice(ra.nv + rb.base.nv, self.nv)
            self.q_slice_a, self.q_slice_b = slice(0, ra.nq), slice(ra.nq, self.nq)
            self.q_index_a, self.q_index_b = np.arange(ra.nq), np.arange(ra.nq, self.nq)
            self.v_index_a, self.v_index_b = np.arange(ra.nv), np.arange(ra.nv, self.nv)
            self.velocity_names = (
                [f"A.{n}" for n in ra.base.velocity_names]
                + [f"A.{n}" for n in ra.joint_names]
                + [f"B.{n}" for n in rb.base.velocity_names]
                + [f"B.{n}" for n in rb.joint_names]
            )
        # Every joint entry (trunk and arms) once, and each distinct base once.
        iq, iv = np.arange(self.nq), np.arange(self.nv)
        self.joint_q = np.r_[iq[self.q_shared], iq[self.q_arm_a], iq[self.q_arm_b]]
        self.joint_v = np.r_[iv[self.v_shared], iv[self.v_arm_a], iv[self.v_arm_b]]
        self.bases = [(base, self.q_base_a, self.v_base_a)]
        if not self.one_robot:
            self.bases.append((rb.base, self.q_base_b, self.v_base_b))
        # The chains' joint entries in q (and v) order: what neutral and the limits read.
        self._scratch: dict[str, Kinematics] = {}

    # -- configuration space ---------------------------------------------------------------
    @property
    def base_types(self) -> tuple[str, str]:
        """The two bases' kinds (``"fixed"``, ``"omni"`` or ``"diff_drive"``), A's first."""
        return self.robot_a.base.kind, self.robot_b.base.kind

    def _joint_values(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Per-joint arrays of the two chains (``a`` over A's chain, ``b`` over B's) laid out as
        the system's joint entries (``joint_q`` order: trunk, A's own, B's own)."""
        nt = len(self.shared)
        return np.concatenate([a, b[nt:]])

    def neutral(self) -> np.ndarray:
        """The preset's start configuration (each base at its placement), inside all limits."""
        ra, rb = self.robot_a, self.robot_b
        if self.one_robot:
            q = np.empty(self.nq)
            q[self.q_base_a] = ra.base.neutral()
            q[self.joint_q] = self._joint_values(ra.q_arm_neutral, rb.q_arm_neutral)
            return q
        return np.concatenate(
            [ra.base.neutral(), ra.q_arm_neutral, rb.base.neutral(), rb.q_arm_neutral]
        )

    def random_configuration(self, rng: np.random.Generator) -> np.ndarray:
        """Joints uniform within their limits (within +-pi of neutral for a continuous joint,
        which has none); bases near their placement."""
        q = self.neutral()
        lo, hi = self.position_limits()
        j = self.joint_q
        lo_j = np.where(np.isfinite(lo[j]), lo[j], q[j] - np.pi)
        hi_j = np.where(np.isfinite(hi[j]), hi[j], q[j] + np.pi)
        q[j] = rng.uniform(lo_j, hi_j)
        for base, qs, _ in self.bases:
            if base.nq:
                q[qs] += rng.uniform([-0.3, -0.3, -np.pi / 2], [0.3, 0.3, np.pi / 2])
        return q

    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` over nq: the joints' URDF limits, ``-inf``/``inf`` for the bases."""
        ra, rb = self.robot_a, self.robot_b
        lo = np.full(self.nq, -np.inf)
        hi = np.full(self.nq, np.inf)
        lo[self.joint_q] = self._joint_values(ra.arm_lower, rb.arm_lower)
        hi[self.joint_q] = self._joint_values(ra.arm_upper, rb.arm_upper)
        return lo, hi

    @property
    def position_names(self) -> list[str]:
        """A name per q entry: each planar base as ``<prefix>.x``, ``.y`` (m, world) and
        ``.yaw`` (rad, world), with the prefix its velocity names carry (``A``/``B``, or
        ``base`` for one robot); every joint as in ``velocity_names`` (1-DoF: the same entry
        in q and v)."""
        names: list[str] = [""] * self.nq
        for base, qs, vs in self.bases:
            if base.nq:
                prefix = self.velocity_names[vs.start].split(".", 1)[0]
                names[qs] = [f"{prefix}.{c}" for c in ("x", "y", "yaw")]
        for iq, iv in zip(self.joint_q.tolist(), self.joint_v.tolist(), strict=True):
            names[iq] = self.velocity_names[iv]
        return names

    def velocity_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` over nv: the joints' URDF velocity limits and the bases' preset ones."""
        ra, rb = self.robot_a, self.robot_b
        hi = np.empty(self.nv)
        for base, _, vs in self.bases:
            hi[vs] = base.velocity_limits()
        hi[self.joint_v] = self._joint_values(ra.arm_velocity, rb.arm_velocity)
        return -hi, hi

    def check_q(self, q: object, name: str = "q") -> np.ndarray:
        """``q`` as a float array of length nq; a [`DualArmError`][dualarm_qp.errors.DualArmError]
        naming ``name`` if not (wrong size, non-finite)."""
        return check_vector(name, q, self.nq)

    def check_v(self, v: object, name: str = "v") -> np.ndarray:
        """``v`` as a float array of length nv; a [`DualArmError`][dualarm_qp.errors.DualArmError]
        naming ``name`` if not."""
        return check_vector(name, v, self.nv)

    def integrate(self, q: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """``q`` moved by velocity ``v`` for ``dt`` seconds (exact arcs for the bases)."""
        q = self.check_q(q)
        v = self.check_v(v)
        if not np.isfinite(dt):
            raise DualArmError(f"argument 'dt' must be finite, got {dt}")
        ra, rb = self.robot_a, self.robot_b
        if self.one_robot:
            # Every chain joint is 1-DoF with its angle (or position) in q: q + v dt exactly.
            out = q.copy()
            out[self.q_base_a] = ra.base.integrate(q[self.q_base_a], v[self.v_base_a], dt)
            out[self.joint_q] += v[self.joint_v] * dt
            return out
        return np.concatenate(
            [
                ra.integrate(q[: ra.nq], v[: ra.nv], dt),
                rb.integrate(q[ra.nq :], v[ra.nv :], dt),
            ]
        )

    # -- kinematics ------------------------------------------------------------------------
    def new_kinematics(self, form: str = "exact") -> Kinematics:
        """An empty [`Kinematics`][dualarm_qp.system.Kinematics] for this system, its ``JR`` in
        ``form``; fill it with [`update`][dualarm_qp.system.DualArmSystem.update]."""
        return Kinematics(self, form)

    def update(self, q: np.ndarray, kin: Kinematics) -> Kinematics:
        """Fill ``kin`` from q: both arms, both bases, the relative pose and both Jacobians.

        The caller has validated q (the controller does once per tick).
        """
        kin.q[:] = q
        if self.one_robot:
            # Each chain from its own entries of q; its whole-body Jacobian into its columns.
            np.take(q, self.q_index_a, out=kin.qa)
            np.take(q, self.q_index_b, out=kin.qb)
            a = self.robot_a.update(kin.qa, kin.a)
            b = self.robot_b.update(kin.qb, kin.b)
            scatter_columns(a.W, self.v_index_a, kin.W, 0)
            scatter_columns(b.W, self.v_index_b, kin.W, 6)
        else:
            a = self.robot_a.update(q[: self.robot_a.nq], kin.a)
            b = self.robot_b.update(q[self.robot_a.nq :], kin.b)
        inv_mul(a.H_we, b.H_we, kin.H23)
        kin.tick += 1
        return kin

    def _kin(self, q: object, form: str = "exact") -> Kinematics:
        if form not in FORMS:
            raise DualArmError(f"argument 'form' must be one of {FORMS}, got '{form}'")
        kin = self._scratch.get(form)
        if kin is None:
            kin = self._scratch[form] = Kinematics(self, form)
        return self.update(self.check_q(q), kin)

    def relative_pose(self, q: np.ndarray) -> pin.SE3:
        """``2T3``: B's tool {3} in A's end-effector frame {2}."""
        return self._kin(q).relative_pose()

    def reference_pose(self, q: np.ndarray) -> pin.SE3:
        """``0T2``: A's end-effector {2} in the world."""
        return self._kin(q).reference_pose()

    def tool_pose(self, q: np.ndarray) -> pin.SE3:
        """``0T3``: B's tool {3} in the world."""
        return self._kin(q).b.T_we

    def relative_jacobian(self, q: np.ndarray, form: str = "exact") -> np.ndarray:
        """(6, nv) map v -> [d/dt 2p3; 2w3].

        ``form="exact"``: EQUATIONS.md's corrected mobile form (eq. 2 for fixed bases).
        ``form="paper"``: eq. (13) exactly as printed (eq. 2 for fixed bases).
        ``form="no_wrench"``: ``JR0 = [-2Omega1 JA, 2Omega4 JB]``, the earlier formulation.
        """
        return self._kin(q, form).JR.copy()

    def reference_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, nv) map v -> [d/dt 0p2; 0w2], A's end-effector twist in world coordinates."""
        return self._kin(q).J_ref.copy()

    def arm_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(JA, JB)``: each arm's own Jacobian in its own root frame ({1} and {4})."""
        k = self._kin(q)
        return k.a.J_arm.copy(), k.b.J_arm.copy()

    def base_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(JbA, JbB)``: base velocity -> [0p1_dot; 0w1] (resp. {4}), world coordinates."""
        k = self._kin(q)
        return k.a.J_base.copy(), k.b.J_base.copy()

    def min_distance(self, q: np.ndarray) -> tuple[float, tuple[str, str] | None]:
        """The smallest distance between any collision pair (m) and the names of that pair.

        Pairs: arm A against arm B link by link, each arm against the other robot's base, and each
        arm against itself for non-adjacent links, filtered by the preset's ``[collision]`` table
        (see [`dualarm_qp.collision`][dualarm_qp.collision]). Computed with coal.
        """
        from dualarm_qp.collision import min_distance

        return min_distance(self, self.check_q(q))

    def describe(self, collision: bool = True) -> str:
        """A readable account of the system: each robot's URDF, root, end-effector, controlled
        and locked joints, and (``collision``) the collision geometry and how its pairs were
        chosen (built on first use, cached)."""
        lines = [f"{self.name}: nq = {self.nq}, nv = {self.nv}"]
        if self.one_robot:
            r = self.robot_a
            lines.append(
                f"one robot, two arms: {r.urdf.name} on {_article(r.base.kind)} base, "
                f"root {r.root_link}; "
                f"shared: the base and {len(self.shared)} trunk joint(s) {self.shared}"
            )
        for tag, r in (("A", self.robot_a), ("B", self.robot_b)):
            cont = set(r.source.continuous)
            joints = ", ".join(n + (" (continuous)" if n in cont else "") for n in r.joint_names)
            lines.append(
                f"robot {tag}: {r.urdf.name} on {_article(r.base.kind)} base; "
                f"arm root {r.root_link}, "
                f"end-effector {r.ee_frame}"
            )
            lines.append(f"  controlled joints ({r.nv_arm}): {joints}")
            other = set(self.robot_b.joint_names if r is self.robot_a else self.robot_a.joint_names)
            locked = {k: v for k, v in r.locked.items() if k not in other}  # not the other arm's
            if locked:
                items = [f"{k} = {v:g}" for k, v in locked.items()]
                more = f", ... ({len(items) - 8} more)" if len(items) > 8 else ""
                lines.append(f"  locked joints ({len(items)}): {', '.join(items[:8])}{more}")
            if r.srdf is not None:
                lines.append(
                    f"  SRDF {r.srdf.path.name}: {len(r.srdf.disabled)} disabled pairs, "
                    f"group states {sorted(r.srdf.group_states)}"
                )
        if collision:
            from dualarm_qp.collision import collision_model

            cm = collision_model(self)
            c = cm.counts
            kinds = {k: cm.kinds.count(k) for k in sorted(set(cm.kinds))}
            lines.append(f"collision geometry: {cm.n_geom} objects {kinds} (meshes: convex hulls)")
            lines.append(
                f"collision pairs: {c['checked']} checked of {c['all']}; dropped: {c['rigid']} "
                f"rigid together, {c['adjacent']} adjacent, {c['srdf']} by the SRDF, "
                f"{c['touching_at_rest']} touching at rest, {c['allowed_pairs']} by allowed_pairs"
                + (f", {c['no_self']} self pairs off" if c["no_self"] else "")
                + (f", {c['edges']} box pair(s) checked edge by edge" if c.get("edges") else "")
            )
        return "\n".join(lines)

    def __repr__(self) -> str:
        ra, rb = self.robot_a, self.robot_b
        return (
            f"DualArmSystem('{self.name}', A={ra.urdf.name}/{ra.base.kind}, "
            f"B={rb.urdf.name}/{rb.base.kind}, nq={self.nq}, nv={self.nv})"
        )


def relative_jacobian_into(
    system: DualArmSystem, kin: Kinematics, form: str, out: np.ndarray
) -> np.ndarray:
    """The relative Jacobian (eq. 2 / eq. 13) in ``form``, written into ``out`` (6, nv).

    ``exact`` is computed from the two whole-body Jacobians ``W`` (one product): B's tool twist
    minus A's end-effector twist carried to the tool point, rotated into {2},

        JR = [ -Ad(2R0, -2p3) W_A,  Ad(2R0, 0) W_B ] = 2Omega0 [ -X(0p3 - 0p2) W_A,  W_B ]

    with ``W_A = [X(0p2 - 0p1) JbA, 0Omega1 JA]`` and ``W_B = [X(0p3 - 0p4) JbB, 0Omega4 JB]``.
    Multiplied out, this is EQUATIONS.md's corrected eq. (13), which
    [`composed_relative_jacobian`][dualarm_qp.system.composed_relative_jacobian] builds block by
    block (the two agree to rounding, a test checks it, and both match finite differences). The
    other forms are composed.

    One robot with two arms. A shared joint s (the base, a torso lift) moves the common root
    {1} = {4} and everything after it, so it moves A's end-effector {2} and B's tool {3}
    rigidly together. Its column of each whole-body Jacobian is the same rigid twist ``xi_s``,
    seen at each point: ``W_A e_s = [v_s + w_s x 0p2; w_s]`` and ``W_B e_s = [v_s + w_s x
    0p3; w_s]`` (world axes, ``v_s`` the velocity of the world origin under the motion). In
    eq. (2)'s composition above, its column is

        2Omega0 ( W_B e_s - X(0p3 - 0p2) W_A e_s )
          = 2Omega0 [ v_s + w_s x 0p3 - (v_s + w_s x 0p2) - w_s x (0p3 - 0p2);  w_s - w_s ]
          = 0,

    as it must: ``2T3 = 0T2^-1 0T3`` does not depend on a motion applied to both. So the
    shared columns of ``JR`` are exactly zero (rounding: 1e-16 here; tested against 1e-9 and
    finite differences), and the trunk and the base serve the reference task alone, the
    secondary, as the paper's null-space design intends.
    """
    if form != "exact":
        out[:] = composed_relative_jacobian(system, kin, form)
        return out
    exact_relative_jacobian(kin.a.H_we, kin.H23, kin.W, out)
    return out


@kernel
def exact_relative_jacobian(H02: np.ndarray, H23: np.ndarray, W: np.ndarray, out: np.ndarray):
    """``JR = [-Ad(2R0, -2p3) W_A, Ad(2R0, 0) W_B]`` (corrected eq. 13) into ``out`` (6, nv).

    ``Ad(R, p) [v; w] = [R v + p x R w; R w]``. ``W_A`` (rows 0-5 of W) is zero in B's
    columns and ``W_B`` (rows 6-11) in A's, so every column takes both halves.
    """
    px, py, pz = H23[0, 3], H23[1, 3], H23[2, 3]
    R20 = H02.T  # its rotation block is 2R0 = 0R2^T
    for k in range(W.shape[1]):
        # 2R0 on each twist half: A's (u, w) and B's (b, c).
        u0, u1, u2 = rotate_column(R20, W, 0, k)
        w0, w1, w2 = rotate_column(R20, W, 3, k)
        b0, b1, b2 = rotate_column(R20, W, 6, k)
        c0, c1, c2 = rotate_column(R20, W, 9, k)
        # -(u - p23 x w) + b, and -w + c
        out[0, k] = b0 - u0 + (py * w2 - pz * w1)
        out[1, k] = b1 - u1 + (pz * w0 - px * w2)
        out[2, k] = b2 - u2 + (px * w1 - py * w0)
        out[3, k] = c0 - w0
        out[4, k] = c1 - w1
        out[5, k] = c2 - w2


def composed_relative_jacobian(system: DualArmSystem, kin: Kinematics, form: str) -> np.ndarray:
    """The relative Jacobian composed from the four individual Jacobians, as the paper writes it.

    Columns over ``[qbA, qA, qbB, qB]``, with ``X(r) = [[I, -S(r)], [0, I]]`` and
    ``2Psi3 = X(2p3)``:

    - ``exact``  (EQUATIONS.md, corrected eq. 13; equals eq. 2 for fixed bases)::

        [ -X(2p3 - 2p1) 2Omega0 JbA, -X(2p3) 2Omega1 JA, X(2p3 - 2p4) 2Omega0 JbB, 2Omega4 JB ]

    - ``paper``  (eq. 13 as printed; its base-yaw columns use the wrong lever arm)::

        [ -X(2p3) 2Omega0 JbA, -X(2p3) 2Omega1 JA, X(2p3) 2Omega0 JbB, 2Omega4 JB ]

    - ``no_wrench`` (refs [3, 4] of the paper: ``JR0 = [-2Omega1 JA, 2Omega4 JB]``, no Psi). With
      mobile bases each robot's Jacobian is its whole-body one at its own end point::

        [ -X(-2p1) 2Omega0 JbA, -2Omega1 JA, X(2p3 - 2p4) 2Omega0 JbB, 2Omega4 JB ]
    """
    if form not in FORMS:
        raise DualArmError(f"argument 'form' must be one of {FORMS}, got '{form}'")
    a, b = kin.a, kin.b
    R20 = a.R_we.T
    R21 = a.R_1e.T
    p23 = kin.p23
    p21 = -(R21 @ a.p_1e)  # origin of {1} in {2}: 2p1 = -2R1 1p2
    p24 = R20 @ (b.p_w1 - a.p_we)  # origin of {4} in {2}
    if form == "exact":
        lever_a, lever_arm_a, lever_b = p23 - p21, p23, p23 - p24
    elif form == "paper":
        lever_a, lever_arm_a, lever_b = p23, p23, p23
    else:  # each robot's own full Jacobian at its own end point, no Psi on A's side
        lever_a, lever_arm_a, lever_b = -p21, None, p23 - p24
    # Each block into its columns; with one robot, the shared base and trunk columns take both
    # robots' blocks, which cancel (the shared-joint note in relative_jacobian_into).
    JR = np.zeros((6, system.nv))
    nba, nbb = system.robot_a.base.nv, system.robot_b.base.nv
    ia, ib = system.v_index_a, system.v_index_b
    JR[:, ia[:nba]] -= shift_rotate_matrix(R20, lever_a) @ a.J_base
    JR[:, ia[nba:]] -= shift_rotate_matrix(R21, lever_arm_a) @ a.J_arm
    JR[:, ib[:nbb]] += shift_rotate_matrix(R20, lever_b) @ b.J_base
    JR[:, ib[nbb:]] += shift_rotate_matrix(kin.R24) @ b.J_arm
    return JR
