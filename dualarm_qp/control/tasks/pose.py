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

from dualarm_qp.control.tasks.base import Task
from dualarm_qp.errors import DualArmError, check_vector
from dualarm_qp.jit import kernel
from dualarm_qp.lie import exp6, inv_mul, jlog6_from, log6, mul


@kernel
def rigid_error(H: np.ndarray) -> float:
    """How far the rotation of the pose ``H`` is from a proper rotation, or -1 if ``H`` has
    non-finite entries.

    Rows r1, r2 orthonormal and r3 = r1 x r2: then R^T R = I and det R = +1 (no reflection).
    """
    s = 0.0
    for i in range(3):
        for j in range(4):
            s += H[i, j]
    if not math.isfinite(s):
        return -1.0
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, i = H[2, 0], H[2, 1], H[2, 2]
    return max(
        abs(a * a + b * b + c * c - 1.0),
        abs(d * d + e * e + f * f - 1.0),
        abs(a * d + b * e + c * f),
        abs(b * f - c * e - g),
        abs(c * d - a * f - h),
        abs(a * e - b * d - i),
    )


def _check_pose(name: str, T) -> np.ndarray:
    """``T`` as a fresh 4x4 homogeneous array if it is a finite, proper rigid transform; else a
    clear error. (This runs for every target of every tick.)"""
    if not isinstance(T, pin.SE3):
        raise DualArmError(f"argument '{name}' must be a pinocchio.SE3, got {type(T).__name__}")
    H = T.homogeneous  # a copy
    err = rigid_error(H)
    if err < 0.0:
        raise DualArmError(f"argument '{name}' has non-finite entries (NaN or inf)")
    if err > 1e-6:
        raise DualArmError(f"argument '{name}' has a rotation that is not orthonormal")
    return H


@kernel
def walk_target(cur: np.ndarray, goal: np.ndarray, step_lin: float, step_ang: float) -> bool:
    """Move pose ``cur`` toward ``goal`` along the SE(3) geodesic, by at most ``step_lin`` (m)
    and ``step_ang`` (rad); True when it has arrived (``cur`` is then ``goal``)."""
    D = np.empty((4, 4))
    d = np.empty(6)
    inv_mul(cur, goal, D)
    log6(D, d)
    lin = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    ang = math.sqrt(d[3] * d[3] + d[4] * d[4] + d[5] * d[5])
    scale = 1.0
    if lin > 0.0:
        scale = min(scale, step_lin / lin)
    if ang > 0.0:
        scale = min(scale, step_ang / ang)
    if scale >= 1.0:
        cur[:, :] = goal
        return True
    for i in range(6):
        d[i] *= scale
    exp6(d, D)
    N = np.empty((4, 4))
    mul(cur, D, N)
    cur[:, :] = N
    return False


# The limiter of the extrapolation to the tick's midpoint (control.tick_motion): all of an
# entry's last difference while its relative change per tick is at most RHO_FULL, none from
# RHO_NONE on. Here, beside the kernels that compile it in: numba refreshes a cached kernel
# when its own file changes, not when a module it calls into does.
RHO_FULL = 0.25
RHO_NONE = 0.75


@kernel
def limiter(rho: float) -> float:
    """The share of the last difference to extrapolate, for its relative change ``rho``:
    1 up to RHO_FULL, 0 from RHO_NONE (and for NaN), linear between."""
    if not rho <= RHO_NONE:
        return 0.0
    if rho <= RHO_FULL:
        return 1.0
    return (RHO_NONE - rho) / (RHO_NONE - RHO_FULL)


