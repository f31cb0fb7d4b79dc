"""The task interface: rows ``A v ~= b``, weighted, grouped into priority levels."""

from __future__ import annotations

import numpy as np

from dualarm_qp.errors import DualArmError


class Task:
    """A task wants ``A v = b``. Its cost in the weighted QP is ``sum_i w_i (A_i v - b_i)^2``.

    Subclasses set ``nrows`` in [`bind`][dualarm_qp.control.tasks.base.Task.bind] and fill
    ``self.A`` and ``self.b`` in [`compute`][dualarm_qp.control.tasks.base.Task.compute]. The
    controller hands each task views into one stacked matrix, so writing into ``self.A[:]`` is the
    whole job: no allocation per tick.

    ``level`` is the task's place in the strict hierarchy (1 first). The weighted mode ignores
    it and adds every task to one cost.
    """

    name = "task"
    level = 3

    def __init__(self, weight: float | np.ndarray = 1.0):
        self._weight_arg = weight
        self.active = True
        # Levenberg-Marquardt damping this tick: adds ``lm * I`` to the task's Hessian block.
        self.lm = 0.0
        self.nrows = 0
        self.A = np.zeros((0, 0))
        self.b = np.zeros(0)
        self.sqrt_weight = np.zeros(0)

    # -- set-up ------------------------------------------------------------------------------
    def bind(self, system) -> int:
        """Size the task for ``system``; return its number of rows."""
        raise NotImplementedError

    def attach(self, A: np.ndarray, b: np.ndarray) -> None:
        """Take the views this task writes into (called once by the controller)."""
        self.A, self.b = A, b
        self.set_weight(self._weight_arg)

    def set_weight(self, weight: float | np.ndarray) -> None:
        """Set the task's weight (a scalar, or one value per row); finite and >= 0."""
        w = np.broadcast_to(self.row_weights(np.asarray(weight, dtype=float)), (self.nrows,))
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise DualArmError(
                f"{self.name}: argument 'weight' must be finite and >= 0, got {weight}"
            )
        self._weight_arg = weight
        self.sqrt_weight = np.sqrt(w)
        self.weight_version = getattr(self, "weight_version", 0) + 1

    def row_weights(self, weight: np.ndarray) -> np.ndarray:
        """The weight of each row, from the user's weight (subclasses add per-axis factors)."""
        return weight

    # -- per tick ----------------------------------------------------------------------------
    def compute(self, kin, dt: float) -> None:
        """Fill ``self.A`` and ``self.b`` from the shared kinematics of this tick."""
        raise NotImplementedError

    def error_norms(self) -> tuple[float, float]:
        """(position-like, rotation-like) error of the last compute, for reports."""
        return 0.0, 0.0
