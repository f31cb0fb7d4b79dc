"""``dualarm-qp web``: the viser viewer process, the control process, and the publisher.

The viewer process holds viser (scene + GUI) and a publisher thread that, ~30 times a second,
copies the control process's state out of shared memory and moves the scene inside
``server.atomic()`` (so a client never draws half an update). The control loop itself runs in
a separate process (`control_process`), so nothing here can delay a tick.

Browsers come and go without touching the controller: the scene and GUI are server-wide, every
client sees the same robot, and a client that connects late gets the current state.

Who may move the robot: on a loopback address, any browser on this machine. Off loopback the
viewer needs a shared token (``--token`` or ``$DUALARM_QP_TOKEN``, the input stream's) and
refuses to start without one; the URL it prints carries the token to the browser's websocket,
and a browser that connects without it sees the robot but cannot move anything
(`PanelGuard` refuses and counts its messages).
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import socket
import threading
import time
from pathlib import Path

from dualarm_qp.web.control_process import ControlProcess
from dualarm_qp.web.settings import Settings
from dualarm_qp.web.shared_state import BASE_CHOICES

log = logging.getLogger("dualarm_qp.web")

PUBLISH_HZ = 30.0
ALL_INTERFACES = ("", "0.0.0.0", "::")


def is_loopback(host: str) -> bool:
    """True if ``host`` only accepts connections from this machine.

    A name other than ``localhost`` counts as not loopback: it may resolve to any address, and
    resolving it here could mean a DNS query.
    """
    h = host.strip().strip("[]").lower()
    if h == "localhost" or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str, port: int) -> str | None:
    """The one-line warning for a viewer reachable from other machines (None on loopback)."""
    if is_loopback(host):
        return None
    where = "every interface" if host.strip() in ALL_INTERFACES else repr(host)
    return (
        f"warning: serving on {where}, not a loopback address: anyone who can reach port "
        f"{port} and holds the token can move the robot (--host 127.0.0.1 keeps it to this "
        "machine)"
    )


def viewer_url(host: str, port: int) -> str:
    """The URL to open for a server on ``host``:``port``."""
    host = host.strip()
    if host in ALL_INTERFACES:
        host = "localhost"
    elif ":" in host and not host.startswith("["):
        host = f"[{host}]"  # an IPv6 address: a bare one would read as host:port
    return f"http://{host}:{port}"


def check_port(port: int) -> int:
    """``port`` as an int in [0, 65535] (0: any free port), else a DualArmError naming it."""
    from dualarm_qp.errors import DualArmError

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise DualArmError(f"argument '--port' must be an integer in [0, 65535], got {port!r}")
    return port


def check_host(host: str) -> None:
    """Raise a DualArmError naming ``--host`` unless a server can bind there.

    viser retries the next port on any OSError, so an address this machine does not have
    (or a name that does not resolve) would make it try a thousand ports and then wait
    forever for a server that never started. A socket bound to port 0 and closed at once
    finds out first.
    """
    from dualarm_qp.errors import DualArmError

    try:
        infos = socket.getaddrinfo(
            host or None, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
    except (socket.gaierror, UnicodeError) as exc:
        raise DualArmError(f"argument '--host': cannot resolve {host!r}: {exc}") from None
    errors = []
    for family, kind, proto, _, addr in infos:
        try:
            with socket.socket(family, kind, proto) as probe:
                probe.bind(addr)
            return
        except OSError as exc:
            errors.append(exc.strerror or str(exc))
    raise DualArmError(f"argument '--host': cannot serve on {host!r}: {'; '.join(errors)}")


class WebApp:
    """The whole viewer. ``start()`` returns the URL to open: the real one (viser may move off
    a busy port), with the token if there is one (`open_url`)."""

    def __init__(
        self,
        system: str = "dual_ur5_omni",
        base: str | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate: float = 1000.0,
        scenario_folder: str | Path | None = None,
        verbose: bool = True,
        priority: str = "realtime",
        plant: str = "kinematic",
        plant_options: dict | None = None,
        input_host: str = "127.0.0.1",
        input_port: int | None = 0,
        token: str | None = None,
        record: str | Path | None = None,
        record_folder: str | Path | None = None,
    ):
        """``input_port``: the device stream's port (0: any free one; None: no stream);
        ``token``: the shared secret of the viewer and the stream (needed off loopback, for
        either; default ``$DUALARM_QP_TOKEN``): with one, a browser must present it to move
        anything (`open_url` carries it);
        ``record``: a folder to record a session into from the start; ``record_folder``:
        where the panel's Record button puts sessions (default: ``record``, else
        ``runs/sessions``)."""
        import dualarm_qp as dq
        from dualarm_qp.plants.registry import PLANTS
        from dualarm_qp.transport.protocol import require_token_off_loopback, resolve_token

        self.io: dict = {"record": None}
        secret = resolve_token(token, "argument '--token'")
        # Before anything is bound: a viewer off loopback without a token is never started.
        require_token_off_loopback(host, secret, "argument '--host'", "--token")
        self.token = secret.decode() if secret is not None else None
        if input_port is not None:
            from dualarm_qp.transport.protocol import check_port as check_zmq_port

            check_zmq_port(input_port, "argument '--input-port'", allow_zero=True)
            require_token_off_loopback(input_host, secret, "argument '--input-host'", "--token")
            self.io.update(
                input_host=input_host,
                input_port=input_port,
                token=secret.decode() if secret is not None else None,
            )
        folder = record if record is not None else record_folder
        self.io["record"] = str(folder) if folder is not None else None
        self.io["record_at_start"] = record is not None

        if plant not in PLANTS:
            raise dq.DualArmError(f"argument '--plant' must be one of {PLANTS}, got {plant!r}")
        self.plant = plant
        self.plant_options = dict(plant_options or {})

        if base is not None and base not in BASE_CHOICES[1:]:
            raise dq.DualArmError(
                f"argument '--base' must be one of {BASE_CHOICES[1:]}, got {base!r}"
            )
        self.requested_port = check_port(port)
        self.preset = system
        self.system = dq.load_system(system, base=base)  # validates the preset, for the scene
        self.host = host
        self.rate = float(rate)
        self.priority = priority
        self.verbose = verbose
        self.scenario_folder = scenario_folder
        self.server = None
        self.proc: ControlProcess | None = None
        self.scene = None
        self.panel = None
        self.guard = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.publish_count = 0
        self._base = base

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> str:
        import viser

        from dualarm_qp.web.camera import CameraFramer
        from dualarm_qp.web.guard import PanelGuard
        from dualarm_qp.web.gui import Panel
        from dualarm_qp.web.scenarios import list_scenarios
        from dualarm_qp.web.scene import Scene

        check_host(self.host)  # before anything starts: a bad address is a clear error
        entries, broken, elsewhere = list_scenarios(self.system, self.scenario_folder)
        for note in broken:
            log.warning("scenario not listed: %s", note)
        if elsewhere:  # the normal case for every preset: one quiet line, not one per file
            log.debug("%d scenarios play on other presets: %s", len(elsewhere), elsewhere)
        settings = Settings(base=self._base or "preset")
        self.proc = ControlProcess(
            self.preset,
            self.rate,
            settings,
            [e.spec() for e in entries],
            priority=self.priority,
            plant=self.plant,
            plant_options=self.plant_options,
            io=self.io,
        )
        self.proc.start()
        self.server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        # Bound now (viser binds in its constructor): only now is the warning true.
        warning = exposure_warning(self.host, self.port)
        if warning:
            log.warning(warning)
        # The gate goes in before any control exists: no message reaches viser unchecked.
        self.guard = PanelGuard(self.server, token=self.token)
        self.server.on_client_connect(self._greet)
        # A browser can ask viser for a public share link (a tunnel through viser's server);
        # its handler calls this method, looked up on the instance at call time. Refused: with
        # the link, anyone anywhere could move the robot, whatever --host says.
        self.server.request_share_url = self._refuse_share_url
        self.server.gui.set_panel_label("dualarm-qp")
        self.scene = Scene(self.server, self.system)
        self.collision = None
        try:
            import dualarm_qp.collision  # noqa: F401
            from dualarm_qp.web.collision_view import CollisionView

            self.collision = CollisionView(self.server, self.preset)
        except ImportError as exc:
            log.info("no collision view: %s", exc)
        self.panel = Panel(
            self.server, self.proc, self.scene, entries, self.collision, guard=self.guard
        )
        from dualarm_qp.web.camera import FRONT_DIRECTION, VIEW_DIRECTION

        view = FRONT_DIRECTION if self.scene.system.one_robot else VIEW_DIRECTION
        self.framer = CameraFramer(self.server, self.scene.framing_points, direction=view)
        self._thread = threading.Thread(target=self._publish_loop, name="publisher", daemon=True)
        self._thread.start()
        return self.open_url

    @staticmethod
    def _refuse_share_url(*args, **kwargs) -> None:
        log.warning(
            "refused a browser's request for a public share link: anyone with it could move "
            "the robot"
        )

    def _greet(self, client) -> None:
        """Tell a browser that connected without the token that it only watches."""
        if self.guard is None or self.guard.authorized(client.client_id):
            return
        try:
            client.add_notification(
                title="View only",
                body="This browser did not present the viewer's token: it sees the robot but "
                "cannot move it. Open the URL the viewer printed (it carries the token).",
                color="yellow",
                with_close_button=True,
                auto_close_seconds=None,
            )
        except Exception:  # a client that left mid-call is not our problem
            pass

    @property
    def port(self) -> int:
        """The port viser actually bound (it moves up from the requested one if busy)."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The server's URL, without the token."""
        return viewer_url(self.host, self.port)

    @property
    def open_url(self) -> str:
        """The URL to open in a browser: `url`, with the token (if any) for the
        browser's websocket (`url_with_token`)."""
        from dualarm_qp.web.guard import url_with_token

        return url_with_token(self.url, self.token)

    def wait_ready(self, timeout: float = 60.0) -> bool:
        return self.proc.wait_ready(timeout)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self.proc is not None:
            self.proc.close()
        if self.server is not None:
            self.server.stop()

    def __enter__(self) -> WebApp:
        try:
            self.start()
        except BaseException:  # half started: __exit__ will not run, so stop here
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the publisher ---------------------------------------------------------------------
    def _publish_loop(self) -> None:
        period = 1.0 / PUBLISH_HZ
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.publish_once()
            except Exception:  # never let one bad frame stop the viewer
                log.exception("publishing the scene failed")
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                next_t = time.perf_counter()  # fell behind: skip frames, do not burst
            elif delay > 0:
                self._stop.wait(delay)

    def publish_once(self) -> None:
        m = self.proc.read()
        now = time.monotonic()
        if m.f.ready[()] or m.f.tick[()] > 0:
            with self.server.atomic():
                self.scene.update(m)
                self.panel.sync_gizmos(m)
        if self.collision is not None:
            try:
                self.collision.update(m, now)
            except Exception:  # a geometry problem must not stop the publisher
                log.exception("collision view failed; turning it off")
                self.collision.set_visible(False)
        self.panel.update(m, now)
        self.publish_count += 1


