"""Collision avoidance: geometry, pairs, witness-point Jacobians against finite differences of
coal's distance, and scripted runs that drag the relative target through the other arm."""

from __future__ import annotations

import inspect
import itertools
import math
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.collision import (
    CollisionConfig,
    CollisionModel,
    collision_model,
    collision_shapes,
    min_distance,
    near_pairs,
    read_config,
)
from dualarm_qp.control.limits import BaseVelocityLimit, JointPositionLimit, JointVelocityLimit
from dualarm_qp.control.limits.collision import CollisionLimit
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.resources import robots_dir
from dualarm_qp.robot import BASE_TYPES

PRESETS = tuple(  # bundled two-robot presets (one robot with two arms: test_one_robot.py)
    p["name"] for p in dq.preset_info() if p["extra"] is None and not p["one_robot"]
)
D_S = CollisionConfig().d_s
# The damper keeps d >= d_s in continuous time; one tick's linearisation (flat cylinder caps
# turning about a witness point) can dip below by a fraction of a millimetre.
TOL = 1.5e-3
# Controller(collision=...) and system.min_distance are wired in by the lead (controller.py,
# system.py); the tests that need them run once they are there.
_WIRED = "collision" in inspect.signature(dq.Controller).parameters


# -- configuration ------------------------------------------------------------------------------
def _preset_with(tmp_path: Path, collision: str) -> Path:
    """The default preset with absolute URDF paths and a [collision] table appended."""
    text = (robots_dir() / "dual_ur5_omni.toml").read_text()
    text = re.sub(r"(?ms)^\[collision\].*?(?=^\[|\Z)", "", text)  # drop the shipped table
    for name in ("ur5.urdf", "mobile_base.urdf"):
        text = text.replace(f'"{name}"', f'"{(robots_dir() / name).as_posix()}"')
    path = tmp_path / "preset.toml"
    path.write_text(text + "\n[collision]\n" + collision)
    return path


def test_preset_collision_table_is_read(tmp_path):
    path = _preset_with(
        tmp_path,
        'd_s = 0.03\nd_i = 0.2\nxi = 0.4\nmax_pairs = 8\nallowed_pairs = [["A.link6", "B.*"]]\n',
    )
    system = dq.load_system(path, base="fixed")
    cfg = read_config(system)
    assert (cfg.d_s, cfg.d_i, cfg.xi, cfg.max_pairs) == (0.03, 0.2, 0.4, 8)
    cm = CollisionModel(system)
    names = {frozenset((p.name1, p.name2)) for p in cm.pairs}
    assert not any("A.link6" in n and any(x.startswith("B.") for x in n) for n in names)
    assert frozenset(("A.link5", "B.link6")) in names  # only the allowed pairs are gone
    lim = CollisionLimit()
    lim.bind(system)
    assert lim.n_in == 8


@pytest.mark.parametrize(
    "table, key",
    [
        ("d_s = 0.1\nd_i = 0.05\n", "collision.d_i"),
        ("d_s = -0.01\n", "collision.d_s"),
        ("xi = 0\n", "collision.xi"),
        ('xi = "fast"\n', "collision.xi"),
        ("max_pairs = 2.5\n", "collision.max_pairs"),
        ("self_collision = 1\n", "collision.self_collision"),
        ('allowed_pairs = ["A.link1"]\n', "collision.allowed_pairs"),
        ("margin = 0.1\n", "collision.margin"),
        ("max_pairs = 1000000000000\n", "collision.max_pairs"),
        ("d_i = 1e300\n", "collision.d_i"),
    ],
)
def test_bad_collision_table_names_file_and_key(tmp_path, table, key):
    with pytest.raises(ConfigError) as err:  # refused when the preset loads
        CollisionModel(dq.load_system(_preset_with(tmp_path, table), base="fixed"))
    assert key in str(err.value) and "preset.toml" in str(err.value)


