"""``dualarm-qp paper [--out DIR] [--mobile]``: the paper's Section 3.2 and Fig. 3, reproduced.

Runs the shipped scenarios ``paper_spin0``, ``paper_spin1`` and ``paper_spin3`` (joint six of
robot A at 0, 1 and 3 rev/s), each with the eq. (18) controller twice: with ``JR`` (Psi,
eq. 2, ``form="exact"``) and with ``JR0`` (no Psi, ``form="no_wrench"``). With ``--mobile``
it also runs ``paper_mobile``: both omni bases drive and turn while the relative circle runs,
with the exact ``JRT`` and with eq. (13) as printed.

Writes ``metrics.json`` (``{"rows": [{"speed_rev_s", "rms_mm_with_psi",
"rms_mm_without_psi", ...}], "mobile": [...]}``), ``fig3.png`` (the paper's three panels),
``mobile.png`` and the per-run logs; prints the table beside the paper's numbers.

The paper reports the *maximum over time* of its "RMS error" signal; we give both the RMS
over 1-10 s of the relative position error norm (``rms_mm_*``) and its maximum (``max_mm_*``),
which is the number to set beside the paper's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from rich.table import Table

from dualarm_qp.errors import DualArmError
from dualarm_qp.tools import plots
from dualarm_qp.tools.playback import (
    default_out,
    make_out_dir,
    plain_console,
    progress_bar,
    write_json_atomic,
)
from dualarm_qp.tools.scenario import Scenario, ScenarioResult
from dualarm_qp.tools.scenario_file import DT_RANGE, MAX_DURATION, MAX_TICKS

SPEEDS = (0, 1, 3)
# The paper's numbers (Section 3.2), mm: (with Psi, without Psi), "maximum RMS error".
PAPER_MM = {0: (0.1, 0.1), 1: (0.2, 3.3), 3: (0.45, 100.0)}


def _load(name: str, dt: float | None, duration: float | None) -> Scenario:
    sc = Scenario.load(name)
    changes: dict[str, Any] = {}
    if dt is not None:
        lo, hi = DT_RANGE
        if not lo <= dt <= hi:
            raise DualArmError(f"argument '--dt' must be in [{lo:g}, {hi:g}] s, got {dt}")
        changes["dt"] = dt
    if duration is not None:
        if not 1.0 < duration <= MAX_DURATION:
            raise DualArmError(
                f"argument '--duration' must be in (1, {MAX_DURATION:g}] s, got {duration}"
            )
        changes["duration"] = duration
        lo, hi = sc.metrics_window or (0.0, sc.duration)
        changes["metrics_window"] = (min(lo, duration / 2), min(hi, duration))
    ticks = changes.get("duration", sc.duration) / changes.get("dt", sc.dt)
    if ticks > MAX_TICKS + 0.5:
        raise DualArmError(
            f"arguments '--duration' / '--dt': at most {MAX_TICKS} ticks, got {ticks:.0f}"
        )
    return dataclasses.replace(sc, **changes) if changes else sc


def run_paper(
    dt: float | None = None,
    duration: float | None = None,
    mobile: bool = False,
    quiet: bool = True,
) -> tuple[dict[str, ScenarioResult], dict[str, Any]]:
    """Run the paper's scenarios; return the results and the metrics.json dict."""
    results: dict[str, ScenarioResult] = {}
    names = [f"paper_spin{s}" for s in SPEEDS] + (["paper_mobile"] if mobile else [])
    scenarios = {n: _load(n, dt, duration) for n in names}  # every file checked first
    with progress_bar(quiet) as update:
        for n, sc in scenarios.items():
            results[n] = sc.run(progress=lambda v, k, m, n=n: update(f"{n} {v}", k, m))
    rows = []
    for s in SPEEDS:
        res = results[f"paper_spin{s}"]
        w, wo = res["with_psi"].metrics, res["without_psi"].metrics
        rows.append(
            {
                "speed_rev_s": s,
                "rms_mm_with_psi": w["relative_position_rms_mm"],
                "rms_mm_without_psi": wo["relative_position_rms_mm"],
                "max_mm_with_psi": w["relative_position_max_mm"],
                "max_mm_without_psi": wo["relative_position_max_mm"],
                "paper_mm_with_psi": PAPER_MM[s][0],
                "paper_mm_without_psi": PAPER_MM[s][1],
                "rotation_max_deg_with_psi": w["relative_rotation_max_deg"],
                "rotation_max_deg_without_psi": wo["relative_rotation_max_deg"],
                "reference_rms_mm_with_psi": w["reference_position_rms_mm"],
                "reference_rms_mm_without_psi": wo["reference_position_rms_mm"],
            }
        )
    sc0 = scenarios["paper_spin0"]
    opts = sc0.variants[0].controller
    out: dict[str, Any] = {
        "rows": rows,
        "settings": {
            "controller": "eq. (18), pseudo-inverse, no limits",
            "dt_s": sc0.dt,
            "duration_s": sc0.duration,
            "metrics_window_s": list(sc0.metrics_window or (0.0, sc0.duration)),
            "relative_gain_per_s": opts.relative.gain,
            "reference_gain_per_s": opts.reference.gain,
            "reference_axis_weights": list(opts.reference.axis_weights),
            "spin": "imposed on A.joint6 with Controller.set_joint_velocity, ramped in over 0-1 s",
        },
    }
    if mobile:
        res = results["paper_mobile"]
        out["mobile"] = [
            {
                "form": v,
                "label": {"exact": "exact JRT", "paper": "eq. (13) as printed"}[v],
                "rms_mm": res[v].metrics["relative_position_rms_mm"],
                "max_mm": res[v].metrics["relative_position_max_mm"],
                "limit_violations": res[v].metrics["limit_violations"],
                "base_a_yaw_change_deg": res[v].metrics["base_a_yaw_change_deg"],
            }
            for v in ("exact", "paper")
        ]
    return results, out


