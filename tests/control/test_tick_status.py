"""TickWindow: the rate is ticks counted in the last second, and the verdict is ``ok`` only
when no tick of that second was a safe stop. Deterministic: a fake clock, no sleeping."""

from __future__ import annotations

import pytest

from dualarm_qp.control.tick_status import TickWindow


def feed(w: TickWindow, t0: float, rate: float, seconds: float, status: str = "ok") -> float:
    """Ticks at ``rate`` Hz from ``t0`` for ``seconds``; returns the last tick's time."""
    n = round(rate * seconds)
    t = t0
    for k in range(n):
        t = t0 + k / rate
        w.add(t, status)
    return t


def test_rate_counts_ticks_when_the_loop_is_slow():
    """0.7 ticks/s: ticks 1/0.7 s apart; each second holds at most one of them. A rate of
    1 / period from two quick ticks would read 1000 Hz; the count says what happened."""
    w = TickWindow()
    w.add(0.0, "ok")
    w.add(0.001, "ok")  # two ticks 1 ms apart, then a stall
    t = 0.001 + 1 / 0.7
    w.add(t, "ok")
    assert w.rate(t) == 1.0
    assert w.rate(t + 0.999) == 1.0
    assert w.rate(t + 1.001) == 0.0  # nothing in the last second: the truth is zero
    assert w.verdict(t + 1.5) == "no ticks" and not w.ok(t + 1.5)


@pytest.mark.parametrize("rate", [440.0, 1000.0, 2.0])
def test_rate_is_the_count_at_steady_rates(rate):
    w = TickWindow()
    last = feed(w, 10.0, rate, 3.0)
    assert w.rate(last) == pytest.approx(rate, abs=1.0)
    assert w.ticks == round(rate * 3.0)


def test_rate_over_the_first_second_uses_the_time_since_the_first_tick():
    w = TickWindow()
    last = feed(w, 0.0, 100.0, 0.5)  # 50 ticks in 0.49 s
    assert w.rate(last) == pytest.approx(50 / 0.49)


def test_never_ok_after_a_safe_stop_in_the_window():
    w = TickWindow()
    t = feed(w, 0.0, 1000.0, 2.0)
    assert w.ok(t) and w.verdict(t) == "ok"
    t += 0.001
    w.add(t, "solver_timeout")
    stop_t = t
    # Every tick after it is ok, but for one second every verdict names the stop.
    k = 0
    while t < stop_t + 0.999:
        k += 1
        t = stop_t + k * 0.001
        w.add(t, "ok")
        assert not w.ok(t)
        assert w.verdict(t) == "STOP solver_timeout 1 (total 1)"
    t = stop_t + 1.0005
    w.add(t, "ok")
    assert w.ok(t) and w.verdict(t) == "ok (stops total 1)"


def test_stops_by_kind_in_the_window_and_in_total():
    w = TickWindow()
    for k in range(26):
        w.add(0.05 + k * 0.1, "solver_timeout")  # 26 timeouts over 2.5 s
    w.add(2.58, "plant_fault")
    w.add(2.6, "ok")
    assert w.stops(2.6) == {"solver_timeout": 10, "plant_fault": 1}
    assert w.totals == {"solver_timeout": 26, "plant_fault": 1} and w.total_stops == 27
    assert w.verdict(2.6) == "STOP solver_timeout 10, plant_fault 1 (total 27)"


@pytest.mark.parametrize("status", ["task_unmet", "hold", "idle"])
def test_statuses_that_are_not_safe_stops(status):
    w = TickWindow()
    w.add(0.0, status)
    assert w.ok(0.0) and w.verdict(0.0) == status and w.total_stops == 0


@pytest.mark.parametrize("status", ["solver_failed", "plant_fault", "error", "deadline_miss"])
def test_every_other_status_is_a_safe_stop(status):
    """A status added later counts as a stop until someone says otherwise."""
    w = TickWindow()
    w.add(0.0, status)
    assert not w.ok(0.0) and w.verdict(0.0).startswith(f"STOP {status} 1")


def test_memory_is_the_window_not_the_run():
    w = TickWindow()
    feed(w, 0.0, 1000.0, 20.0, status="solver_failed")
    assert len(w._times) <= 1001 and len(w._stops) <= 1001
    assert w.totals["solver_failed"] == 20000


def test_bad_window():
    with pytest.raises(ValueError, match="window"):
        TickWindow(0.0)


def test_a_deadline_hold_is_not_ok_and_not_a_stop():
    w = TickWindow(1.0)
    w.add(0.0, "ok")
    w.add(0.001, "deadline_hold")
    w.add(0.002, "ok")
    assert not w.ok(0.5)
    assert w.verdict(0.5).startswith("WARN deadline_hold 1") and w.total_stops == 0
    w.add(0.6, "solver_timeout")
    assert w.verdict(0.7).startswith("STOP solver_timeout 1 (total 1)")
    w.add(1.65, "ok")
    assert w.verdict(1.7) == "ok (stops total 1)"  # both left the window; the total stays


def test_degraded_ticks_are_kept_apart_from_the_stops():
    w = TickWindow(1.0)
    for k in range(5):
        w.add(0.01 * k, "deadline_hold")
    w.add(0.1, "collision_breach")
    w.add(0.2, "solver_failed")
    assert w.stops(0.3) == {"solver_failed": 1}
    assert w.degraded(0.3) == {"deadline_hold": 5, "collision_breach": 1}
    assert w.totals == {"solver_failed": 1} and w.total_stops == 1
    assert w.degraded_totals == {"deadline_hold": 5, "collision_breach": 1}
    w.add(1.15, "ok")  # the holds and the breach left the window, the stop is still in it
    assert w.degraded(1.15) == {} and w.stops(1.15) == {"solver_failed": 1}
    w.add(1.25, "ok")
    assert w.ok(1.25) and w.degraded_totals["deadline_hold"] == 5
