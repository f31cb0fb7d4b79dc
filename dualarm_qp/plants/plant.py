"""The other side of the loop: where a velocity command goes and a measured state comes from.

Every loop of the project (scenario playback, the viewer's control process, the bench) runs

    q, v_measured, t = plant.read()
    v = ctrl.step(q)
    plant.send(v)
    plant.advance(dt)

A [`Plant`][dualarm_qp.plants.plant.Plant] is that one place. Three ship, each in its own module,
and [`dualarm_qp.plants.registry`][dualarm_qp.plants.registry] makes one by name (importing it only
then):

- [`KinematicPlant`][dualarm_qp.plants.kinematic.KinematicPlant] (the default):
  ``q <- system.integrate(q, v, dt)``, a perfect robot (no inertia, gravity, torque limits or
  delay), bit for bit what the loops did before plants;
- [`MujocoPlant`][dualarm_qp.plants.mujoco.MujocoPlant]: MuJoCo physics built from the same URDFs
  (the ``sim`` extra);
- [`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant]: a real robot's driver (or the fake one,
  ``python -m dualarm_qp.plants.drivers.fake``) over ZeroMQ.

A plant that cannot be trusted this tick (a driver gone quiet, physics blown up) says why in
`Plant.fault`; the loop then commands the controller's safe stop
([`stop`][dualarm_qp.control.controller.Controller.stop]) instead of a step, and reports the reason.
A plant whose state comes from outside (a driver's encoders) runs each state through
[`StateCheck`][dualarm_qp.plants.state_check.StateCheck], the one plausibility layer, and faults on
what it rejects.

This module imports no plant: each implementation imports it (the interface), and only the
registry imports the implementations, so the package has no import cycle.
"""

from __future__ import annotations

import numpy as np

# How the MuJoCo plant's hands hold a box (dualarm_qp.plants.mujoco): through compliant pads of
# this stiffness (N/m, N m/rad: a firm grasp through rubber pads), or welded rigidly.
GRASPS = ("compliant", "rigid")
GRASP_STIFFNESS = (2.0e4, 200.0)


class Plant:
    """The interface (see [the module docstring][dualarm_qp.plants.plant]). ``q`` and ``v`` follow
    the system's layout; ``t`` is the plant's own clock in seconds."""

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

    def send_gripper(self, command) -> None:
        """The gripper commands (A, B), 0 open .. 1 closed, NaN for none
        ([`dualarm_qp.gripper`][dualarm_qp.gripper]). A plant without fingers ignores them."""

    def read_gripper(self) -> np.ndarray:
        """The measured gripper values (A, B), NaN where the plant does not measure one."""
        return np.full(2, np.nan)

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
