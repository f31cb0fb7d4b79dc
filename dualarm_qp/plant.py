"""The other side of the loop: where a velocity command goes and a measured state comes from.

Every loop of the project (scenario playback, the viewer's control process, the bench) runs

    q, v_measured, t = plant.read()
    v = ctrl.step(q)
    plant.send(v)
    plant.advance(dt)

A :class:`Plant` is that one place. Three ship:

- :class:`KinematicPlant` (the default): ``q <- system.integrate(q, v, dt)``, a perfect robot
  (no inertia, gravity, torque limits or delay), bit for bit what the loops did before plants;
- :class:`~dualarm_qp.mujoco_plant.MujocoPlant`: MuJoCo physics built from the same URDFs
  (the ``sim`` extra);
- :class:`~dualarm_qp.network_plant.NetworkPlant`: a real robot's driver (or the fake one,
  ``python -m dualarm_qp.drivers.fake``) over ZeroMQ.

A plant that cannot be trusted this tick (a driver gone quiet, physics blown up) says why in
:attr:`Plant.fault`; the loop then commands the controller's safe stop
(:meth:`~dualarm_qp.controller.Controller.stop`) instead of a step, and reports the reason.
"""

from __future__ import annotations

import numpy as np

from .errors import DualArmError

PLANTS = ("kinematic", "mujoco", "network")
# How the MuJoCo plant's hands hold a box (dualarm_qp.mujoco_plant): through compliant pads of
# this stiffness (N/m, N m/rad: a firm grasp through rubber pads), or welded rigidly.
GRASPS = ("compliant", "rigid")
GRASP_STIFFNESS = (2.0e4, 200.0)


class Plant:
    """The interface (see the module docstring). ``q`` and ``v`` follow the system's layout;
    ``t`` is the plant's own clock in seconds."""

    name = "plant"

    def __init__(self, system):
        self.system = system
        self.fault: str | None = None  # why the plant cannot be trusted now, or None
        self.saturations = 0  # actuator commands clipped at a torque limit, since reset
        self.internal_wrench: np.ndarray | None = None  # (6,) on a held object, if any

    def reset(self, q: np.ndarray) -> None:
        """Put the robot at ``q``, at rest."""
        raise NotImplementedError

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(q, v_measured, t)``: the latest state (copies)."""
        raise NotImplementedError

    def send(self, v: np.ndarray) -> None:
        """The velocity command (nv,) to apply from now on."""
        raise NotImplementedError

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass (a simulation steps; a real robot's plant waits)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release what the plant holds (processes, sockets)."""

    def describe(self) -> str:
        """One line for a panel or a log: the plant and how it runs."""
        return self.name

    @property
    def rate_hz(self) -> float:
        """How often the plant updates its state, in Hz (a simulation's physics rate, a
        driver's measured state rate)."""
        return 0.0


class KinematicPlant(Plant):
    """The perfect robot: the command is the velocity, held over each ``dt``, and the
    configuration is its exact integral (``system.integrate``: exact arcs for the bases)."""

    name = "kinematic"

    def __init__(self, system, q: np.ndarray | None = None):
        super().__init__(system)
        self.q = system.neutral() if q is None else system.check_q(q).copy()
        self.v = np.zeros(system.nv)
        self.t = 0.0

    def reset(self, q: np.ndarray) -> None:
        self.q = self.system.check_q(q).copy()
        self.v = np.zeros(self.system.nv)
        self.t = 0.0

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.q.copy(), self.v.copy(), self.t

    def send(self, v: np.ndarray) -> None:
        self.v = self.system.check_v(v, "v").copy()

    def advance(self, dt: float) -> None:
        self.q = self.system.integrate(self.q, self.v, dt)
        self.t += dt
        self._dt = dt

    @property
    def rate_hz(self) -> float:
        return 1.0 / self._dt if getattr(self, "_dt", 0.0) > 0 else 0.0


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
    """The plant called ``name`` (one of :data:`PLANTS`) for ``system`` at control period
    ``dt``; ``options`` go to its constructor."""
    if name == "kinematic":
        return KinematicPlant(system, **options)
    if name == "mujoco":
        from .mujoco_plant import MujocoPlant

        return MujocoPlant(system, dt=dt, **options)
    if name == "network":
        from .network_plant import NetworkPlant

        return NetworkPlant(system, **options)
    raise DualArmError(f"argument 'plant' must be one of {PLANTS}, got {name!r}")
