"""SE(3) on plain arrays, compiled: composition, inverse, ``log6``, ``exp6`` and ``Jlog6``.

A pose is a 4x4 homogeneous matrix ``H = [[R, p], [0, 1]]`` (float64, C order); a twist is
``[v; w]``, linear first, as in Pinocchio and [`dualarm_qp.spatial`][dualarm_qp.spatial]. The
functions equal Pinocchio's ``log6``, ``exp6`` and ``Jlog6`` to rounding (``tests/test_lie.py``
checks them against Pinocchio, near the identity and near a half turn). They exist because the
control tick calls them from inside its compiled kernels, where a call into Pinocchio is not
possible.

- ``log6(H)``: the twist ``xi`` with ``exp6(xi) = H``; its angular part has norm <= pi.
- ``jlog6(H)``: ``d log6(H exp6(d)) / dd`` at ``d = 0``, the inverse right Jacobian of SE(3)
  (Barfoot, *State Estimation for Robotics*, eq. 7.86 with ``xi -> -xi``).
"""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.jit import kernel


@kernel
def inv_mul(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A^-1 B`` for poses A, B (``out`` may not alias A or B)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]
        dx, dy, dz = B[0, 3] - A[0, 3], B[1, 3] - A[1, 3], B[2, 3] - A[2, 3]
        out[i, 3] = A[0, i] * dx + A[1, i] * dy + A[2, i] * dz
        out[3, i] = 0.0
    out[3, 3] = 1.0


@kernel
def mul(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A B`` for poses A, B (``out`` may not alias A or B)."""
    for i in range(3):
        for j in range(4):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
        out[i, 3] += A[i, 3]
        out[3, i] = 0.0
    out[3, 3] = 1.0


@kernel
def rotate_column(H: np.ndarray, M: np.ndarray, row: int, k: int) -> tuple[float, float, float]:
    """``R M[row:row+3, k]``, with R the rotation of pose H: one 3-vector half of a twist.
    ``rotate_column(H.T, ...)`` turns it by ``R^T``."""
    a, b, c = M[row, k], M[row + 1, k], M[row + 2, k]
    return (
        H[0, 0] * a + H[0, 1] * b + H[0, 2] * c,
        H[1, 0] * a + H[1, 1] * b + H[1, 2] * c,
        H[2, 0] * a + H[2, 1] * b + H[2, 2] * c,
    )


@kernel
def log3(R: np.ndarray) -> tuple[float, float, float, float]:
    """``(wx, wy, wz, theta)``: the rotation vector of R (``|w| = theta <= pi``)."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    sx, sy, sz = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]  # 2 sin(theta) axis
    s = 0.5 * math.sqrt(sx * sx + sy * sy + sz * sz)
    theta = math.atan2(s, c)
    if c > -0.99:
        # theta / (2 sin theta), by its series where sin theta is tiny.
        k = 0.5 * (1.0 + theta * theta / 6.0) if theta < 1e-5 else 0.5 * theta / s
        return k * sx, k * sy, k * sz, theta
    # Near a half turn the antisymmetric part vanishes: the axis comes from the symmetric
    # part, R + R^T = 2 c I + 2 (1 - c) a a^T, and its sign from the antisymmetric part.
    d = 1.0 - c
    i = 0
    if R[1, 1] > R[i, i]:
        i = 1
    if R[2, 2] > R[i, i]:
        i = 2
    ai = math.sqrt(max(0.0, (R[i, i] - c) / d))
    a0 = 0.5 * (R[0, i] + R[i, 0]) / (d * ai)
    a1 = 0.5 * (R[1, i] + R[i, 1]) / (d * ai)
    a2 = 0.5 * (R[2, i] + R[i, 2]) / (d * ai)
    if i == 0:
        a0 = ai
    elif i == 1:
        a1 = ai
    else:
        a2 = ai
    if a0 * sx + a1 * sy + a2 * sz < 0.0:
        a0, a1, a2 = -a0, -a1, -a2
    return theta * a0, theta * a1, theta * a2, theta


@kernel
def _beta(theta: float) -> float:
    """``1/theta^2 - (1 + cos theta) / (2 theta sin theta)``, the S(w)^2 factor of Jlog3."""
    if theta < 1e-3:
        t2 = theta * theta
        return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    return 1.0 / (theta * theta) - 0.5 / (theta * math.tan(0.5 * theta))


@kernel
def log6(H: np.ndarray, out: np.ndarray) -> None:
    """``out = log6(H) = [v; w]``: ``v = V(w)^-1 p``, ``V^-1 = I - S(w)/2 + beta S(w)^2``."""
    wx, wy, wz, theta = log3(H)
    px, py, pz = H[0, 3], H[1, 3], H[2, 3]
    b = _beta(theta)
    # w x p and w x (w x p)
    cx, cy, cz = wy * pz - wz * py, wz * px - wx * pz, wx * py - wy * px
    ccx, ccy, ccz = wy * cz - wz * cy, wz * cx - wx * cz, wx * cy - wy * cx
    out[0] = px - 0.5 * cx + b * ccx
    out[1] = py - 0.5 * cy + b * ccy
    out[2] = pz - 0.5 * cz + b * ccz
    out[3], out[4], out[5] = wx, wy, wz


@kernel
def exp6(xi: np.ndarray, out: np.ndarray) -> None:
    """``out = exp6(xi)``: ``R = I + A S + B S^2``, ``p = (I + B S + C S^2) v``, S = S(w)."""
    vx, vy, vz, wx, wy, wz = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-4:  # theta < 0.01: series, exact to rounding (the next terms are < 1e-16)
        A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        C = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        theta = math.sqrt(t2)
        s = math.sin(theta)
        h = math.sin(0.5 * theta) / theta
        # (1 - cos) / theta^2 as 2 sin^2(theta/2) / theta^2: no cancellation.
        A, B, C = s / theta, 2.0 * h * h, (theta - s) / (t2 * theta)
    # S^2 = w w^T - t2 I
    out[0, 0] = 1.0 + B * (wx * wx - t2)
    out[1, 1] = 1.0 + B * (wy * wy - t2)
    out[2, 2] = 1.0 + B * (wz * wz - t2)
    out[0, 1] = -A * wz + B * wx * wy
    out[1, 0] = A * wz + B * wx * wy
    out[0, 2] = A * wy + B * wx * wz
    out[2, 0] = -A * wy + B * wx * wz
    out[1, 2] = -A * wx + B * wy * wz
    out[2, 1] = A * wx + B * wy * wz
    cx, cy, cz = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx
    ccx, ccy, ccz = wy * cz - wz * cy, wz * cx - wx * cz, wx * cy - wy * cx
    out[0, 3] = vx + B * cx + C * ccx
    out[1, 3] = vy + B * cy + C * ccy
    out[2, 3] = vz + B * cz + C * ccz
    out[3, 0] = out[3, 1] = out[3, 2] = 0.0
    out[3, 3] = 1.0


@kernel
def _skew(x: float, y: float, z: float) -> np.ndarray:
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2], S[1, 2] = -z, y, -x
    S[1, 0], S[2, 0], S[2, 1] = z, -y, x
    return S


