"""``dualarm-qp export``: a recorded session as a scenario (a regression test), or as MCAP (to
look at).

``dualarm-qp export SESSION [--scenario OUT.toml] [--mcap OUT.mcap] [--rate HZ]
[--tolerance TOL] [--skip-corrupt]``

This module is the command ([`main`][dualarm_qp.tools.export.main]); each format has its own
module:

- [`dualarm_qp.sessions.export_scenario`][dualarm_qp.sessions.export_scenario]
  ([`export_scenario`][dualarm_qp.sessions.export_scenario.export_scenario]): the targets the
  recorded controller tracked become ``waypoints`` segments of a scenario file, so
  ``dualarm-qp run OUT.toml`` asks the controller for the recorded motion again;
- [`dualarm_qp.sessions.export_mcap`][dualarm_qp.sessions.export_mcap]
  ([`export_mcap`][dualarm_qp.sessions.export_mcap.export_mcap]): one file Foxglove opens, the joint
  states, poses, frames, commands, inputs and events on their channels.

Both read the session with [`load_session`][dualarm_qp.sessions.reader.load_session] and load the
system it was recorded on with
[`recorded_system`][dualarm_qp.sessions.reader.Session.recorded_system], which names the key of
``session.json`` that does not fit it.
"""

from __future__ import annotations

import argparse

from dualarm_qp.errors import DualArmError
from dualarm_qp.sessions.reader import load_session


def main(args: argparse.Namespace) -> int:
    """``dualarm-qp export``: load the session, print what it holds, write the files asked for
    (see [the module docstring][dualarm_qp.tools.export]); 0 on success."""
    if not args.scenario and not args.mcap:
        raise DualArmError("export: nothing to write; give --scenario OUT.toml and/or --mcap OUT")
    session = load_session(args.session, skip_corrupt=args.skip_corrupt)
    print(session.describe())
    # Each format's module is imported when its file is asked for, as the CLI imports a
    # sub-command's module only when it runs.
    if args.scenario:
        from dualarm_qp.sessions.export_scenario import export_scenario

        out = export_scenario(session, args.scenario, tolerance=args.tolerance)
        segs = ", ".join(
            f"{k}: {v} segments, {out.knots[k]} knots" for k, v in out.segments.items()
        )
        dev = ", ".join(
            f"{k} {p * 1e3:.3g} mm / {r:.2g} rad" for k, (p, r) in out.deviation.items()
        )
        print(f"wrote {out.path} ({segs}; {out.spins} spins); largest target deviation: {dev}")
        for note in out.notes:
            print(f"  note: {note}")
    if args.mcap:
        from dualarm_qp.sessions.export_mcap import export_mcap

        mc = export_mcap(session, args.mcap, rate=args.rate)
        total = sum(mc.counts.values())
        print(
            f"wrote {mc.path}: {total} messages on {len(mc.counts)} topics "
            f"({len(mc.ticks)} ticks of the per-tick channels)"
        )
    return 0
