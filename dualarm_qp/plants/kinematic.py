"""The perfect robot: the default plant, bit for bit what the loops did before plants.

``q <- system.integrate(q, v, dt)``: no inertia, gravity, torque limits or delay; the base's arcs
are exact
([`dualarm_qp.system.DualArmSystem.integrate`][dualarm_qp.system.DualArmSystem.integrate]). ``q``
and ``v`` follow the system's layout ([`dualarm_qp.system`][dualarm_qp.system]); ``t`` is the sum of
the ``dt`` advanced, in s.
"""

from __future__ import annotations

import numpy as np

from dualarm_qp.gripper import GripperPair
from dualarm_qp.plants.plant import Plant


class KinematicPlant(Plant):
    """The perfect robot: the command is the velocity, held over each ``dt``, and the
    configuration is its exact integral (``system.integrate``: exact arcs for the bases)."""

    name = "kinematic"

    def __init__(self, system, q: np.ndarray | None = None):
        super().__init__(system)
        self.q = system.neutral() if q is None else system.check_q(q).copy()
        self.v = np.zeros(system.nv)
        self.t = 0.0
        self.gripper = GripperPair(system)  # the fingers, moving at their speed limit

    def reset(self, q: np.ndarray) -> None:
        self.q = self.system.check_q(q).copy()
        self.v = np.zeros(self.system.nv)
        self.t = 0.0
        self.gripper.reset()

    def send_gripper(self, command) -> None:
        self.gripper.set_all(command)

    def read_gripper(self) -> np.ndarray:
        return self.gripper.value.copy()

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.q.copy(), self.v.copy(), self.t

    def send(self, v: np.ndarray) -> None:
        self.v = self.system.check_v(v, "v").copy()

    def advance(self, dt: float) -> None:
        self.q = self.system.integrate(self.q, self.v, dt)
        self.gripper.step(dt)
        self.t += dt
        self._dt = dt

    @property
    def rate_hz(self) -> float:
        return 1.0 / self._dt if getattr(self, "_dt", 0.0) > 0 else 0.0
