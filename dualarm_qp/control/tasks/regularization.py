"""Joint-space tasks: posture, base regularisation and damping (all level 3)."""

from __future__ import annotations

import numpy as np

from dualarm_qp.control.tasks.base import Task
from dualarm_qp.errors import DualArmError
from dualarm_qp.jit import kernel


@kernel
def posture_rhs(q_ref: np.ndarray, q: np.ndarray, cols: np.ndarray, gain: float, b: np.ndarray):
    """``b = gain (q_ref - q)`` over the q entries ``cols``."""
    for i in range(cols.shape[0]):
        j = cols[i]
        b[i] = gain * (q_ref[j] - q[j])


class PostureTask(Task):
    """Pull the arm joints toward a reference posture: ``v_arm = -K (q_arm - q_ref)``.

    Bases are left out: a posture says nothing about where a base should be. ``q_ref``
    defaults to ``system.neutral()``.
    """

    name = "posture"
    level = 3

    def __init__(self, gain: float = 1.0, weight: float = 1e-2, q_ref: np.ndarray | None = None):
        super().__init__(weight)
        self.gain = float(gain)
        self._q_ref_arg = q_ref

    def bind(self, system) -> int:
        self.system = system
        self.q_ref = (
            system.neutral()
            if self._q_ref_arg is None
            else system.check_q(self._q_ref_arg, "q_ref")
        )
        # Every joint (arms and trunk), each once; the bases are left out.
        self._q_cols = system.joint_q.copy()
        self._v_cols = system.joint_v.copy()
        self.nrows = len(self._v_cols)
        return self.nrows

    def attach(self, A, b) -> None:
        super().attach(A, b)
        self.A[:] = 0.0
        self.A[np.arange(self.nrows), self._v_cols] = 1.0

    def set_reference(self, q_ref) -> None:
        """A new reference posture (nq; only the joint entries are used)."""
        self.q_ref = self.system.check_q(q_ref, "q_ref")

    def compute(self, kin, dt: float) -> None:
        posture_rhs(self.q_ref, kin.q, self._q_cols, self.gain, self.b)
        self.error = self.b


class BaseRegularizationTask(Task):
    """Penalise base velocity: how much to prefer arm motion over base motion.

    ``linear`` weighs (m/s)^2 of base translation, ``angular`` (rad/s)^2 of base rotation, against
    the arms' (rad/s)^2 in [`DampingTask`][dualarm_qp.control.tasks.regularization.DampingTask].
    Larger means "use the arms first".
    """

    name = "base_regularization"
    level = 3

    def __init__(self, linear: float = 1.0, angular: float = 0.5):
        if not (linear >= 0 and angular >= 0):
            raise DualArmError("base regularisation weights must be >= 0")
        self.linear, self.angular = float(linear), float(angular)
        super().__init__(1.0)

    def bind(self, system) -> int:
        cols, w = [], []
        for base, _, sl in system.bases:  # a shared base once
            for k, name in enumerate(base.velocity_names):
                cols.append(sl.start + k)
                w.append(self.angular if name.startswith("w") else self.linear)
        self._cols = np.array(cols, dtype=int)
        self._w = np.array(w)
        self.nrows = len(cols)
        self._weight_arg = self._w
        return self.nrows

    def attach(self, A, b) -> None:
        super().attach(A, b)
        self.A[:] = 0.0
        self.A[np.arange(self.nrows), self._cols] = 1.0
        self.b[:] = 0.0

    def compute(self, kin, dt: float) -> None:
        pass  # constant rows


class DampingTask(Task):
    """``min weight * ||v||^2``: keeps the QP strictly convex, damps motion near singularities."""

    name = "damping"
    level = 3

    def __init__(self, weight: float = 1e-4):
        super().__init__(weight)

    def bind(self, system) -> int:
        self.nrows = system.nv
        return self.nrows

    def attach(self, A, b) -> None:
        super().attach(A, b)
        self.A[:] = np.eye(self.nrows)
        self.b[:] = 0.0

    def compute(self, kin, dt: float) -> None:
        pass