@kernel
def _midpoint(cur: np.ndarray, prev: np.ndarray, diff: np.ndarray, hist: int, weight: float):
    """``cur <- cur + weight * limiter(rho_i) * d_i`` entry by entry, with ``d = cur - prev`` and
    ``rho_i = |d_i - diff_i| / |d_i|``: the limited extrapolation to the tick's midpoint
    ([`dualarm_qp.control.tick_motion`][dualarm_qp.control.tick_motion]). ``hist`` counts the valid
    histories: ``prev`` (1), and ``diff``, the previous tick's difference (2); with fewer, nothing
    is extrapolated. Then ``prev`` holds the unextrapolated ``cur`` and ``diff`` this tick's
    difference. Returns the effective weight ``weight * max|limited d| / max|d|``. 1-d arrays of one
    size."""
    on = hist >= 2 and weight > 0.0
    dmax = 0.0
    smax = 0.0
    for i in range(cur.shape[0]):
        x = cur[i]
        d = x - prev[i]
        s = 0.0
        if on:
            # limiter(|d - diff| / |d|) without the division in the common cases
            dd, ad = abs(d - diff[i]), abs(d)
            if dd <= RHO_FULL * ad:
                s = d
            elif dd < RHO_NONE * ad:
                s = d * limiter(dd / ad)
        dmax = max(dmax, abs(d))
        smax = max(smax, abs(s))
        if hist >= 1:
            diff[i] = d
        prev[i] = x
        cur[i] = x + weight * s
    return weight * smax / dmax if dmax > 0.0 else 0.0


