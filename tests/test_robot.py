import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.robot import make_base


@pytest.mark.parametrize("kind", ["omni", "diff_drive"])
def test_integrate_follows_the_exact_arc(kind):
    base = make_base(kind, (0.0, 0.0, 0.0))
    v = np.array([0.4, 0.0, 0.8]) if kind == "omni" else np.array([0.4, 0.8])
    q = np.array([0.3, -0.2, 0.5])
    # One step of 1 s equals a thousand steps of 1 ms: no Euler drift.
    q_one = base.integrate(q, v, 1.0)
    q_many = q.copy()
    for _ in range(1000):
        q_many = base.integrate(q_many, v, 1e-3)
    assert np.allclose(q_one, q_many, atol=1e-12)
    # The arc has radius v/w about a fixed centre.
    radius = 0.4 / 0.8
    centre = q[:2] + radius * np.array([-np.sin(q[2]), np.cos(q[2])])
    assert np.isclose(np.linalg.norm(q_one[:2] - centre), radius)


def test_diff_drive_never_moves_sideways(rng):
    system = dq.load_system(base="diff_drive")
    q = system.neutral()
    for _ in range(300):
        v = rng.uniform(*system.velocity_limits())
        q_next = system.integrate(q, v, 0.01)
        for qs in (system.q_base_a, system.q_base_b):
            (x0, y0, yaw0), (x1, y1, yaw1) = q[qs], q_next[qs]
            d = np.array([x1 - x0, y1 - y0])
            # The chord of an arc bisects the start and end headings: no lateral component.
            mid = 0.5 * (yaw0 + yaw1)
            lateral = -np.sin(mid) * d[0] + np.cos(mid) * d[1]
            assert abs(lateral) < 1e-12
        q = q_next
    # Velocity Jacobian of the base: no column moves the base's own point (q_base[:2], where
    # the arm root's velocity is carried back to by the column's yaw rate) sideways, and the
    # forward column drives it along its heading at unit speed.
    kin = system.update(q, system.new_kinematics())
    JbA, JbB = system.base_jacobians(q)
    for J, qs, root in (
        (JbA, system.q_base_a, kin.a.H_w1[:3, 3]),
        (JbB, system.q_base_b, kin.b.H_w1[:3, 3]),
    ):
        assert J.shape == (6, 2)
        x, y, yaw = q[qs]
        heading, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        for col in J.T:
            p_dot, w = col[:3], col[3:]
            at_base = p_dot + np.cross(w, np.r_[x, y, root[2]] - root)
            assert abs(at_base[:2] @ left) < 1e-12 and abs(at_base[2]) < 1e-12
        assert np.isclose(J[:3, 0][:2] @ heading, 1.0) and np.isclose(J[5, 1], 1.0)


def test_omni_velocity_is_in_the_base_frame():
    system = dq.load_system(base="omni")
    q = system.neutral()
    q[system.q_base_a] = [0.0, 0.0, np.pi / 2]  # A faces +y
    v = np.zeros(system.nv)
    v[0] = 1.0  # forward in the base frame
    q2 = system.integrate(q, v, 0.1)
    assert np.allclose(q2[system.q_base_a], [0.0, 0.1, np.pi / 2])
