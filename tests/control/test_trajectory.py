import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.control.trajectory import (
    Circle,
    Hold,
    Line,
    PoseTrajectory,
    Square,
    VelocityWindow,
    Waypoints,
    imposed_velocities,
    time_scaling,
)
from dualarm_qp.errors import DualArmError

ORIGIN = pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 1.1), np.array([0.1, -0.2, 0.3]))


def fd_twist(traj: PoseTrajectory, t: float, h: float = 1e-6) -> np.ndarray:
    """Central difference of the pose: [d/dt p; w] with w from R(t+h) R(t-h)^T."""
    Tp, _ = traj.sample(t + h)
    Tm, _ = traj.sample(t - h)
    v = (Tp.translation - Tm.translation) / (2 * h)
    w = pin.log3(Tp.rotation @ Tm.rotation.T) / (2 * h)
    return np.r_[v, w]


SEGMENTS = {
    "line": [Line(0.5, 2.0, to=[0.1, -0.2, 0.05], rotate=[0.2, 0.1, -0.4])],
    "circle": [Circle(0.2, 2.2, radius=0.1, plane="zx", turns=1.5, direction=-1)],
    "square": [Square(0.0, 2.0, side=0.2, plane="yz")],
    "waypoints": [
        Waypoints(
            0.3,
            2.3,
            points=[[0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0.05]],
            rotations=[[0, 0, 0.3], [0.2, 0, 0.5], [0.1, -0.3, 0.9]],
        )
    ],
    # Overlapping windows superpose: a circle drawn while a rotating line drifts.
    "composed": [
        Line(0.0, 2.5, to=[0.2, 0, 0], rotate=[0, 0, 0.8]),
        Circle(0.5, 2.0, radius=0.05, plane="xy"),
        Waypoints(1.0, 2.4, points=[[0, 0, 0.1]], rotations=[[0.3, 0.2, 0]]),
        Hold(0.0, 2.5),
    ],
}


@pytest.mark.parametrize("name", sorted(SEGMENTS))
def test_feed_forward_twist_matches_finite_differences(name):
    traj = PoseTrajectory(SEGMENTS[name]).with_origin(ORIGIN)
    for t in np.linspace(0.05, 2.45, 41):
        _, twist = traj.sample(t)
        np.testing.assert_allclose(twist, fd_twist(traj, t), atol=2e-6, err_msg=f"t={t}")


@pytest.mark.parametrize("name", sorted(SEGMENTS))
def test_continuous_and_at_rest_at_the_ends(name):
    traj = PoseTrajectory(SEGMENTS[name]).with_origin(ORIGIN)
    T0, tw0 = traj.sample(0.0)
    assert np.allclose(T0.translation, ORIGIN.translation)
    assert np.allclose(T0.rotation, ORIGIN.rotation)
    assert np.allclose(tw0, 0.0)
    ts = np.linspace(0, 3, 3001)
    poses = np.array([traj.sample(t)[0].translation for t in ts])
    assert np.abs(np.diff(poses, axis=0)).max() < 2e-3  # no jumps (max speed < 2 m/s)
    _, tw_end = traj.sample(3.0)
    assert np.allclose(tw_end, 0.0)


def test_circle_geometry():
    c = Circle(1.0, 3.0, radius=0.1, plane="xy", turns=1.0)
    traj = PoseTrajectory([c]).with_origin(pin.SE3(np.eye(3), np.array([0, 0, 0.24])))
    centre = np.array([-0.1, 0.0, 0.24])  # -radius along e1 from the start point
    for t in np.linspace(1, 3, 50):
        p = traj.sample(t)[0].translation
        assert abs(np.linalg.norm(p - centre) - 0.1) < 1e-12
        assert abs(p[2] - 0.24) < 1e-12
    # A quarter of the way round (smooth profile: at u = 1/2 the phase is pi) ...
    assert np.allclose(traj.sample(2.0)[0].translation, [-0.2, 0, 0.24])
    # ... it starts along +e2 and ends where it began.
    assert traj.sample(1.1)[1][1] > 0
    assert np.allclose(traj.sample(3.0)[0].translation, [0, 0, 0.24])


