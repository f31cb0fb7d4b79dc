"""Vendor robots as they ship (example-robot-data): meshes found, the chain to the end-effector
driven and the rest locked, continuous joints, SRDFs, hulls, and bad input named.

Needs the ``robots`` extra (``pip install "dualarm-qp[robots]"``; the test extra pulls it in).
"""

import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.collision import CollisionModel
from dualarm_qp.control.limits import (
    CollisionLimit,
)
from dualarm_qp.errors import ConfigError
from dualarm_qp.resources import robots_dir
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.tools.verify import finite_difference_relative_jacobian
from dualarm_qp.urdf import robot_data_dir

DATA = robot_data_dir()
pytestmark = pytest.mark.skipif(
    DATA is None, reason="example-robot-data is missing: pip install 'dualarm-qp[robots]'"
)
REAL = tuple(  # two robots; one robot with two arms: tests/test_one_robot.py
    p["name"] for p in dq.preset_info() if p["extra"] == "robots" and not p["one_robot"]
)
ERD = "package://example-robot-data/robots"


@pytest.fixture(scope="module")
def real():
    return {(p, b): dq.load_system(p, base=b) for p in REAL for b in BASE_TYPES}


def test_the_real_presets_ship():
    assert {"panda_ur5_omni", "tiago_pair"} <= set(REAL)


@pytest.mark.parametrize("preset", REAL)
def test_only_the_chain_moves(real, preset):
    s = real[preset, "omni"]
    for r in (s.robot_a, s.robot_b):
        assert r.nq_arm == r.nv_arm  # continuous joints as unbounded revolute ones
        assert not any("finger" in n or "head" in n or "wheel" in n for n in r.joint_names)
    if preset == "panda_ur5_omni":
        assert s.nv == 3 + 7 + 3 + 6
        assert s.robot_a.locked == {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}
    if preset == "tiago_pair":
        assert s.robot_a.joint_names[0] == "torso_lift_joint" and s.robot_a.nv_arm == 8
        assert s.robot_a.root_link == "base_footprint"


@pytest.mark.parametrize("base", BASE_TYPES)
@pytest.mark.parametrize("preset", REAL)
def test_jacobians_against_finite_differences(real, preset, base):
    s = real[preset, base]
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = s.random_configuration(rng)
        fd = finite_difference_relative_jacobian(s, q)
        assert np.abs(s.relative_jacobian(q, "exact") - fd).max() < 1e-6
        if base == "fixed":  # eq. (13) as printed is exact without base motion
            assert np.abs(s.relative_jacobian(q, "paper") - fd).max() < 1e-6


def _circle(system, ticks=2500, dt=1e-3):
    """B's tool draws a 5 cm relative circle at 0.5 Hz with feed-forward; (RMS error, velocity
    violations, position violations)."""
    ctrl = dq.Controller(system, dt=dt)
    q = system.neutral()
    T0 = system.relative_pose(q)
    w, r = 2 * np.pi * 0.5, 0.05
    vlo, vhi = system.velocity_limits()
    lo, hi = system.position_limits()
    errs, vbad, qbad = [], 0, 0
    for k in range(ticks):
        t = k * dt
        p = r * np.array([np.cos(w * t) - 1, np.sin(w * t), 0.0])
        dp = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
        target = pin.SE3(T0.rotation, T0.translation + T0.rotation @ p)
        ctrl.set_relative_target(target, np.r_[T0.rotation @ dp, 0, 0, 0])
        v = ctrl.step(q)
        vbad += int(np.any(v > vhi) or np.any(v < vlo))
        q = system.integrate(q, v, dt)
        qbad += int(np.any(q > hi + 1e-12) or np.any(q < lo - 1e-12))
        if k > 500:  # after the target's first walk
            t1 = t + dt
            p1 = r * np.array([np.cos(w * t1) - 1, np.sin(w * t1), 0.0])
            goal = T0.translation + T0.rotation @ p1
            errs.append(np.linalg.norm(system.relative_pose(q).translation - goal))
    return float(np.sqrt(np.mean(np.square(errs)))), vbad, qbad


@pytest.mark.parametrize("preset", REAL)
def test_a_relative_circle_is_tracked_under_a_millimetre(real, preset):
    rms, vbad, qbad = _circle(real[preset, "omni"])
    # Measured: 8.4e-5 mm (both presets) with the shipped second-order tick motion, 0.0122 mm
    # with first-order rows; 2 um is well above the one and well below the other.
    assert rms < 2e-6 and vbad == 0 and qbad == 0, (rms, vbad, qbad)


def _through_the_wrist(system):
    """B's tool target 12 cm behind A's flange {2}: inside A's wrist."""
    T = system.relative_pose(system.neutral())
    return pin.SE3(T.rotation, np.array([0.0, 0.0, -0.12]))


@pytest.mark.parametrize("preset", REAL)
def test_dragging_through_the_other_arm(real, preset, drag_distances):
    system = real[preset, "omni"]
    d = drag_distances(system, _through_the_wrist(system), 250)
    cfg = CollisionLimit()
    cfg.bind(system)
    assert d[False].min() <= 0.0, "off: the arms must collide, or the test cannot fail"
    assert d[True].min() >= cfg.config.d_s - 3e-3, d[True].min()


