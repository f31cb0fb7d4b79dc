"""SE(3) pose tasks: B's tool relative to A's end-effector, and A's end-effector in the world.

Both use the same error and rows. With ``T`` the current pose, ``T*`` the target and
``E = T*^-1 T``, the error is ``e = log6(E)`` (Pinocchio order ``[linear; angular]``). Its rate is

    d/dt e = Jlog6(E) (nu - Ad(E^-1) nu*)

where ``nu`` is the body twist of T and ``nu*`` the target's. The task asks for
``d/dt e = -K e``, so its rows are ``A = Jlog6(E) Omega(R)^T J`` and
``b = -K e + Jlog6(E) Ad(E^-1) nu*``. ``J`` maps v to the twist ``[d/dt p; w]`` in the
parent frame's axes ({2} for the relative task, the world for the reference task), and
``Omega(R)^T`` turns that into the body twist. Using Jlog6 rather than the identity makes
large errors converge along the SE(3) geodesic.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from ..errors import DualArmError, check_vector
from .base import Task

_ZERO3 = np.zeros(3)


def _check_pose(name: str, T) -> pin.SE3:
    """A copy of ``T`` if it is a finite, proper rigid transform; else a clear error.

    Scalar arithmetic on the 12 numbers: this runs for every target of every tick, and numpy's
    per-call overhead would cost more than the checks.
    """
    if not isinstance(T, pin.SE3):
        raise DualArmError(f"argument '{name}' must be a pinocchio.SE3, got {type(T).__name__}")
    # One call for all twelve numbers: [[R, p], [0, 1]] row by row.
    a, b, c, x, d, e, f, y, g, h, i, z = T.homogeneous.ravel().tolist()[:12]
    if not math.isfinite(a + b + c + d + e + f + g + h + i + x + y + z):
        raise DualArmError(f"argument '{name}' has non-finite entries (NaN or inf)")
    # Rows r1, r2 orthonormal and r3 = r1 x r2: then R^T R = I and det R = +1 (no reflection).
    err = max(
        abs(a * a + b * b + c * c - 1),
        abs(d * d + e * e + f * f - 1),
        abs(a * d + b * e + c * f),
        abs(b * f - c * e - g),
        abs(c * d - a * f - h),
        abs(a * e - b * d - i),
    )
    if err > 1e-6:
        raise DualArmError(f"argument '{name}' has a rotation that is not orthonormal")
    return pin.SE3(T)


class PoseTarget:
    """A pose goal, and the target the task tracks, which moves to the goal at bounded speed.

    ``max_speed = (linear m/s, angular rad/s)`` or None. A goal that jumps by metres is
    approached along the SE(3) geodesic at that speed instead of in one tick.
    """

    # A feed-forward twist describes the goal's motion when it was given: once no new goal
    # has come for this long (a stopped drag, a dead client), it is dropped.
    twist_timeout = 0.1

    def __init__(self, max_speed: tuple[float, float] | None):
        self.goal: pin.SE3 | None = None
        self.current: pin.SE3 | None = None
        self.body_twist: pin.Motion | None = None  # the goal's twist in its own axes
        self.twist_age = 0.0
        self.max_speed = max_speed
        self.settled = True
        self._rotation = pin.SE3.Identity()

    def set(self, T: pin.SE3, twist) -> None:
        self.goal = T
        self.twist_age = 0.0
        if twist is None:
            self.body_twist = None
        else:
            # The goal's body twist: both halves turned into the goal's own axes, R^T [v; w]
            # (the action of the pure rotation; pin.Motion copies the caller's array).
            rot = self._rotation
            rot.rotation = T.rotation
            self.body_twist = rot.actInv(pin.Motion(twist))
        if self.max_speed is None:
            self.current = T
            self.settled = True
        else:
            # Rate-limited from where the tracked target is, or, for a first goal, from the
            # measured pose: the task starts ``current`` there in its next compute.
            self.settled = False

    def start_at(self, T: pin.SE3) -> None:
        """Track from pose ``T``: toward the goal if there is one, else hold ``T``."""
        self.current = T
        if self.goal is None:
            self.goal, self.settled = T, True

    @property
    def twist(self) -> np.ndarray:
        """The goal's feed-forward twist as given (parent-frame axes), zeros if none."""
        if self.body_twist is None:
            return np.zeros(6)
        return self.goal.rotation.dot(self.body_twist.vector.reshape(2, 3).T).T.ravel()

    def feed_forward(self, dt: float) -> pin.Motion | None:
        """The goal's body twist while it is fresh, else None."""
        if self.body_twist is None:
            return None
        self.twist_age += dt
        if self.twist_age > self.twist_timeout:
            self.body_twist = None
        return self.body_twist

    def advance(self, dt: float) -> bool:
        """Move ``current`` toward ``goal``; True while it lags (feed-forward is then off)."""
        if self.settled or self.current is None:
            return False
        vmax, wmax = self.max_speed
        d = pin.log6(self.current.actInv(self.goal)).vector
        x, y, z, a, b, c = d.tolist()
        lin, ang = math.sqrt(x * x + y * y + z * z), math.sqrt(a * a + b * b + c * c)
        scale = min(1.0, vmax * dt / lin if lin > 0 else 1.0, wmax * dt / ang if ang > 0 else 1.0)
        if scale >= 1.0:
            self.current = self.goal  # goals are private copies: sharing one is safe
            self.settled = True
            return False
        self.current = self.current * pin.exp6(scale * d)
        return True


