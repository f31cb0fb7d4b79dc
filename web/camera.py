"""The start-up camera: both robots framed for each browser's own viewport.

One fixed camera pose cannot suit a 16:10 monitor and a 390 x 844 phone: on the phone robot B
fell off the right edge and the panel hid the rest. `frame_points` finds, for a given
viewing direction, field of view and aspect ratio, the closest camera position that shows
every point inside a chosen part of the image. `CameraFramer` applies it to each browser
when it connects, from the canvas size the browser reports, and again when that canvas changes
size (the docked panel settling, a phone turned), until the user moves the camera.

Where the panel sits decides the part of the image that is free:

- a landscape canvas: viser docks the panel at the right edge, *outside* the canvas
  (``main_panel.dock_right()``), so the whole canvas is free;
- a portrait canvas: viser's mobile layout (below 576 CSS px) lays the panel over the canvas
  as a bottom sheet, up to 60 % of the height (viser 1.1 keeps it open at start-up and has no
  server command to close it), so the robots go in the top 40 %.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

log = logging.getLogger("dualarm_qp.web")

# Normalised canvas regions (left, top, right, bottom) left free by the panel.
LANDSCAPE_REGION = (0.0, 0.0, 1.0, 1.0)
PORTRAIT_REGION = (0.0, 0.0, 1.0, 0.4)  # viser's mobile sheet: at most 60 % of the height
MARGIN = 0.08  # of the region, kept clear on each side
VIEW_DIRECTION = np.array([0.95, 1.75, -0.8])  # from front-left and above, as before
# One robot with two arms faces +x with its arms at +-y: from the front, a little to its right.
FRONT_DIRECTION = np.array([-1.75, 0.55, -0.8])
NEAREST = 0.2  # m: no framed point closer to the camera than this


def region_for(aspect: float) -> tuple[float, float, float, float]:
    """The part of a canvas of this width / height that the panel leaves free."""
    return LANDSCAPE_REGION if aspect >= 1.0 else PORTRAIT_REGION


def camera_axes(direction: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, ...]:
    """(right, up, forward) unit vectors of a camera looking along ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    r = np.cross(d, np.asarray(up, dtype=float))
    norm = np.linalg.norm(r)
    if norm < 1e-9:
        raise ValueError("direction must not be parallel to up")
    r /= norm
    return r, np.cross(r, d), d


def frame_points(
    points: np.ndarray,
    fov_y: float,
    aspect: float,
    region: tuple[float, float, float, float] = LANDSCAPE_REGION,
    direction: np.ndarray = VIEW_DIRECTION,
    up: np.ndarray = (0.0, 0.0, 1.0),
    margin: float = MARGIN,
) -> tuple[np.ndarray, np.ndarray]:
    """``(position, look_at)`` of the closest camera looking along ``direction`` (vertical field
    of view ``fov_y`` in radians, ``aspect`` = width / height) that shows every one of
    ``points`` (N, 3) inside ``region`` of the image, (left, top, right, bottom) in [0, 1] with
    y down, less ``margin`` of it on each side.

    With the orientation fixed, the projection of a point stays inside a vertical or a
    horizontal line of the image exactly when one inequality, linear in the camera position,
    holds; so the nearest such position is a three-variable linear programme. ``look_at`` is on
    the optical axis at the depth of the points' centre (the orbit pivot).
    """
    from scipy.optimize import linprog

    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if not (np.all(np.isfinite(pts)) and len(pts)):
        raise ValueError("points must be a non-empty array of finite 3D points")
    if not (0.0 < fov_y < np.pi and aspect > 0.0):
        raise ValueError(f"need 0 < fov_y < pi and aspect > 0, got {fov_y}, {aspect}")
    x0, y0, x1, y1 = region
    if not (0.0 <= x0 < x1 <= 1.0 and 0.0 <= y0 < y1 <= 1.0):
        raise ValueError(f"region must be (left, top, right, bottom) within [0, 1], got {region}")
    w, h = (x1 - x0) * margin, (y1 - y0) * margin
    x0, x1, y0, y1 = x0 + w, x1 - w, y0 + h, y1 - h
    r, u, d = camera_axes(direction, up)
    c0 = pts.mean(axis=0)
    X, Y, Z = ((pts - c0) @ axis for axis in (r, u, d))
    ty = np.tan(fov_y / 2.0)
    tx = ty * aspect
    # Camera at c0 + a r + b u - t d: a point has camera coordinates (X - a, Y - b, Z + t).
    # Its image coordinates are s = 1/2 + x / (2 z tx) and v = 1/2 - y / (2 z ty).
    kx0, kx1 = (2 * x0 - 1) * tx, (2 * x1 - 1) * tx
    ky0, ky1 = (1 - 2 * y0) * ty, (1 - 2 * y1) * ty
    one, zero = np.ones_like(X), np.zeros_like(X)
    A = np.concatenate(
        [
            np.column_stack([one, zero, kx0 * one]),  # s >= x0
            np.column_stack([-one, zero, -kx1 * one]),  # s <= x1
            np.column_stack([zero, -one, -ky0 * one]),  # v >= y0
            np.column_stack([zero, one, ky1 * one]),  # v <= y1
            np.column_stack([zero, zero, -one]),  # in front of the camera
        ]
    )
    b = np.concatenate([X - kx0 * Z, kx1 * Z - X, ky0 * Z - Y, Y - ky1 * Z, Z - NEAREST])
    res = linprog([0.0, 0.0, 1.0], A_ub=A, b_ub=b, bounds=[(None, None)] * 3, method="highs")
    if res.status != 0:
        raise RuntimeError(f"cannot frame the points: {res.message}")
    a, bb, t = res.x
    position = c0 + a * r + bb * u - t * d
    look_at = position + d * (t + float(Z.mean()))
    return position, look_at