@kernel
def pose_rows(
    T: np.ndarray, cur: np.ndarray, goal: np.ndarray, walk: bool, step_lin: float,
    step_ang: float, J: np.ndarray, twist: np.ndarray, use_twist: bool, history: np.ndarray,
    hist: int, nu_count: int, weight: float, active: bool, gain: float, lm_gain: float,
    lm_lin2: float, lm_ang2: float, lm_axes: int, free_axis: int,
    E: np.ndarray, e: np.ndarray, Jl: np.ndarray, A: np.ndarray, b: np.ndarray,
) -> tuple[bool, float, float, float]:  # fmt: skip
    """One pose task's tick (see [the module docstring][dualarm_qp.control.tasks.pose]):
    ``(arrived, lm, c, c_twist)``.

    Walks the tracked target ``cur`` toward ``goal`` when ``walk``; then ``E = cur^-1 T``,
    ``e = log6(E)``, ``Jl = Jlog6(E)``, the rows ``A = Jl M_mid`` and
    ``b = -K e + Jl Ad(E^-1) nu*_mid`` (while the target walks, the feed-forward is off).

    ``M = Omega(R^T) J`` is the body Jacobian (R: T's rotation; J maps v to ``[d/dt p; w]``
    in the parent frame's axes) and ``nu* = Omega(R*^T) twist`` the goal's body twist (R*: the
    goal's rotation). Both are carried to the tick's midpoint
    ([`dualarm_qp.control.tick_motion`][dualarm_qp.control.tick_motion]),
    with weights ``c`` and ``c_twist`` up to ``weight``, from ``history`` (2, 6 n + 6): row 0
    the previous M (flat, ``hist`` valid) and nu*, row 1 their previous differences
    (``nu_count`` valid for nu*). ``lm`` is the Levenberg-Marquardt damping,
    ``lm_gain (max(0, |e_lin|^2 - lm_lin2) + max(0, |e_ang|^2 - lm_ang2))``: each half of the
    error against its own squared threshold (m^2, rad^2), with the goal's error counting
    while the target lags; the norms over the axes whose bit is set in ``lm_axes`` (bit i:
    axis i weighted).

    ``free_axis`` (0, 1, 2; -1: none) is a rotation axis the task leaves free (its weight 0,
    the others not), e.g. the roll of a spinning wrist: ``T`` is first turned about that axis
    of its own frame by the angle it is turned from the target about it (the twist of the
    swing-twist split of ``R*^T R``), so ``E`` is the swing alone. Otherwise the free roll
    keeps growing, and ``log6`` flips at half a turn: a jump in every row, once a revolution.
    """
    arrived = walk and walk_target(cur, goal, step_lin, step_ang)
    lagging = walk and not arrived
    if free_axis >= 0:
        T = _without_twist(T, cur, free_axis)
    inv_mul(cur, T, E)
    log6(E, e)
    sq_lin = sq_ang = 0.0
    for i in range(6):
        if (lm_axes >> i) & 1:
            if i < 3:
                sq_lin += e[i] * e[i]
            else:
                sq_ang += e[i] * e[i]
    if lagging:
        D = np.empty((4, 4))
        d = np.empty(6)
        inv_mul(goal, T, D)
        log6(D, d)
        sd_lin = sd_ang = 0.0
        for i in range(6):
            if (lm_axes >> i) & 1:
                if i < 3:
                    sd_lin += d[i] * d[i]
                else:
                    sd_ang += d[i] * d[i]
        sq_lin = max(sq_lin, sd_lin)
        sq_ang = max(sq_ang, sd_ang)
    if not active:
        A[:, :] = 0.0
        b[:] = 0.0
        return arrived, 0.0, 0.0, 0.0
    # Metres and radians each against their own threshold: a sum of both would let a
    # rotation lag of a few tens of mrad (no length at all) count as centimetres.
    lm = lm_gain * (max(0.0, sq_lin - lm_lin2) + max(0.0, sq_ang - lm_ang2))
    jlog6_from(e, Jl)
    n = J.shape[1]
    # M = Omega(R^T) J: each 3-row half of J turned into T's own axes.
    M = np.empty((6, n))
    for k in range(n):
        for i in range(3):
            M[i, k] = T[0, i] * J[0, k] + T[1, i] * J[1, k] + T[2, i] * J[2, k]
            M[i + 3, k] = T[0, i] * J[3, k] + T[1, i] * J[4, k] + T[2, i] * J[5, k]
    if free_axis >= 0:
        # Before the midpoint: the twist-free rows are the smooth quantity carried forward.
        _twist_free(E, M, free_axis)
    m = 6 * n
    c = _midpoint(M.ravel(), history[0, :m], history[1, :m], hist, weight)  # M <- M_mid
    for i in range(6):
        for k in range(n):
            acc = 0.0
            for j in range(6):
                acc += Jl[i, j] * M[j, k]
            A[i, k] = acc
    for i in range(6):
        b[i] = -gain * e[i]
    c_twist = 0.0
    if use_twist and not lagging:
        # nu* = R*^T [v; w] (the goal's own axes), carried to the midpoint; then
        # Ad(E^-1) nu* = [RE^T (v - pE x w); RE^T w].
        nu = np.empty(6)
        for i in range(3):
            nu[i] = goal[0, i] * twist[0] + goal[1, i] * twist[1] + goal[2, i] * twist[2]
            nu[i + 3] = goal[0, i] * twist[3] + goal[1, i] * twist[4] + goal[2, i] * twist[5]
        c_twist = _midpoint(nu, history[0, m:], history[1, m:], nu_count, weight)  # at t + dt/2
        px, py, pz = E[0, 3], E[1, 3], E[2, 3]
        t0 = nu[0] - (py * nu[5] - pz * nu[4])
        t1 = nu[1] - (pz * nu[3] - px * nu[5])
        t2 = nu[2] - (px * nu[4] - py * nu[3])
        x = np.empty(6)
        for i in range(3):
            x[i] = E[0, i] * t0 + E[1, i] * t1 + E[2, i] * t2
            x[i + 3] = E[0, i] * nu[3] + E[1, i] * nu[4] + E[2, i] * nu[5]
        if free_axis >= 0:
            _twist_free(E, x.reshape(6, 1), free_axis)
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += Jl[i, j] * x[j]
            b[i] += acc
    return arrived, lm, c, c_twist


_NEXT = (1, 2, 2)  # a history count after one more tick


