"""The relative Jacobian against finite differences and against a combined Pinocchio model."""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.robot import BASE_TYPES as BASES
from dualarm_qp.system import composed_relative_jacobian
from dualarm_qp.tools.bench_runners import _prefixed  # names both robots' joints apart in one tree
from dualarm_qp.tools.verify import (
    finite_difference_reference_jacobian,
    finite_difference_relative_jacobian,
)

PRESETS = tuple(  # bundled two-robot presets (one robot with two arms: test_one_robot.py)
    p["name"] for p in dq.preset_info() if p["extra"] is None and not p["one_robot"]
)

CASES = [(p, b) for p in PRESETS for b in BASES]


def yaw_columns(system):
    cols = []
    for r, sl in ((system.robot_a, system.v_base_a), (system.robot_b, system.v_base_b)):
        if r.base.nv:
            cols.append(sl.stop - 1)  # yaw rate is the last base coordinate
    return cols


@pytest.mark.parametrize(("preset", "base"), CASES)
def test_exact_form_matches_finite_differences(systems, rng, preset, base):
    system = systems[preset, base]
    for _ in range(25):
        q = system.random_configuration(rng)
        J_fd = finite_difference_relative_jacobian(system, q)
        J = system.relative_jacobian(q, form="exact")
        assert J.shape == (6, system.nv)
        assert np.abs(J - J_fd).max() < 1e-6


@pytest.mark.parametrize(("preset", "base"), CASES)
def test_fast_exact_form_equals_the_block_by_block_composition(systems, rng, preset, base):
    """The tick's one-product JR (from the whole-body Jacobians W) is eq. 13 multiplied out."""
    system = systems[preset, base]
    kin = system.new_kinematics("exact")
    for _ in range(10):
        system.update(system.random_configuration(rng), kin)
        composed = composed_relative_jacobian(system, kin, "exact")
        assert np.abs(kin.JR - composed).max() < 1e-12


@pytest.mark.parametrize(("preset", "base"), CASES)
def test_reference_jacobian_matches_finite_differences(systems, rng, preset, base):
    system = systems[preset, base]
    for _ in range(10):
        q = system.random_configuration(rng)
        J_fd = finite_difference_reference_jacobian(system, q)
        assert np.abs(system.reference_jacobian(q) - J_fd).max() < 1e-6


@pytest.mark.parametrize("preset", PRESETS)
def test_paper_form_equals_exact_form_for_fixed_bases(systems, rng, preset):
    system = systems[preset, "fixed"]
    for _ in range(10):
        q = system.random_configuration(rng)
        assert np.allclose(
            system.relative_jacobian(q, "paper"), system.relative_jacobian(q, "exact"), atol=1e-12
        )


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("base", ["omni", "diff_drive"])
def test_printed_eq13_is_wrong_exactly_in_the_base_yaw_columns(systems, rng, preset, base):
    system = systems[preset, base]
    yaw = yaw_columns(system)
    others = [i for i in range(system.nv) if i not in yaw]
    for _ in range(10):
        q = system.random_configuration(rng)
        J_fd = finite_difference_relative_jacobian(system, q)
        J_paper = system.relative_jacobian(q, "paper")
        # Every non-yaw column is exact ...
        assert np.abs(J_paper[:, others] - J_fd[:, others]).max() < 1e-6
        # ... and each yaw column is off by the missing lever arm, order 0.1 to 1 m/rad.
        for c in yaw:
            assert np.abs(J_paper[:3, c] - J_fd[:3, c]).max() > 1e-2
            assert np.allclose(J_paper[3:, c], J_fd[3:, c], atol=1e-6)  # angular rows agree


