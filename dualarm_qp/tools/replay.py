"""``dualarm-qp replay SESSION [--plant NAME] [--plant-option K=V] [--base TYPE] [--set K=V]
[--plot OUT.png] [--json OUT.json] [--tolerance TOL]``: a recorded session replayed
([`replay`][dualarm_qp.sessions.replay.replay]), its report printed, and optionally its figure
([`replay_plot`][dualarm_qp.tools.replay.replay_plot]) and its summary as JSON; exit code 1 when
the replay strays from the recording by more than ``--tolerance``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.registry import check_plant_available
from dualarm_qp.sessions.reader import Session, load_session
from dualarm_qp.sessions.replay import ReplayResult, parse_overrides, recorded_errors, replay
from dualarm_qp.tools.cli import plant_options
from dualarm_qp.tools.playback import write_json_atomic
from dualarm_qp.tools.plots import _figure, _save


def replay_plot(
    session: Session,
    results: dict[str, ReplayResult],
    path: str | os.PathLike,
    title: str = "",
    velocities: list[str] | None = None,
) -> Path:
    """A figure of a session and its replays: the relative position error, a few velocities
    (the recorded solid, each replay dashed) and, per replay, max |v_replay - v_recorded|.

    ``velocities``: the names to draw (default the three the recording moved most).
    """
    rec_rel, _ = recorded_errors(session)
    t = session.t - (session.t[0] if session.ticks else 0.0)
    names = session.velocity_names
    if velocities is None:
        spread = np.ptp(session.v, axis=0) if session.ticks else np.zeros(len(names))
        velocities = [names[i] for i in np.argsort(spread)[::-1][:3]]
    fig = _figure(9, 7.2)
    axes = fig.subplots(3, 1, sharex=True)
    floor_mm = 1e-6
    axes[0].semilogy(t, np.maximum(rec_rel * 1e3, floor_mm), color="k", lw=1.4, label="recorded")
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for c, (label, r) in zip(colors, results.items(), strict=False):
        axes[0].semilogy(
            t, np.maximum(r.relative_error * 1e3, floor_mm), "--", color=c, lw=1.0, label=label
        )
    axes[0].set_ylabel("relative position\nerror |2p3 - 2p3*| (mm)")
    for j, name in enumerate(velocities):
        i = names.index(name)
        shade = f"C{j}"
        axes[1].plot(t, session.v[:, i], color=shade, lw=1.4, label=f"{name} recorded")
        for ls, (label, r) in zip(("--", ":", "-."), results.items(), strict=False):
            if name in r.velocity_names:
                axes[1].plot(
                    t,
                    r.v[:, r.velocity_names.index(name)],
                    ls,
                    color=shade,
                    lw=1.0,
                    label=f"{name} {label}",
                )
    axes[1].set_ylabel("velocity (rad/s, m/s)")
    floor = 1e-17
    for c, (label, r) in zip(colors, results.items(), strict=False):
        exact = " (0: bit-identical, drawn at 1e-17)" if r.max_dv == 0.0 else ""
        axes[2].semilogy(
            t, np.maximum(r.dv, floor), color=c, lw=1.0, label=f"{label}: max {r.max_dv:.2e}{exact}"
        )
    axes[2].set_ylabel("max |v_replay - v_recorded|\n(rad/s, m/s)")
    axes[2].set_ylim(floor / 3, None)
    axes[-1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=7, ncol=2)
    fig.suptitle(title or f"session {session.path.name}: recorded and replayed")
    return _save(fig, path)


def main(args) -> int:
    """``dualarm-qp replay`` (see [the module docstring][dualarm_qp.tools.replay])."""
    check_plant_available(args.plant)  # before loading the session, which may take a while
    session = load_session(args.session, skip_corrupt=args.skip_corrupt)
    print(session.describe())
    for flag, out in (("--plot", args.plot), ("--json", args.json)):
        if out is not None and not Path(out).parent.is_dir():
            raise DualArmError(f"argument '{flag}': folder {Path(out).parent} does not exist")
    result = replay(
        session,
        plant=args.plant,
        plant_options=plant_options(args.plant_option or []),
        base=args.base,
        overrides=parse_overrides(args.set or []),
    )
    print(result.report())
    if args.plot:
        label = f"replay on {result.plant}" + (f", base {args.base}" if args.base else "")
        replay_plot(session, {label: result}, args.plot)
        print(f"wrote {args.plot}")
    if args.json:
        write_json_atomic(args.json, result.summary())
        print(f"wrote {args.json}")
    if args.tolerance is not None and result.max_dv > args.tolerance:
        print(f"FAIL: max |dv| {result.max_dv:.3e} > tolerance {args.tolerance:g}")
        return 1
    return 0