@kernel
def _twist_free(E: np.ndarray, X: np.ndarray, k: int) -> None:
    """Rows ``X`` (6, n) of body twists, their angular ``k`` entry replaced by the one that
    keeps ``E``'s rotation twist-free about axis ``k``: with ``(w, q)`` its quaternion,
    ``d/dt q_k = (w w_k + q_i w_j - q_j w_i) / 2 = 0`` gives ``w_k = (q_j w_i - q_i w_j) / w``
    ((i, j, k) cyclic). A turn about the free axis, which moves the axis in place, then leaves
    the swing's rows; the exact rate keeps them the swing's true rate at any swing angle."""
    i, j = (k + 1) % 3, (k + 2) % 3
    tr = E[0, 0] + E[1, 1] + E[2, 2]
    w = 0.5 * math.sqrt(max(0.0, 1.0 + tr))
    if w < 1e-6:
        # The two axes opposite: the swing's axis is undefined, and so is its rate.
        for col in range(X.shape[1]):
            X[3 + k, col] = 0.0
        return
    qi = (E[(i + 2) % 3, (i + 1) % 3] - E[(i + 1) % 3, (i + 2) % 3]) / (4.0 * w)
    qj = (E[(j + 2) % 3, (j + 1) % 3] - E[(j + 1) % 3, (j + 2) % 3]) / (4.0 * w)
    for col in range(X.shape[1]):
        X[3 + k, col] = (qj * X[3 + i, col] - qi * X[3 + j, col]) / w


@kernel
def _without_twist(T: np.ndarray, cur: np.ndarray, k: int) -> np.ndarray:
    """A copy of ``T`` turned about axis ``k`` of its own frame by minus the twist angle of
    ``R = cur_R^T T_R`` about that axis: ``theta = atan2(R_ji - R_ij, R_ii + R_jj)``, (i, j, k)
    cyclic (twice the angle of the quaternion's twist part about axis k)."""
    i, j = (k + 1) % 3, (k + 2) % 3
    rii = rjj = rij = rji = 0.0
    for r in range(3):
        rii += cur[r, i] * T[r, i]
        rjj += cur[r, j] * T[r, j]
        rij += cur[r, i] * T[r, j]
        rji += cur[r, j] * T[r, i]
    theta = math.atan2(rji - rij, rii + rjj)
    c, s = math.cos(theta), math.sin(theta)
    out = T.copy()
    for r in range(3):
        out[r, i] = c * T[r, i] - s * T[r, j]
        out[r, j] = s * T[r, i] + c * T[r, j]
    return out


def _free_axis(axis_weights: np.ndarray) -> int:
    """The one rotation axis left free (weight 0 while the other two are not), else -1."""
    free = [k for k in range(3) if axis_weights[3 + k] == 0]
    return free[0] if len(free) == 1 else -1


def _axis_bits(axis_weights: np.ndarray) -> int:
    """Bit i set where axis i has a non-zero weight (the axes the damping counts)."""
    return sum(1 << i for i in range(6) if axis_weights[i] > 0)


