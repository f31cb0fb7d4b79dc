"""MuJoCo physics behind the controller (dualarm_qp.plants.mujoco; the sim extra)."""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.controller import Controller
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.plants.registry import make_plant
from dualarm_qp.resources import scenarios_dir
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.tools.scenario import STATUSES, Scenario

mujoco = pytest.importorskip("mujoco", reason="the MuJoCo plant needs the sim extra (mujoco)")
from dualarm_qp.plants.mujoco import MujocoPlant  # noqa: E402

PRESETS = {p["name"]: p for p in dq.preset_info()}


def _hand_poses(plant):
    return plant._site_pose("A")[0], plant._site_pose("B")[0]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_builds_with_the_controllers_kinematics(preset):
    """Every preset loads (DAE meshes too: the plant needs none), and MuJoCo puts both end
    points where Pinocchio does, for every base type, to machine precision. A preset whose
    extra is not installed is skipped, named in the test log."""
    rng = np.random.default_rng(7)
    info = PRESETS[preset]
    if not info["available"]:
        pytest.skip(f"preset {preset!r} needs the {info['extra']!r} extra")
    for base in BASE_TYPES if not info["one_robot"] else (None,):
        system = dq.load_system(preset, base=base)
        plant = MujocoPlant(system, dt=0.002)
        worst = 0.0
        for _ in range(5):
            q = system.random_configuration(rng)
            plant.reset(q)
            T_a, T_b = _hand_poses(plant)
            for T, T_pin in ((T_a, system.reference_pose(q)), (T_b, system.tool_pose(q))):
                worst = max(worst, np.abs(pin.log6(T.actInv(T_pin)).vector).max())
            q_read, v_read, _ = plant.read()
            assert np.allclose(q_read, q, atol=1e-12) and not v_read.any()
        assert worst < 1e-9, (preset, base, worst)


@pytest.mark.parametrize("base", BASE_TYPES)
def test_holds_still_under_gravity(base):
    """Zero command for 1 s: the drives' gravity compensation and servos hold the arms."""
    system = dq.load_system("dual_ur5_omni", base=base)
    plant = MujocoPlant(system, dt=0.002)
    q0 = system.neutral()
    plant.send(np.zeros(system.nv))
    for _ in range(500):
        plant.advance(0.002)
    q, v, t = plant.read()
    assert t == pytest.approx(1.0)
    assert np.abs(q - q0).max() < 1e-6 and np.abs(v).max() < 1e-5
    assert plant.saturations == 0 and plant.fault is None


def _both(name, duration, **options):
    sc = Scenario.load(scenarios_dir() / f"{name}.toml")
    sc = dataclasses.replace(sc, duration=duration)
    var = sc.variants[0].name
    kin = sc.run([var]).runs[var]
    mj = sc.with_plant("mujoco", options).run([var]).runs[var]
    return kin, mj


def test_stiff_servos_agree_with_the_kinematic_plant():
    """handover_omni's first 4 s (arms and omni bases moving) with 75 Hz servos: every joint
    and base coordinate within 1e-3 of the kinematic run (measured 2.0e-4), the relative task
    as tight (measured 0.022 mm max vs 0.013 mm)."""
    kin, mj = _both("handover_omni", 4.0, servo_hz=75.0)
    assert np.abs(kin.log.q - mj.log.q).max() < 1e-3
    assert mj.metrics["relative_position_max_mm"] < 0.05
    assert mj.metrics["torque_saturations"] == 0
    assert mj.metrics["plant"] == "mujoco" and kin.metrics["plant"] == "kinematic"
    assert kin.metrics["velocity_tracking_rms"] == 0.0 < mj.metrics["velocity_tracking_rms"]


def test_relative_circle_under_gravity_with_default_gains():
    """paper_mobile: the 0.1 m relative circle while both omni bases drive and turn, MuJoCo
    with gravity and the default 20 Hz servos: within 0.5 mm (measured 0.12 mm max,
    0.028 mm RMS; the kinematic plant 0.004 mm)."""
    kin, mj = _both("paper_mobile", 10.0)
    assert mj.metrics["relative_position_max_mm"] < 0.5
    assert mj.metrics["relative_position_rms_mm"] < 0.1
    assert kin.metrics["relative_position_max_mm"] < mj.metrics["relative_position_max_mm"]
    assert mj.metrics["torque_saturations"] == 0
    assert mj.metrics["solver_failures"] == 0


def test_diff_drive_does_not_slide_sideways():
    """diffdrive_turn: the bases turn while the arms work; the wheels' lateral grip keeps the
    sideways slip under 1 mm/s (and the commanded velocity has no sideways part)."""
    sc = Scenario.load(scenarios_dir() / "diffdrive_turn.toml")
    sc = dataclasses.replace(sc, duration=6.0).with_plant("mujoco")
    slips, plants = [], []
    make = sc.make_plant

    def recording():
        p = make()
        plants.append(p)
        advance = p.advance

        def advance_and_record(dt):
            advance(dt)
            slips.append(np.abs(p.lateral_slip).max())

        p.advance = advance_and_record
        return p

    sc.make_plant = recording
    run = sc.run([sc.variants[0].name]).runs[sc.variants[0].name]
    assert run.metrics["base_a_yaw_change_deg"] > 30  # it did turn
    assert max(slips) < 1e-3
    assert run.metrics["relative_position_max_mm"] < 0.5


