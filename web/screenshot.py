"""Screenshots of the viewer in headless Chromium, and the pixel check that finds both robots.

``python -m dualarm_qp.web.screenshot docs/screenshot.png`` starts the app on a free port,
opens it in Debian's Chromium (``/usr/bin/chromium``, driven by Playwright), waits until the
scene is drawn and saves the picture. The browser test uses the same functions.

Chromium flags: ``--use-gl=swiftshader`` breaks WebGL, so rendering goes through
``--enable-unsafe-swiftshader`` with the GPU disabled.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def robot_masks(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel masks of robot A (teal) and robot B (orange), by hue and saturation.

    Teal (hue ~185°) and orange (hue ~25°) are the robots' own colours (see `scene`);
    the gizmos and frames are red, green and blue, the grid grey and the trails indigo and
    pink, so none of them falls in either band.
    """
    x = rgb[..., :3].astype(float) / 255.0
    mx, mn = x.max(axis=-1), x.min(axis=-1)
    d = np.maximum(mx - mn, 1e-9)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    hue = np.where(
        mx == r,
        (60 * ((g - b) / d)) % 360,
        np.where(mx == g, 60 * ((b - r) / d) + 120, 60 * ((r - g) / d) + 240),
    )
    colourful = ((mx - mn) / np.maximum(mx, 1e-9) > 0.45) & (mx > 0.2)
    return colourful & (hue > 170) & (hue < 200), colourful & (hue > 15) & (hue < 40)


def robot_pixels(rgb: np.ndarray) -> tuple[int, int]:
    """How many pixels show robot A and robot B (see `robot_masks`)."""
    a, b = robot_masks(rgb)
    return int(a.sum()), int(b.sum())


# The panel: the nearest fixed-position ancestor of its label (viser's mobile bottom sheet), or
# None when it is docked beside the canvas instead.
_PANEL_BOX_JS = """(label) => {
  const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  let node = null;
  while ((node = walker.nextNode())) { if (node.textContent.trim() === label) break; }
  let el = node ? node.parentElement : null;
  while (el && getComputedStyle(el).position !== "fixed") el = el.parentElement;
  if (!el) return null;
  const r = el.getBoundingClientRect();
  return [r.x, r.y, r.width, r.height];
}"""
# The 3D canvas: the largest one (the panel's plots are canvases too).
_CANVAS_BOX_JS = """() => {
  let best = null, area = 0;
  for (const c of document.querySelectorAll("canvas")) {
    const r = c.getBoundingClientRect();
    if (r.width * r.height > area) {
      area = r.width * r.height;
      best = [r.x, r.y, r.width, r.height];
    }
  }
  return best;
}"""


class ViewerPage:
    """The viewer at ``url`` in one headless Chromium page of ``width`` x ``height`` CSS px.

    A context manager (the browser and its temporary profile go at exit). Mouse input goes
    through Playwright's ``page.mouse``, which Chromium receives as real input events (the
    DevTools protocol's ``Input.dispatchMouseEvent``), exactly as from a user's mouse.
    """

    def __init__(self, url: str, width: int = 1400, height: int = 860, timeout: float = 60.0):
        self.url = url
        self.width, self.height = int(width), int(height)
        self.timeout = float(timeout)
        self.page = None

    def __enter__(self) -> ViewerPage:
        from playwright.sync_api import sync_playwright

        self._profile = tempfile.TemporaryDirectory(prefix="dualarm-chromium-")
        self._pw = sync_playwright().start()
        try:
            self._ctx = self._pw.chromium.launch_persistent_context(
                self._profile.name,
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_FLAGS,
                viewport={"width": self.width, "height": self.height},
            )
            self.page = self._ctx.pages[0] if self._ctx.pages else self._ctx.new_page()
            ms = self.timeout * 1000
            self.page.set_default_timeout(ms)
            self.page.goto(self.url, wait_until="domcontentloaded")
            self.page.wait_for_selector("canvas")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            if getattr(self, "_ctx", None) is not None:
                self._ctx.close()
        finally:
            self._pw.stop()
            self._profile.cleanup()

    def screenshot(self, path: str | Path | None = None) -> np.ndarray:
        """The page as an (H, W, 3) array (and a PNG at ``path``)."""
        import imageio.v3 as iio

        png = self.page.screenshot(type="png", path=None if path is None else str(path))
        return iio.imread(png)[..., :3]

    def wait_drawn(self, pixels: int = 500, until=None) -> np.ndarray:
        """Screenshots until both robots show ``pixels`` pixels each (and ``until(img)``, if
        given, holds), or the timeout; the last one. Software WebGL on a loaded machine can
        take a while to draw a frame."""
        t_end = time.monotonic() + self.timeout
        hidden = False
        while True:
            img = self.screenshot()
            a, b = robot_pixels(img)
            done = a > pixels and b > pixels and (until is None or until(img))
            if done or time.monotonic() > t_end:
                return img
            if not hidden:
                # The "software WebGL rendering" toast covers the scene: hide it.
                self.page.add_style_tag(
                    content="#webgl-software-rendering {display: none !important}"
                )
                hidden = True
            time.sleep(0.5)

    def wait_still(self, changed: int = 200, pause: float = 0.5) -> np.ndarray:
        """A screenshot once the robots stop moving on screen: two taken ``pause`` s apart
        whose robot masks differ in fewer than ``changed`` pixels (or the timeout's last)."""
        t_end = time.monotonic() + self.timeout
        last = self.wait_drawn()
        while True:
            time.sleep(pause)
            img = self.screenshot()
            pairs = zip(robot_masks(last), robot_masks(img), strict=True)
            moved = sum(int((m0 ^ m1).sum()) for m0, m1 in pairs)
            if moved < changed or time.monotonic() > t_end:
                return img
            last = img

    def canvas_box(self) -> tuple[float, float, float, float]:
        """(x, y, width, height) of the 3D canvas, CSS px."""
        return tuple(self.page.evaluate(_CANVAS_BOX_JS))

    def panel_box(self, label: str = "dualarm-qp") -> tuple[float, float, float, float] | None:
        """(x, y, width, height) of the panel where it lies over the page (the phone layout's
        bottom sheet), CSS px; None when it is docked beside the canvas."""
        box = self.page.evaluate(_PANEL_BOX_JS, label)
        return None if box is None else tuple(box)

    def drag(self, start, end, steps: int = 20, pause: float = 0.05) -> None:
        """Press the left button at ``start`` (CSS px), move to ``end`` in ``steps`` steps
        ``pause`` s apart (a drag of about steps * pause seconds), release."""
        mouse = self.page.mouse
        mouse.move(float(start[0]), float(start[1]))
        time.sleep(pause)
        mouse.down()
        for k in range(1, steps + 1):
            s = k / steps
            mouse.move(
                float(start[0] + s * (end[0] - start[0])), float(start[1] + s * (end[1] - start[1]))
            )
            time.sleep(pause)
        mouse.up()