def test_bad_limit_arguments(systems):
    with pytest.raises(DualArmError, match="'d_i'"):
        CollisionLimit(d_i=float("nan"))
    with pytest.raises(DualArmError, match="'max_pairs'"):
        CollisionLimit(max_pairs=3.0)
    lim = CollisionLimit(d_s=0.2, d_i=0.1)
    with pytest.raises(ConfigError, match="d_i"):
        lim.bind(systems[("dual_ur5_omni", "fixed")])


def _preset_with_urdf(tmp_path: Path, urdf_text: str) -> Path:
    """The default preset over a modified UR5 URDF (both arms), without base URDFs."""
    (tmp_path / "arm.urdf").write_text(urdf_text)
    text = (robots_dir() / "dual_ur5_omni.toml").read_text()
    text = text.replace('"ur5.urdf"', '"arm.urdf"').replace('base_urdf = "mobile_base.urdf"\n', "")
    path = tmp_path / "preset.toml"
    path.write_text(text)
    return path


def test_urdf_without_collision_elements_gives_an_inert_limit(tmp_path):
    text = re.sub(r"<collision>.*?</collision>", "", (robots_dir() / "ur5.urdf").read_text())
    system = dq.load_system(_preset_with_urdf(tmp_path, text))
    cm = CollisionModel(system)
    assert cm.n_geom == 0 and cm.pairs == []
    assert min_distance(system, system.neutral()) == (math.inf, None)
    ctrl = dq.Controller(system, dt=1e-2, limits=[CollisionLimit()])
    ctrl.step(system.neutral())
    assert ctrl.last.status == "ok" and ctrl.limits[-1].active_pairs == []


def test_missing_collision_mesh_names_the_urdf(tmp_path):
    text = (robots_dir() / "ur5.urdf").read_text()
    text = re.sub(
        r"<collision>.*?</collision>",
        '<collision><geometry><mesh filename="no_such_mesh.stl"/></geometry></collision>',
        text,
        count=1,
    )
    system = dq.load_system(_preset_with_urdf(tmp_path, text))
    with pytest.raises(ConfigError, match=r"arm\.urdf.*collision.*no_such_mesh"):
        CollisionModel(system)


# -- geometry and pairs -------------------------------------------------------------------------
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("base", BASE_TYPES)
def test_pairs_cover_arms_bases_and_self(systems, preset, base):
    system = systems[(preset, base)]
    cm = CollisionModel(system)
    names = {frozenset((p.name1, p.name2)) for p in cm.pairs}
    links = {r: {n for n in cm.names if n.startswith(r + ".") and n != r + ".base"} for r in "AB"}
    # Arm A x arm B, link by link (the pedestals of fixed bases never move: no pair).
    for a in links["A"]:
        for b in links["B"]:
            static = base == "fixed" and a.endswith("base_link") and b.endswith("base_link")
            assert (frozenset((a, b)) in names) != static, (a, b)
    # Each arm against the other robot's base.
    for r, other in (("A", "B"), ("B", "A")):
        for link in links[r]:
            if base == "fixed" and link.endswith("base_link"):
                continue
            assert frozenset((link, f"{other}.base")) in names
    assert (frozenset(("A.base", "B.base")) in names) == (base != "fixed")
    # Self pairs: never adjacent links, never touching at rest, and some exist.
    robots = {"A": system.robot_a, "B": system.robot_b}
    self_pairs = [p for p in cm.pairs if p.name1[0] == p.name2[0]]
    assert len(self_pairs) > 5
    for p in self_pairs:
        g1, g2 = cm.geoms[p.g1], cm.geoms[p.g2]
        model = robots[p.name1[0]].model
        assert g1.joint != g2.joint
        assert model.parents[g1.joint] != g2.joint and model.parents[g2.joint] != g1.joint
    for q in (system.neutral(),):
        cm.place(q)
        for k, p in enumerate(cm.pairs):
            if p in self_pairs:
                assert cm.exact(k) >= cm.config.d_s


