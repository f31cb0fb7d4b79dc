"""The motion over one control tick, as known at its start: second-order tracking.

A tick computes ``v`` at ``q_k`` and the robot holds it for ``dt``; the error that counts is the one
at ``q_{k+1} = integrate(q_k, v, dt)`` against the target at ``t_{k+1}``. A pose task's rows
([`dualarm_qp.control.tasks.pose`][dualarm_qp.control.tasks.pose]) ask ``d/dt e = -K e`` of its
error ``e = log6(T*^-1 T)``:

    Jlog6(E) (M v - Ad(E^-1) nu*) = -K e,        M = Omega(R^T) J

with ``M`` the body Jacobian (``J`` is the task's Jacobian in its parent frame's axes: JR of
eq. (2) / eq. (13) in {2} for the relative task, A's end-effector Jacobian in the world for
the reference task of eq. (18); ``Omega(R^T)`` turns a twist ``[d/dt p; w]`` in those axes
into the body twist, in the axes of the task's own end frame) and ``nu*`` the target's body
twist, in the target's axes.

**First order** (``"first_order"``): the rows are the tangent at ``t_k``. Over the tick the
pose really moves by ``log6(T_k^-1 T_{k+1}) = dt M(q_k) v + dt^2/2 (dM/dt) v + O(dt^3)``; the
dropped ``dt^2/2 (dM/dt) v`` (a wrist spinning at ``w`` carries the tool on an arc, about
``r (w dt)^2 / 2`` off the straight line) is corrected by the feedback only at the rate
``K dt``: a steady error ``dt |(dM/dt) v| / (2 K)``, first order in ``dt`` and growing as the
square of the speed. The target's acceleration likewise leaves ``dt |d nu*/dt| / (2 K)``.

**Second order** (``"extrapolated"``, the default): the rows describe the whole tick. For a
velocity held over ``[t_k, t_k + dt]`` the body twist ``M(q(s)) v`` integrates, by the
midpoint rule and the Magnus expansion (its commutator term is ``O(dt^3)``), to
``log6(T_k^-1 T_{k+1}) = dt M(q_mid) v + O(dt^3)``; the target's to ``dt nu*(t_k + dt/2)``.
So the rows take ``M`` and ``nu*`` at the tick's midpoint,

    M_mid   = M_k   + c  (M_k - M_{k-1}),
    nu*_mid = nu*_k + c' (nu*_k - nu*_{k-1}),          c, c' = 1/2 where the motion is smooth,

from the previous tick's body Jacobian and target twist: no second kinematics pass.
``M_k - M_{k-1} = dt dM/dt + O(dt^2)`` along the motion the robot made over the last tick,
which the command repeats to ``O(dt)``: the drift ``dt^2/2 (dM/dt) v`` of every joint, those
imposed (the paper's spin) and those the controller moves alike, is known to ``O(dt^3)``.
The error after the tick is then ``(1 - K dt) e_k + O(dt^3)``: a steady error ``O(dt^2)``;
halving ``dt`` quarters it (``tests/control/test_tick_motion.py``).

**The limiter.** The extrapolation assumes the motion goes on as in the last tick, which a
command that chatters (a joint or a base bang-banging between its velocity limits at a
singularity), a jump of the configuration (a new start) or a target twist that steps (the
viewer's piecewise-constant drag ramps) do not. As slope limiters do in finite-volume schemes,
each entry of ``M`` and ``nu*`` falls back to first order where its last two differences
disagree:

    rho_i = |D_k,i - D_{k-1},i| / |D_k,i|,   D_k = M_k - M_{k-1}   (nu*: the same),
    entry i takes  c_i = 1/2 (rho_i <= 1/4),  0 (rho_i >= 3/4),  linear between.

On a smooth motion ``rho = O(dt)`` (``dt w`` for a wrist spinning at ``w``: 0.02 at 3 rev/s
and 1 kHz), so ``c = 1/2`` exactly. A chattering joint gives ``rho ~ 2`` in the entries it
moves, a configuration jump or a twist step ``rho ~ 1``: those entries get first-order rows,
and the entries that a smooth motion rules keep the midpoint. (Entry by entry, a base that
chatters under a smoothly turning arm costs the arm's entries nothing.) The history is only
used across consecutive ticks with rows (no hold, no reset between them), and the weights
need two differences, so a fresh controller is first order for its first two ticks. A task
reports the weights it used as ``extrapolation = (c, c_twist)``: 1/2 times the largest
limited difference over the largest difference.
"""

from __future__ import annotations

# The limiter (RHO_FULL, RHO_NONE, limiter) is compiled into the pose tasks' kernels: it lives
# in their file, whose change is what refreshes numba's cache of them.
from dualarm_qp.control.tasks.pose import RHO_FULL, RHO_NONE, limiter
from dualarm_qp.errors import DualArmError

__all__ = ["RHO_FULL", "RHO_NONE", "SCHEMES", "TickMotion", "limiter"]

SCHEMES = ("extrapolated", "first_order")


class TickMotion:
    """One controller's tick-motion scheme, shared with its pose tasks.

    Args:
        scheme: one of `SCHEMES` (see [the module docstring][dualarm_qp.control.tick_motion]).

    ``weight`` is the largest extrapolation weight, 1/2 for ``"extrapolated"`` and 0 for
    ``"first_order"``. A task extrapolates from its last compute only if that was on the
    previous update of the same kinematics (``Kinematics.tick``): a tick without rows (hold,
    a safe stop commanded from outside) still updates the kinematics and breaks the chain, and
    a reset makes the tasks forget their histories.
    """

    def __init__(self, scheme: str = "extrapolated"):
        if scheme not in SCHEMES:
            raise DualArmError(f"argument 'tick_motion' must be one of {SCHEMES}, got {scheme!r}")
        self.scheme = scheme
        self.weight = 0.5 if scheme == "extrapolated" else 0.0
