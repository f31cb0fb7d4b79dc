"""The collision model's per-tick kernels (numba, [`dualarm_qp.jit`][dualarm_qp.jit]): the scene's
configuration from the system's, the bounding-sphere broad phase, the closest pairs, each
robot's world twist Jacobian and the damper rows.

They are the arithmetic of
[`dualarm_qp.collision.CollisionModel`][dualarm_qp.collision.CollisionModel]'s tick, on the arrays
it preallocates; what they compute, and in which frames, is written in that module's docstring.
Apart, because they are another kind of code (compiled, no Python objects, cached by numba beside
this file) from the model's construction and pair selection.

Frames: world {0}; a twist is ``[v_O; w]`` with the world origin as reference point.
"""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.jit import kernel
from dualarm_qp.lie import rotate_column
from dualarm_qp.robot import base_columns


@kernel
def scene_configuration(
    q: np.ndarray, src: np.ndarray, dst: np.ndarray, yaw_src: np.ndarray, yaw_dst: np.ndarray,
    out: np.ndarray,
) -> None:  # fmt: skip
    """The scene model's configuration from the system's q: ``out[dst] = q[src]``, and each
    planar base joint's (cos, sin) of its yaw."""
    for i in range(src.shape[0]):
        out[dst[i]] = q[src[i]]
    for i in range(yaw_src.shape[0]):
        yaw = q[yaw_src[i]]
        out[yaw_dst[i]] = math.cos(yaw)
        out[yaw_dst[i] + 1] = math.sin(yaw)


@kernel
def closest_under(ds: np.ndarray, d_i: float, max_pairs: int) -> np.ndarray:
    """Indices into ``ds`` of the (at most ``max_pairs``) distances below ``d_i``, closest
    first."""
    order = np.argsort(ds, kind="mergesort")
    n = 0
    while n < order.shape[0] and n < max_pairs and ds[order[n]] < d_i:
        n += 1
    return order[:n]


@kernel
def sphere_gaps(
    centers: np.ndarray, i1: np.ndarray, i2: np.ndarray, rsum: np.ndarray, out: np.ndarray
) -> None:
    """``out[k]``: the gap between pair k's bounding spheres (centre distance minus both
    radii), a lower bound of its distance."""
    for k in range(i1.shape[0]):
        a, b = i1[k], i2[k]
        dx = centers[a, 0] - centers[b, 0]
        dy = centers[a, 1] - centers[b, 1]
        dz = centers[a, 2] - centers[b, 2]
        out[k] = math.sqrt(dx * dx + dy * dy + dz * dz) - rsum[k]


@kernel
def sphere_candidates(gaps: np.ndarray, d_i: float, out: np.ndarray) -> int:
    """Broad phase: the pairs whose sphere gap is below ``d_i`` into ``out[:n]``, in pair
    order; returns n."""
    n = 0
    for k in range(gaps.shape[0]):
        if gaps[k] < d_i:
            out[n] = k
            n += 1
    return n


@kernel
def robot_world_jacobian(
    code: int, H_w1: np.ndarray, x: float, y: float, yaw: float, J_joints: np.ndarray,
    out: np.ndarray,
) -> None:  # fmt: skip
    """One robot's columns of the world twist ``[v_O; w]`` (world-origin reference) into
    ``out`` (6, nv_robot): ``Ad(0T1) Ja`` for the arm, and for a mobile base its columns at the
    world origin, i.e. with the lever ``O - (x, y)``."""
    nb = out.shape[1] - J_joints.shape[1]
    px, py, pz = H_w1[0, 3], H_w1[1, 3], H_w1[2, 3]
    for k in range(J_joints.shape[1]):
        u0, u1, u2 = rotate_column(H_w1, J_joints, 0, k)
        w0, w1, w2 = rotate_column(H_w1, J_joints, 3, k)
        out[0, nb + k] = u0 + py * w2 - pz * w1
        out[1, nb + k] = u1 + pz * w0 - px * w2
        out[2, nb + k] = u2 + px * w1 - py * w0
        out[3, nb + k], out[4, nb + k], out[5, nb + k] = w0, w1, w2
    if code != 0:
        base_columns(code, out, math.cos(yaw), math.sin(yaw), -x, -y)


@kernel
def damper_rows(
    normals: np.ndarray, points: np.ndarray, J: np.ndarray, mask_diff: np.ndarray,
    active: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """``out[r] = ([n; p x n]^T J) * mask_diff[active[r]]`` for each active pair r: its
    ``d_dot`` row (see [`CollisionModel.rows`][dualarm_qp.collision.CollisionModel.rows])."""
    for r in range(active.shape[0]):
        n0, n1, n2 = normals[r, 0], normals[r, 1], normals[r, 2]
        p0, p1, p2 = points[r, 0], points[r, 1], points[r, 2]
        m0, m1, m2 = p1 * n2 - p2 * n1, p2 * n0 - p0 * n2, p0 * n1 - p1 * n0
        pair = active[r]
        for c in range(J.shape[1]):
            val = n0 * J[0, c] + n1 * J[1, c] + n2 * J[2, c] + m0 * J[3, c] + m1 * J[4, c]
            out[r, c] = (val + m2 * J[5, c]) * mask_diff[pair, c]
