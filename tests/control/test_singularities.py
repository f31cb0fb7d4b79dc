"""Singularities of the bundled DH arms, and the controller driven through and into them.

The singular configurations are worked out from the DH tables of robots/generate.py and
checked through the smallest singular value of each arm's Jacobian ``JA`` (6 x n, in its root
frame):

- UR5 elbow: ``q3 = 0`` (upper arm and forearm in line, the arm stretched) or ``q3 = pi``
  (folded back): the wrist centre cannot move along the shoulder-wrist line.
- UR5 wrist: ``q5 = 0`` (or pi): the axes of joints 4 and 6 are parallel.
- UR5 stretched straight up (``q2 = -pi/2, q3 = 0, q4 = -pi/2, q5 = 0``): elbow and wrist at
  once, rank 3.
- SRS7 elbow: ``q4 = 0``: the 7-DOF arm stretched; redundancy cannot help, the radial
  direction is lost. SRS7 ``q2 = q4 = q6 = 0``: every pivot straight, rank 4. (Its wrist
  ``q6 = 0`` alone is *not* singular: the seventh joint makes up for it.)
- Both arms collinear: both UR5s stretched horizontally toward each other along one line
  (fixed bases, 1.92 m apart, tools 9 cm apart on the line). Neither arm can move its tool along
  the line, so the relative Jacobian ``JR`` loses a rank; mobile bases restore it.

In every case the controller must give finite velocities within the limits, and the task
error must not blow up while the arm passes through or stays at the singularity.

Collision avoidance is off in these runs (``collision=False``): they drive the tools toward
each other and stretch one arm over the other on purpose, to reach the singularity; the
collision limit has its own tests.
"""

import math
import re
import shutil

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.resources import robots_dir

UR5_STRAIGHT_UP = [0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0]


def sigma(robot, q_arm) -> np.ndarray:
    """Singular values of ``JA`` at ``q_arm``, largest first."""
    st = robot.new_state()
    robot.update(np.asarray(q_arm, float), st)
    return np.linalg.svd(st.J_arm, compute_uv=False)


def with_joint(q, j, value):
    q = np.array(q, float)
    q[j] = value
    return q


UR5_REGULAR = np.array([0.3, -1.2, 1.0, -0.8, 1.1, 0.4])
SRS7_REGULAR = np.array([0.3, 0.7, -0.4, 1.1, 0.5, 0.9, 0.2])

# (arm, q_arm, expected rank)
SINGULAR = {
    "ur5-elbow-stretched": ("ur5", with_joint(UR5_REGULAR, 2, 0.0), 5),
    "ur5-elbow-folded": ("ur5", with_joint(UR5_REGULAR, 2, np.pi), 5),
    "ur5-wrist": ("ur5", with_joint(UR5_REGULAR, 4, 0.0), 5),
    "ur5-straight-up": ("ur5", np.array(UR5_STRAIGHT_UP), 3),
    "srs7-elbow": ("srs7", with_joint(SRS7_REGULAR, 3, 0.0), 5),
    "srs7-all-straight": ("srs7", np.array([0.3, 0.0, -0.4, 0.0, 0.5, 0.0, 0.2]), 4),
}


@pytest.fixture(scope="module")
def arms():
    return {
        "ur5": dq.load_system("dual_ur5_omni", base="fixed").robot_a,
        "srs7": dq.load_system("ur5_srs7_omni", base="fixed").robot_b,
    }


@pytest.mark.parametrize("case", SINGULAR)
def test_singular_configurations_are_singular(arms, case):
    arm, q, rank = SINGULAR[case]
    s = sigma(arms[arm], q)
    assert s[rank - 1] > 1e-2 and np.all(s[rank:] < 1e-9), s


@pytest.mark.parametrize("arm", ["ur5", "srs7"])
def test_regular_configurations_are_not(arms, arm):
    q = UR5_REGULAR if arm == "ur5" else SRS7_REGULAR
    assert sigma(arms[arm], q)[-1] > 1e-2
    if arm == "srs7":  # the redundant arm's wrist alone is not singular
        assert sigma(arms[arm], with_joint(q, 5, 0.0))[-1] > 1e-2


def goal_errors(ctrl) -> tuple[float, float, float]:
    """Errors of the last step's pose to the goals given (not to the rate-limited targets
    the tasks track): reference position, relative position and relative rotation."""
    kin = ctrl.kin
    rel_goal = ctrl.relative_task.target.goal
    ref_goal = ctrl.reference_task.target.goal if ctrl.reference_task.active else None
    rel = rel_rot = ref = 0.0
    if rel_goal is not None:
        rel = float(np.linalg.norm(kin.p23 - rel_goal.translation))
        rel_rot = float(np.linalg.norm(pin.log3(rel_goal.rotation.T @ kin.R23)))
    if ref_goal is not None:
        ref = float(np.linalg.norm(kin.a.p_we - ref_goal.translation))
    return ref, rel, rel_rot