def test_torque_limits_clip_and_are_counted():
    """A 3 rad/s step on A's shoulder asks the servo for far more than the URDF's 150 N m:
    the torque stays at the limit, and the ticks at it are counted (by joint, too)."""
    system = dq.load_system("dual_ur5_omni", base="fixed")
    plant = MujocoPlant(system, dt=0.001)
    v = np.zeros(system.nv)
    v[system.velocity_names.index("A.joint2")] = 3.0
    plant.send(v)
    dof = plant._arm_dadr[plant.joint_names.index("A.joint2")]
    peak = 0.0
    for _ in range(50):
        plant.advance(0.001)
        peak = max(peak, abs(plant.data.qfrc_actuator[dof]))
    assert plant.saturations > 0
    assert plant.saturation_counts[plant.joint_names.index("A.joint2")] > 0
    assert peak <= 150.0 + 1e-6 and peak > 149.0


def test_divergence_is_a_fault_and_the_loop_stops_safely():
    system = dq.load_system("dual_ur5_omni", base="fixed")
    plant = MujocoPlant(system, dt=0.001)
    plant.data.qvel[:] = 1e300  # what an exploding simulation looks like
    plant.advance(0.001)
    assert plant.fault is not None and "diverged" in plant.fault
    q, _, _ = plant.read()
    assert np.isfinite(q).all()  # the last good state, not NaN
    ctrl = Controller(system, dt=0.001)
    ctrl.set_relative_target(system.relative_pose(q))
    v = ctrl.stop(q, plant.fault)
    assert not v.any() and ctrl.last.status == "plant_fault" and "diverged" in ctrl.last.message
    assert "plant_fault" in STATUSES


def test_one_robot_shares_its_trunk():
    """mobile_bimanual: one base, one trunk joint, two arms: the trunk is one MuJoCo joint,
    driven once, and a hand-over runs within its kinematic figure."""
    system = dq.load_system("mobile_bimanual")
    plant = MujocoPlant(system, dt=0.002)
    names = plant.joint_names
    assert len(names) == len(set(names)) == system.nv - system.robot_a.base.nv
    for shared in system.shared:
        assert names.count(shared) == 1
    kin, mj = _both("handover_bimanual", 3.0)
    assert np.abs(kin.log.q - mj.log.q).max() < 5e-3
    assert mj.metrics["relative_position_max_mm"] < 0.5


@pytest.mark.parametrize(
    "option, value, match",
    [
        ("servo_hz", 0.0, "servo_hz"),
        ("servo_hz", 500.0, "servo_hz"),
        ("physics_hz", -1.0, "physics_hz"),
        ("base_mass", "heavy", "base_mass"),
        ("gravity", "yes", "gravity"),
        ("armature", -0.1, "armature"),
        ("joint_limits", 1, "joint_limits"),
        ("unlimited_joints", "A.joint6", "unlimited_joints"),
        ("unlimited_joints", ["A.joint9"], "A.joint9"),
        ("held_object", {"mass": 1.0, "colour": "red"}, "colour"),
        ("held_object", {"mass": 0.0}, "held_object.mass"),
        ("held_object", {"size": [0.1, 0.1]}, "held_object.size"),
        ("held_object", {"grasp": "glued"}, "held_object.grasp"),
        ("held_object", {"grasp_stiffness": [1e4, -1.0]}, "grasp_stiffness"),
        ("weld_timeconst", 1e-5, "weld_timeconst"),
    ],
)
def test_bad_options_are_named(option, value, match):
    system = dq.load_system("dual_ur5_omni", base="fixed")
    with pytest.raises(DualArmError, match=match):
        MujocoPlant(system, dt=0.002, **{option: value})


def test_wrong_dt_and_bad_command_are_named():
    system = dq.load_system("dual_ur5_omni", base="fixed")
    plant = make_plant("mujoco", system, 0.002)
    with pytest.raises(DualArmError, match="argument 'dt'"):
        plant.advance(0.001)
    with pytest.raises(DualArmError, match="argument 'v'"):
        plant.send(np.full(system.nv, np.inf))


def test_bad_plant_option_in_a_scenario_names_file_and_key(tmp_path):
    path = tmp_path / "s.toml"
    text = (scenarios_dir() / "held_box.toml").read_text()
    path.write_text(text.replace("joint_limits = false", "joint_limits = false\nservo_hz = -3"))
    with pytest.raises(ConfigError) as info:
        Scenario.load(path).run()
    assert str(path) in str(info.value) and "plant_options" in str(info.value)
    assert "servo_hz" in str(info.value)


# -- the held box --------------------------------------------------------------------------
def _held(duration, rev_s=3.0):
    sc = Scenario.load(scenarios_dir() / "held_box.toml")
    spins = [dataclasses.replace(sc.spins[0], rev_s=rev_s)]
    return dataclasses.replace(sc, duration=duration, spins=spins)


