"""The plant interface and the kinematic plant (the default)."""

import dataclasses

import numpy as np
import pytest

from dualarm_qp.control.trajectory import imposed_velocities
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.plants.kinematic import KinematicPlant
from dualarm_qp.plants.registry import PLANTS, make_plant
from dualarm_qp.preset import load_system
from dualarm_qp.resources import scenarios_dir
from dualarm_qp.tools.scenario import STATUSES, Scenario


def _loop_before_plants(sc: Scenario, var):
    """The scenario loop as it was before plants: ``q <- system.integrate(q, v, dt)``."""
    system, dt = sc.system, sc.dt
    q, rel, ref = sc.start_configuration()
    ctrl = var.controller.build(system, dt, with_reference=ref is not None)
    windows = sc.velocity_windows()
    imposed: dict[int, float] = {}
    qs, vs = [], []
    for k in range(sc.ticks):
        t = k * dt
        T23, tw23 = rel.sample(t)
        ctrl.set_relative_target(T23, tw23)
        if ref is not None:
            ctrl.set_reference_target(*ref.sample(t))
        new = imposed_velocities(windows, t, system.nv)
        for i in imposed.keys() - new.keys():
            ctrl.set_joint_velocity(i, None)
        for i, val in new.items():
            ctrl.set_joint_velocity(i, val)
        imposed = new
        v = ctrl.step(q)
        qs.append(q)
        vs.append(v)
        q = system.integrate(q, v, dt)
    return np.array(qs), np.array(vs)


@pytest.mark.parametrize("name", ["handover_omni", "diffdrive_turn"])
def test_kinematic_plant_is_the_integrator_bit_for_bit(name):
    sc = Scenario.load(scenarios_dir() / f"{name}.toml")
    sc = dataclasses.replace(sc, duration=min(sc.duration, 2.0))
    assert sc.plant == "kinematic"
    var = sc.variants[0]
    q_old, v_old = _loop_before_plants(sc, var)
    log = sc.run([var.name]).runs[var.name].log
    assert np.array_equal(log.q, q_old)  # bit for bit, not close
    assert np.array_equal(log.v, v_old)
    # The kinematic plant measures what it was sent: the command of the tick before.
    assert np.array_equal(log.v_measured[1:], v_old[:-1])
    assert not log.v_measured[0].any()
    assert not log.saturations.any()
    assert np.isnan(log.internal_wrench).all()  # no object held


def test_kinematic_plant_interface():
    system = load_system("dual_ur5_omni")
    plant = make_plant("kinematic", system, 0.01)
    assert isinstance(plant, KinematicPlant) and plant.fault is None
    q0 = system.random_configuration(np.random.default_rng(0))
    plant.reset(q0)
    q, v, t = plant.read()
    assert np.array_equal(q, q0) and not v.any() and t == 0.0
    q[0] += 1.0  # read() hands out copies
    assert np.array_equal(plant.read()[0], q0)
    cmd = np.linspace(-0.2, 0.2, system.nv)
    plant.send(cmd)
    plant.advance(0.01)
    q1, v1, t1 = plant.read()
    assert np.array_equal(q1, system.integrate(q0, cmd, 0.01))
    assert np.array_equal(v1, cmd) and t1 == pytest.approx(0.01)


def test_bad_plant_arguments_are_named():
    system = load_system("dual_ur5_omni")
    with pytest.raises(DualArmError, match="argument 'plant'.*'kinematic'"):
        make_plant("gazebo", system, 0.01)
    plant = make_plant("kinematic", system, 0.01)
    with pytest.raises(DualArmError, match="argument 'v'"):
        plant.send(np.zeros(system.nv + 1))
    with pytest.raises(DualArmError, match="argument 'v'"):
        plant.send(np.full(system.nv, np.nan))
    with pytest.raises(DualArmError, match="argument 'q'"):
        plant.reset(np.zeros(3))
    assert set(PLANTS) == {"kinematic", "mujoco", "network"}


TINY = """
name = "tiny"
system = "dual_ur5_omni"
base = "fixed"
dt = 0.01
duration = 0.1
{extra}
[relative]
[[relative.segments]]
type = "hold"
start = 0.0
end = 0.1
"""