@pytest.mark.parametrize("base", BASE_TYPES)
def test_scene_places_geometry_like_each_robots_own_kinematics(systems, rng, base):
    """The scene model is only a placement device: it must agree with R_w1 * own-model oMg."""
    system = systems[("ur5_srs7_omni", base)]
    cm = CollisionModel(system)
    kin = system.new_kinematics()
    for _ in range(5):
        q = system.random_configuration(rng)
        system.update(q, kin)
        cm.place(q)
        for robot, st, qs in (
            (system.robot_a, kin.a, system.q_arm_a),
            (system.robot_b, kin.b, system.q_arm_b),
        ):
            gm = pin.buildGeomFromUrdf(robot.model, str(robot.urdf), pin.COLLISION)
            gd = pin.GeometryData(gm)
            data = robot.model.createData()
            pin.updateGeometryPlacements(robot.model, data, gm, gd, q[qs])
            T_w1 = pin.SE3(st.R_w1, st.p_w1)
            prefix = "A." if robot is system.robot_a else "B."
            for i, g in enumerate(gm.geometryObjects):
                k = cm.geom.getGeometryId(prefix + g.name)
                expect = T_w1 * gd.oMg[i]
                assert np.allclose(cm.geom_data.oMg[k].homogeneous, expect.homogeneous, atol=1e-12)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("base", BASE_TYPES)
def test_witness_point_rows_match_finite_differences(systems, preset, base):
    """``d_dot = n^T (J_p2 - J_p1) v`` against central differences of coal's distance."""
    system = systems[(preset, base)]
    rng = np.random.default_rng(7)
    cm = CollisionModel(system, CollisionConfig(d_i=0.3, max_pairs=60))
    for req in cm.geom_data.distanceRequests:
        req.gjk_tolerance = 1e-11  # finite differences need distances far below h * |d_dot|
    kin = system.new_kinematics()
    h = 1e-5
    checked = 0
    for trial in range(12):
        q = system.random_configuration(rng) if trial else system.neutral()
        system.update(q, kin)
        act = cm.compute(q)
        if act.size == 0:
            continue
        # coal's convention: p2 - p1 = d n, n the unit normal from geometry 1 to 2.
        for j, k in enumerate(act):
            p1, p2 = cm.witness_points(k)
            d = cm.active_distance[j]
            assert np.allclose(p2 - p1, d * cm.active_normal[j], atol=1e-6)
        C = np.zeros((act.size, system.nv))
        d = cm.rows(kin, C).copy()
        v = rng.normal(size=system.nv)
        ends = []
        for sign in (1.0, -1.0):
            cm.place(system.integrate(q, sign * v, h))
            ends.append(np.array([cm.exact(k) for k in act]))
        forward, backward = (ends[0] - d) / h, (d - ends[1]) / h
        # Skip kinks (a witness point jumping between a cap and a side): no derivative there.
        smooth = (np.abs(forward - backward) < 1e-3) & (d > 0)
        fd = (ends[0] - ends[1]) / (2 * h)
        err = np.abs(fd - C @ v)[smooth]
        assert err.size == 0 or err.max() < 1e-4, err.max()
        checked += err.size
    assert checked >= 20


def test_min_distance_is_the_exact_minimum_over_all_pairs(systems, rng):
    system = systems[("dual_ur5_omni", "omni")]
    cm = CollisionModel(system)
    for trial in range(6):
        q = system.random_configuration(rng) if trial else system.neutral()
        d, names = min_distance(system, q)
        cm.place(q)
        brute = [cm.exact(k) for k in range(len(cm.pairs))]
        k = int(np.argmin(brute))
        # GJK stops at coal's gjk_tolerance (1e-6): a warm-started query and a fresh one can
        # differ by ~1e-9, so compare at that tolerance, not at rounding.
        assert d == pytest.approx(brute[k], abs=1e-6)
        assert set(names) == {cm.pairs[k].name1, cm.pairs[k].name2}
    with pytest.raises(DualArmError, match="'q'"):
        min_distance(system, np.zeros(3))