class PoseTarget:
    """A pose goal, and the target the task tracks, which moves to the goal at bounded speed.

    ``max_speed = (linear m/s, angular rad/s)`` or None. A goal that jumps by metres is
    approached along the SE(3) geodesic at that speed instead of in one tick. ``goal`` and
    ``current`` read and set ``pin.SE3`` poses; the tick works on their 4x4 arrays
    ``goal_H``, ``cur_H``.
    """

    # A feed-forward twist describes the goal's motion when it was given: once no new goal
    # has come for this long (a stopped drag, a dead client), it is dropped.
    twist_timeout = 0.1

    def __init__(self, max_speed: tuple[float, float] | None):
        self.goal_H = np.eye(4)
        self.cur_H = np.eye(4)
        self.has_goal = False
        self.has_current = False
        self._goal: pin.SE3 | None = None  # goal_H as an SE3, made when first asked for
        self._twist = np.zeros(6)  # the goal's twist as given, parent-frame axes
        self.has_twist = False
        self.twist_age = 0.0
        self.max_speed = max_speed
        self.settled = True

    @property
    def goal(self) -> pin.SE3 | None:
        """The goal pose, or None before the first one."""
        if not self.has_goal:
            return None
        if self._goal is None:
            self._goal = pin.SE3(self.goal_H)
        return self._goal

    @goal.setter
    def goal(self, T: pin.SE3 | None) -> None:
        self.has_goal = T is not None
        self._goal = None
        if T is not None:
            self.goal_H = T.homogeneous

    @property
    def current(self) -> pin.SE3 | None:
        """The tracked target (it walks toward ``goal``), or None before tracking starts."""
        return pin.SE3(self.cur_H) if self.has_current else None

    @current.setter
    def current(self, T: pin.SE3 | None) -> None:
        self.has_current = T is not None
        if T is not None:
            self.cur_H[:] = T.homogeneous

    def set(self, T: pin.SE3 | np.ndarray, twist) -> None:
        """New goal ``T`` (an SE3, or a 4x4 array the target may keep) and its twist or None."""
        if isinstance(T, np.ndarray):
            self.goal_H, self._goal, self.has_goal = T, None, True
        else:
            self.goal = T
        self.twist_age = 0.0
        self.has_twist = twist is not None
        if twist is not None:
            self._twist[:] = twist
        if self.max_speed is None:
            self.cur_H[:] = self.goal_H
            self.has_current = self.settled = True
        else:
            # Rate-limited from where the tracked target is, or, for a first goal, from the
            # measured pose: the task starts ``current`` there in its next compute.
            self.settled = False

    def start_at(self, T: pin.SE3 | np.ndarray) -> None:
        """Track from pose ``T``: toward the goal if there is one, else hold ``T``."""
        self.cur_H[:] = T if isinstance(T, np.ndarray) else T.homogeneous
        self.has_current = True
        if not self.has_goal:
            self.goal_H = self.cur_H.copy()
            self._goal, self.has_goal, self.settled = None, True, True

    @property
    def twist(self) -> np.ndarray:
        """The goal's feed-forward twist as given (parent-frame axes), zeros if none."""
        return self._twist.copy() if self.has_twist else np.zeros(6)

    def feed_forward(self, dt: float) -> bool:
        """Age the goal's twist by ``dt``; True while it is fresh enough to feed forward."""
        if not self.has_twist:
            return False
        self.twist_age += dt
        if self.twist_age > self.twist_timeout:
            self.has_twist = False
        return self.has_twist

    def advance(self, dt: float) -> bool:
        """Move ``current`` toward ``goal``; True while it lags (feed-forward is then off)."""
        if self.settled or not self.has_current:
            return False
        vmax, wmax = self.max_speed if self.max_speed is not None else (math.inf, math.inf)
        self.settled = walk_target(self.cur_H, self.goal_H, vmax * dt, wmax * dt)
        return not self.settled