@pytest.mark.parametrize(
    "extra, key",
    [
        ('plant = "gazebo"', "plant"),
        ("plant = 3", "plant"),
        ('plant_options = "fast"', "plant_options"),
        ("[plant_options]\nwarp = 2.0\n", "plant_options"),
        ("[object]\nmass = 1.0\n", "object"),  # a held object needs the mujoco plant
        ('plant = "mujoco"\n[object]\nmass = -1.0\n', "object.mass"),
        ('plant = "mujoco"\n[object]\nsize = [0.1, 0.0, 0.1]\n', "object.size"),
        ('plant = "mujoco"\n[object]\ncolour = "red"\n', "object.colour"),
    ],
)
def test_bad_plant_keys_name_file_and_key(tmp_path, extra, key):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.format(extra=extra))
    with pytest.raises(ConfigError) as info:
        Scenario.load(path).run()  # plant_options are checked when the plant is built
    assert str(path) in str(info.value) and key in str(info.value)


def test_run_overrides_the_plant_and_reports_a_fault(tmp_path):
    """A plant that reports a fault gets the controller's safe stop, logged as plant_fault."""
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(extra=""))
    sc = Scenario.load(path)

    class Faulty(KinematicPlant):
        def advance(self, dt):
            super().advance(dt)
            if self.t > 0.05:
                self.fault = "driver silent for 50 ms"

    sc_faulty = dataclasses.replace(sc)
    sc_faulty.make_plant = lambda: Faulty(sc.system)
    run = sc_faulty.run().runs[sc.variants[0].name]
    log = run.log
    assert run.metrics["plant_fault"] == "driver silent for 50 ms"  # why, not only when

    codes = [STATUSES[s] for s in log.status]
    first = codes.index("plant_fault")
    assert log.t[first] == pytest.approx(0.06)  # the tick after the plant said so
    assert "plant_fault" not in codes[:first] and set(codes[first:]) == {"plant_fault"}
    assert not log.v[-1].any()  # no acceleration limit here: the stop is immediate
    with pytest.raises(DualArmError, match="argument 'plant'"):
        sc.run(plant="gazebo")


def test_controller_stop_says_why():
    system = load_system("dual_ur5_omni")
    from dualarm_qp.control.controller import Controller

    ctrl = Controller(system, dt=0.01)
    q = system.neutral()
    ctrl.set_relative_target(system.relative_pose(q))
    ctrl.step(q)
    v = ctrl.stop(q, "driver silent for 120 ms")
    assert not v.any()
    assert ctrl.last.status == "plant_fault" and "driver silent for 120 ms" in ctrl.last.message
    assert not ctrl.last.solver_ok and ctrl.last.failures == 1


def test_network_plant_plays_one_variant(tmp_path):
    """A real robot cannot be put back at the start between variants: a network scenario with
    several is refused before anything moves, naming the way out."""
    path = tmp_path / "two.toml"
    path.write_text(
        TINY.format(extra='plant = "network"')
        + '[[variant]]\nname = "a"\n[[variant]]\nname = "b"\n'
    )
    sc = Scenario.load(path)
    with pytest.raises(ConfigError, match="one variant per run.*--variant"):
        sc.run()


def test_cli_variant_and_plant_options(tmp_path, capsys):
    from dualarm_qp.tools import cli

    path = tmp_path / "two.toml"
    path.write_text(TINY.format(extra="") + '[[variant]]\nname = "a"\n[[variant]]\nname = "b"\n')
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--variant", "b", "--quiet", "--out", str(out)]) == 0
    assert (out / "log-b.npz").is_file() and not (out / "log-a.npz").exists()
    assert cli.main(["run", str(path), "--plant-option", "nonsense", "--quiet"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
    assert cli.main(["run", str(path), "--plant-option", "speed=fast", "--quiet"]) == 2
    assert "not a TOML value" in capsys.readouterr().err
    assert cli.main(["run", str(path), "--plant-option", "speed=2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "plant_options" in err and "speed" in err
