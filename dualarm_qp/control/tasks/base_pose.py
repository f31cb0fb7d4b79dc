"""Mobile bases to planar goals (the viewer's base gizmos, a device's base target)."""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.control.tasks.base import Task


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class BasePoseTask(Task):
    """Each commanded mobile base to its planar goal: ``d/dt [x, y, yaw] = K e``, speed-capped.

    Rows per mobile base (3 each), with ``c, s = cos, sin(yaw)``: the world-frame planar rate as
    a function of the base's own velocity coordinates ([`dualarm_qp.robot`][dualarm_qp.robot]):

    - omni ``(vx, vy, w)`` (base frame): ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``;
    - diff-drive ``(v_forward, w)``: the rows are the velocity coordinates themselves and the rates
      come from a unicycle go-to-pose law
      ([`unicycle`][dualarm_qp.control.tasks.base_pose.BasePoseTask.unicycle]): a least-squares fit
      of ``d/dt [x, y]`` would align the yaw first and then never correct a sideways error, which
      the no-slip constraint forbids it to fix directly.

    For omni bases ``e = [x*, y*, yaw*] - [x, y, yaw]`` (yaw wrapped to (-pi, pi]) and the rate
    is ``K e``. Rates are capped at the base's speed limits so the task never asks for the
    impossible. A base that is not commanded has weight zero: its rows drop out of the QP.
    """

    name = "base_pose"
    level = 2

    def __init__(self, gain: float = 2.0, weight: float = 10.0, arrive: float = 0.01):
        super().__init__(weight)
        self.gain = float(gain)
        self.arrive = float(arrive)
        self.goals = [None, None]
        self._entries = []  # (robot index, q slice, v slice, base, row start)
        self._mask = np.zeros(0)

    def bind(self, system) -> int:
        self._entries = []
        row = 0
        for i, (base, qs, vs) in enumerate(system.bases):  # a shared base once, as robot A's
            if base.nq:
                self._entries.append((i, qs, vs, base, row))
                row += 3
        self.nrows = row
        self._mask = np.zeros(row)
        return row

    @property
    def mobile(self) -> list[int]:
        """Indices (0 = A, 1 = B) of the robots with a mobile base."""
        return [e[0] for e in self._entries]

    def row_weights(self, weight):
        return weight * self._mask

    def set_goal(self, robot: int, goal: np.ndarray | None) -> None:
        """Planar goal ``(x, y, yaw)`` for robot 0 (A) or 1 (B); None leaves it to the QP."""
        self.goals[robot] = None if goal is None else np.array(goal, dtype=float)
        for i, _, _, _, row in self._entries:
            self._mask[row : row + 3] = 0.0 if self.goals[i] is None else 1.0
        self.set_weight(self._weight_arg)

    def compute(self, kin, dt: float) -> None:
        self.A[:] = 0.0
        self.b[:] = 0.0
        for i, qs, vs, base, row in self._entries:
            goal = self.goals[i]
            if goal is None:
                continue
            x, y, yaw = kin.q[qs]
            A = self.A[row : row + 3, vs]
            if base.nv == 3:
                c, s = math.cos(yaw), math.sin(yaw)
                A[0, 0], A[0, 1], A[1, 0], A[1, 1], A[2, 2] = c, -s, s, c, 1.0
                e = np.array([goal[0] - x, goal[1] - y, wrap_angle(goal[2] - yaw)])
                rate = self.gain * e
                lin = math.hypot(rate[0], rate[1])
                if lin > base.max_linear:
                    rate[:2] *= base.max_linear / lin
            else:
                A[0, 0], A[1, 1] = 1.0, 1.0
                rate = np.array([*self.unicycle(goal, x, y, yaw), 0.0])
                rate[0] = max(-base.max_linear, min(base.max_linear, rate[0]))
            rate[2 if base.nv == 3 else 1] = max(
                -base.max_angular, min(base.max_angular, rate[2 if base.nv == 3 else 1])
            )
            self.b[row : row + 3] = rate

    def unicycle(self, goal, x: float, y: float, yaw: float) -> tuple[float, float]:
        """``(v_forward, w)`` toward a planar goal: head for the goal point (forward or in
        reverse, whichever faces it), then turn to the goal's yaw once within ``arrive``."""
        dx, dy = goal[0] - x, goal[1] - y
        rho = math.hypot(dx, dy)
        if rho < self.arrive:
            return 0.0, self.gain * wrap_angle(goal[2] - yaw)
        alpha = wrap_angle(math.atan2(dy, dx) - yaw)
        if abs(alpha) > math.pi / 2:  # behind: back up instead of turning round
            alpha = wrap_angle(alpha - math.pi)
            return -self.gain * rho * math.cos(alpha), 2.0 * self.gain * alpha
        return self.gain * rho * math.cos(alpha), 2.0 * self.gain * alpha

    def error_norms(self) -> tuple[float, float]:
        return 0.0, 0.0