class _PoseTask(Task):
    level = 2

    def __init__(
        self, gain, weight, axis_weights, max_target_speed, lm_damping, lm_threshold=0.02,
        lm_angular_threshold=0.1,
    ):  # fmt: skip
        super().__init__(weight)
        thresholds = {"lm_threshold": lm_threshold, "lm_angular_threshold": lm_angular_threshold}
        for arg, val in thresholds.items():
            if not 0 <= val < math.inf:
                raise DualArmError(
                    f"{self.name}: argument '{arg}' must be finite and >= 0, got {val}"
                )
        self.lm_threshold = float(lm_threshold)
        self.lm_angular_threshold = float(lm_angular_threshold)
        if not lm_damping >= 0:
            raise DualArmError(f"{self.name}: argument 'lm_damping' must be >= 0, got {lm_damping}")
        self.lm_damping = float(lm_damping)
        if not gain > 0:
            raise DualArmError(f"{self.name}: argument 'gain' must be > 0, got {gain}")
        self.gain = float(gain)
        self.axis_weights = np.broadcast_to(np.asarray(axis_weights, float), (6,)).copy()
        self._lm_axes = _axis_bits(self.axis_weights)
        self._free_axis = _free_axis(self.axis_weights)
        self.target = PoseTarget(max_target_speed)
        self.error = np.zeros(6)
        self.E = np.eye(4)  # cur^-1 T of the last compute
        self._computed = False
        self._Jl = np.zeros((6, 6))
        # The tick's motion (control.tick_motion), set by the controller; None: first-order
        # rows. The histories the rows extrapolate from: the previous body Jacobian M and
        # difference M - M_prev, and the same of the goal's body twist; how many of each are
        # valid, and the tick they are from.
        self.motion = None
        self._history = np.zeros((2, 6))
        self._hist = self._nu_count = 0
        self._tick, self._kin = -10, None  # the kinematics update of the last compute
        # The extrapolation weights of the last compute (0: first order, 1/2: midpoint), of
        # the Jacobian and of the goal's twist.
        self.extrapolation = (0.0, 0.0)

    def bind(self, system) -> int:
        self.nrows = 6
        self._history = np.zeros((2, 6 * system.nv + 6))
        return 6

    def row_weights(self, weight):
        return weight * self.axis_weights

    def set_axis_weights(self, axis_weights) -> None:
        """Per-axis weights on ``[linear xyz, angular xyz]`` of the error (0: axis left free)."""
        self.axis_weights = np.broadcast_to(np.asarray(axis_weights, float), (6,)).copy()
        self._lm_axes = _axis_bits(self.axis_weights)
        self._free_axis = _free_axis(self.axis_weights)
        self.set_weight(self._weight_arg)

    def set_target(self, T: pin.SE3 | None, twist=None, name: str = "T") -> None:
        """New goal pose ``T`` with an optional feed-forward ``twist`` (6,); None turns the task
        off. A non-finite or malformed input is a [`DualArmError`][dualarm_qp.errors.DualArmError]
        naming ``name``."""
        if T is None:
            self.active = False
            return
        H = _check_pose(name, T)
        if twist is not None:
            twist = check_vector("twist", twist, 6)
        self.target.set(H, twist)
        self.active = True

    def _pose(self, kin) -> np.ndarray:
        """The 4x4 pose this task controls, from the tick's kinematics."""
        raise NotImplementedError

    def _jacobian(self, kin) -> np.ndarray:
        """(6, nv) map from v to the pose's twist ``[d/dt p; w]`` in its parent frame's axes."""
        raise NotImplementedError

    def compute(self, kin, dt: float) -> None:
        T = self._pose(kin)
        tgt = self.target
        if not tgt.has_current:
            # The first tick tracks from the measured pose: toward a goal given before it at
            # the rate limit, or, with no goal yet, holding here.
            tgt.start_at(T)
        walk = not tgt.settled
        step_lin = step_ang = math.inf  # no speed limit (set after the goal): arrive at once
        if walk and tgt.max_speed is not None:
            vmax, wmax = tgt.max_speed
            step_lin, step_ang = vmax * dt, wmax * dt
        use_twist = self.active and tgt.feed_forward(dt)
        m = self.motion
        weight, hist, nu_count = 0.0, 0, 0
        # The histories go on only from the kinematics' previous update: any tick without rows
        # in between (a hold, a stop) updates them too, and breaks the chain.
        if m is not None and kin.tick == self._tick + 1 and kin is self._kin:
            weight, hist, nu_count = m.weight, self._hist, self._nu_count
        arrived, self.lm, c, c_twist = pose_rows(
            T, tgt.cur_H, tgt.goal_H, walk, step_lin, step_ang, self._jacobian(kin),
            tgt._twist, use_twist, self._history, hist, nu_count, weight, self.active,
            self.gain, self._lm_gain, self.lm_threshold**2, self.lm_angular_threshold**2,
            self._lm_axes, self._free_axis,
            self.E, self.error, self._Jl, self.A, self.b,
        )  # fmt: skip
        if arrived:
            tgt.settled = True
        self.extrapolation = (c, c_twist)
        # This tick's M and nu* go on into the next tick only if they were computed: an
        # inactive task, or a twist not fed forward (absent, stale, the target lagging),
        # starts over.
        self._hist = _NEXT[hist] if self.active else 0
        self._nu_count = _NEXT[nu_count] if use_twist and not (walk and not arrived) else 0
        self._tick, self._kin = kin.tick, kin
        self._computed = True

    def forget(self) -> None:
        """Drop the last compute's error (a reset controller reports none until it ticks)."""
        self._computed = False
        self.error[:] = 0.0
        self.E[:] = np.eye(4)
        self._hist = self._nu_count = 0
        self.extrapolation = (0.0, 0.0)

    def set_weight(self, weight) -> None:
        super().set_weight(weight)
        w = self.sqrt_weight
        # Damping that grows with the error (Levenberg-Marquardt): negligible near the target,
        # it keeps a far or unreachable target from driving a stretched arm into chatter. While
        # the tracked target still walks toward a far goal, the goal's distance counts: the
        # small lag alone would leave a singular arm undamped (bang-bang at its limits).
        self._lm_gain = self.lm_damping * float(w @ w) / 6.0

    def error_norms(self) -> tuple[float, float]:
        """``(|p - p*|, |log3(R*^T R)|)``: E's translation is ``R*^T (p - p*)``, same norm."""
        if not self._computed:
            return 0.0, 0.0
        x, y, z = self.E[:3, 3].tolist()
        a, b, c = self.error[3:].tolist()
        return math.sqrt(x * x + y * y + z * z), math.sqrt(a * a + b * b + c * c)

    @property
    def position_error(self) -> float:
        """The last compute's position error (m)."""
        return self.error_norms()[0]

    @property
    def rotation_error(self) -> float:
        """The last compute's rotation error (rad)."""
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
        lm_damping: Levenberg-Marquardt factor: ``lm_damping * mean(w) * (max(0, |e_lin|^2 -
            lm_threshold^2) + max(0, |e_ang|^2 - lm_angular_threshold^2))`` is added to the
            diagonal of the QP (the norms over the axes of non-zero weight: an axis the task
            leaves free, such as the roll of a spinning joint six, is no error to damp). A far
            or unreachable target then gives damped motion instead of Gauss-Newton overshoot
            (bang-bang at the velocity limits); tracking near the target is exact.
        lm_threshold: m, the position error past which the damping starts (2 cm).
        lm_angular_threshold: rad, the rotation error past which it starts (0.1 rad, 5.7 deg).
            Each unit has its own threshold: a sum of metres and radians against 2 cm made a
            20 mrad rotation lag count as a 2 cm miss, and the rocking of a teleoperated tool
            (the bench's circle: a 30 mrad lag without feed-forward) damped the whole QP and
            tripled A's end-effector error. 0.1 rad is the same 2 cm at 0.2 m, about a tool's
            length from the wrist: a rotation error that moves a held object as far as the
            linear threshold. Above both thresholds the damping is what it was (the same gain
            per m^2 and rad^2).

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
        lm_threshold: float = 0.02,
        lm_angular_threshold: float = 0.1,
    ):
        self.hard = hard
        self.slack_penalty = float(slack_penalty)
        self.form = form
        super().__init__(
            gain, weight, axis_weights, max_target_speed, lm_damping, lm_threshold,
            lm_angular_threshold,
        )  # fmt: skip

    def row_weights(self, weight):
        return super().row_weights(weight) * (self.slack_penalty if self.hard else 1.0)

    def set_hard(self, hard: bool) -> None:
        """Make the task hard (a slack penalised ``slack_penalty`` times the weight) or soft."""
        self.hard = bool(hard)
        self.set_weight(self._weight_arg)

    def _pose(self, kin) -> np.ndarray:
        return kin.H23

    def _jacobian(self, kin) -> np.ndarray:
        # The tick's shared JR: v -> [d/dt 2p3; 2w3], {2} axes (the rows take 3Omega2 JR).
        return kin.JR


class FramePoseTask(_PoseTask):
    """A's end-effector {2} in the world: the paper's secondary task ``xA``.

    Same arguments as [`RelativePoseTask`][dualarm_qp.control.tasks.pose.RelativePoseTask] (without
    ``hard`` and ``form``). The target is ``0T2`` and the feed-forward ``twist = [d/dt 0p2*; 0w2*]``
    in world coordinates.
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
        lm_threshold: float = 0.02,
        lm_angular_threshold: float = 0.1,
    ):
        super().__init__(
            gain, weight, axis_weights, max_target_speed, lm_damping, lm_threshold,
            lm_angular_threshold,
        )  # fmt: skip

    def _pose(self, kin) -> np.ndarray:
        return kin.a.H_we

    def _jacobian(self, kin) -> np.ndarray:
        # A's end-effector twist in the world, W_A (the rows take 2Omega0 W_A).
        return kin.W[0:6]
