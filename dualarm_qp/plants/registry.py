"""The plants by name: `PLANTS`, [`make_plant`][dualarm_qp.plants.registry.make_plant] and
[`check_plant_available`][dualarm_qp.plants.registry.check_plant_available].

A name comes from a flag (``--plant``), a scenario file (``plant = "mujoco"``) or a recording; the
registry imports a plant's module only when that plant is asked for, so a command that runs the
kinematic plant never imports MuJoCo or ZeroMQ. The implementations import the interface
([`dualarm_qp.plants.plant`][dualarm_qp.plants.plant]), never this module: no import cycle.
"""

from __future__ import annotations

from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.plant import Plant

PLANTS = ("kinematic", "mujoco", "network")


def check_plant_available(name: str | None, flag: str = "--plant") -> None:
    """Raise, naming ``flag``, if plant ``name`` needs an extra that is not installed: called
    before a command does slow work (loading a session, building a model) for that plant."""
    import importlib.util

    if name == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise DualArmError(
            f"argument '{flag} mujoco' needs MuJoCo, which is not installed: "
            "pip install 'dualarm-qp[sim]' (PyPI package mujoco)"
        )


def make_plant(name: str, system, dt: float, **options) -> Plant:
    """The plant called ``name`` (one of `PLANTS`) for ``system`` at control period
    ``dt``; ``options`` go to its constructor."""
    if name == "kinematic":
        from dualarm_qp.plants.kinematic import KinematicPlant

        return KinematicPlant(system, **options)
    if name == "mujoco":
        from dualarm_qp.plants.mujoco import MujocoPlant

        return MujocoPlant(system, dt=dt, **options)
    if name == "network":
        from dualarm_qp.plants.network import NetworkPlant

        return NetworkPlant(system, **options)
    raise DualArmError(f"argument 'plant' must be one of {PLANTS}, got {name!r}")
