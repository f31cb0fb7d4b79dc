"""One robot with two arms on a shared base and trunk: the bundled mobile_bimanual (always) and
the vendor TIAGo++, PR2 and Baxter (with the robots extra)."""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.collision import CollisionModel
from dualarm_qp.control.solvers import SOLVERS
from dualarm_qp.errors import ConfigError
from dualarm_qp.resources import robots_dir
from dualarm_qp.system import FORMS
from dualarm_qp.tools.verify import (
    finite_difference_reference_jacobian,
    finite_difference_relative_jacobian,
)

INFO = {p["name"]: p for p in dq.preset_info()}
ONE = ("mobile_bimanual", "tiago_dual", "pr2", "baxter")


def _system(name, base=None):
    if not INFO[name]["available"]:
        pytest.skip("example-robot-data is missing: pip install 'dualarm-qp[robots]'")
    return dq.load_system(name, base=base)


@pytest.fixture(scope="module")
def bimanual():
    return dq.load_system("mobile_bimanual")


def test_the_layout_has_each_shared_joint_once(bimanual):
    s = bimanual
    assert s.one_robot and s.shared == ["torso_lift_joint"]
    assert s.nv == 3 + 1 + 6 + 6 and s.nq == 3 + 1 + 6 + 6
    assert s.velocity_names[:4] == ["base.vx", "base.vy", "base.w_yaw", "torso_lift_joint"]
    assert s.velocity_names[4].startswith("A.") and s.velocity_names[-1].startswith("B.")
    assert list(s.v_index_a) == list(range(0, 10))
    assert list(s.v_index_b) == [0, 1, 2, 3, *range(10, 16)]
    text = s.describe()
    assert "one robot, two arms" in text and "torso_lift_joint" in text
    # Integration moves the shared joint once, exactly.
    v = np.zeros(s.nv)
    v[3] = 0.1
    q = s.integrate(s.neutral(), v, 0.5)
    assert q[3] == pytest.approx(s.neutral()[3] + 0.05)


@pytest.mark.parametrize("base", ["fixed", "omni", "diff_drive"])
@pytest.mark.parametrize("name", ONE)
def test_every_form_against_finite_differences_and_zero_shared_columns(name, base):
    s = _system(name, base)
    rng = np.random.default_rng(7)
    shared = np.r_[np.arange(s.nv)[s.v_base_a], np.arange(s.nv)[s.v_shared]]
    for _ in range(3):
        q = s.random_configuration(rng)
        fd = finite_difference_relative_jacobian(s, q)
        J = s.relative_jacobian(q, "exact")
        assert np.abs(J - fd).max() < 1e-6
        # A motion of the shared base and trunk moves both end points rigidly: 2T3 is blind.
        assert np.abs(J[:, shared]).max(initial=0.0) < 1e-9
        assert np.abs(fd[:, shared]).max(initial=0.0) < 1e-6
        for form in FORMS:  # every form composes, with the shared columns in both blocks
            assert np.all(np.isfinite(s.relative_jacobian(q, form)))
        assert (
            np.abs(s.reference_jacobian(q) - finite_difference_reference_jacobian(s, q)).max()
            < 1e-6
        )
    if shared.size:  # the reference task does use them
        assert np.abs(s.reference_jacobian(s.neutral())[:, shared]).max() > 0.1


# The circle's RMS error, measured: at most 1.2e-4 mm over the presets, hierarchies and solvers
# with the shipped second-order tick motion, 0.0117-0.0126 mm with first-order rows. 2 um is
# well above the first and well below the second.
CIRCLE_RMS = 2e-6


def _circle(system, hierarchy="weighted", solver="daqp", ticks=2000, dt=1e-3):
    ctrl = dq.Controller(system, dt=dt, hierarchy=hierarchy, solver=solver)
    q = system.neutral()
    T0 = system.relative_pose(q)
    w, r = 2 * np.pi * 0.5, 0.05
    vlo, vhi = system.velocity_limits()
    lo, hi = system.position_limits()
    errs, bad = [], 0
    for k in range(ticks):
        t = k * dt
        p = r * np.array([np.cos(w * t) - 1, np.sin(w * t), 0.0])
        dp = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
        target = pin.SE3(T0.rotation, T0.translation + T0.rotation @ p)
        ctrl.set_relative_target(target, np.r_[T0.rotation @ dp, 0, 0, 0])
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        bad += int(np.any(v > vhi) or np.any(v < vlo))
        q = system.integrate(q, v, dt)
        bad += int(np.any(q > hi + 1e-12) or np.any(q < lo - 1e-12))
        if k > 500:
            t1 = t + dt
            p1 = r * np.array([np.cos(w * t1) - 1, np.sin(w * t1), 0.0])
            goal = T0.translation + T0.rotation @ p1
            errs.append(np.linalg.norm(system.relative_pose(q).translation - goal))
    return float(np.sqrt(np.mean(np.square(errs)))), bad