def test_held_box_at_rest_feels_its_own_weight_only():
    """Zero command, the box held: the two hands' wrenches balance its weight, with no squeeze
    (internal force ~0) and an internal torque of the order of the bending moment of a beam
    on two pins, (m g / 2)(L / 2) sin(phi) for mass m held L apart, its axis at phi from the
    vertical (the pads' rotational springs take a share: measured 1.06x). The welds' rows
    are the first 12 of MuJoCo's."""
    sc = _held(1.0)
    q0, _, _ = sc.start_configuration()
    plant = sc.make_plant()
    plant.reset(q0)
    plant.send(np.zeros(sc.system.nv))
    for _ in range(500):
        plant.advance(sc.dt)
    d = plant.data
    assert (d.efc_type[:12] == mujoco.mjtConstraint.mjCNSTR_EQUALITY).all()
    assert list(d.efc_id[:12]) == [plant._welds[0]] * 6 + [plant._welds[1]] * 6
    T_a, T_b = _hand_poses(plant)
    L = np.linalg.norm(T_a.translation - T_b.translation)
    axis = (T_b.translation - T_a.translation) / L
    m = sc.held_object["mass"]
    bending = 0.5 * m * 9.81 * 0.5 * L * np.linalg.norm(np.cross(axis, [0.0, 0.0, 1.0]))
    f, tau = plant.internal_wrench[:3], plant.internal_wrench[3:]
    assert np.linalg.norm(f) < 0.05  # 0.5 % of the weight (measured 0.02 N, still settling)
    assert 0.9 * bending < np.linalg.norm(tau) < 1.2 * bending
    # The two hands carry the weight between them: no net torque about the box's centre.
    w_a, w_b = plant.object_wrenches
    R = plant.data.xmat[plant._box_body].reshape(3, 3)
    assert R @ (w_a[:3] + w_b[:3]) == pytest.approx([0.0, 0.0, m * 9.81], abs=0.01)
    assert np.linalg.norm(w_a[3:] + w_b[3:]) < 1e-3


def test_held_box_internal_wrench_with_and_without_psi():
    """held_box at 3 rev/s (3 s: the spin at full speed from 1 s): with Psi the internal force
    stays small (measured 2.9 N RMS), without Psi it is over 10x larger (measured ~50x),
    and the relative error with it."""
    runs = _held(3.0).run().runs
    w, wo = runs["with_psi"].metrics, runs["without_psi"].metrics
    assert w["internal_force_rms_n"] < 10.0
    assert wo["internal_force_rms_n"] > 10.0 * w["internal_force_rms_n"]
    assert wo["relative_position_rms_mm"] > 10.0 * w["relative_position_rms_mm"]
    assert w["torque_saturations"] == 0


def test_held_box_with_the_controller_off_is_squeezed():
    """The measurement itself: with only the spin commanded (no controller to turn B's hand
    along), A's wrist twists the box against B's grip until it saturates: the internal
    torque is large, and it is the wrist's effort limit that bounds it."""
    sc = _held(1.5)
    q0, _, _ = sc.start_configuration()
    plant = sc.make_plant()
    plant.reset(q0)
    spin = sc.system.velocity_names.index("A.joint6")
    worst = 0.0
    for k in range(sc.ticks):
        v = np.zeros(sc.system.nv)
        v[spin] = 2.0 * np.pi * 3.0 * min(1.0, k * sc.dt)  # the scenario's 1 s ramp
        plant.send(v)
        plant.advance(sc.dt)
        worst = max(worst, np.linalg.norm(plant.internal_wrench[3:]))
    effort = 28.0 * sc.plant_options.get("effort_scale", 1.0)
    assert worst > 10.0
    assert worst < 1.05 * effort + 1.0  # the wrist's torque, shared between the two hands
    assert plant.saturation_counts[plant.joint_names.index("A.joint6")] > 0


def test_held_box_on_the_move():
    """held_box_mobile, 4 s (the bases drive from 1 s): the box is barely squeezed, with Psi
    or without. Measured over this window: 0.017 N RMS with Psi, 0.025 N without; relative
    position RMS 0.012 mm with, 0.0071 mm without. So this window does not show Psi's
    benefit (0.13 N over 10 s with Psi); the wrong Jacobian's cost is shown where it is
    large (tests/control/test_tick_motion.py: 1000x the error without Psi, and the viewer's spin in
    tests/web/test_app.py)."""
    sc = Scenario.load(scenarios_dir() / "held_box_mobile.toml")
    runs = dataclasses.replace(sc, duration=4.0).run().runs
    w, wo = runs["with_psi"].metrics, runs["without_psi"].metrics
    assert w["base_a_travel_m"] > 0.3 and wo["base_a_travel_m"] > 0.3
    for m in (w, wo):
        # About 3-4x the larger measured figure of the two (0.025 N, 0.012 mm): the old bound
        # (1 N, 60x) let a hand-over lose most of its accuracy unnoticed.
        assert m["internal_force_rms_n"] < 0.08, m["internal_force_rms_n"]
        assert m["relative_position_rms_mm"] < 0.05, m["relative_position_rms_mm"]
