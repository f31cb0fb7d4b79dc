"""Smooth targets from sparse samples: a gizmo drag at ~20 Hz, a device stream at any rate.

[`GoalInterpolator`][dualarm_qp.control.goal_interpolator.GoalInterpolator] turns samples that
arrive every few tens of ms into a target that moves smoothly every tick (a first-order hold, one
sample interval behind), with the feed-forward twist of that motion. The controller's
[`PoseTarget`][dualarm_qp.control.tasks.pose.PoseTarget] then caps the speed (``max_speed``), so a
fast drag never jerks the arms.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class GoalInterpolator:
    """Piecewise-geodesic interpolation between teleop samples.

    A new sample ``T_k`` received at time ``t_k`` starts a ramp from wherever the output is now
    to ``T_k``, lasting the interval since the previous sample (clipped to
    ``[min_interval, max_interval]``; ``default_interval`` for the first sample of a drag).
    Translation is linear and rotation follows ``R0 exp(s log(R0^T R1))``, so the feed-forward
    twist is constant over the ramp: ``[(p1 - p0) / D; R0 log(R0^T R1) / D]`` in the parent
    frame of the pose ({2} for the relative target, the world for the reference target).
    Without new samples the output stops at the last one: the interpolator never extrapolates.
    """

    def __init__(
        self,
        default_interval: float = 0.05,
        min_interval: float = 1e-3,
        max_interval: float = 0.15,
    ):
        self.default_interval = default_interval
        self.min_interval = min_interval
        self.max_interval = max_interval
        self.reset(None)

    def reset(self, T: pin.SE3 | None) -> None:
        """Jump to ``T`` (or forget everything with None)."""
        self.end = None if T is None else pin.SE3(T)
        self._p0 = None if T is None else T.translation.copy()
        self._R0 = None if T is None else T.rotation.copy()
        self._dp = np.zeros(3)
        self._w = np.zeros(3)
        self.t0 = self.t1 = 0.0
        self.last_sample = None
        self.pending = False  # a sample not yet handed to the controller

    @property
    def ramping(self) -> bool:
        return self.t1 > self.t0

    def push(self, T: pin.SE3, now: float) -> None:
        """A new sample ``T`` arrived at ``now`` (seconds, the control process's clock)."""
        if self.end is None:
            self.reset(T)
            self.last_sample = now
            self.pending = True
            return
        start, _ = self.sample(now)
        gap = self.default_interval if self.last_sample is None else now - self.last_sample
        if gap > self.max_interval:  # the first sample after a pause: assume the nominal rate
            gap = self.default_interval
        duration = min(max(gap, self.min_interval), self.max_interval)
        self._p0 = start.translation.copy()
        self._R0 = start.rotation.copy()
        self._dp = T.translation - self._p0
        self._w = pin.log3(self._R0.T @ T.rotation)
        self.end = pin.SE3(T)
        self.t0, self.t1 = now, now + duration
        self.last_sample = now
        self.pending = True

    def finish(self) -> None:
        """Stop the ramp at its end: the output holds the last sample from now on."""
        if self.end is not None:
            self.t0 = self.t1 = 0.0
        self.pending = False

    def sample(self, now: float) -> tuple[pin.SE3 | None, np.ndarray | None]:
        """``(pose, twist)`` at ``now``; the twist is None when the output is at rest."""
        if self.end is None or now >= self.t1 or not self.ramping:
            return self.end, None
        D = self.t1 - self.t0
        s = max(0.0, (now - self.t0) / D)
        R = self._R0 @ pin.exp3(s * self._w)
        p = self._p0 + s * self._dp
        twist = np.concatenate([self._dp / D, self._R0 @ self._w / D])
        return pin.SE3(R, p), twist