@pytest.mark.parametrize("preset", REAL)
def test_hulls_contain_their_meshes_and_come_from_the_cache(real, preset, tmp_path, monkeypatch):
    import coal

    from dualarm_qp.geometry import hull_points

    system = real[preset, "fixed"]
    mesh = next(p for _, _, p in system.robot_a.source.meshes() if p.suffix.lower() == ".stl")
    monkeypatch.setenv("DUALARM_CACHE", str(tmp_path))
    from dualarm_qp.geometry import GeometryReport

    rep = GeometryReport()
    pts = hull_points(mesh, np.ones(3), rep)
    assert rep.hulls_built == 1 and rep.hulls_cached == 0
    again = hull_points(mesh, np.ones(3), rep)
    assert rep.hulls_cached == 1 and np.array_equal(pts, again)
    # Every vertex of the mesh is inside the hull (no face plane has it outside).
    bvh = coal.MeshLoader().load(str(mesh), np.ones(3))
    verts = np.asarray(bvh.vertices(), dtype=float)
    from scipy.spatial import ConvexHull

    eq = ConvexHull(pts).equations
    assert (verts @ eq[:, :3].T + eq[:, 3]).max() < 1e-9


def test_describe_names_the_joints_and_pairs(real):
    text = real["panda_ur5_omni", "omni"].describe()
    assert "panda_finger_joint1 = 0.02" in text and "by the SRDF" in text
    assert re.search(r"collision pairs: \d+ checked of \d+", text)


def test_tick_cost_with_collision_stays_in_budget_terms(real):
    """Not timed (timings are the bench's): the exact-distance work of a tick is bounded by the
    broad phase, here a few dozen pairs of the hundreds checked."""
    system = real["panda_ur5_omni", "omni"]
    ctrl = dq.Controller(system)
    ctrl.step(system.neutral())
    cm = ctrl.collision.model
    assert cm.n_exact <= 3 * ctrl.collision.config.max_pairs
    assert len(cm.pairs) < 200


# -- an arm no preset ships: Kinova's Jaco2, with three continuous joints ----------------------
def _preset(tmp_path: Path, a: str, b: str, extra: str = "") -> Path:
    text = f"""
name = "custom"
[robot_a]
{a}
base = "omni"
base_urdf = "{robots_dir() / "mobile_base.urdf"}"
mount = {{ xyz = [0.0, 0.0, 0.35] }}
[robot_b]
{b}
base = "omni"
placement = [1.1, 0.0, 3.141592653589793]
mount = {{ xyz = [0.0, 0.0, 0.35] }}
{extra}
"""
    p = tmp_path / "custom.toml"
    p.write_text(text)
    return p


UR5 = f'urdf = "{ERD}/ur_description/urdf/ur5_robot.urdf"\nee_frame = "tool0"'
JACO = f'urdf = "{ERD}/kinova_description/robots/kinova.urdf"\nee_frame = "j2s6s200_end_effector"'


def test_jaco2_with_continuous_joints_works_end_to_end(tmp_path):
    system = dq.load_system(
        _preset(tmp_path, UR5, JACO + "\nq_neutral = [0.0, 3.2, 1.5, 0.0, 2.0, 0.0]")
    )
    jaco = system.robot_b
    assert jaco.source.continuous == ["j2s6s200_joint_1", "j2s6s200_joint_4", "j2s6s200_joint_6"]
    assert jaco.nq_arm == jaco.nv_arm == 6
    lo, hi = system.position_limits()
    cont = [system.q_arm_b.start + jaco.joint_names.index(n) for n in jaco.source.continuous]
    assert np.all(np.isinf(lo[cont])) and np.all(np.isinf(hi[cont]))
    rng = np.random.default_rng(0)
    q = system.random_configuration(rng)
    assert np.all(np.isfinite(q))
    fd = finite_difference_relative_jacobian(system, q)
    assert np.abs(system.relative_jacobian(q) - fd).max() < 1e-6
    # A continuous joint turns past 2 pi and keeps its angle in q.
    v = np.zeros(system.nv)
    v[system.v_arm_b.start + jaco.joint_names.index("j2s6s200_joint_6")] = 1.0
    q2 = system.integrate(system.neutral(), v, 10.0)
    assert q2[cont[-1]] == pytest.approx(system.neutral()[cont[-1]] + 10.0)
    ctrl = dq.Controller(system, dt=1e-2)
    ctrl.step(system.neutral())
    assert ctrl.last.solver_ok and len(ctrl.collision.model.pairs) > 0