class _PoseTask(Task):
    level = 2

    def __init__(self, gain, weight, axis_weights, max_target_speed, lm_damping, lm_threshold=0.02):
        super().__init__(weight)
        self.lm_threshold = float(lm_threshold)
        if not lm_damping >= 0:
            raise DualArmError(f"{self.name}: argument 'lm_damping' must be >= 0, got {lm_damping}")
        self.lm_damping = float(lm_damping)
        if not gain > 0:
            raise DualArmError(f"{self.name}: argument 'gain' must be > 0, got {gain}")
        self.gain = float(gain)
        self.axis_weights = np.broadcast_to(np.asarray(axis_weights, float), (6,)).copy()
        self.target = PoseTarget(max_target_speed)
        self.error = np.zeros(6)
        self._E: pin.SE3 | None = None

    def bind(self, system) -> int:
        self.nrows = 6
        return 6

    def row_weights(self, weight):
        return weight * self.axis_weights

    def set_axis_weights(self, axis_weights) -> None:
        self.axis_weights = np.broadcast_to(np.asarray(axis_weights, float), (6,)).copy()
        self.set_weight(self._weight_arg)

    def set_target(self, T: pin.SE3 | None, twist=None, name: str = "T") -> None:
        if T is None:
            self.active = False
            return
        T = _check_pose(name, T)
        if twist is not None:
            twist = check_vector("twist", twist, 6)
        self.target.set(T, twist)
        self.active = True

    def _pose(self, kin) -> pin.SE3:
        """The pose this task controls, from the tick's kinematics."""
        raise NotImplementedError

    def _body_map(self, kin) -> tuple[np.ndarray, np.ndarray]:
        """``(Op, J)`` with ``Op @ J`` the (6, nv) map from v to the pose's body twist."""
        raise NotImplementedError

    def compute(self, kin, dt: float) -> None:
        T = self._pose(kin)
        tgt = self.target
        if tgt.current is None:
            # The first tick tracks from the measured pose: toward a goal given before it at
            # the rate limit, or, with no goal yet, holding here.
            tgt.start_at(pin.SE3(T))
        lagging = tgt.advance(dt)
        E = self._E = tgt.current.actInv(T)
        e = self.error = pin.log6(E).vector
        if not self.active:
            self.A[:] = 0.0
            self.b[:] = 0.0
            self.lm = 0.0
            return
        # Damping that grows with the error (Levenberg-Marquardt): negligible near the target,
        # it keeps a far or unreachable target from driving a stretched arm into chatter. While
        # the tracked target still walks toward a far goal, the goal's distance counts: the
        # small lag alone would leave a singular arm undamped (bang-bang at its limits).
        sq = float(e.dot(e))
        if lagging:
            e_goal = pin.log6(tgt.goal.actInv(T)).vector
            sq = max(sq, float(e_goal.dot(e_goal)))
        excess = sq - self.lm_threshold**2
        if excess > 0.0 and self.lm_damping:
            self.lm = self.lm_damping * excess * self._mean_weight
        else:
            self.lm = 0.0
        Jl = pin.Jlog6(E)
        Op, J = self._body_map(kin)
        np.matmul(Jl.dot(Op), J, out=self.A)
        np.multiply(e, -self.gain, out=self.b)
        nu_star = tgt.feed_forward(dt)
        if nu_star is not None and not lagging:
            self.b += Jl.dot(E.actInv(nu_star).vector)

    def set_weight(self, weight) -> None:
        super().set_weight(weight)
        w = self.sqrt_weight
        self._mean_weight = float(w @ w) / 6.0

    def error_norms(self) -> tuple[float, float]:
        """``(|p - p*|, |log3(R*^T R)|)``: E's translation is ``R*^T (p - p*)``, same norm."""
        if self._E is None:
            return 0.0, 0.0
        x, y, z = self._E.translation.tolist()
        a, b, c = self.error[3:].tolist()
        return math.sqrt(x * x + y * y + z * z), math.sqrt(a * a + b * b + c * c)

    @property
    def position_error(self) -> float:
        return self.error_norms()[0]

    @property
    def rotation_error(self) -> float:
        return self.error_norms()[1]


