"""How ``dualarm-qp bench`` shows its result: the terminal tables and the Markdown tables.

Both read the result dict of [`dualarm_qp.tools.bench.run`][dualarm_qp.tools.bench.run] (the
``--json`` object) and nothing else, so a saved result prints the same.
"""

from __future__ import annotations

from dualarm_qp.tools.machine import machine_line


def print_tables(result: dict) -> None:
    """Print every table, the agreement line and the goals to the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    # markup=False: the text carries square brackets of its own ("dualarm-qp[bench]", load
    # averages, row names) that rich would otherwise read as style tags and drop. Colour goes
    # through style= and Text spans instead.
    con = Console(markup=False)
    if not con.is_terminal:  # piped: do not wrap the table at 80 columns
        con = Console(width=120, markup=False)
    m = result["machine"]
    t = Table(
        title=f"Tick time, nv = {result['nv']}, {result['ticks']} ticks per row after "
        f"{result['warmup']} warm-up, {result['rounds']} interleaved rounds",
        caption=f"{m['processor']}, {m['cpus']} CPUs, load {m['loadavg']}; "
        "speed-up = best pink median / row median; "
        "step = the tick without setting the two targets",
    )
    cols = ("row", "median µs", "p99 µs", "max µs", "p99/median", "step median µs", "vs pink")
    for col in cols:
        t.add_column(col, justify="left" if col == "row" else "right")
    for r in result["rows"]:
        sp = r["speedup_vs_pink"]
        t.add_row(
            r["name"] + (f" ({r['failures']} failed)" if r.get("failures") else ""),
            f"{r['median_us']:.1f}",
            f"{r['p99_us']:.1f}",
            f"{r['max_us']:.0f}",
            f"{r['p99_us'] / r['median_us']:.2f}",
            f"{r['step_median_us']:.1f}",
            "-" if sp is None else f"{sp:.2f}x",
        )
    con.print(t)
    if result["pink_missing"]:
        con.print(result["pink_missing"], style="yellow")
    if result["scaling"]:
        s = Table(title=f"Scaling: ours, weighted, {result['scaling'][0]['solver']}")
        for col in ("case", "nv", "task rows", "median µs", "p99 µs", "vs default"):
            s.add_column(col, justify="left" if col == "case" else "right")
        for r in result["scaling"]:
            s.add_row(
                r["name"], str(r["nv"]), str(r["task_rows"]), f"{r['median_us']:.1f}",
                f"{r['p99_us']:.1f}", f"{r['ratio_vs_default']:.2f}",
            )  # fmt: skip
        con.print(s)
    a = result["agreement"]
    if a:
        verdict = ("AGREE", "green") if a["agree"] else ("DISAGREE", "red")
        con.print(
            Text.assemble(
                f"Same work: ours (weighted, proxsuite) vs {a['pink_solver']} "
                f"over {a['ticks']} ticks, "
                f"no feed-forward: max |Δv| = {a['max_velocity_difference']:.1e} "
                f"(tol {a['tolerance_velocity']:.0e}), "
                f"max |Δ task error| = {a['max_error_difference']:.1e} "
                f"(tol {a['tolerance_error']:.0e}), "
                f"max |Δq| = {a['max_configuration_difference']:.1e} -> ",
                verdict,
            )
        )
        con.print(
            "  (pink proxqp, at qpsolvers' default tolerances, differs from pink daqp by up to "
            f"{a['pink_proxqp_vs_pink_daqp_max_velocity_difference']:.1e} in v on the same states)"
        )
        e = a["ours"]
        con.print(
            f"  task errors after {a['ticks']} ticks (ours): "
            f"relative {e['relative_position_m'] * 1e3:.3f} mm / "
            f"{e['relative_rotation_rad'] * 1e3:.3f} mrad, "
            f"reference {e['reference_position_m'] * 1e3:.3f} mm / "
            f"{e['reference_rotation_rad'] * 1e3:.3f} mrad"
        )
    tr = result.get("tracking")
    if tr:
        con.print(
            f"Circle tracking, A's end-effector position error over {tr['ticks']} ticks "
            "(no feed-forward unless named): "
            + "; ".join(
                f"{r['name']} {r['rms_m'] * 1e3:.2f} mm RMS, {r['max_m'] * 1e3:.2f} max"
                for r in tr["rows"]
            )
        )
    mem = result["memory"]
    if mem:
        con.print(
            f"Memory over {mem['ticks']} ticks (tracemalloc): {mem['growth_bytes']} B growth, "
            f"range {mem['range_bytes']} B over {len(mem['checkpoints'])} checkpoints, "
            f"trend {mem['trend_per_1k_ticks_bytes']:.1f} B per 1k ticks, "
            f"peak {mem['peak_bytes'] / 1e3:.0f} kB"
        )
        for g in mem["top_growth"]:
            con.print(f"  +{g['size_diff_bytes']} B {g['where']}")
    con.print("Goals (measured in this run, not asserted):")
    for k, g in result["goals"].items():
        val = g["value"]
        if isinstance(val, dict):
            val = ", ".join(f"{n}: {x:.2f}" for n, x in val.items() if n in g.get("judged_on", val))
        elif isinstance(val, float):
            val = f"{val:.2f}"
        mark = ("met", "green") if g["ok"] else ("not met", "red")
        row = f"({g['row']}) " if "row" in g else ""
        con.print(Text.assemble(f"  {k}: {val} {row}", mark))


def markdown(result: dict) -> str:
    """Both tables and the agreement line as Markdown, for a README."""
    out = [
        f"nv = {result['nv']}, {result['ticks']} ticks per row after {result['warmup']} warm-up; "
        + machine_line(result["machine"]),
        "",
        "| row | median µs | p99 µs | max µs | step median µs | speed-up vs best pink |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        sp = "-" if r["speedup_vs_pink"] is None else f"{r['speedup_vs_pink']:.2f}x"
        out.append(
            f"| {r['name']} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {r['max_us']:.0f} | "
            f"{r['step_median_us']:.1f} | {sp} |"
        )
    if result["scaling"]:
        out += [
            "",
            f"| scaling (weighted, {result['scaling'][0]['solver']}) | nv | task rows | "
            "median µs | p99 µs | vs default |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in result["scaling"]:
            out.append(
                f"| {r['name']} | {r['nv']} | {r['task_rows']} | {r['median_us']:.1f} | "
                f"{r['p99_us']:.1f} | {r['ratio_vs_default']:.2f} |"
            )
    a = result["agreement"]
    if a:
        verdict = "agree" if a["agree"] else "DISAGREE"
        out += [
            "",
            f"Same work (ours weighted vs {a['pink_solver']}, {a['ticks']} ticks): "
            f"max |Δv| {a['max_velocity_difference']:.1e} "
            f"(tolerance {a['tolerance_velocity']:.0e}), "
            f"max |Δ task error| {a['max_error_difference']:.1e} "
            f"(tolerance {a['tolerance_error']:.0e}): {verdict}.",
        ]
    tr = result.get("tracking")
    if tr:
        out += [
            "",
            f"| circle tracking, {tr['ticks']} ticks | A's end-effector RMS mm | max mm |",
            "|---|---:|---:|",
        ]
        for r in tr["rows"]:
            out.append(f"| {r['name']} | {r['rms_m'] * 1e3:.2f} | {r['max_m'] * 1e3:.2f} |")
    return "\n".join(out) + "\n"
