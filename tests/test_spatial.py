import numpy as np

from dualarm_qp.spatial import rotate_shift_into, rotation_pair, skew, twist_shift, wrench_transform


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


def test_rotate_shift_into_matches_matrix_products(rng):
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    r = rng.normal(size=3)
    J = rng.normal(size=(6, 7))
    out = np.empty((6, 7))
    rotate_shift_into(out, R, r, J, -1.0)
    assert np.allclose(out, -wrench_transform(r) @ rotation_pair(R) @ J)
    rotate_shift_into(out, R, None, J)
    assert np.allclose(out, rotation_pair(R) @ J)