class RelativePoseTask(_PoseTask):
    """B's tool {3} relative to A's end-effector {2}, through ``JRT`` (eq. 2 / eq. 13).

    Args:
        gain: K in 1/s; the error decays as ``exp(-K t)``.
        weight: task weight in the weighted QP.
        axis_weights: per-axis weights on ``[linear xyz, angular xyz]`` of the error, e.g.
            ``(1, 1, 1, 0, 0, 0)`` to constrain only the position.
        hard: treat the task as the equality ``JRT v = rhs``, relaxed by a slack penalised
            ``slack_penalty`` times the weight, so the QP stays feasible at limits and
            ``ctrl.last`` reports when the equality was not met.
        form: ``"exact"`` (default), ``"paper"`` (eq. 13 as printed) or ``"no_wrench"`` (JR0).
        max_target_speed: (m/s, rad/s) at which the tracked target follows a jumping goal.
        lm_damping: Levenberg-Marquardt factor. Once ``|e|`` exceeds 2 cm (``lm_threshold``),
            ``lm_damping * (|e|^2 - lm_threshold^2) * mean(w)`` is added to the diagonal of the
            QP. A far or unreachable target then gives damped motion instead of Gauss-Newton
            overshoot (bang-bang at the velocity limits); tracking near the target is exact.

    The target is ``2T3`` and the feed-forward ``twist = [d/dt 2p3*; 2w3*]`` in {2}.
    """

    name = "relative"
    level = 1

    def __init__(
        self,
        gain: float = 20.0,
        weight: float = 1.0,
        axis_weights=(1.0,) * 6,
        hard: bool = True,
        slack_penalty: float = 1e4,
        form: str = "exact",
        max_target_speed: tuple[float, float] | None = (1.0, 3.0),
        lm_damping: float = 1.0,
    ):
        self.hard = hard
        self.slack_penalty = float(slack_penalty)
        self.form = form
        super().__init__(gain, weight, axis_weights, max_target_speed, lm_damping)

    def row_weights(self, weight):
        return super().row_weights(weight) * (self.slack_penalty if self.hard else 1.0)

    def set_hard(self, hard: bool) -> None:
        self.hard = bool(hard)
        self.set_weight(self._weight_arg)

    def _pose(self, kin) -> pin.SE3:
        return kin.T23

    def _body_map(self, kin):
        # The body twist of {3} relative to {2}, in {3}: 3Omega2 JR, with the tick's shared JR.
        return pin.SE3(kin.T23.rotation.T, _ZERO3).action, kin.JR


class FramePoseTask(_PoseTask):
    """A's end-effector {2} in the world: the paper's secondary task ``xA``.

    Same arguments as :class:`RelativePoseTask` (without ``hard`` and ``form``). The target is
    ``0T2`` and the feed-forward ``twist = [d/dt 0p2*; 0w2*]`` in world coordinates.
    """

    name = "reference"
    level = 2

    def __init__(
        self,
        gain: float = 10.0,
        weight: float = 1.0,
        axis_weights=(1.0,) * 6,
        max_target_speed: tuple[float, float] | None = (1.0, 3.0),
        lm_damping: float = 1.0,
    ):
        super().__init__(gain, weight, axis_weights, max_target_speed, lm_damping)

    def _pose(self, kin) -> pin.SE3:
        return kin.a.T_we

    def _body_map(self, kin):
        # A's end-effector body twist: 2Omega0 W_A.
        return pin.SE3(kin.a.T_we.rotation.T, _ZERO3).action, kin.W[0:6]
