"""How the control loop keeps its rate (dualarm_qp.web.realtime): the deadline sleep never
returns early, and a priority request reports what the OS granted. No assertion on how late a
wake-up is (the machine is shared)."""

from __future__ import annotations

import os
import time

import pytest

from dualarm_qp.web.realtime import raise_priority, sleep_until


def test_sleep_until_never_returns_before_the_deadline():
    for ahead in (-1e-3, 0.0, 2e-4, 2e-3):
        deadline = time.perf_counter() + ahead
        sleep_until(deadline)
        assert time.perf_counter() >= deadline


def test_normal_priority_changes_nothing_and_says_so():
    if not hasattr(os, "getpriority"):
        pytest.skip("no getpriority on this platform")
    before = os.getpriority(os.PRIO_PROCESS, 0)
    assert raise_priority("normal") == f"nice {before}"
    assert os.getpriority(os.PRIO_PROCESS, 0) == before
