import numpy as np
import pinocchio as pin

from dualarm_qp.spatial import (
    rotation_pair,
    shift_rotate_matrix,
    skew,
    twist_shift,
    wrench_transform,
)


def test_skew_is_cross_product(rng):
    for _ in range(20):
        v, w = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(skew(v) @ w, np.cross(v, w))
        assert np.allclose(skew(v).T, -skew(v))


def test_wrench_transform_shifts_point_velocity(rng):
    # A rigid body with twist [v; w] at point o: the point o + r moves at v + w x r.
    v, w, r = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    shifted = wrench_transform(r) @ np.r_[v, w]
    assert np.allclose(shifted[:3], v + np.cross(w, r))
    assert np.allclose(shifted[3:], w)
    assert twist_shift is wrench_transform


def test_shift_rotate_matrix_is_the_product_of_the_paper_matrices(rng):
    R = pin.exp3(rng.normal(size=3))
    r = rng.normal(size=3)
    assert np.allclose(shift_rotate_matrix(R, r), wrench_transform(r) @ rotation_pair(R))
    assert np.allclose(shift_rotate_matrix(R), rotation_pair(R))
