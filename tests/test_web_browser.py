"""The viewer in a real browser: Debian's Chromium, headless, driven by Playwright.

Skipped when /usr/bin/chromium is missing, unless DUALARM_REQUIRE_BROWSER=1 (then it fails).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from dualarm_qp.web.screenshot import CHROMIUM, capture, robot_masks, robot_pixels

pytestmark = pytest.mark.browser


def _need_browser() -> None:
    if Path(CHROMIUM).exists():
        return
    if os.environ.get("DUALARM_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{CHROMIUM} is missing and DUALARM_REQUIRE_BROWSER=1")
    pytest.skip(f"{CHROMIUM} is missing")


def test_page_loads_and_both_robots_are_visible(tmp_path):
    _need_browser()
    from dualarm_qp.web.app import WebApp

    # nice -10, not SCHED_FIFO: on a loaded 2-core machine the software renderer needs the CPU.
    app = WebApp(system="dual_ur5_omni", host="127.0.0.1", port=0, verbose=False, priority="high")
    app.start()
    try:
        assert app.wait_ready(60), app.proc.read().text("error")
        shot = tmp_path / "viewer.png"
        img = capture(app.url, shot, width=1200, height=800, timeout=120.0, settle=1.0)
        assert shot.is_file() and img.shape[:2] == (800, 1200)
        # The 3D area is left of the GUI panel: count each robot's colour there.
        scene = img[:, :850]
        a, b = robot_pixels(scene)
        assert a > 2000, f"robot A (teal) not visible: {a} px"
        assert b > 2000, f"robot B (orange) not visible: {b} px"
        # And where they should be: A on the left, B on the right, as the camera looks +y.
        x = np.arange(scene.shape[1])[None, :]
        mask_a, mask_b = robot_masks(scene)
        assert (x * mask_a).sum() / mask_a.sum() < (x * mask_b).sum() / mask_b.sum()
        # The controller kept ticking with the browser connected.
        m = app.proc.read()
        assert m.f.tick[()] > 0 and app.proc.alive
    finally:
        app.stop()