def run(system, ctrl, q, ticks):
    """Step ``ticks`` times; check finiteness and limits each tick. Returns q and a record.

    ``chatter`` is, per tick, the largest ``min(|dv_k|, |dv_k-1|)`` over the components whose
    change of velocity flips sign: ~0 for smooth motion and ramps, ``2a`` for a bang-bang
    oscillation of amplitude ``a``.
    """
    vlo, vhi = system.velocity_limits()
    lo, hi = system.position_limits()
    v_prev = np.zeros(system.nv)
    dv_prev = np.zeros(system.nv)
    rec = {"dv": [], "chatter": [], "ref": [], "rel": [], "rel_rot": [], "ok": []}
    for _ in range(ticks):
        v = ctrl.step(q)
        assert np.all(np.isfinite(v)) and np.all(v <= vhi) and np.all(v >= vlo)
        dv = v - v_prev
        rec["dv"].append(np.abs(dv).max())
        # Chatter: the change of v flips sign from one tick to the next (a ramp does not).
        rec["chatter"].append(
            np.where(dv * dv_prev < 0, np.minimum(abs(dv), abs(dv_prev)), 0).max()
        )
        dv_prev = dv
        ref, rel, rel_rot = goal_errors(ctrl)
        rec["ref"].append(ref)
        rec["rel"].append(rel)
        rec["rel_rot"].append(rel_rot)
        rec["ok"].append(ctrl.last.solver_ok)
        v_prev = v
        q = system.integrate(q, v, ctrl.dt)
        assert np.all(q <= hi + 1e-12) and np.all(q >= lo - 1e-12)
    return q, {k: np.array(x) for k, x in rec.items()}


@pytest.mark.parametrize(("joint", "name"), [(4, "wrist q5"), (2, "elbow q3")])
def test_driving_arm_a_through_a_singularity(systems, joint, name):
    """A's target is its own pose with ``q_joint = -0.15`` from ``+0.15``: the straight path
    passes the singular ``q_joint = 0``."""
    system = systems["dual_ur5_omni", "fixed"]
    j = system.q_arm_a.start + joint
    q = with_joint(system.neutral(), j, 0.15)
    goal = with_joint(q, j, -0.15)
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_reference_target(system.reference_pose(goal))
    ctrl.set_relative_target(system.relative_pose(goal))
    q, rec = run(system, ctrl, q, 1500)
    assert rec["ok"].all()
    # The error grows at most a few cm while the arm crosses, then falls well below its start.
    assert rec["ref"].max() < rec["ref"][0] + 0.05, name
    assert rec["ref"][-1] < 0.25 * rec["ref"][0], name
    assert rec["rel"][-1] < 1e-3 and rec["rel_rot"][-1] < 1e-2, name
    assert rec["chatter"].max() < 0.2, name  # bang-bang at the limits would be ~6 rad/s


def test_arm_stretched_straight_toward_an_unreachable_target_settles(systems):
    """A's reference target 0.6 m beyond its reach, radially: the arm stretches toward the
    elbow singularity and stops there, damped, instead of chattering."""
    system = systems["dual_ur5_omni", "fixed"]
    q = system.neutral()
    T = system.reference_pose(q)
    root = system.robot_a.mount_p + np.array([0.0, 0.0, 0.089159])  # A's shoulder (base at 0)
    radial = T.translation - root
    radial[2] = 0.0
    radial /= np.linalg.norm(radial)
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_reference_target(pin.SE3(T.rotation, T.translation + 0.6 * radial))
    q, rec = run(system, ctrl, q, 2000)
    assert rec["ok"].all()
    assert np.all(np.diff(rec["ref"]) <= 1e-9)  # the error never grows
    assert rec["ref"][-1] < 0.6 - 0.25  # it got as close as the (stretched) arm allows
    assert rec["dv"][-500:].max() < 1e-2  # at rest near the singularity: no chatter
    assert sigma(system.robot_a, q[system.q_arm_a])[-1] < 0.05  # it is near-singular there
    assert rec["rel"][-1] < 1e-3  # and B kept the relative pose meanwhile


@pytest.mark.parametrize("preset", ["dual_ur5_omni", "ur5_srs7_omni"])
def test_arm_b_stretched_by_the_relative_target(systems, preset):
    """The relative target pulled 0.6 m away along B's arm: B stretches, A follows as far as
    both can; the error must not grow and the command must settle."""
    system = systems[preset, "fixed"]
    q = system.neutral()
    T = system.relative_pose(q)
    kin = system.new_kinematics()
    system.update(q, kin)
    away = kin.b.p_we - kin.b.p_w1  # from B's root toward its tool, in the world
    away[2] = 0.0
    away /= np.linalg.norm(away)
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_relative_target(pin.SE3(T.rotation, T.translation + kin.a.R_we.T @ (0.6 * away)))
    q, rec = run(system, ctrl, q, 2000)
    assert rec["ok"].all()
    assert rec["rel"].max() <= rec["rel"][0] + 1e-9
    assert rec["rel"][-1] < 0.6 - 0.1
    assert rec["dv"][-500:].max() < 1e-2


# -- both arms collinear -------------------------------------------------------------------


