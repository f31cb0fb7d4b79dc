"""Time-windowed target trajectories for scripted scenarios.

A *pose channel* (B's tool relative to A's end-effector, or A's end-effector in the world) is an
origin pose plus a list of segments. Each segment is active in its window ``[start, end]`` and
yields a *displacement*: a translation ``d`` and a rotation vector ``r``, zero before the
window and frozen at its final value after it. Displacements superpose, so segments compose:
in sequence (a line, then a circle from where the line ended) or at once (a circle drawn while
a line drifts). With the segments ordered by start time::

    p(t) = p0 + sum_i d_i(t)
    R(t) = exp(r_n(t)) ... exp(r_1(t)) R0

Translations and rotation vectors are in the channel's parent frame: {2} for the relative
channel, the world {0} for the reference channel. The feed-forward twist is
``[d/dt p; w]`` in that same frame, which is what
[`set_relative_target`][dualarm_qp.control.controller.Controller.set_relative_target] and
[`set_reference_target`][dualarm_qp.control.controller.Controller.set_reference_target] take.

A *velocity channel* imposes a velocity on one or more components of v during its windows: a base
drive (the base's own velocity coordinates, see [`dualarm_qp.robot`][dualarm_qp.robot]), a base hold
(zero), or a joint spin (the paper's joint six). Outside every window the components are free.

Every profile is smooth: position segments use the quintic minimum-jerk time scaling
``s(u) = 10u^3 - 15u^4 + 6u^5`` (zero velocity and acceleration at both ends) unless
``profile = "linear"``; waypoints use a clamped cubic spline (zero velocity at both ends);
velocity ramps use the same quintic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from dualarm_qp.errors import DualArmError

PROFILES = ("smooth", "linear")
_AXES = {"x": 0, "y": 1, "z": 2}
_ZERO3 = np.zeros(3)


def time_scaling(u: float, profile: str = "smooth") -> tuple[float, float]:
    """``(s, ds/du)`` of the time scaling at ``u`` in [0, 1] (clamped outside)."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    if profile == "linear":
        return u, 1.0
    u2 = u * u
    return u2 * u * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - u) ** 2


def plane_axes(plane: str) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors of a plane named by two axis letters, e.g. ``"xy"`` or ``"zx"``."""
    if len(plane) != 2 or plane[0] not in _AXES or plane[1] not in _AXES or plane[0] == plane[1]:
        raise DualArmError(
            f"'plane' must be two different axes of x, y, z (e.g. 'xy'), got {plane!r}"
        )
    e1, e2 = np.zeros(3), np.zeros(3)
    e1[_AXES[plane[0]]] = 1.0
    e2[_AXES[plane[1]]] = 1.0
    return e1, e2


def _vector(name: str, value, n: int = 3) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise DualArmError(f"'{name}' must be {n} finite numbers, got {value!r}")
    return arr


@dataclass
class Segment:
    """A displacement over the window ``[start, end]`` (seconds)."""

    start: float
    end: float

    kind = "segment"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and math.isfinite(self.end)):
            raise DualArmError("'start' and 'end' must be finite")
        if self.start < 0:
            raise DualArmError(f"'start' must be >= 0, got {self.start}")
        if self.end <= self.start:
            raise DualArmError(f"'end' ({self.end}) must be after 'start' ({self.start})")

    def phase(self, t: float) -> tuple[float, float]:
        """(u in [0, 1], du/dt) of the window at time t."""
        span = self.end - self.start
        if t <= self.start:
            return 0.0, 0.0
        if t >= self.end:
            return 1.0, 0.0
        return (t - self.start) / span, 1.0 / span

    def displacement(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(d, r, d_dot, w)``: translation, rotation vector, their rates (w is the spatial
        angular velocity of ``exp(r)``), all in the parent frame."""
        raise NotImplementedError


@dataclass
class Hold(Segment):
    """No displacement: keep the pose (documents an explicit hold in a scenario)."""

    kind = "hold"

    def displacement(self, t):
        return _ZERO3, _ZERO3, _ZERO3, _ZERO3


@dataclass
class Line(Segment):
    """Straight line by ``to`` (m), optionally rotating by the rotation vector ``rotate`` (rad),
    both in the parent frame, with the minimum-jerk (or linear) profile."""

    to: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    profile: str = "smooth"

    kind = "line"

    def __post_init__(self) -> None:
        super().__post_init__()
        self.to = _vector("to", self.to)
        self.rotate = _vector("rotate", self.rotate)
        if self.profile not in PROFILES:
            raise DualArmError(f"'profile' must be one of {PROFILES}, got {self.profile!r}")

    def displacement(self, t):
        u, du = self.phase(t)
        s, ds = time_scaling(u, self.profile)
        return self.to * s, self.rotate * s, self.to * (ds * du), self.rotate * (ds * du)