@kernel
def _mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@kernel
def jlog6_from(xi: np.ndarray, out: np.ndarray) -> None:
    """``out = Jlog6`` of the pose whose logarithm is ``xi = [rho; phi]``.

    ``[[J3, -J3 Q J3], [0, J3]]`` with ``J3 = I + S(phi)/2 + beta S(phi)^2`` (Jlog3) and
    ``Q = Q(-rho, -phi)``, Barfoot's eq. 7.86.
    """
    P = _skew(xi[3], xi[4], xi[5])
    Rh = _skew(xi[0], xi[1], xi[2])
    t2 = xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5]
    theta = math.sqrt(t2)
    if theta < 0.1:
        # The closed forms cancel catastrophically for small theta (c3's numerator is
        # theta^5 / 60 from terms of size theta); the series to theta^6 is exact to rounding.
        t4, t6 = t2 * t2, t2 * t2 * t2
        c1 = 1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0 - t6 / 362880.0
        c2 = 1.0 / 24.0 - t2 / 720.0 + t4 / 40320.0 - t6 / 3628800.0
        c3 = 1.0 / 120.0 - t2 / 2520.0 + t4 / 120960.0 - t6 / 9979200.0
    else:
        s, c = math.sin(theta), math.cos(theta)
        c1 = (theta - s) / (t2 * theta)
        c2 = (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2)
        c3 = (2.0 * theta - 3.0 * s + theta * c) / (2.0 * t2 * t2 * theta)
    PR, RP = _mm(P, Rh), _mm(Rh, P)
    PRP = _mm(PR, P)
    PP = _mm(P, P)
    Q = (
        -0.5 * Rh
        + c1 * (PR + RP - PRP)
        - c2 * (_mm(P, PR) + _mm(RP, P) - 3.0 * PRP)
        + c3 * (_mm(PRP, P) + _mm(P, PRP))
    )
    b = _beta(theta)
    J3 = 0.5 * P + b * PP
    for i in range(3):
        J3[i, i] += 1.0
    top = _mm(_mm(J3, Q), J3)
    for i in range(3):
        for j in range(3):
            out[i, j] = out[i + 3, j + 3] = J3[i, j]
            out[i, j + 3] = -top[i, j]
            out[i + 3, j] = 0.0


@kernel
def jlog6(H: np.ndarray, out: np.ndarray) -> None:
    """``out = Jlog6(H)`` (6x6), Pinocchio's ``pin.Jlog6``."""
    xi = np.empty(6)
    log6(H, xi)
    jlog6_from(xi, out)