def capture(
    url: str,
    path: str | Path,
    width: int = 1400,
    height: int = 860,
    timeout: float = 60.0,
    settle: float = 2.0,
) -> np.ndarray:
    """Open ``url`` in headless Chromium, wait for both robots to be drawn, save a PNG at
    ``path`` and return it as an (H, W, 3) array."""
    with ViewerPage(url, width, height, timeout) as view:
        view.wait_drawn()
        time.sleep(settle)  # let the status text and plots fill in
        return view.screenshot(path)


def build_parser() -> argparse.ArgumentParser:
    from dualarm_qp.tools.cli import HelpFormatter

    parser = argparse.ArgumentParser(
        prog="python -m dualarm_qp.web.screenshot",
        description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "out", nargs="?", default="docs/screenshot.png", help="PNG to write (default: %(default)s)"
    )
    parser.add_argument("--system", default="dual_ur5_omni", help="robot preset name or path")
    parser.add_argument(
        "--base",
        default=None,
        choices=("fixed", "omni", "diff_drive"),
        help="base type for both robots (default: the preset's own)",
    )
    parser.add_argument("--width", type=int, default=1400, help="browser viewport width, px")
    parser.add_argument("--height", type=int, default=860, help="browser viewport height, px")
    parser.add_argument("--spin", type=float, default=0.0, help="rev/s on A's joint six")
    parser.add_argument(
        "--scenario", default=None, help="play this shipped scenario first (default: none)"
    )
    parser.add_argument("--at", type=float, default=4.0, help="pause the scenario at (s)")
    parser.add_argument("--collision", action="store_true", help="show the collision geometry")
    parser.add_argument(
        "--priority",
        default="realtime",
        choices=("realtime", "high", "normal"),
        help="control-process scheduling, as for dualarm-qp web",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("width", "height"):
        if getattr(args, name) < 1:
            print(f"argument '--{name}' must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2

    from dualarm_qp.web.app import WebApp

    app = WebApp(system=args.system, base=args.base, port=0, priority=args.priority)
    app.start()
    try:
        if not app.wait_ready(60):
            print("the control process did not start", file=sys.stderr)
            return 1
        if args.spin:
            app.proc.set_spin(args.spin)
        if args.scenario:
            labels = [e.label for e in app.panel.entries]
            if args.scenario not in labels:
                print(f"unknown scenario {args.scenario!r}; shipped: {labels}", file=sys.stderr)
                return 2
            idx = labels.index(args.scenario)
            app.proc.scenario(idx, play=True)
            t_end = time.monotonic() + 120
            while time.monotonic() < t_end and app.proc.read().f.scenario_time[()] < args.at:
                time.sleep(0.05)
            app.proc.scenario(idx, play=False)
        if args.collision:
            app.panel.collision_box.value = True
        img = capture(app.url, args.out, args.width, args.height)
        a, b = robot_pixels(img)
        print(f"saved {args.out} ({img.shape[1]}x{img.shape[0]}): robot A {a} px, robot B {b} px")
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