@dataclass
class Circle(Segment):
    """A circle of ``radius`` (m) through the point where the segment starts.

    ``plane`` names two parent-frame axes ``e1 e2``: the centre sits at ``-radius e1`` from the
    start point and the motion begins along ``+e2`` (``direction = -1`` reverses it). ``turns``
    revolutions over the window, phase with the minimum-jerk (or linear) profile.
    """

    radius: float = 0.1
    plane: str = "xy"
    turns: float = 1.0
    direction: int = 1
    profile: str = "smooth"

    kind = "circle"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise DualArmError(f"'radius' must be > 0, got {self.radius}")
        if not (math.isfinite(self.turns) and self.turns > 0):
            raise DualArmError(f"'turns' must be > 0, got {self.turns}")
        if self.direction not in (1, -1):
            raise DualArmError(f"'direction' must be 1 or -1, got {self.direction}")
        if self.profile not in PROFILES:
            raise DualArmError(f"'profile' must be one of {PROFILES}, got {self.profile!r}")
        self._e1, self._e2 = plane_axes(self.plane)

    def displacement(self, t):
        u, du = self.phase(t)
        s, ds = time_scaling(u, self.profile)
        a = 2.0 * math.pi * self.turns * s
        a_dot = 2.0 * math.pi * self.turns * ds * du
        c, sn = math.cos(a), self.direction * math.sin(a)
        r = self.radius
        d = r * ((c - 1.0) * self._e1 + sn * self._e2)
        d_dot = r * a_dot * (-math.sin(a) * self._e1 + self.direction * c * self._e2)
        return d, _ZERO3, d_dot, _ZERO3


@dataclass
class Square(Segment):
    """A square of ``side`` (m) with a corner at the start point: sides along ``+e1, +e2,
    -e1, -e2`` of ``plane`` (``direction = -1`` swaps the turning sense), each side a quarter
    of the window with its own minimum-jerk profile (the path stops at every corner)."""

    side: float = 0.2
    plane: str = "yz"
    direction: int = 1
    profile: str = "smooth"

    kind = "square"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.side) and self.side > 0):
            raise DualArmError(f"'side' must be > 0, got {self.side}")
        if self.direction not in (1, -1):
            raise DualArmError(f"'direction' must be 1 or -1, got {self.direction}")
        if self.profile not in PROFILES:
            raise DualArmError(f"'profile' must be one of {PROFILES}, got {self.profile!r}")
        e1, e2 = plane_axes(self.plane)
        e2 = e2 * self.direction
        self._corners = self.side * np.array([_ZERO3, e1, e1 + e2, e2, _ZERO3])

    def displacement(self, t):
        u, du = self.phase(t)
        k = min(int(u * 4.0), 3)
        s, ds = time_scaling(u * 4.0 - k, self.profile)
        a, b = self._corners[k], self._corners[k + 1]
        return a + (b - a) * s, _ZERO3, (b - a) * (ds * 4.0 * du), _ZERO3


