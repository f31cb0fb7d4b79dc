"""Spatial algebra of the relative Jacobian: skew, Psi, Omega and the twist shift X.

Conventions (used everywhere in the package):

- A twist is ``[v; w]``: linear velocity first, angular velocity second, both expressed in the
  same frame.
- ``iRj`` is the rotation of frame j in frame i and ``ipj`` the origin of j in i.
- ``X(r) = [[I, -S(r)], [0, I]]`` moves a twist's reference point: if ``[v; w]`` is the
  velocity of a point o, ``X(r) [v; w]`` is the velocity of the point ``o + r`` (same axes).

The pure functions build the paper's matrices for reading and testing;
``shift_rotate_matrix`` forms ``X(r) Omega(R)`` in one Pinocchio call for the control tick.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

_ZERO3 = np.zeros(3)

__all__ = [
    "rotation_pair",
    "shift_rotate_matrix",
    "skew",
    "twist_shift",
    "wrench_transform",
]


def skew(v: np.ndarray) -> np.ndarray:
    """``S(v)``: the 3x3 skew matrix with ``S(v) w = v x w``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def wrench_transform(p: np.ndarray) -> np.ndarray:
    """``iPsij = [[I, -S(ipj)], [0, I]]``, the wrench transformation matrix of eq. (3).

    Applied to a twist it is the twist shift ``X(ipj)``: ``2Psi3 = X(2p3)``.
    """
    psi = np.eye(6)
    psi[:3, 3:] = -skew(p)
    return psi


twist_shift = wrench_transform
"""``X(r) = [[I, -S(r)], [0, I]]``: the same matrix, named for what it does to a twist."""


def rotation_pair(R: np.ndarray) -> np.ndarray:
    """``iOmegaj = [[iRj, 0], [0, iRj]]``, eq. (3): re-expresses a twist in frame i."""
    omega = np.zeros((6, 6))
    omega[:3, :3] = R
    omega[3:, 3:] = R
    return omega


def shift_rotate_matrix(R: np.ndarray, r: np.ndarray | None = None) -> np.ndarray:
    """``X(r) Omega(R) = [[R, -S(r) R], [0, R]]`` as one 6x6 matrix, built in C++.

    It is the SE(3) action matrix of the pose ``(R, -r)``, so Pinocchio forms it in one call.
    ``iPsij iOmegak = shift_rotate_matrix(iRk, ipj)``.
    """
    return pin.SE3(R, -r if r is not None else _ZERO3).toActionMatrix()