def test_square_corners_and_straight_sides():
    sq = Square(1.0, 9.0, side=0.2, plane="yz")
    traj = PoseTrajectory([sq]).with_origin(pin.SE3.Identity())
    corners = {
        1.0: [0, 0, 0],
        3.0: [0, 0.2, 0],
        5.0: [0, 0.2, 0.2],
        7.0: [0, 0, 0.2],
        9.0: [0, 0, 0],
    }
    for t, c in corners.items():
        np.testing.assert_allclose(traj.sample(t)[0].translation, c, atol=1e-12)
        np.testing.assert_allclose(traj.sample(t)[1], 0.0, atol=1e-12)  # stops at corners
    p = traj.sample(4.0)[0].translation  # mid second side: only z moves
    np.testing.assert_allclose(p, [0, 0.2, 0.1], atol=1e-12)


def test_waypoints_pass_through_points_at_their_times():
    pts = [[0.1, 0, 0], [0.1, 0.2, 0], [0, 0, 0.3]]
    wp = Waypoints(1.0, 4.0, points=pts, times=[1.5, 3.0, 4.0])
    traj = PoseTrajectory([wp]).with_origin(pin.SE3.Identity())
    for t, p in zip([1.5, 3.0, 4.0], pts, strict=True):
        np.testing.assert_allclose(traj.sample(t)[0].translation, p, atol=1e-12)
    np.testing.assert_allclose(traj.sample(1.0)[1], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.sample(4.0 - 1e-9)[1], 0.0, atol=1e-6)


def test_time_scaling_is_minimum_jerk():
    assert time_scaling(0.5) == (0.5, 1.875)
    assert time_scaling(-1) == (0.0, 0.0) and time_scaling(2) == (1.0, 0.0)
    assert time_scaling(0.3, "linear") == (0.3, 1.0)


def test_velocity_windows_ramp_and_superpose():
    a = VelocityWindow(1.0, 3.0, (0, 2), np.array([0.2, -0.4]), ramp_in=0.5, ramp_out=0.5)
    b = VelocityWindow(2.0, 4.0, (2,), np.array([0.1]))
    assert imposed_velocities([a, b], 0.5, 6) == {}
    assert imposed_velocities([a, b], 1.25, 6) == pytest.approx({0: 0.1, 2: -0.2})
    assert imposed_velocities([a, b], 2.25, 6) == pytest.approx({0: 0.2, 2: -0.3})
    assert imposed_velocities([a, b], 3.5, 6) == pytest.approx({2: 0.1})
    hold = VelocityWindow(0.0, 1.0, (3,), np.zeros(1), kind="hold")
    assert imposed_velocities([hold], 0.2, 6) == {3: 0.0}  # a hold imposes zero


@pytest.mark.parametrize(
    "make, word",
    [
        (lambda: Line(2.0, 1.0), "after 'start'"),
        (lambda: Line(-1.0, 1.0), "'start'"),
        (lambda: Line(0, 1, to=[1, 2]), "'to'"),
        (lambda: Line(0, 1, profile="fast"), "'profile'"),
        (lambda: Circle(0, 1, radius=-0.1), "'radius'"),
        (lambda: Circle(0, 1, radius=0.1, plane="xx"), "'plane'"),
        (lambda: Circle(0, 1, radius=0.1, direction=2), "'direction'"),
        (lambda: Square(0, 1, side=0), "'side'"),
        (lambda: Waypoints(0, 1, points=[[0, 0]]), "'points'"),
        (lambda: Waypoints(0, 1, points=[[0, 0, 0]] * 2, times=[0.7, 0.5]), "'times'"),
        (lambda: VelocityWindow(0, 1, (0,), np.ones(2)), "'velocity'"),
        (lambda: VelocityWindow(0, 1, (0,), np.ones(1), ramp_in=0.8, ramp_out=0.8), "ramp"),
    ],
)
def test_bad_segments_name_the_field(make, word):
    with pytest.raises(DualArmError, match=word):
        make()
