"""Is a browser still there? Its messages, and its answers to websocket pings.

A drag sends no update while the pointer is held still, and a busy client (software WebGL on a
loaded machine) sends them late, so "no update for a while" cannot tell a lost browser from a
still or slow one. A websocket ping can: the browser's network stack answers it whatever the
page's script is doing, and a browser whose network is gone, whose machine sleeps or whose
process is stopped does not. `Liveness` pings the browsers that hold a drag about ten
times a second and records when each was last heard from.

viser has no public handle on a client's websocket; this reaches for its server's
``_websock_server._live_connections`` (the raw ``websockets`` connections by client id) and its
event loop. Without them (another viser), only messages count as signs of life, and
`Liveness.pings` is False so the viewer can say so.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger("dualarm_qp.web")

PING_PERIOD = 0.1  # s between pings of one browser while it drags
PING_TIMEOUT = 5.0  # s before an unanswered ping is given up (a new one is sent meanwhile)


class Liveness:
    """When each client was last heard from (``time.monotonic()``)."""

    def __init__(
        self,
        server,
        period: float = PING_PERIOD,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.period = float(period)
        self.clock = clock
        self._last: dict[int, float] = {}
        self._sent: dict[int, float] = {}
        self._in_flight: dict[int, int] = {}
        self._lock = threading.Lock()
        ws = getattr(server, "_websock_server", None)
        self._connections = getattr(ws, "_live_connections", None)
        self._loop = getattr(server, "_event_loop", None)
        self.pings = isinstance(self._connections, dict) and isinstance(
            self._loop, asyncio.AbstractEventLoop
        )
        if not self.pings:
            log.warning(
                "this viser exposes no websocket to ping: a drag held still longer than the "
                "'Lost input hold' time will read as lost input"
            )

    def heard(self, client_id: int | None) -> None:
        """A message from ``client_id`` arrived now."""
        if client_id is None:
            return
        with self._lock:
            self._last[client_id] = self.clock()

    def last(self, client_id: int | None) -> float | None:
        """When ``client_id`` was last heard from (None: never, or unknown)."""
        with self._lock:
            return self._last.get(client_id)

    def forget(self, client_id: int | None) -> None:
        with self._lock:
            self._last.pop(client_id, None)
            self._sent.pop(client_id, None)

    def ping(self, client_id: int | None) -> bool:
        """Send ``client_id`` a websocket ping unless one went out less than ``period`` ago;
        its answer counts as hearing from it. True if a ping was sent."""
        if client_id is None or not self.pings:
            return False
        now = self.clock()
        with self._lock:
            if now - self._sent.get(client_id, -1e9) < self.period:
                return False
            # Two pings without an answer are enough in flight: a lost client's waiters would
            # otherwise pile up until PING_TIMEOUT.
            if self._in_flight.get(client_id, 0) >= 2:
                return False
            conn = self._connections.get(client_id)
            if conn is None:
                return False
            self._sent[client_id] = now
            self._in_flight[client_id] = self._in_flight.get(client_id, 0) + 1
        try:
            asyncio.run_coroutine_threadsafe(self._ping(client_id, conn), self._loop)
        except RuntimeError:  # the event loop is closed: the server is stopping
            with self._lock:
                self._in_flight[client_id] -= 1
            return False
        return True

    async def _ping(self, client_id: int, conn) -> None:
        try:
            waiter = await conn.ping()
            await asyncio.wait_for(waiter, PING_TIMEOUT)
            self.heard(client_id)
        except Exception:  # closed, timed out: no sign of life, which is the point
            pass
        finally:
            with self._lock:
                self._in_flight[client_id] = max(0, self._in_flight.get(client_id, 1) - 1)


__all__ = ["Liveness"]