def test_a_joint_and_a_link_of_the_same_name(tmp_path):
    """ee_frame names the link (BODY frame); the collision scene still builds."""
    text = (robots_dir() / "ur5.urdf").read_text()
    text = text.replace('<joint name="joint6"', '<joint name="link6"')
    (tmp_path / "twin.urdf").write_text(text)
    arm = f'urdf = "{tmp_path / "twin.urdf"}"\nee_frame = "link6"'
    system = dq.load_system(_preset(tmp_path, arm, UR5))
    r = system.robot_a
    assert r.model.frames[r.ee_id].type == pin.BODY
    assert "link6" in r.joint_names
    cm = CollisionModel(system)
    assert cm.n_geom > 0
    T = system.relative_pose(system.neutral())
    assert np.all(np.isfinite(T.homogeneous))


# -- bad input: one ConfigError line naming the file and the key ---------------------------------
def _error(path: Path) -> str:
    with pytest.raises(ConfigError) as exc:
        system = dq.load_system(path)
        CollisionModel(system)  # meshes load with the collision geometry
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_a_missing_mesh_names_urdf_link_uri_and_folders(tmp_path):
    text = (DATA / "example-robot-data/robots/ur_description/urdf/ur5_robot.urdf").read_text()
    text = text.replace("collision/forearm.stl", "collision/no_such_forearm.stl")
    (tmp_path / "ur5_missing.urdf").write_text(text)
    arm = f'urdf = "{tmp_path / "ur5_missing.urdf"}"\nee_frame = "tool0"'
    msg = _error(_preset(tmp_path, arm, UR5))
    assert "ur5_missing.urdf" in msg and "forearm_link" in msg and "no_such_forearm.stl" in msg
    assert "searched" in msg and str(DATA) in msg


def test_an_unknown_locked_joint(tmp_path):
    arm = UR5 + "\nlocked_joints = { elbow = 0.0 }"
    msg = _error(_preset(tmp_path, arm, UR5))
    assert "custom.toml" in msg and "robot_a.locked_joints" in msg and "'elbow'" in msg


def test_an_unknown_group_state(tmp_path):
    panda = (
        f'urdf = "{ERD}/panda_description/urdf/panda.urdf"\nee_frame = "panda_hand_tcp"\n'
        f'srdf = "{ERD}/panda_description/srdf/panda.srdf"\nq_neutral = "home"'
    )
    msg = _error(_preset(tmp_path, panda, UR5))
    assert "panda.srdf" in msg and "q_neutral" in msg and "'home'" in msg and "default" in msg
    # The one it has loads, and is the start pose.
    ok = panda.replace('"home"', '"default"')
    system = dq.load_system(_preset(tmp_path, ok, UR5))
    assert system.robot_a.q_arm_neutral[1] == pytest.approx(-0.785398)


def test_a_malformed_srdf(tmp_path):
    (tmp_path / "bad.srdf").write_text("<robot name='x'><disable_collisions link1='a'/>")
    arm = UR5 + f'\nsrdf = "{tmp_path / "bad.srdf"}"'
    msg = _error(_preset(tmp_path, arm, UR5))
    assert "bad.srdf" in msg and "malformed SRDF" in msg and "robot_a" in msg


def test_a_root_link_that_is_not_an_ancestor(tmp_path):
    arm = UR5 + '\nroot_link = "tool0_nope"'
    msg = _error(_preset(tmp_path, arm, UR5))
    assert "robot_a.root_link" in msg and "tool0_nope" in msg
    tiago = (
        f'urdf = "{ERD}/tiago_description/robots/tiago.urdf"\nee_frame = "arm_tool_link"\n'
        'root_link = "head_2_link"'
    )
    msg = _error(_preset(tmp_path, tiago, UR5))
    assert "not an ancestor" in msg and "head_2_link" in msg and "root_link" in msg


def test_a_mesh_resolves_through_package_dirs_ros_path_and_ancestors(tmp_path, monkeypatch):
    """The four places, in order: the preset's package_dirs, ROS_PACKAGE_PATH, an ancestor
    folder named as the package, example-robot-data."""
    from dualarm_qp.urdf import resolve_uri

    pkg = tmp_path / "pkgs" / "my_arm"
    (pkg / "meshes").mkdir(parents=True)
    (pkg / "meshes" / "m.stl").write_text("solid m\nendsolid m\n")
    urdf = pkg / "urdf" / "a.urdf"
    urdf.parent.mkdir()
    uri = "package://my_arm/meshes/m.stl"
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    assert resolve_uri(uri, urdf) == (pkg / "meshes" / "m.stl").resolve()  # the ancestor
    other = tmp_path / "other" / "my_arm" / "meshes"
    other.mkdir(parents=True)
    (other / "m.stl").write_text("solid m\nendsolid m\n")
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "other"))
    assert resolve_uri(uri, urdf) == (other / "m.stl").resolve()  # ROS before the ancestor
    first = tmp_path / "first" / "my_arm" / "meshes"
    first.mkdir(parents=True)
    (first / "m.stl").write_text("solid m\nendsolid m\n")
    got = resolve_uri(uri, urdf, package_dirs=[tmp_path / "first"])
    assert got == (first / "m.stl").resolve()  # package_dirs first of all
    with pytest.raises(ConfigError, match="no_such"):
        resolve_uri("package://my_arm/no_such.stl", urdf, link="l1")