def fig3(results: dict[str, ScenarioResult], path: Path) -> Path:
    panels = []
    for s in SPEEDS:
        res = results[f"paper_spin{s}"]
        panels.append(
            {
                "speed": s,
                "t": res["with_psi"].log.t,
                "with_psi": res["with_psi"].log.relative_position_error,
                "without_psi": res["without_psi"].log.relative_position_error,
            }
        )
    return plots.fig3_plot(panels, path, paper=PAPER_MM)


def table(metrics: dict[str, Any]) -> Table:
    """One row per run: the paper's three speeds with and without Psi, then the mobile runs."""
    t = Table(title="Relative position error over 1-10 s (mm), beside the paper's")
    for col in ("run", "relative Jacobian", "RMS", "max", "paper (max)"):
        t.add_column(col, justify="right")
    for r in metrics["rows"]:
        s = f"{r['speed_rev_s']} rev/s"
        t.add_row(
            s,
            "JR, with Psi",
            f"{r['rms_mm_with_psi']:.3g}",
            f"{r['max_mm_with_psi']:.3g}",
            f"~{r['paper_mm_with_psi']:g}",
        )
        t.add_row(
            s,
            "JR0, without Psi",
            f"{r['rms_mm_without_psi']:.3g}",
            f"{r['max_mm_without_psi']:.3g}",
            f"~{r['paper_mm_without_psi']:g}",
        )
    if "mobile" in metrics:
        t.add_section()
        for r in metrics["mobile"]:
            t.add_row("mobile", r["label"], f"{r['rms_mm']:.3g}", f"{r['max_mm']:.3g}", "-")
    return t


def main(args) -> int:
    for name in ("dt", "duration"):
        value = getattr(args, name, None)
        if value is not None and not value > 0:
            raise DualArmError(f"argument '--{name}' must be > 0, got {value}")
    out = make_out_dir(Path(args.out) if args.out else default_out("paper"))
    results, metrics = run_paper(
        dt=getattr(args, "dt", None),
        duration=getattr(args, "duration", None),
        mobile=args.mobile,
        quiet=args.quiet,
    )
    write_json_atomic(out / "metrics.json", metrics)
    fig3(results, out / "fig3.png")
    if args.mobile:
        res = results["paper_mobile"]
        plots.errors_plot(res.runs, out / "mobile.png", title="paper_mobile: exact JRT vs eq. (13)")
        plots.topview_plot(res.runs, out / "mobile-topview.png", title="paper_mobile: top view")
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    for name, res in results.items():
        for v, run in res.runs.items():
            run.log.save(logs / f"{name}-{v}.npz")
    console = plain_console()
    console.print(table(metrics))
    console.print(
        f"wrote {out}/metrics.json, fig3.png" + (", mobile.png" if args.mobile else ""),
        soft_wrap=True,  # a path broken over two lines cannot be copied
    )
    return 0
