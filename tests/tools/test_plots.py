"""The figures' conventions that a glance must get right (the data in them is tested with the
runs that make them)."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib.colors as mcolors
import numpy as np

from dualarm_qp.tools import plots


def _run(offset: float) -> SimpleNamespace:
    t = np.linspace(0.0, 1.0, 50)
    path = np.stack([t, offset + 0 * t, 0 * t], axis=1)
    log = SimpleNamespace(
        base_a=path,
        base_b=path + np.array([0.0, 1.2, np.pi]),
        ee_a=path[:, :3],
        tool_b=path[:, :3] + 0.1,
    )
    return SimpleNamespace(log=log)


def test_topview_tells_the_two_bases_apart_and_the_runs_apart(monkeypatch, tmp_path):
    saved = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path: saved.setdefault("fig", fig) and path)
    plots.topview_plot({"one": _run(0.0), "two": _run(0.3)}, tmp_path / "top.png")
    lines = {ln.get_label(): ln for ln in saved["fig"].axes[0].get_lines()}
    a, b = lines["base A (one)"], lines["base B (one)"]
    # The two bases of one run: different colours (they were the same).
    assert not np.allclose(mcolors.to_rgb(a.get_color()), mcolors.to_rgb(b.get_color()))
    # The same base in two runs: the same colour, another line style.
    a2 = lines["base A (two)"]
    assert mcolors.to_rgb(a2.get_color()) == mcolors.to_rgb(a.get_color())
    assert a2.get_linestyle() != a.get_linestyle()