def project(
    points: np.ndarray,
    position: np.ndarray,
    wxyz: np.ndarray,
    fov_y: float,
    width: float,
    height: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world ``points`` in a viser camera
    (``client.camera``: OpenCV axes, x right, y down, z forward; ``wxyz`` its orientation in
    the world; ``fov_y`` vertical) on a ``width`` x ``height`` image."""
    import pinocchio as pin

    q = pin.Quaternion(*(float(c) for c in wxyz))
    q.normalize()
    pc = (np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(position)) @ q.matrix()
    f = 0.5 * height / np.tan(fov_y / 2.0)
    uv = np.column_stack(
        [0.5 * width + f * pc[:, 0] / pc[:, 2], 0.5 * height + f * pc[:, 1] / pc[:, 2]]
    )
    return uv, pc[:, 2]


class CameraFramer:
    """Frames ``points()`` for every browser that connects to ``server``, and keeps doing so
    while that browser's canvas changes size, until its user moves the camera."""

    def __init__(
        self, server, points: Callable[[], np.ndarray], default_aspect: float = 1.6,
        direction: np.ndarray = VIEW_DIRECTION,
    ):  # fmt: skip
        self.server = server
        self.points = points
        self.direction = np.asarray(direction, dtype=float)
        self._lock = threading.Lock()
        # client -> (position we set, canvas aspect then, poses the browser takes by itself)
        self._framed: dict[int, tuple[np.ndarray, float, list[np.ndarray]]] = {}
        self._left: set[int] = set()  # clients whose user moved the camera
        self.handled: dict[int, int] = {}  # camera reports looked at, per client (for tests)
        # Clients that have not reported their canvas yet start from a framing for a common
        # monitor; a browser may also reset to this pose by itself.
        fov = float(server.initial_camera.fov)
        pos, look = frame_points(
            points(), fov, default_aspect, region_for(default_aspect), direction=self.direction
        )
        server.initial_camera.position = tuple(pos)
        server.initial_camera.look_at = tuple(look)
        self.initial = np.array(pos)
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)

    # Async callbacks: viser runs them on its event loop, in the order the browser's camera
    # reports arrive, so a report is never judged against a framing that has not been sent.
    # The framing itself is a small linear programme (a few ms), once per connect or resize.
    async def _connected(self, client) -> None:
        async def moved(camera) -> None:
            self._camera_moved(client)

        client.camera.on_update(moved)
        self._camera_moved(client)

    async def _disconnected(self, client) -> None:
        with self._lock:
            self._framed.pop(client.client_id, None)
            self._left.discard(client.client_id)
            self.handled.pop(client.client_id, None)

    def _camera_moved(self, client) -> None:
        try:
            self._frame(client)
        finally:
            with self._lock:
                self.handled[client.client_id] = self.handled.get(client.client_id, 0) + 1

    def _frame(self, client) -> None:
        cam = client.camera
        cid = client.client_id
        if cam.image_height <= 0 or cam.image_width <= 0:
            return
        aspect = cam.image_width / cam.image_height
        here = np.asarray(cam.position, dtype=float)
        with self._lock:
            if cid in self._left:
                return
            framed = self._framed.get(cid)
            if framed is None:
                # Poses the browser takes by itself, not its user: where it arrived, viser's
                # default and the initial camera (it may reset to these after our framing).
                own = [here.copy(), self.initial, np.full(3, 3.0)]
            else:
                pos, framed_aspect, own = framed
                if np.linalg.norm(here - pos) < 1e-3:
                    if abs(aspect / framed_aspect - 1.0) < 0.01:
                        return  # where we put it, canvas unchanged
                elif not any(np.linalg.norm(here - p) < 1e-3 for p in own):
                    self._left.add(cid)  # the user moved it: theirs from now on
                    return
            try:
                pos, look = frame_points(
                    self.points(), float(cam.fov), aspect, region_for(aspect),
                    direction=self.direction,
                )  # fmt: skip
            except (ValueError, RuntimeError) as exc:
                log.warning("cannot frame the robots for a %.2f canvas: %s", aspect, exc)
                return
            self._framed[cid] = (pos, aspect, own)
        cam.position = tuple(pos)
        cam.look_at = tuple(look)  # after position: the position setter moves look_at along

    def framed(self, client_id: int) -> bool:
        """True while the framer manages this client's camera."""
        with self._lock:
            return client_id in self._framed and client_id not in self._left


__all__ = ["CameraFramer", "frame_points", "project", "region_for"]
