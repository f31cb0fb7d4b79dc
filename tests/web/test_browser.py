"""The viewer in a real browser: Debian's Chromium, headless, driven by Playwright.

Skipped when /usr/bin/chromium is missing, unless DUALARM_REQUIRE_BROWSER=1 (then it fails).
One app for the module (127.0.0.1, a free port); each test opens its own page. Every wait is
bounded (the page's timeout, ``_wait``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.web.camera import project
from dualarm_qp.web.scene import RELATIVE_GIZMO_SCALE
from dualarm_qp.web.screenshot import CHROMIUM, ViewerPage, robot_masks, robot_pixels
from dualarm_qp.web.shared_state import pose_from7

from waiting import wait_for as _wait

pytestmark = pytest.mark.browser

PAGE_TIMEOUT = 90.0  # s: software WebGL on a loaded 2-core machine draws slowly


def _need_browser() -> None:
    if Path(CHROMIUM).exists():
        return
    if os.environ.get("DUALARM_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{CHROMIUM} is missing and DUALARM_REQUIRE_BROWSER=1")
    pytest.skip(f"{CHROMIUM} is missing")


@pytest.fixture(scope="module")
def app():
    _need_browser()
    from dualarm_qp.web.app import WebApp

    # nice -10, not SCHED_FIFO: on a loaded 2-core machine the software renderer needs the CPU.
    a = WebApp(system="dual_ur5_omni", host="127.0.0.1", port=0, verbose=False, priority="high")
    a.start()
    try:
        assert a.wait_ready(60), a.proc.read().text("error")
        yield a
    finally:
        a.stop()


def _browser_camera(app, width: int):
    """The camera of the one browser whose canvas is ``width`` device px wide, as it reported
    it (and as the framer set it)."""
    clients = [c for c in app.server.get_clients().values() if c.camera.image_width == width]
    assert len(clients) == 1, [c.camera.image_width for c in app.server.get_clients().values()]
    return clients[0].camera


def _to_page(cam, box, points) -> np.ndarray:
    """Page coordinates (CSS px) of world ``points`` in a canvas at ``box`` seen by ``cam``."""
    uv, depth = project(points, cam.position, cam.wxyz, cam.fov, cam.image_width, cam.image_height)
    assert np.all(depth > 0)
    return np.asarray(box[:2]) + uv * (box[2] / cam.image_width)


def test_page_loads_and_both_robots_are_visible(app, tmp_path):
    tick0 = app.proc.read().f.tick[()]
    with ViewerPage(app.url, 1200, 800, timeout=PAGE_TIMEOUT) as view:
        img = view.wait_drawn(pixels=2000)
        view.screenshot(tmp_path / "viewer.png")
        assert (tmp_path / "viewer.png").is_file() and img.shape[:2] == (800, 1200)
        x, y, w, h = (round(v) for v in view.canvas_box())
        assert view.panel_box() is None  # docked beside the canvas, not over it
        assert w < 1200 - 200  # the panel took its own column
        scene = img[y : y + h, x : x + w]
        a, b = robot_pixels(scene)
        assert a > 2000, f"robot A (teal) not visible: {a} px"
        assert b > 2000, f"robot B (orange) not visible: {b} px"
        # And where they should be: A on the left, B on the right, as the camera looks +y.
        cols = np.arange(scene.shape[1])[None, :]
        mask_a, mask_b = robot_masks(scene)
        assert (cols * mask_a).sum() / mask_a.sum() < (cols * mask_b).sum() / mask_b.sum()
        # The controller kept ticking with the browser connected: the count grows past its
        # value before the page opened (the fixture's start guarantees only that it is > 0).
        _wait(lambda: app.proc.read().f.tick[()] > tick0 + 10, 30, f"ticks past {tick0}")
    assert app.proc.alive


def test_phone_sized_viewer_frames_both_robots_clear_of_the_panel(app, tmp_path):
    """390 x 844: viser lays its panel over the bottom of the scene; both robots, whole, and
    the relative gizmo at B's tool must be in the part it leaves uncovered."""
    with ViewerPage(app.url, 390, 844, timeout=PAGE_TIMEOUT) as view:
        view.wait_drawn()
        panel = _wait(view.panel_box, PAGE_TIMEOUT, "the panel")  # the phone layout's sheet
        cx, cy, cw, ch = (round(v) for v in view.canvas_box())
        px, py, pw, ph = (round(v) for v in panel)
        assert px < cx + cw and py < cy + ch, "the sheet lies over the canvas"

        def uncovered(img):
            mask_a, mask_b = robot_masks(img[cy : cy + ch, cx : cx + cw])
            for mask in (mask_a, mask_b):
                mask[py - cy : py - cy + ph, px - cx : px - cx + pw] = False
            return mask_a, mask_b

        def both_visible(img):
            a, b = uncovered(img)
            return a.sum() > 1500 and b.sum() > 1500

        img = view.wait_drawn(until=both_visible)
        view.screenshot(tmp_path / "phone.png")
        mask_a, mask_b = uncovered(img)
        assert mask_a.sum() > 1500, f"robot A (teal) in the uncovered part: {mask_a.sum()} px"
        assert mask_b.sum() > 1500, f"robot B (orange) in the uncovered part: {mask_b.sum()} px"
        # Whole robots: none of their pixels touches the canvas's sides or top (cut off).
        a_all, b_all = robot_masks(img[cy : cy + ch, cx : cx + cw])
        for name, mask in (("A", a_all), ("B", b_all)):
            assert not mask[:, :2].any() and not mask[:, -2:].any(), f"robot {name} cut off"
            assert not mask[:2, :].any(), f"robot {name} cut off at the top"
        # The relative-target gizmo at B's tool is on the canvas, outside the panel.
        cam = _browser_camera(app, 390)
        tool = pose_from7(app.proc.read().f.ee_b.copy()).translation
        ((tx, ty_),) = _to_page(cam, view.canvas_box(), tool[None])
        assert cx <= tx <= cx + cw and cy <= ty_ <= cy + ch
        assert not (px <= tx <= px + pw and py <= ty_ <= py + ph), "the gizmo is under the panel"