def test_shapes_for_the_viewer(systems):
    system = systems[("dual_ur5_omni", "omni")]
    q = system.neutral()
    shapes = collision_shapes(system, q)
    cm = collision_model(system)
    assert len(shapes) == cm.n_geom
    kinds = {s.kind for s in shapes}
    assert kinds == {"cylinder", "box", "edge"}  # edge: a base box's corner rows, not drawn
    base_b = next(s for s in shapes if s.name == "B.base")
    assert base_b.kind == "box" and len(base_b.size) == 3
    # B's base sits at its placement (1.2, 0, yaw pi), box centre above the ground.
    assert np.allclose(base_b.placement[:2, 3], [1.2, 0.0], atol=1e-9)
    assert base_b.placement[2, 3] > 0
    # Pairs within d_i, for highlighting: closest first, consistent with min_distance.
    near = near_pairs(system, q)
    assert near and all(a.distance <= b.distance for a, b in itertools.pairwise(near))
    d, names = min_distance(system, q)
    assert near[0].distance == pytest.approx(d, abs=1e-6)  # GJK tolerance
    ties = [{p.name1, p.name2} for p in near if p.distance < d + 1e-6]  # A and B are mirrored
    assert set(names) in ties
    for p in near:
        assert p.distance < cm.config.d_i
        assert (shapes[p.shape1].name, shapes[p.shape2].name) == (p.name1, p.name2)
        assert np.linalg.norm(p.p2 - p.p1) == pytest.approx(abs(p.distance), abs=1e-6)


# -- the limit in a controller --------------------------------------------------------------------
def _controller(system, on: bool, **kw):
    limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]
    if on:
        limits.append(CollisionLimit(**kw))
    off = {"collision": False} if _WIRED else {}  # once avoidance is the default
    return dq.Controller(system, dt=1e-2, limits=limits, **off)


def _target(system, scenario: str) -> pin.SE3:
    """Relative targets that drag one arm through the other (from the neutral pose)."""
    q = system.neutral()
    T = system.relative_pose(q)
    if scenario == "tool_behind_wrist":  # B's tool 12 cm behind A's flange, inside A's wrist
        return pin.SE3(T.rotation, np.array([0.0, 0.0, -0.12]))
    # "ee_into_forearm": move B so that its forearm's centre lands on A's end-effector.
    cm = CollisionModel(system)
    cm.place(q)
    forearm = cm.geom_data.oMg[cm.names.index("B.link3")].translation
    kin = system.update(q, system.new_kinematics())
    m2 = kin.R02.T @ (forearm - kin.p02)
    return pin.SE3(T.rotation, T.translation - m2)


def _run(system, ctrl, target, ticks=250):
    q = system.neutral()
    ctrl.set_relative_target(target)
    lo, hi = system.position_limits()
    vlo, vhi = system.velocity_limits()
    dists, unmet = [], 0
    for _ in range(ticks):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        assert np.all(v >= vlo - 1e-9) and np.all(v <= vhi + 1e-9)
        q = system.integrate(q, v, ctrl.dt)
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
        dists.append(min_distance(system, q)[0])
        unmet += not ctrl.last.relative_task_met
    return np.array(dists), unmet, v


@pytest.mark.parametrize("scenario", ["tool_behind_wrist", "ee_into_forearm"])
@pytest.mark.parametrize("base", BASE_TYPES)
def test_dragging_through_the_other_arm(systems, base, scenario):
    system = systems[("dual_ur5_omni", base)]
    target = _target(system, scenario)
    # Off: the same run collides, so the test can fail.
    d_off, _, _ = _run(system, _controller(system, on=False), target)
    assert d_off.min() <= 0.0
    # On: never closer than d_s (minus the linearisation tolerance) at any tick.
    ctrl = _controller(system, on=True)
    d_on, unmet, v = _run(system, ctrl, target)
    assert d_on.min() >= D_S - TOL, d_on.min()
    # As close as geometry allows: it ends pressed against d_s, settled, with the hard
    # relative task reported unmet rather than the collision row given up.
    assert d_on[-1] <= D_S + 2e-3
    assert np.abs(v).max() < 0.05
    assert unmet > 0 and not ctrl.last.relative_task_met
    assert ctrl.last.status == "task_unmet"
    lim = ctrl.limits[-1]
    assert lim.active_pairs and lim.min_distance == pytest.approx(lim.distances.min())
    assert lim.min_distance <= D_S + 2e-3