@pytest.mark.parametrize("name", ONE)
def test_a_relative_circle_is_tracked_under_a_millimetre(name):
    rms, bad = _circle(_system(name))
    assert rms < CIRCLE_RMS and bad == 0, (rms, bad)


@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_every_hierarchy_and_solver(bimanual, hierarchy, solver):
    rms, bad = _circle(bimanual, hierarchy, solver, ticks=900)
    assert rms < CIRCLE_RMS and bad == 0, (rms, bad)


@pytest.mark.parametrize("name", ONE)
def test_dragging_one_tool_through_the_other_arm(name, drag_distances):
    system = _system(name)
    T = system.relative_pose(system.neutral())
    target = pin.SE3(T.rotation, np.array([0.0, 0.0, -0.12]))  # inside A's wrist
    d = {on: dist.min() for on, dist in drag_distances(system, target, 300).items()}
    assert d[False] <= 0.0, "off: the arms must collide, or the test cannot fail"
    assert d[True] >= 0.02 - 3e-3, d[True]


@pytest.mark.parametrize("name", ["mobile_bimanual", "pr2", "tiago_dual"])
def test_a_reference_out_of_reach_drives_the_base_and_the_lift(name):
    """A's end-effector asked 1 m ahead and 0.2 m up: beyond the arms, so the shared base and
    trunk (which the relative task cannot see) carry it there, with the relative pose held."""
    system = _system(name)
    ctrl = dq.Controller(system, dt=1e-2)
    q = system.neutral()
    T02 = system.reference_pose(q)
    goal = pin.SE3(T02.rotation, T02.translation + np.array([1.0, 0.0, 0.2]))
    T23 = system.relative_pose(q)
    ctrl.set_relative_target(T23)
    ctrl.set_reference_target(goal)
    for _ in range(800):
        v = ctrl.step(q)
        assert ctrl.last.solver_ok, ctrl.last.message
        q = system.integrate(q, v, 1e-2)
    assert np.linalg.norm(system.reference_pose(q).translation - goal.translation) < 0.01
    assert np.linalg.norm(system.relative_pose(q).translation - T23.translation) < 1e-3
    base_moved = np.linalg.norm(q[:2] - system.neutral()[:2])
    lift_moved = abs(q[system.q_shared][0] - system.neutral()[system.q_shared][0])
    assert base_moved > 0.3 and lift_moved > 0.01, (base_moved, lift_moved)


def test_pairs_cover_the_arms_the_trunk_and_the_base(bimanual):
    cm = CollisionModel(bimanual)
    names = {frozenset(p) for p in cm.pair_names(range(len(cm.pairs)))}
    assert frozenset(("A.a_link6", "B.b_link6")) in names  # arm against arm
    assert frozenset(("A.torso_link", "B.b_link4")) in names  # B's arm against the trunk
    assert frozenset(("A.base", "B.b_link6")) in names  # and the base
    assert frozenset(("A.a_link2", "A.a_link6")) in names  # each arm against itself
    assert not any(n.startswith("B.base") or n.startswith("B.torso") for p in names for n in p)
    # Adjacent across the chains: B's first link hangs on the trunk.
    assert frozenset(("A.torso_link", "B.b_link1")) not in names


def test_bad_one_robot_presets(tmp_path):
    src = (robots_dir() / "mobile_bimanual.toml").read_text()
    src = src.replace('urdf = "bimanual.urdf"', f'urdf = "{robots_dir() / "bimanual.urdf"}"')
    src = src.replace(
        'base_urdf = "mobile_base.urdf"', f'base_urdf = "{robots_dir() / "mobile_base.urdf"}"'
    )

    def err(text):
        p = tmp_path / "p.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as e:
            dq.load_system(p)
        return str(e.value)

    assert "robot.b" in err(
        src.replace('[robot.b]                # the tool end point\nee_frame = "tool_b"', "")
    )
    assert "robot.b.ee_frame" in err(src.replace('ee_frame = "tool_b"', 'ee_frame = "a_link3"'))
    both = src + '\n[robot_a]\nurdf = "x"\nee_frame = "y"\n'
    assert "not both" in err(both)
    assert "robot.q_neutral" in err(
        src.replace("torso_lift_joint = 0.15,", "torso_lift_joint = nan,")
    )
