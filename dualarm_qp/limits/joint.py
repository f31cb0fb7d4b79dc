"""Joint position and velocity limits, and base velocity limits."""

from __future__ import annotations

import numpy as np

from ..errors import DualArmError
from .base import Limit


class _VelocityBox(Limit):
    """A constant box: the system's velocity limits on the components this limit owns."""

    priority = 0
    constant = True

    def slices(self, system) -> tuple[slice, ...]:
        raise NotImplementedError

    def bind(self, system) -> None:
        super().bind(system)
        lo, hi = system.velocity_limits()
        for sl in self.slices(system):
            self.lo[sl], self.hi[sl] = lo[sl], hi[sl]

    def bounds(self, kin, dt, v_prev):
        return self.box


class JointVelocityLimit(_VelocityBox):
    """``|v_i| <= vmax_i`` for every arm joint, from the URDFs."""

    name = "joint_velocity"

    def slices(self, system):
        return system.v_arm_a, system.v_arm_b


class BaseVelocityLimit(_VelocityBox):
    """Base speed limits from the preset: linear (m/s) and angular (rad/s).

    ``omni``: ``|vx|, |vy| <= linear``, ``|w| <= angular``. ``diff_drive``: ``|v_forward| <=
    linear``, ``|w| <= angular``. Base velocity coordinates are described in
    :mod:`dualarm_qp.robot`.
    """

    name = "base_velocity"

    def slices(self, system):
        return system.v_base_a, system.v_base_b


class JointPositionLimit(Limit):
    """Position limits as velocity bounds: ``gain (q_lo - q) / dt <= v <= gain (q_hi - q) / dt``.

    With ``0 < gain <= 1`` one step never crosses a limit. From outside a limit the whole
    violation is corrected (gain 1 on that side), so the robot returns inside at most at its
    velocity limit, instead of making the QP infeasible or creeping back asymptotically.
    """

    name = "joint_position"
    priority = 1

    def __init__(self, gain: float = 0.5):
        if not 0 < gain <= 1:
            raise DualArmError(
                f"joint position limit: argument 'gain' must be in (0, 1], got {gain}"
            )
        self.gain = float(gain)

    def bind(self, system) -> None:
        super().bind(system)
        nq = system.nq
        self._q_box = np.vstack(system.position_limits())  # (2, nq); bases are unbounded
        self._d = np.zeros((2, nq))
        self._t = np.zeros((2, nq))
        # The q entry behind each v entry (a base's v entries take an unbounded base q entry);
        # with bases whose q and v have the same size the layouts agree and no gather is needed.
        v_of_q = np.zeros(system.nv, dtype=int)
        for qs, vs in ((system.q_arm_a, system.v_arm_a), (system.q_arm_b, system.v_arm_b)):
            v_of_q[vs] = np.arange(qs.start, qs.stop)
        for qs, vs in ((system.q_base_a, system.v_base_a), (system.q_base_b, system.v_base_b)):
            v_of_q[vs] = qs.start
        self._gather = None if np.array_equal(v_of_q, np.arange(nq)) else v_of_q

    def bounds(self, kin, dt, v_prev):
        k = 1.0 / dt
        d, t = self._d, self._t
        # d = [q_lo - q; q_hi - q] / dt: <= 0 and >= 0 inside the limits.
        np.subtract(self._q_box, kin.q, out=d)
        d *= k
        np.multiply(d, self.gain, out=t)
        out = self.box if self._gather is None else d
        # Inside, the gain scales the step (g d); outside, the whole violation d is corrected:
        # max(g d, d) on the lower side, min(g d, d) on the upper.
        np.maximum(t[0], d[0], out=out[0])
        np.minimum(t[1], d[1], out=out[1])
        if self._gather is not None:
            np.take(d, self._gather, axis=1, out=self.box)
        return self.box


class AccelerationLimit(Limit):
    """``|v - v_prev| <= a_max dt``: stops jitter between ticks. Optional, off by default.

    ``arm`` in rad/s^2 for every arm joint; ``linear`` (m/s^2) and ``angular`` (rad/s^2) for
    the bases.
    """

    name = "acceleration"
    priority = 2

    def __init__(self, arm: float = 20.0, linear: float = 2.0, angular: float = 4.0):
        if not (arm > 0 and linear > 0 and angular > 0):
            raise DualArmError("acceleration limits must be > 0")
        self.arm, self.linear, self.angular = float(arm), float(linear), float(angular)

    def bind(self, system) -> None:
        super().bind(system)
        a = np.full(system.nv, self.arm)
        for robot, sl in ((system.robot_a, system.v_base_a), (system.robot_b, system.v_base_b)):
            for k, name in enumerate(robot.base.velocity_names):
                a[sl.start + k] = self.angular if name.startswith("w") else self.linear
        self.a_max = a

    def max_change(self, dt: float) -> np.ndarray:
        return self.a_max * dt

    def bounds(self, kin, dt, v_prev):
        step = self.a_max * dt
        np.subtract(v_prev, step, out=self.lo)
        np.add(v_prev, step, out=self.hi)
        return self.box
