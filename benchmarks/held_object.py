"""The paper's claim made physical: the internal wrench on a box both hands hold, in MuJoCo.

Runs ``scenarios/held_box.toml`` with A's joint six spinning at 0, 1 and 3 rev/s and
``scenarios/held_box_mobile.toml`` (the bases drive and turn), each with Psi (the exact JR /
JRT) and without it (JR0), plus the controller off (zero command but the imposed spin, so the
measurement itself is shown to read a squeeze). Prints a Markdown table and draws
``docs/internal_wrench.png``::

    python benchmarks/held_object.py [--duration 10] [--out docs/internal_wrench.png] [--json F]

The internal wrench is ``(w_A - w_B) / 2`` of the two pads' wrenches on the box
(:mod:`dualarm_qp.plants.mujoco`); its force and torque norms are reported over the metrics
window (1 s on: the spin ramps up in the first second).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from dualarm_qp.control.trajectory import imposed_velocities
from dualarm_qp.plants.registry import make_plant
from dualarm_qp.tools.plots import _figure, _save
from dualarm_qp.tools.scenario import Scenario


def spin_case(rev_s: float, duration: float, **options) -> Scenario:
    sc = Scenario.load("held_box")
    spins = [dataclasses.replace(sc.spins[0], rev_s=rev_s)] if rev_s else []
    sc = dataclasses.replace(sc, spins=spins, duration=duration)
    return sc.with_plant(None, options) if options else sc


def controller_off(sc: Scenario) -> np.ndarray:
    """(N, 6) internal wrench with no controller: the spin alone is commanded (the other
    joints hold), so A's hand twists the box against B's."""
    q0, _, _ = sc.start_configuration()
    plant = make_plant(sc.plant, sc.system, sc.dt, held_object=sc.held_object, **sc.plant_options)
    plant.reset(q0)
    windows = sc.velocity_windows()
    out = np.zeros((sc.ticks, 6))
    for k in range(sc.ticks):
        v = np.zeros(sc.system.nv)
        for i, val in imposed_velocities(windows, k * sc.dt, sc.system.nv).items():
            v[i] = val
        plant.send(v)
        plant.advance(sc.dt)
        out[k] = plant.internal_wrench
    plant.close()
    return out


def _norms(w: np.ndarray, t: np.ndarray, start: float) -> dict:
    k = t >= start
    f = np.linalg.norm(w[k, :3], axis=1)
    tau = np.linalg.norm(w[k, 3:], axis=1)
    return {
        "force_rms_n": float(np.sqrt(np.mean(f**2))),
        "force_max_n": float(f.max()),
        "torque_rms_nm": float(np.sqrt(np.mean(tau**2))),
        "torque_max_nm": float(tau.max()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="s per run (default 10)")
    parser.add_argument("--out", default="docs/internal_wrench.png", help="the figure")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    rows, traces = [], {}
    t0 = time.perf_counter()
    cases = [(f"joint 6 at {s:g} rev/s", spin_case(s, args.duration)) for s in (0.0, 1.0, 3.0)]
    # The scenario's arm is twice as strong as a UR5 (its file says why); the stock limits:
    stock = spin_case(3.0, args.duration, effort_scale=1.0)
    cases.append(("joint 6 at 3 rev/s, UR5 torque limits", stock))
    mobile = Scenario.load("held_box_mobile")
    cases.append(("bases driving", dataclasses.replace(mobile, duration=args.duration)))
    for label, sc in cases:
        start = sc.metrics_window[0] if sc.metrics_window else 0.0
        result = sc.run()
        for name, run in result.runs.items():
            log, m = run.log, run.metrics
            row = {"case": label, "variant": name, **_norms(log.internal_wrench, log.t, start)}
            row["relative_rms_mm"] = m["relative_position_rms_mm"]
            row["torque_saturations"] = m["torque_saturations"]
            rows.append(row)
            traces[(label, name)] = (log.t, log.internal_wrench)
        if sc.spins:
            w = controller_off(sc)
            t = np.arange(sc.ticks) * sc.dt
            rows.append({"case": label, "variant": "controller off", **_norms(w, t, start)})
            rows[-1].update(relative_rms_mm=None, torque_saturations=None)
            traces[(label, "controller off")] = (t, w)
    wall = time.perf_counter() - t0

    print("| case | controller | internal force RMS / max (N) | internal torque RMS / max "
          "(N m) | relative error RMS (mm) | torque saturations |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for r in rows:
        rel = "-" if r["relative_rms_mm"] is None else f"{r['relative_rms_mm']:.3g}"
        sat = "-" if r["torque_saturations"] is None else str(r["torque_saturations"])
        print(
            f"| {r['case']} | {r['variant'].replace('_', ' ')} | "
            f"{r['force_rms_n']:.3g} / {r['force_max_n']:.3g} | "
            f"{r['torque_rms_nm']:.3g} / {r['torque_max_nm']:.3g} | {rel} | {sat} |"
        )
    print(f"\n({len(cases)} cases, {wall:.0f} s wall)")
    for label, _ in cases:
        by = {r["variant"]: r for r in rows if r["case"] == label}
        ratio = by["without_psi"]["force_rms_n"] / by["with_psi"]["force_rms_n"]
        print(f"{label}: internal force RMS without Psi / with Psi = {ratio:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    _plot(traces, [c for c, _ in cases], args.out)
    print(f"wrote {args.out}")
    return 0


def _plot(traces: dict, cases: list[str], path: str) -> None:
    fig = _figure(11.0, 2.1 * len(cases))
    styles = {
        "with_psi": ("with Psi (JR)", "tab:blue"),
        "without_psi": ("without Psi (JR0)", "tab:red"),
        "controller off": ("controller off (the spin alone)", "0.55"),
    }
    axes = fig.subplots(len(cases), 2, sharex=True, squeeze=False)
    for i, case in enumerate(cases):
        parts = ((slice(0, 3), "|f| (N)", "force"), (slice(3, 6), "|tau| (N m)", "torque"))
        for col, (part, label, what) in enumerate(parts):
            ax = axes[i, col]
            for variant, (name, colour) in styles.items():
                if (case, variant) in traces:
                    t, w = traces[(case, variant)]
                    ax.plot(t, np.linalg.norm(w[:, part], axis=1), color=colour, lw=0.8, label=name)
            ax.set_yscale("log")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
            ax.set_title(f"{case}: internal {what}", fontsize=9, loc="left")
    axes[1, 0].legend(fontsize=8, loc="lower right")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(
        "Internal wrench on a 1 kg box held by both hands (MuJoCo, compliant grasp); "
        "the torque's floor is the box's own bending moment",
        fontsize=10,
    )
    _save(fig, path)


if __name__ == "__main__":
    raise SystemExit(main())
