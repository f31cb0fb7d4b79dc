"""PNG plots of scenario runs (matplotlib, Agg canvas; no pyplot, no global backend state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

_FLOOR_MM = 1e-6  # log axes: errors below a nanometre are drawn at the floor


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path)
    return path


def errors_plot(runs: dict, path: str | Path, title: str = "") -> Path:
    """Relative position/rotation error and reference position error over time, per variant."""
    has_ref = any(np.isfinite(r.log.reference_position_error).any() for r in runs.values())
    n = 3 if has_ref else 2
    fig = _figure(9, 2.4 * n)
    axes = fig.subplots(n, 1, sharex=True)
    for name, r in runs.items():
        log = r.log
        axes[0].semilogy(
            log.t, np.maximum(log.relative_position_error * 1e3, _FLOOR_MM), label=name
        )
        axes[1].plot(log.t, np.degrees(log.relative_rotation_error), label=name)
        if has_ref:
            axes[2].plot(log.t, log.reference_position_error * 1e3, label=name)
    axes[0].set_ylabel("relative position\nerror |2p3 - 2p3*| (mm)")
    axes[1].set_ylabel("relative rotation\nerror (deg)")
    if has_ref:
        axes[2].set_ylabel("A's end-effector\nposition error (mm)")
    axes[-1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def velocities_plot(run, path: str | Path, title: str = "") -> Path:
    """Every velocity component as a fraction of its limit (the dashed lines at +-1).

    Imposed components (spins, base drives) are drawn dotted: their limits do not apply.
    """
    log = run.log
    names = log.velocity_names
    groups = [
        ("arm A", [i for i, n in enumerate(names) if n.startswith("A.joint")]),
        ("arm B", [i for i, n in enumerate(names) if n.startswith("B.joint")]),
        ("bases", [i for i, n in enumerate(names) if "joint" not in n]),
    ]
    groups = [g for g in groups if g[1]]
    fig = _figure(9, 2.3 * len(groups))
    axes = np.atleast_1d(fig.subplots(len(groups), 1, sharex=True))
    lim = np.where(np.isfinite(log.v_upper) & (log.v_upper > 0), log.v_upper, np.nan)
    imposed = log.imposed.any(axis=0)
    for ax, (label, idx) in zip(axes, groups, strict=True):
        for i in idx:
            frac = log.v[:, i] / lim[i]
            style = ":" if imposed[i] else "-"
            tag = f"{names[i]} (imposed)" if imposed[i] else names[i]
            ax.plot(log.t, frac, style, lw=1.0, label=tag)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.axhline(-1.0, color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{label}\nv / v_max")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=6, ncol=3)
        hi = np.nanmax(np.abs(log.v[:, idx] / lim[idx]), initial=1.0)
        ax.set_ylim(-min(max(1.2, 1.1 * hi), 5.0), min(max(1.2, 1.1 * hi), 5.0))
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or f"velocities against their limits ({run.name})")
    return _save(fig, path)


def topview_plot(runs: dict, path: str | Path, title: str = "") -> Path:
    """Top view: both bases' paths (with heading ticks), A's end-effector and B's tool."""
    fig = _figure(7, 6)
    ax = fig.subplots()
    # One colour per robot (the viewer's: A teal, B orange), one line style per run, so the two
    # bases are told apart in a single run and the runs in a comparison.
    robot_colors = {"A": "#168a8a", "B": "tab:orange"}
    styles = ["-", "-.", (0, (5, 2)), (0, (1, 1)), (0, (3, 1, 1, 1, 1, 1))]
    for ls, (name, r) in zip(styles * 4, runs.items(), strict=False):
        log = r.log
        for base, mark, who in ((log.base_a, "o", "A"), (log.base_b, "s", "B")):
            c = robot_colors[who]
            ax.plot(base[:, 0], base[:, 1], ls=ls, color=c, lw=1.5, label=f"base {who} ({name})")
            ax.plot(base[0, 0], base[0, 1], mark, color=c, mfc="none")
            step = max(1, len(base) // 12)
            h = base[::step]
            ax.quiver(
                h[:, 0],
                h[:, 1],
                np.cos(h[:, 2]),
                np.sin(h[:, 2]),
                color=c,
                width=0.003,
                scale=25,
                alpha=0.7,
            )
        ax.plot(log.ee_a[:, 0], log.ee_a[:, 1], "--", color=robot_colors["A"], lw=0.7, alpha=0.8)
        ax.plot(log.tool_b[:, 0], log.tool_b[:, 1], ":", color=robot_colors["B"], lw=0.7)
    ax.plot([], [], "k--", lw=0.7, label="A's end-effector")
    ax.plot([], [], "k:", lw=0.7, label="B's tool")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title or "top view: base paths (arrows: heading)")
    return _save(fig, path)


def fig3_plot(panels: list[dict], path: str | Path, paper: dict | None = None) -> Path:
    """The paper's Fig. 3 layout: one panel per joint-six speed, the relative position error
    over time with Psi (JR, eq. 2) and without (JR0).

    ``panels``: dicts with ``speed``, ``t``, ``with_psi``, ``without_psi`` (errors in m).
    """
    fig = _figure(12, 3.8)
    axes = fig.subplots(1, len(panels), sharey=True)
    for ax, p, letter in zip(np.atleast_1d(axes), panels, "abcdef", strict=False):
        ax.semilogy(
            p["t"],
            np.maximum(p["without_psi"] * 1e3, _FLOOR_MM),
            color="tab:red",
            label="without Psi (JR0)",
        )
        ax.semilogy(
            p["t"],
            np.maximum(p["with_psi"] * 1e3, _FLOOR_MM),
            color="tab:blue",
            label="with Psi (JR, eq. 2)",
        )
        if paper and p["speed"] in paper:
            w, wo = paper[p["speed"]]
            ax.axhline(wo, color="tab:red", ls="--", lw=0.8, label="paper, without Psi")
            ax.axhline(w, color="tab:blue", ls="--", lw=0.8, label="paper, with Psi")
        ax.axvline(1.0, color="k", lw=0.5, alpha=0.5)
        ax.set_title(f"({letter}) joint six at {p['speed']:g} rev/s")
        ax.set_xlabel("time (s)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("relative position error |2p3 - 2p3*| (mm)")
    axes[0].set_ylim(_FLOOR_MM, None)  # second-order rows at rest: a few nanometres
    axes[-1].legend(loc="lower right", fontsize=7)
    return _save(fig, path)