def _orange_centroid(img, centre, radius) -> np.ndarray | None:
    """Centre of robot B's pixels within ``radius`` of ``centre`` (None: fewer than 50)."""
    _, mask = robot_masks(img)
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    near = mask & ((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 < radius**2)
    if near.sum() < 50:
        return None
    return np.array([xx[near].mean(), yy[near].mean()])


def test_real_mouse_drag_of_the_relative_gizmo_moves_b_tool(app, tmp_path):
    """Press on the tip of one of the relative gizmo's translation arrows and drag along it
    with the mouse: the controller's target moves along that axis, B's tool follows, and the
    picture shows it."""
    with ViewerPage(app.url, 1200, 800, timeout=PAGE_TIMEOUT) as view:
        view.wait_drawn(pixels=2000)
        # The framing camera may land a few frames after the first picture: aim and compare
        # against a picture taken once the view has settled.
        before = view.wait_still()
        box = view.canvas_box()
        cam = _browser_camera(app, round(box[2]))
        m = app.proc.read()
        goal0 = pose_from7(m.f.rel_goal.copy())  # the gizmo's pose in {2}
        tool0 = pose_from7(m.f.ee_b.copy()).translation
        gizmo = pose_from7(m.f.ee_a.copy()) * goal0  # in the world
        ref = pose_from7(m.f.ref_goal.copy()).translation  # the other gizmo, at A's tool
        c, r = _to_page(cam, box, np.array([gizmo.translation, ref]))
        # The arrows' cones span 0.8 to 1 of the gizmo's scale, past the rotation rings (0.65).
        tip_len = 0.9 * RELATIVE_GIZMO_SCALE
        tips = _to_page(cam, box, gizmo.translation + tip_len * gizmo.rotation.T[:2])
        # The x or the y arrow (z points at A's tool), whichever looks longer on screen.
        k = int(np.argmax(np.linalg.norm(tips - c, axis=1)))
        start = tips[k]
        length = np.linalg.norm(start - c)
        assert length > 25, f"the arrows are {length:.0f} px long: too small to aim at"
        along = (start - c) / length
        metres_per_px = tip_len / length
        end = start + along * 0.08 / metres_per_px  # about 8 cm further out
        assert np.linalg.norm(start - r) > 20, "the arrow tip overlaps the other gizmo"
        view.drag(start, end, steps=20, pause=0.05)  # a 1 s drag

        def moved():
            g = pose_from7(app.proc.read().f.rel_goal.copy())
            return goal0.rotation.T @ (g.translation - goal0.translation)

        _wait(lambda: moved()[k] > 0.03, 10.0, "the target to move")
        _wait(lambda: app.proc.read().f.rel_pos_err[()] < 2e-3, 15.0, "B's tool to follow")
        m = app.proc.read()
        goal1 = pose_from7(m.f.rel_goal.copy())
        local = goal0.rotation.T @ (goal1.translation - goal0.translation)
        # Along the arrow grabbed, by about what the mouse travelled; not a rotation ring.
        assert 0.03 < local[k] < 0.2, local
        assert np.abs(np.delete(local, k)).max() < 0.3 * local[k], local
        angle = np.linalg.norm(pin.log3(goal0.rotation.T @ goal1.rotation))
        assert angle < np.radians(2.0), f"the drag turned the target by {np.degrees(angle):.1f}°"
        tool1 = pose_from7(m.f.ee_b.copy()).translation
        assert np.linalg.norm(tool1 - tool0) > 0.03
        # In the picture: B's wrist, drawn round the projected tool, moved the same way.
        s0, s1 = _to_page(cam, box, np.array([tool0, tool1]))
        shift = s1 - s0
        assert np.linalg.norm(shift) > 8, f"B's tool moved {np.linalg.norm(shift):.0f} px"
        radius = 40.0 + np.linalg.norm(shift)  # round the midpoint: both positions inside
        mid = (s0 + s1) / 2
        c0 = _orange_centroid(before, mid, radius)
        assert c0 is not None, "robot B not drawn round its tool before the drag"

        def wrist_moved(img) -> float:
            """How far B's pixels round the tool moved along the tool's on-screen path."""
            c1 = _orange_centroid(img, mid, radius)
            return -np.inf if c1 is None else float((c1 - c0) @ shift) / np.linalg.norm(shift)

        # Software WebGL can be seconds behind the robot: wait (bounded) for a frame that
        # shows where it is now.
        after = view.wait_drawn(
            pixels=2000, until=lambda img: wrist_moved(img) > 0.25 * np.linalg.norm(shift)
        )
        view.screenshot(tmp_path / "after-drag.png")
        assert wrist_moved(after) > 0.25 * np.linalg.norm(shift), (c0, s0, s1)


_INFO = __import__("dualarm_qp").preset_info()
REAL = [p["name"] for p in _INFO if p["extra"] == "robots"]
ONE_ROBOT = {p["name"] for p in _INFO if p["one_robot"]}


@pytest.mark.parametrize("preset", ["mobile_bimanual", *REAL])
def test_vendor_robots_are_drawn_from_their_meshes(preset, tmp_path):
    """The real presets' meshes (DAE, STL) load in the viewer, tinted: both robots' colours;
    one robot with two arms is drawn once, each arm (and A's trunk and base) in its colour."""
    _need_browser()
    import dualarm_qp as dq
    from dualarm_qp.web.app import WebApp

    if not next(p for p in dq.preset_info() if p["name"] == preset)["available"]:
        pytest.skip("example-robot-data is missing: pip install 'dualarm-qp[robots]'")
    a = WebApp(system=preset, host="127.0.0.1", port=0, verbose=False, priority="high")
    a.start()
    try:
        assert a.wait_ready(90), a.proc.read().text("error")
        tick0 = a.proc.read().f.tick[()]
        with ViewerPage(a.url, 1200, 800, timeout=PAGE_TIMEOUT) as view:
            img = view.wait_drawn(pixels=2000)
            view.screenshot(tmp_path / f"{preset}.png")
            x, y, w, h = (round(v) for v in view.canvas_box())
            scene = img[y : y + h, x : x + w]
            pa, pb = robot_pixels(scene)
            assert pa > 2000 and pb > 2000, (pa, pb)
            if preset not in ONE_ROBOT:  # two robots side by side: A on the left
                cols = np.arange(scene.shape[1])[None, :]
                mask_a, mask_b = robot_masks(scene)
                assert (cols * mask_a).sum() / mask_a.sum() < (cols * mask_b).sum() / mask_b.sum()
            # Still ticking with the page open: past the count from before it opened.
            _wait(lambda: a.proc.read().f.tick[()] > tick0 + 10, 30, f"ticks past {tick0}")
        assert a.proc.alive
    finally:
        a.stop()
