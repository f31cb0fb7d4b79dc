"""The compiled SE(3) functions against Pinocchio and against finite differences."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import expm

from dualarm_qp import lie

# Rotation angles that exercise every branch: the series near zero, both sides of each
# threshold, the general case and the half-turn branch.
ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 9.99e-4, 1.001e-3, 9.9e-3, 0.0101, 0.099, 0.101, 0.5, 3.1]
NEAR_PI = [1e-2, 1e-4, 1e-6, 1e-8, 0.0]


def pose(rng, theta):
    xi = rng.normal(size=6)
    axis = xi[3:] / np.linalg.norm(xi[3:])
    xi[3:] = theta * axis
    return xi, pin.exp6(pin.Motion(xi))


def hat(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = pin.skew(xi[3:])
    X[:3, 3] = xi[:3]
    return X


def numeric_jlog6(T, eps=1e-6):
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus = pin.log6(T * pin.exp6(pin.Motion(d))).vector
        minus = pin.log6(T * pin.exp6(pin.Motion(-d))).vector
        J[:, k] = (plus - minus) / (2 * eps)
    return J


@pytest.mark.parametrize("theta", ANGLES)
def test_log6_and_exp6_equal_pinocchio(rng, theta):
    out, H = np.empty(6), np.empty((4, 4))
    for _ in range(5):
        xi, T = pose(rng, theta)
        lie.log6(T.homogeneous, out)
        assert np.allclose(out, pin.log6(T).vector, rtol=0, atol=1e-11)
        lie.exp6(xi, H)
        # The matrix exponential of the twist's 4x4 form is the reference; Pinocchio's exp6
        # itself is off by up to 1.6e-14 near theta = 1e-3.
        assert np.allclose(H, expm(hat(xi)), rtol=0, atol=2e-15)
        assert np.allclose(H, pin.exp6(pin.Motion(xi)).homogeneous, rtol=0, atol=1e-13)


@pytest.mark.parametrize("gap", NEAR_PI)
def test_log6_near_a_half_turn_inverts_exp6(rng, gap):
    # At a half turn +-axis are both logarithms: check exp6(log6(T)) = T instead.
    out, H = np.empty(6), np.empty((4, 4))
    for _ in range(5):
        _, T = pose(rng, np.pi - gap)
        lie.log6(T.homogeneous, out)
        assert np.linalg.norm(out[3:]) <= np.pi + 1e-12
        lie.exp6(out, H)
        assert np.allclose(H, T.homogeneous, rtol=0, atol=1e-9)


@pytest.mark.parametrize("theta", [*ANGLES, np.pi - 1e-3])
def test_jlog6_matches_finite_differences_and_pinocchio(rng, theta):
    J = np.empty((6, 6))
    for _ in range(3):
        _, T = pose(rng, theta)
        lie.jlog6(T.homogeneous, J)
        # Central differences of pin.log6: truncation ~1e-12, rounding ~1e-10 (and the
        # curvature of log6 near a half turn).
        assert np.abs(J - numeric_jlog6(T)).max() < (1e-6 if theta > 2 else 1e-8)
        # Pinocchio's own Jlog6 switches to its series a little late (errors up to 2e-7 just
        # under theta = 1e-3, where ours matches the differences to 4e-10).
        assert np.abs(J - pin.Jlog6(T)).max() < 1e-6


def test_composition_and_inverse(rng):
    out = np.empty((4, 4))
    for _ in range(20):
        A, B = pin.SE3.Random(), pin.SE3.Random()
        lie.mul(A.homogeneous, B.homogeneous, out)
        assert np.allclose(out, (A * B).homogeneous, rtol=0, atol=1e-15)
        lie.inv_mul(A.homogeneous, B.homogeneous, out)
        assert np.allclose(out, A.actInv(B).homogeneous, rtol=0, atol=1e-15)
