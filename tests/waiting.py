"""Waiting for an event in a test, never for a fixed time (the machine's speed varies)."""

from __future__ import annotations

import time


def wait_for(pred, timeout: float = 10.0, what: str = "condition"):
    """``pred()``'s first truthy value, polled every 50 ms; AssertionError naming ``what`` if
    none came within ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        out = pred()
        if out:
            return out
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")