@pytest.mark.parametrize(("preset", "base"), CASES)
def test_no_wrench_form_is_wrong_exactly_when_A_rotates(systems, rng, preset, base):
    system = systems[preset, base]
    for _ in range(10):
        q = system.random_configuration(rng)
        J_fd = finite_difference_relative_jacobian(system, q)
        J0 = system.relative_jacobian(q, "no_wrench")
        w_A = np.linalg.norm(system.reference_jacobian(q)[3:], axis=0)  # does column rotate {2}?
        p23 = system.relative_pose(q).translation
        for c in range(system.nv):
            err = np.abs(J0[:, c] - J_fd[:, c]).max()
            if w_A[c] < 1e-12:
                assert err < 1e-6, f"column {c} moves A's end-effector without rotating it"
            else:
                # The missing term is exactly S(2p3) 2w2 on the linear rows (eq. 1).
                w2 = system.reference_pose(q).rotation.T @ system.reference_jacobian(q)[3:, c]
                missing = np.cross(p23, w2)
                assert np.allclose(J_fd[:3, c] - J0[:3, c], missing, atol=1e-6)
                if np.linalg.norm(missing) > 1e-3:
                    assert err > 1e-4


def test_section_3_1_claim_JR_JR0T_is_not_zero(systems, rng):
    system = systems["dual_ur5_omni", "fixed"]
    checked = 0
    while checked < 50:
        q = system.random_configuration(rng)
        JA, JB = system.arm_jacobians(q)
        if min(np.linalg.svd(JA)[1].min(), np.linalg.svd(JB)[1].min()) < 1e-3:
            continue  # the claim is for full-rank arms
        JR = system.relative_jacobian(q, "exact")
        JR0 = system.relative_jacobian(q, "no_wrench")
        assert np.linalg.matrix_rank(JR) == 6 and np.linalg.matrix_rank(JR0) == 6
        assert np.abs(JR @ JR0.T).max() > 1e-3
        # Hence a self-motion of JR that JR0 sees as motion:
        null_JR = np.linalg.svd(JR)[2][6:].T
        assert np.abs(JR0 @ null_JR).max() > 1e-3
        checked += 1


# -- an independent cross-check: both robots in one Pinocchio tree ------------------------


def combined_model(system):
    """One tree: a planar joint per mobile base, each arm appended at its mount."""
    model = pin.Model()
    for tag, robot in (("A_", system.robot_a), ("B_", system.robot_b)):
        x, y, yaw = robot.base.placement
        world_base = pin.SE3(pin.utils.rpyToMatrix(0, 0, yaw), np.array([x, y, 0.0]))
        if robot.base.nv:
            jid = model.addJoint(0, pin.JointModelPlanar(), pin.SE3.Identity(), tag + "base")
            parent_frame = model.addFrame(
                pin.Frame(tag + "mount", jid, 0, robot.mount, pin.FrameType.OP_FRAME)
            )
            model = pin.appendModel(
                model, _prefixed(robot.model, tag), parent_frame, pin.SE3.Identity()
            )
        else:
            model = pin.appendModel(model, _prefixed(robot.model, tag), 0, world_base * robot.mount)
    return model


def to_combined(system, model, q, v):
    """Map our q, v to the combined model's (planar: q = x, y, cos, sin; v = body vx, vy, w)."""
    qc, vc = np.zeros(model.nq), np.zeros(model.nv)
    parts = (
        ("A_", system.robot_a, system.q_slice_a, slice(0, system.robot_a.nv)),
        ("B_", system.robot_b, system.q_slice_b, slice(system.robot_a.nv, system.nv)),
    )
    for tag, robot, qs, vs in parts:
        qr, vr = q[qs], v[vs]
        nb, nvb = robot.base.nq, robot.base.nv
        if nvb:
            j = model.joints[model.getJointId(tag + "base")]
            x, y, yaw = qr[:3]
            qc[j.idx_q : j.idx_q + 4] = [x, y, np.cos(yaw), np.sin(yaw)]
            vb = vr[:3] if nvb == 3 else np.array([vr[0], 0.0, vr[1]])
            vc[j.idx_v : j.idx_v + 3] = vb
        for k, name in enumerate(robot.joint_names):
            j = model.joints[model.getJointId(tag + name)]
            qc[j.idx_q] = qr[nb + k]
            vc[j.idx_v] = vr[nvb + k]
    return qc, vc


