"""What a status line may claim about a control loop: the ticks it counted and the safe stops
it made, over a sliding window (1 s by default).

A rate computed as 1 / (median tick period) says nothing about how often the loop ran: a loop
that ticked twice 1 ms apart and then stalled for 1.4 s shows 1000 Hz. Counting the ticks
whose start falls in the last second gives the rate that happened, stalls included. Likewise a
status that shows the last tick's outcome hides the safe stops between two status lines; this
counts every tick's outcome, so a line says ``ok`` only when no tick in its window stopped.

A tick's outcome is the controller's status ([`StepInfo`][dualarm_qp.control.controller.StepInfo]):
``ok``, ``task_unmet``, ``hold`` (the operator's hold) and ``idle`` are not safe stops; every other
status (``solver_failed``, ``solver_timeout``, ``plant_fault``, a viewer's ``error``, and any
status added later) is counted as one, by its name. Two statuses are neither ``ok`` nor a stop,
and are counted and shown apart (`DEGRADED`): ``deadline_hold`` (a missed deadline
bridged by the decaying last command) and ``collision_breach`` (a pair deeper than 1 mm inside
``d_s``). Used by ``dualarm-qp teleop``'s status line
and by the viewer's control process (its panel's Tick and QP lines).
"""

from __future__ import annotations

from collections import deque

NOT_STOPS = frozenset({"ok", "task_unmet", "hold", "idle"})
DEGRADED = frozenset({"deadline_hold", "collision_breach"})  # not ok, yet the robot moves on


class TickWindow:
    """Ticks and safe stops over the last ``window`` s of a monotonic clock (s).

    Call [`add`][dualarm_qp.control.tick_status.TickWindow.add] once per tick with the tick's start
    time and its status. The clock is the caller's (tests pass a fake one); times must not decrease.
    Memory: one float per tick in the window (10 000 at 10 kHz) plus one entry per safe stop in it.
    """

    def __init__(self, window: float = 1.0):
        if not window > 0:
            raise ValueError(f"argument 'window' must be > 0 s, got {window}")
        self.window = float(window)
        self.ticks = 0  # since the start
        self.totals: dict[str, int] = {}  # safe stops by kind since the start
        self.degraded_totals: dict[str, int] = {}  # DEGRADED ticks by kind since the start
        self.last_status = "idle"
        self._start: float | None = None
        self._times: deque[float] = deque()
        # Safe stops and DEGRADED ticks are kept apart, each deque with its per-kind counts
        # (reads cost O(kinds)), so no reader has to split one from the other.
        self._stops = _Events()
        self._degraded = _Events()

    def add(self, now: float, status: str) -> None:
        """Count one tick that started at ``now`` with outcome ``status``."""
        if self._start is None:
            self._start = now
        self.ticks += 1
        self.last_status = status
        self._times.append(now)
        if status in DEGRADED:
            self._degraded.add(now, status)
            self.degraded_totals[status] = self.degraded_totals.get(status, 0) + 1
        elif status not in NOT_STOPS:
            self._stops.add(now, status)
            self.totals[status] = self.totals.get(status, 0) + 1
        self._prune(now)

    def _prune(self, now: float) -> None:
        edge = now - self.window
        times = self._times
        while times and times[0] <= edge:
            times.popleft()
        self._stops.prune(edge)
        self._degraded.prune(edge)

    def rate(self, now: float) -> float:
        """Ticks per second counted over the window ending at ``now`` (over the time since the
        first tick while that is shorter than the window)."""
        self._prune(now)
        if self._start is None:
            return 0.0
        span = min(self.window, now - self._start)
        if span <= 0:
            return 0.0
        return len(self._times) / span

    def stops(self, now: float) -> dict[str, int]:
        """Safe stops by kind in the window ending at ``now`` (no `DEGRADED` kind)."""
        self._prune(now)
        return dict(self._stops.counts)

    def degraded(self, now: float) -> dict[str, int]:
        """`DEGRADED` ticks by kind in the window ending at ``now``."""
        self._prune(now)
        return dict(self._degraded.counts)

    @property
    def total_stops(self) -> int:
        """Safe stops of every kind since the start (the `DEGRADED` ticks not counted)."""
        return sum(self.totals.values())

    def ok(self, now: float) -> bool:
        """True when at least one tick ran in the window and every one of them was neither a
        safe stop nor `DEGRADED`."""
        self._prune(now)
        return bool(self._times) and not self._stops.counts and not self._degraded.counts

    def verdict(self, now: float) -> str:
        """A few words: ``ok``, the last status when it is not a stop and none happened
        (``hold``, ``task_unmet``, ``idle``), ``STOP kind n[, kind n] (total N)`` for the
        safe stops in the window, ``WARN kind n`` for `DEGRADED` ticks in it when no stop
        was, or ``no ticks`` when none ran in it."""
        stops, degraded = self.stops(now), self.degraded(now)
        if stops:
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(stops.items(), key=lambda x: -x[1]))
            return f"STOP {kinds} (total {self.total_stops})"
        if degraded:
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(degraded.items(), key=lambda x: -x[1]))
            return f"WARN {kinds} (stops total {self.total_stops})"
        if not self._times:
            return "no ticks"
        tail = f" (stops total {self.total_stops})" if self.total_stops else ""
        return self.last_status + tail


class _Events:
    """Timed events of a few kinds in a sliding window: the deque and its per-kind counts."""

    def __init__(self):
        self._queue: deque[tuple[float, str]] = deque()
        self.counts: dict[str, int] = {}

    def add(self, now: float, kind: str) -> None:
        self._queue.append((now, kind))
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def __len__(self) -> int:
        return len(self._queue)

    def prune(self, edge: float) -> None:
        queue, counts = self._queue, self.counts
        while queue and queue[0][0] <= edge:
            kind = queue.popleft()[1]
            left = counts[kind] - 1
            if left:
                counts[kind] = left
            else:
                del counts[kind]
