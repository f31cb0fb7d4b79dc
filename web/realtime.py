"""How the control loop keeps its rate: the OS priority, the timer slack and the deadline sleep.

The loop holds its rate with absolute deadlines (tick ``k`` starts at ``t0 + k * period``): it
sleeps until shortly before the deadline and busy-waits the rest (`sleep_until`), because
``time.sleep`` alone wakes up tens of microseconds late. `raise_priority` asks the OS to
run it ahead of ordinary processes, so a busy browser cannot delay a wake-up.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import sys
import time

log = logging.getLogger("dualarm_qp.web.control")


def set_timer_slack() -> None:
    """Ask Linux for 1 us timer slack (default 50 us), so sleeps end closer to the deadline."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, ns


PRIORITIES = ("realtime", "high", "normal")
RT_PRIORITY = 10  # SCHED_FIFO priority: above every ordinary process, below kernel threads


def raise_priority(priority: str) -> str:
    """Ask the OS to run the loop ahead of ordinary processes; return what it got.

    ``"realtime"``: SCHED_FIFO at priority 10, so a busy browser (or anything else at normal
    priority) cannot delay a tick's wake-up; falls back to ``"high"`` without the permission
    (root, CAP_SYS_NICE or an rtprio limit). ``"high"``: nice -10. ``"normal"``: no change.
    Under SCHED_FIFO the loop still sleeps every tick (see `sleep_until`) and the
    kernel's RT throttling caps it at 95 % of a core, so it cannot lock a CPU.
    """
    if priority == "realtime" and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
            return f"SCHED_FIFO {RT_PRIORITY}"
        except OSError as exc:
            log.info("no real-time scheduling for the control loop (%s); trying nice -10", exc)
            priority = "high"
    if priority == "high" and hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -10)
        except OSError as exc:
            log.info("cannot raise the control loop's priority (%s)", exc)
    nice = os.getpriority(os.PRIO_PROCESS, 0) if hasattr(os, "getpriority") else 0
    return f"nice {nice}"


def sleep_until(deadline: float, spin: float = 1.5e-4, min_sleep: float = 5e-5) -> None:
    """Sleep to ``spin`` seconds before ``deadline`` (perf_counter), then busy-wait to it.

    Always sleeps at least ``min_sleep``, even when late, so a loop at real-time priority
    leaves the CPU to others every tick.
    """
    remaining = deadline - time.perf_counter()
    time.sleep(max(remaining - spin, min_sleep))
    while time.perf_counter() < deadline:
        pass