@dataclass
class Waypoints(Segment):
    """A smooth path through ``points`` (displacements from where the segment starts, m) and
    optional ``rotations`` (rotation vectors, rad), reached at ``times`` (absolute seconds
    inside the window; evenly spaced by default). A clamped cubic spline: zero velocity at the
    start and at the last point, continuous acceleration in between."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    rotations: np.ndarray | None = None
    times: np.ndarray | None = None

    kind = "waypoints"

    def __post_init__(self) -> None:
        super().__post_init__()
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1 or not np.all(np.isfinite(pts)):
            raise DualArmError(
                f"'points' must be a list of [x, y, z] (at least one), got {self.points!r}"
            )
        n = len(pts)
        if self.times is None:
            times = np.linspace(self.start, self.end, n + 1)[1:]
        else:
            times = np.asarray(self.times, dtype=float)
            if times.shape != (n,) or not np.all(np.isfinite(times)):
                raise DualArmError(
                    f"'times' must have one number per point ({n}), got {self.times!r}"
                )
        knots = np.r_[self.start, times]
        if np.any(np.diff(knots) <= 0) or abs(knots[-1] - self.end) > 1e-9:
            raise DualArmError(
                f"'times' must increase strictly after 'start' ({self.start}) and end at 'end' "
                f"({self.end}), got {times.tolist()}"
            )
        rot = np.zeros((n, 3)) if self.rotations is None else np.asarray(self.rotations, float)
        if rot.shape != (n, 3) or not np.all(np.isfinite(rot)):
            raise DualArmError(f"'rotations' must be one [rx, ry, rz] per point ({n})")
        self.points, self.rotations, self.times = pts, rot, times
        data = np.vstack([np.zeros((1, 6)), np.hstack([pts, rot])])
        self._spline = CubicSpline(knots, data, bc_type="clamped", axis=0)
        self._rate = self._spline.derivative()
        self._final = data[-1]

    def displacement(self, t):
        if t <= self.start:
            return _ZERO3, _ZERO3, _ZERO3, _ZERO3
        if t >= self.end:
            return self._final[:3], self._final[3:], _ZERO3, _ZERO3
        x, xd = self._spline(t), self._rate(t)
        r = x[3:]
        # Spatial angular velocity of exp(r): exp(r) Jexp3(r) r_dot.
        w = pin.exp3(r) @ (pin.Jexp3(r) @ xd[3:]) if np.any(r) else xd[3:]
        return x[:3], r, xd[:3], w


@dataclass
class PoseTrajectory:
    """An origin pose and superposed segments: the target ``(pose, twist)`` at any time.

    ``origin=None`` means "the pose at the start configuration" and is filled in by the
    scenario (`with_origin`). ``offset`` (m, parent frame) shifts the origin: the
    paper's start-from-rest uses it.
    """

    segments: list[Segment] = field(default_factory=list)
    origin: pin.SE3 | None = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.segments = sorted(self.segments, key=lambda s: s.start)
        self.offset = _vector("offset", self.offset)

    def with_origin(self, origin: pin.SE3) -> PoseTrajectory:
        return PoseTrajectory(list(self.segments), pin.SE3(origin), self.offset.copy())

    @property
    def end(self) -> float:
        return max((s.end for s in self.segments), default=0.0)

    def sample(self, t: float) -> tuple[pin.SE3, np.ndarray]:
        """``(target pose, feed-forward twist [d/dt p; w])`` at time ``t``."""
        if self.origin is None:
            raise DualArmError("trajectory has no origin: call with_origin() first")
        p = self.origin.translation + self.offset
        R = self.origin.rotation
        v = np.zeros(3)
        w = np.zeros(3)
        for seg in self.segments:
            d, r, dd, wi = seg.displacement(t)
            p = p + d
            v += dd
            if r.any() or wi.any():
                E = pin.exp3(r)
                R = E @ R
                w = E @ w + wi  # earlier rotations are carried along by the later ones
        return pin.SE3(R, p), np.r_[v, w]


@dataclass
class VelocityWindow:
    """Impose ``velocity`` on v components ``indices`` during ``[start, end]``, ramped in and
    out over ``ramp_in``/``ramp_out`` seconds with the quintic (a zero velocity is a hold)."""

    start: float
    end: float
    indices: tuple[int, ...]
    velocity: np.ndarray
    ramp_in: float = 0.0
    ramp_out: float = 0.0
    kind: str = "drive"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start) and math.isfinite(self.end)) or self.start < 0:
            raise DualArmError("'start' and 'end' must be finite and 'start' >= 0")
        if self.end <= self.start:
            raise DualArmError(f"'end' ({self.end}) must be after 'start' ({self.start})")
        self.velocity = np.atleast_1d(np.asarray(self.velocity, dtype=float))
        if self.velocity.shape != (len(self.indices),) or not np.all(np.isfinite(self.velocity)):
            raise DualArmError(
                f"'velocity' must be {len(self.indices)} finite numbers, "
                f"got {self.velocity.tolist()}"
            )
        for name, ramp in (("ramp_in", self.ramp_in), ("ramp_out", self.ramp_out)):
            if not (math.isfinite(ramp) and ramp >= 0):
                raise DualArmError(f"'{name}' must be >= 0, got {ramp}")
        if self.ramp_in + self.ramp_out > self.end - self.start + 1e-12:
            raise DualArmError(
                f"'ramp_in' + 'ramp_out' ({self.ramp_in + self.ramp_out}) exceeds the window "
                f"({self.end - self.start} s)"
            )

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def scale(self, t: float) -> float:
        """The ramp factor in [0, 1] at time t."""
        if not self.active(t):
            return 0.0
        k = 1.0
        if self.ramp_in > 0:
            k *= time_scaling((t - self.start) / self.ramp_in)[0]
        if self.ramp_out > 0:
            k *= time_scaling((self.end - t) / self.ramp_out)[0]
        return k


def imposed_velocities(windows: list[VelocityWindow], t: float, nv: int) -> dict[int, float]:
    """Components of v imposed at time ``t`` and their values (overlapping windows add)."""
    out: dict[int, float] = {}
    for w in windows:
        if w.active(t):
            k = w.scale(t)
            for i, val in zip(w.indices, w.velocity, strict=True):
                out[i] = out.get(i, 0.0) + k * float(val)
    return out
