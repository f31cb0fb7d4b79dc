"""The panel's text (web/gui.py), from what the control process wrote."""

from __future__ import annotations


def test_the_viewer_panel_qp_line_never_says_ok_over_stops():
    """web/gui.qp_line reads what the control process wrote from its TickWindow."""
    import types

    import numpy as np

    from dualarm_qp.web.gui import qp_line
    from dualarm_qp.web.shared_state import STATUS_CODES

    def state(stops: int, total: int, kind: str, timeouts: int = 0):
        return types.SimpleNamespace(
            stops_window=np.array(stops),
            stops_total=np.array(total),
            timeouts_total=np.array(timeouts),
            stop_kind=np.array(STATUS_CODES.index(kind)),
            solve_time=np.array(1e-4),
            tick_time=np.array(2e-4),
        )

    line = qp_line(state(3, 26, "solver_timeout"), "ok")  # the last tick was ok
    assert "`ok`" not in line and "`solver_timeout`: 3 safe stops" in line and "26" in line
    assert qp_line(state(0, 26, "ok"), "ok").startswith("**QP** `ok`")
    # The total says how many were solver timeouts, and the line says what a safe stop is.
    line = qp_line(state(0, 5, "ok", timeouts=4), "ok")
    assert "safe stops 5 (solver timeouts 4)" in line and "A safe stop:" in line
    assert "A safe stop:" not in qp_line(state(0, 0, "ok"), "ok")
    assert "deadline_hold" in qp_line(state(2, 1, "deadline_hold", timeouts=1), "ok")