def test_unused_rows_are_trivial_and_row_count_is_fixed(systems):
    system = systems[("dual_ur5_omni", "omni")]
    lim = CollisionLimit(max_pairs=12)
    lim.bind(system)
    assert lim.n_in == 12
    kin = system.update(system.neutral(), system.new_kinematics())
    C, cl, cu = np.ones((12, system.nv)), np.zeros(12), np.zeros(12)
    lim.inequalities(kin, 1e-2, C, cl, cu)
    k = len(lim.active_pairs)
    assert 0 < k < 12
    rows = lim.active_rows
    unused = np.setdiff1d(np.arange(12), rows)
    assert sorted(rows.tolist()) == sorted(set(rows.tolist())) and unused.size == 12 - k
    assert np.all(C[unused] == 0) and np.all(cl[unused] == -np.inf) and np.all(cu == np.inf)
    # Active rows: the damper bound of each pair's distance (none is inside d_s here).
    cfg = lim.config
    expect = -cfg.xi * (lim.distances - cfg.d_s) / (cfg.d_i - cfg.d_s)
    assert np.all(lim.distances > cfg.d_s)
    assert np.allclose(cl[rows], np.minimum(expect, -1e-3))
    assert np.all(np.abs(C[rows]).sum(axis=1) > 0)
    # The next tick keeps each pair on its row (warm starts stay with their pair).
    before = dict(zip(lim.active_pairs, rows.tolist(), strict=True))
    q2 = system.neutral()
    q2[system.q_arm_b.start + 2] += 0.05
    lim.inequalities(system.update(q2, system.new_kinematics()), 1e-2, C, cl, cu)
    after = dict(zip(lim.active_pairs, lim.active_rows.tolist(), strict=True))
    common = before.keys() & after.keys()
    assert common and all(before[p] == after[p] for p in common)
    assert math.isfinite(lim.min_distance) and lim.min_distance <= cfg.d_i


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_other_backends_keep_the_distance(systems, solver):
    system = systems[("dual_ur5_omni", "omni")]
    limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit(), CollisionLimit()]
    ctrl = dq.Controller(system, dt=1e-2, limits=limits, solver=solver, tick_budget=None)
    d, _, _ = _run(system, ctrl, _target(system, "tool_behind_wrist"), ticks=150)
    assert d.min() >= D_S - TOL


# -- integration (controller.py, system.py): wired, so a renamed API fails here, not skips ------
@pytest.mark.parametrize("base", BASE_TYPES)
def test_default_controller_avoids_collisions(systems, base):
    system = systems[("dual_ur5_omni", base)]
    target = _target(system, "tool_behind_wrist")
    assert _WIRED, "Controller has no 'collision' argument"
    ctrl = dq.Controller(system, dt=1e-2)
    assert sum(isinstance(lim, CollisionLimit) for lim in ctrl.limits) == 1
    d, _, _ = _run(system, ctrl, target, ticks=150)
    assert d.min() >= D_S - TOL
    assert ctrl.last.collision_pairs and ctrl.last.min_distance <= D_S + 2e-3
    off = dq.Controller(system, dt=1e-2, collision=False)
    assert not any(isinstance(lim, CollisionLimit) for lim in off.limits)
    d_off, _, _ = _run(system, off, target, ticks=150)
    assert d_off.min() <= 0.0


def test_system_min_distance_delegates(systems):
    system = systems[("dual_ur5_omni", "omni")]
    q = system.neutral()
    d, names = system.min_distance(q)
    assert d == pytest.approx(min_distance(system, q)[0], abs=1e-6) and len(names) == 2


