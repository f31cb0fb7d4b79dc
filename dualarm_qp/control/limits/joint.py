"""Joint position and velocity limits, and base velocity limits."""

from __future__ import annotations

import numpy as np

from dualarm_qp.control.limits.base import Limit
from dualarm_qp.errors import DualArmError
from dualarm_qp.jit import kernel


@kernel
def position_bounds(
    q_box: np.ndarray, q: np.ndarray, gain: float, rate: float, q_of_v: np.ndarray, out: np.ndarray
) -> None:
    """``out`` (2, nv): for each v entry i, with ``j = q_of_v[i]`` and ``d = (q_box[:, j] -
    q[j]) rate`` (<= 0 and >= 0 inside the limits), ``max(gain d_lo, d_lo)`` and
    ``min(gain d_hi, d_hi)``: inside, the gain scales the step; outside, the whole violation is
    corrected. Unbounded entries (the bases) give infinite bounds."""
    for i in range(out.shape[1]):
        j = q_of_v[i]
        lo = (q_box[0, j] - q[j]) * rate
        hi = (q_box[1, j] - q[j]) * rate
        out[0, i] = max(gain * lo, lo)
        out[1, i] = min(gain * hi, hi)


class _VelocityBox(Limit):
    """A constant box: the system's velocity limits on the components this limit owns."""

    priority = 0
    constant = True

    def slices(self, system) -> tuple[slice, ...]:
        """The slices of v this limit bounds."""
        raise NotImplementedError

    def bind(self, system) -> None:
        super().bind(system)
        lo, hi = system.velocity_limits()
        for sl in self.slices(system):
            self.lo[sl], self.hi[sl] = lo[sl], hi[sl]

    def bounds(self, kin, dt, v_prev):
        return self.box


class JointVelocityLimit(_VelocityBox):
    """``|v_i| <= vmax_i`` for every arm and trunk joint, from the URDFs."""

    name = "joint_velocity"

    def slices(self, system):
        return system.v_shared, system.v_arm_a, system.v_arm_b


class BaseVelocityLimit(_VelocityBox):
    """Base speed limits from the preset: linear (m/s) and angular (rad/s).

    ``omni``: ``|vx|, |vy| <= linear``, ``|w| <= angular``. ``diff_drive``: ``|v_forward| <=
    linear``, ``|w| <= angular``. Base velocity coordinates are described in
    [`dualarm_qp.robot`][dualarm_qp.robot].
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
        self._q_box = np.vstack(system.position_limits())  # (2, nq); bases are unbounded
        # The q entry behind each v entry (a base's v entries take an unbounded base q entry).
        q_of_v = np.zeros(system.nv, dtype=np.int64)
        for qs, vs in (
            (system.q_shared, system.v_shared),
            (system.q_arm_a, system.v_arm_a),
            (system.q_arm_b, system.v_arm_b),
        ):
            q_of_v[vs] = np.arange(qs.start, qs.stop)
        for qs, vs in ((system.q_base_a, system.v_base_a), (system.q_base_b, system.v_base_b)):
            q_of_v[vs] = qs.start
        self._q_of_v = q_of_v

    def bounds(self, kin, dt, v_prev):
        position_bounds(self._q_box, kin.q, self.gain, 1.0 / dt, self._q_of_v, self.box)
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
        """The largest change of each velocity component in one tick of ``dt`` s."""
        return self.a_max * dt

    def bounds(self, kin, dt, v_prev):
        step = self.a_max * dt
        np.subtract(v_prev, step, out=self.lo)
        np.add(v_prev, step, out=self.hi)
        return self.box