@pytest.mark.parametrize(("preset", "base"), CASES)
def test_composed_jacobian_equals_combined_model(systems, rng, preset, base):
    system = systems[preset, base]
    model = combined_model(system)
    data = model.createData()
    fa = model.getFrameId("A_" + system.robot_a.ee_frame)
    fb = model.getFrameId("B_" + system.robot_b.ee_frame)
    for _ in range(10):
        q = system.random_configuration(rng)
        qc, _ = to_combined(system, model, q, np.zeros(system.nv))
        pin.computeJointJacobians(model, data, qc)
        pin.updateFramePlacements(model, data)
        T2, T3 = data.oMf[fa], data.oMf[fb]
        # Same poses from the two models.
        T23 = T2.actInv(T3)
        assert np.allclose(T23.homogeneous, system.relative_pose(q).homogeneous, atol=1e-10)
        J2 = pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
        J3 = pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED)
        R20 = T2.rotation.T
        r = T3.translation - T2.translation
        J_rel = np.vstack([R20 @ (J3[:3] - J2[:3] + pin.skew(r) @ J2[3:]), R20 @ (J3[3:] - J2[3:])])
        J = system.relative_jacobian(q, "exact")
        # Compare column by column through the velocity map.
        for i in range(system.nv):
            e = np.zeros(system.nv)
            e[i] = 1.0
            _, vc = to_combined(system, model, q, e)
            assert np.allclose(J_rel @ vc, J[:, i], atol=1e-10), f"column {i}"


def test_swapping_robot_b_changes_nv_and_nothing_else(systems):
    s6, s7 = systems["dual_ur5_omni", "omni"], systems["ur5_srs7_omni", "omni"]
    assert (s6.nv, s7.nv) == (18, 19)
    assert s7.relative_jacobian(s7.neutral()).shape == (6, 19)


@pytest.mark.parametrize("preset", PRESETS)
def test_neutral_is_the_paper_start_pose(systems, preset):
    system = systems[preset, "omni"]
    q = system.neutral()
    lo, hi = system.position_limits()
    assert np.all((q >= lo) & (q <= hi))
    T23 = system.relative_pose(q)
    assert np.allclose(T23.translation, [0, 0, 0.24], atol=1e-5)
    assert np.allclose(T23.rotation[:, 2], [0, 0, -1], atol=1e-5)  # tools face each other
    # A's end-effector at [0.5, 0, 0.4] in A's arm root {1}, facing forward (+x).
    k = system.new_kinematics()
    system.update(q, k)
    assert np.allclose(k.a.p_1e, [0.5, 0.0, 0.4], atol=1e-5)
    assert np.allclose(k.a.R_1e[:, 2], [1, 0, 0], atol=1e-5)


def test_sizes_and_limits(systems, rng):
    system = systems["dual_ur5_omni", "diff_drive"]
    assert (system.nq, system.nv) == (18, 16)
    lo, hi = system.position_limits()
    assert lo.shape == hi.shape == (18,) and np.isinf(lo[:3]).all()
    vlo, vhi = system.velocity_limits()
    assert vlo.shape == (16,) and np.allclose(vhi[:2], [0.5, 1.0]) and np.allclose(vhi[2:8], 3.15)
    q = system.random_configuration(rng)
    assert np.all((q >= lo) & (q <= hi))


def test_dimension_and_nan_errors_name_the_argument(systems):
    system = systems["dual_ur5_omni", "omni"]
    with pytest.raises(ValueError, match="'q'.*shape"):
        system.relative_pose(np.zeros(5))
    q = system.neutral()
    q[4] = np.nan
    with pytest.raises(ValueError, match="'q'.*non-finite"):
        system.relative_jacobian(q)
    with pytest.raises(ValueError, match="'v'.*shape"):
        system.integrate(system.neutral(), np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="'form'"):
        system.relative_jacobian(system.neutral(), form="bogus")
    with pytest.raises(dq.DualArmError):
        system.integrate(system.neutral(), np.full(system.nv, np.inf), 0.01)


def test_describe_reads_as_english_for_every_base_type():
    for base, phrase in (("omni", "on an omni base"), ("fixed", "on a fixed base")):
        text = dq.load_system(base=base).describe(collision=False)
        assert phrase in text and " a omni " not in text, text