def test_rows_yield_to_a_motion_the_box_imposes(systems):
    """Starting 0.3 rad beyond A's joint-2 limit, the position limit forces joint 2 at full
    speed toward A's pedestal; the collision rows must not make the QP infeasible."""
    system = systems[("dual_ur5_omni", "fixed")]
    robot = system.robot_a
    old = robot.arm_lower.copy(), robot.arm_upper.copy()
    q = system.neutral()
    j = system.q_arm_a.start + 1
    try:
        robot.arm_upper[1] = q[j] - 0.3
        robot.arm_lower[1] = q[j] - 1.0
        ctrl = _controller(system, on=True)
        for _ in range(60):
            v = ctrl.step(q)
            assert ctrl.last.solver_ok, ctrl.last.message
            q = system.integrate(q, v, ctrl.dt)
        assert q[j] <= robot.arm_upper[1] + 1e-9  # recovered
        assert min_distance(system, q)[0] > 0.0
    finally:
        robot.arm_lower[:], robot.arm_upper[:] = old


def test_push_apart_rows_are_soft_and_bounded(systems):
    """Pressed against d_s, a pair just inside it gets a push-apart row (cl > 0, at most the
    damper's value at d = 0), which zero velocity does not meet: it is the row that gets a
    slack; every approach row stays hard."""
    system = systems[("dual_ur5_omni", "omni")]
    ctrl = _controller(system, on=True)
    _, _, _ = _run(system, ctrl, _target(system, "tool_behind_wrist"), ticks=150)
    lim = ctrl.limits[-1]
    kin = system.update(ctrl.kin.q.copy(), system.new_kinematics())
    n = lim.n_in
    C, cl, cu = np.zeros((n, system.nv)), np.zeros(n), np.zeros(n)
    lim.inequalities(kin, ctrl.dt, C, cl, cu)
    rows = lim.active_rows
    band = (lim.distances >= 0) & (lim.distances < D_S)
    cfg = lim.config
    assert band.any() and np.all(cl[rows][band] > 0)
    assert np.all(cl[rows][band] <= cfg.xi * cfg.d_s / (cfg.d_i - cfg.d_s) + 1e-12)
    assert np.all(cl[rows][~band] < 0)
    from dualarm_qp.control.qp import SoftRows

    soft = SoftRows(system.nv, n)
    lo, hi = system.velocity_limits()
    k = soft.select(C, cl, cu, lo, hi)
    assert sorted(soft.rows[:k].tolist()) == sorted(rows[band].tolist())
    # v0 = 0 inside this box: each soft row falls short by its whole push-apart speed.
    assert np.allclose(soft.short[:k], cl[soft.rows[:k]])


def test_strict_hierarchy_keeps_the_distance(systems):
    system = systems[("dual_ur5_omni", "omni")]
    limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit(), CollisionLimit()]
    ctrl = dq.Controller(system, dt=1e-2, limits=limits, hierarchy="strict")
    d, unmet, _ = _run(system, ctrl, _target(system, "tool_behind_wrist"), ticks=150)
    assert d.min() >= D_S - TOL and unmet > 0


def test_broad_phase_and_selection_kernels_match_plain_numpy(systems, rng):
    from dualarm_qp.collision_kernels import closest_under

    system = systems["dual_ur5_omni", "omni"]
    cm = dq.Controller(system).collision.model
    for _ in range(20):
        centers = cm.place(system.random_configuration(rng))
        diff = centers[cm.i1] - centers[cm.i2]
        gaps = np.sqrt(np.einsum("ij,ij->i", diff, diff)) - cm.rsum
        assert np.allclose(cm.lower_bounds(), gaps, rtol=0, atol=1e-15)
        assert np.array_equal(cm.broad_phase(), np.flatnonzero(gaps < cm.config.d_i))
    ds = rng.uniform(-0.05, 0.3, size=40)
    ds[5] = ds[6]  # a tie keeps candidate order
    sel = closest_under(ds, 0.1, 7)
    order = np.argsort(ds, kind="stable")
    expected = order[ds[order] < 0.1][:7]
    assert np.array_equal(sel, expected)
    assert closest_under(ds, -1.0, 7).size == 0
