"""The start-up camera's framing (dualarm_qp.web.camera): pure geometry, no server."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.web.camera import (
    LANDSCAPE_REGION,
    MARGIN,
    PORTRAIT_REGION,
    camera_axes,
    frame_points,
    project,
    region_for,
)


def _wxyz(position, look_at, up=(0.0, 0.0, 1.0)):
    """viser's camera orientation (OpenCV axes: x right, y down, z forward) for a look-at."""
    r, u, d = camera_axes(np.asarray(look_at) - np.asarray(position), up)
    q = pin.Quaternion(np.column_stack([r, -u, d]))
    return np.array([q.w, q.x, q.y, q.z])


def _pixels(points, position, look_at, fov, w, h):
    uv, depth = project(points, position, _wxyz(position, look_at), fov, w, h)
    assert np.all(depth > 0)
    return uv / [w, h]  # normalised, y down


@pytest.mark.parametrize(
    "w,h",
    [(1400, 860), (876, 800), (390, 844), (1170, 2532), (2000, 600)],
)
def test_every_point_lands_in_the_free_region_and_the_framing_is_tight(w, h, rng):
    pts = rng.uniform([-0.6, -0.5, 0.0], [1.8, 0.5, 1.1], size=(60, 3))
    fov = math.radians(75.0)
    region = region_for(w / h)
    pos, look = frame_points(pts, fov, w / h, region)
    s = _pixels(pts, pos, look, fov, w, h)
    x0, y0, x1, y1 = region
    mx, my = (x1 - x0) * MARGIN, (y1 - y0) * MARGIN
    tol = 1e-7
    assert np.all(s[:, 0] >= x0 + mx - tol) and np.all(s[:, 0] <= x1 - mx + tol)
    assert np.all(s[:, 1] >= y0 + my - tol) and np.all(s[:, 1] <= y1 - my + tol)
    # The closest such camera: some point touches an edge of the region (less the margin).
    edges = np.abs(np.column_stack([s[:, 0] - x0 - mx, x1 - mx - s[:, 0],
                                    s[:, 1] - y0 - my, y1 - my - s[:, 1]]))  # fmt: skip
    assert edges.min() < 1e-6
    # The camera looks where it was told (the default direction) at the points' depth.
    d = (look - pos) / np.linalg.norm(look - pos)
    assert np.allclose(d, camera_axes(np.array([0.95, 1.75, -0.8]), (0, 0, 1))[2])


def test_a_portrait_canvas_keeps_the_robots_above_the_bottom_sheet(rng):
    pts = rng.uniform([-0.6, -0.5, 0.0], [1.8, 0.5, 1.1], size=(40, 3))
    assert region_for(390 / 844) == PORTRAIT_REGION and region_for(1.6) == LANDSCAPE_REGION
    fov = math.radians(75.0)
    pos, look = frame_points(pts, fov, 390 / 844, PORTRAIT_REGION)
    s = _pixels(pts, pos, look, fov, 390, 844)
    assert s[:, 1].max() <= PORTRAIT_REGION[3]
    # A narrower canvas needs the camera farther away than a wide one for the same points.
    pos_wide, look_wide = frame_points(pts, fov, 1.6, LANDSCAPE_REGION)
    assert np.linalg.norm(look - pos) > np.linalg.norm(look_wide - pos_wide)


def test_project_matches_viser_camera_convention():
    """A point on the optical axis is at the image centre; +x right and +z up of the world
    appear to the right and upward for a camera looking along +y."""
    pos, look = np.zeros(3), np.array([0.0, 1.0, 0.0])
    wxyz = _wxyz(pos, look)
    pts = np.array([[0.0, 2.0, 0.0], [0.5, 2.0, 0.0], [0.0, 2.0, 0.5]])
    uv, depth = project(pts, pos, wxyz, math.radians(90.0), 200, 100)
    assert np.allclose(uv[0], [100, 50]) and np.allclose(depth, 2.0)
    assert uv[1][0] > 100 and np.isclose(uv[1][1], 50)  # right
    assert uv[2][1] < 50 and np.isclose(uv[2][0], 100)  # up is toward the top row


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"points": np.zeros((0, 3))}, "points"),
        ({"points": np.array([[np.nan, 0, 0]])}, "points"),
        ({"fov_y": 0.0}, "fov_y"),
        ({"aspect": -1.0}, "aspect"),
        ({"region": (0.5, 0.0, 0.4, 1.0)}, "region"),
    ],
)
def test_bad_framing_input_names_the_argument(kwargs, match):
    args = {"points": np.ones((3, 3)), "fov_y": 1.0, "aspect": 1.5, **kwargs}
    with pytest.raises(ValueError, match=match):
        frame_points(**args)