def main(args: argparse.Namespace) -> int:
    """``dualarm-qp web``: serve until Ctrl-C."""
    from dualarm_qp.tools.cli import plant_options

    logging.basicConfig(level=logging.INFO, format="dualarm-qp web: %(message)s")
    app = WebApp(
        system=args.system,
        base=args.base,
        host=args.host,
        port=args.port,
        rate=args.rate,
        scenario_folder=getattr(args, "scenarios", None),
        priority=getattr(args, "priority", "realtime"),
        plant=getattr(args, "plant", None) or "kinematic",
        plant_options=plant_options(getattr(args, "plant_option", None) or []),
        input_host=getattr(args, "input_host", "127.0.0.1"),
        input_port=None if getattr(args, "no_input", False) else getattr(args, "input_port", 5562),
        token=getattr(args, "token", None),
        record=getattr(args, "record", None),
    )
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    started = False
    # Everything from start() on is inside the try: a Ctrl-C the moment the URL is printed
    # (or while starting) must still stop the control process and free the shared memory.
    try:
        url = app.start()
        started = True
        if app.requested_port and app.port != app.requested_port:
            print(
                f"dualarm-qp web: port {app.requested_port} is busy; using {app.port}", flush=True
            )
        print(f"dualarm-qp web: open {url}  (Ctrl-C stops)", flush=True)
        if app.token is not None and app.host.strip() in ALL_INTERFACES:
            # The page hands its ?websocket= address to the browser verbatim: both must name
            # an address of this machine that the other machine can reach.
            print(
                "dualarm-qp web: from another machine, put this machine's address in place of "
                "'localhost', in both places of that URL",
                flush=True,
            )
        if not app.wait_ready(60.0):
            log.error("the control process did not start: %s", app.proc.read().text("error"))
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        if started:
            print("dualarm-qp web: stopping", flush=True)
        app.stop()
    return 0