@pytest.fixture(scope="module")
def collinear_preset(tmp_path_factory):
    """Two UR5s on fixed bases 1.92 m apart, both stretched horizontally toward each other,
    tools on the line between the bases (9 cm apart), tool z up."""
    d = tmp_path_factory.mktemp("collinear")
    for f in robots_dir().glob("*.urdf"):
        shutil.copy(f, d)
    arm = dq.load_system(base="fixed").robot_a
    q_arm = np.array([np.pi, 0.0, 0.0, -np.pi / 2, np.pi / 2, 0.0])
    st = arm.new_state()
    arm.update(q_arm, st)
    q_arm[0] -= math.atan2(st.p_1e[1], st.p_1e[0])  # turn the tool onto the x axis
    reach = math.hypot(st.p_1e[0], st.p_1e[1])
    src = (robots_dir() / "dual_ur5_omni.toml").read_text()
    src = re.sub(r"q_neutral = \[.*\]", f"q_neutral = {q_arm.tolist()}", src)
    src = src.replace(
        "placement = [1.2, 0.0, 3.141592653589793]",
        f"placement = [{2 * reach + 0.09}, 0.0, 3.141592653589793]",
    )
    p = d / "collinear.toml"
    p.write_text(src)
    return p


def test_collinear_arms_make_the_relative_jacobian_singular(collinear_preset):
    fixed = dq.load_system(collinear_preset, base="fixed")
    q = fixed.neutral()
    assert sigma(fixed.robot_a, q[fixed.q_arm_a])[-1] < 1e-9
    s = np.linalg.svd(fixed.relative_jacobian(q), compute_uv=False)
    assert s[-1] < 1e-3 * s[0], s
    p = fixed.tool_pose(q).translation - fixed.reference_pose(q).translation
    assert abs(p[1]) < 1e-9 and abs(p[2]) < 1e-9 and 0.05 < p[0] < 0.15  # on one line
    omni = dq.load_system(collinear_preset, base="omni")
    s = np.linalg.svd(omni.relative_jacobian(omni.neutral()), compute_uv=False)
    assert s[-1] > 0.1 * s[0], s  # the bases can move along the line


def along_line(system, q, dx) -> pin.SE3:
    """The relative target moved by dx along the world line between the bases."""
    T = system.relative_pose(q)
    R02 = system.reference_pose(q).rotation
    return pin.SE3(T.rotation, T.translation + R02.T @ np.array([dx, 0.0, 0.0]))


@pytest.mark.parametrize("base", ["fixed", "omni"])
@pytest.mark.parametrize("dx", [-0.05, 0.05], ids=["together", "apart"])
def test_collinear_arms_stay_bounded(collinear_preset, base, dx):
    """At the singularity, tools 5 cm apart (reachable only by bending an elbow: the
    singular direction) or 5 cm together (beyond both arms' reach unless the bases move)."""
    system = dq.load_system(collinear_preset, base=base)
    q = system.neutral()
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_relative_target(along_line(system, q, dx))
    q, rec = run(system, ctrl, q, 1500)
    assert rec["ok"].all()
    assert rec["rel"].max() <= rec["rel"][0] + 1e-6  # never further from the target
    assert rec["chatter"].max() < 0.05  # damped: no bang-bang between ticks
    if base == "omni" or dx > 0:
        assert rec["rel"][-1] < 1e-3  # reached: the bases move, or an elbow bends
    else:
        assert rec["rel"][-1] > 0.04  # unreachable: it stays stretched, and calm
        assert rec["dv"][-500:].max() < 1e-3


def test_collinear_arms_approach_the_singularity_from_bent_elbows(collinear_preset):
    """Elbows bent by 0.3 rad; the tools 1 cm closer is just within reach (stretching both
    arms gains about 2 cm): reached, with the arms nearly straight."""
    system = dq.load_system(collinear_preset, base="fixed")
    q = system.neutral()
    for sl in (system.q_arm_a, system.q_arm_b):
        q[sl.start + 2] = 0.3
    ctrl = dq.Controller(system, dt=1e-3, collision=False)
    ctrl.set_relative_target(along_line(system, q, -0.01))
    q, rec = run(system, ctrl, q, 1500)
    assert rec["ok"].all()
    assert rec["chatter"].max() < 0.05
    assert rec["rel"][-1] < 1e-3


# Strict, so that a fix shows as XPASS (a failure) and this mark is taken off. Measured at
# 0fd913d: chatter up to 5.7 rad/s on 244 of 300 ticks from tick 56, the same with first-order
# tick motion (206 ticks): the tick motion is not the cause; the damping at the singularity is.
@pytest.mark.xfail(
    strict=True,
    reason="BUG: at dt=1e-2, with both arms stretched collinear and the tools asked 5 cm "
    "closer, joints 1 and 6 of both arms chatter at +-2.8 rad/s every tick (bang-bang); the "
    "LM damping does not remove it",
)
def test_collinear_arms_do_not_chatter_at_100_hz(collinear_preset):
    system = dq.load_system(collinear_preset, base="fixed")
    q = system.neutral()
    ctrl = dq.Controller(system, dt=1e-2, collision=False)
    ctrl.set_relative_target(along_line(system, q, -0.05))
    q, rec = run(system, ctrl, q, 300)
    assert rec["chatter"].max() < 0.5
