"""``dualarm-qp run SCENARIO.toml [--out DIR] [--quiet]``: play a scenario, write its outputs.

Into DIR (default ``runs/<name>-<timestamp>``):

- ``metrics.json``: ``{"scenario", "file", "runs": {variant: metrics}}`` (written atomically);
- ``log-<variant>.npz``: every tick (see [`TickLog`][dualarm_qp.tools.scenario.TickLog]);
- ``errors.png``, ``velocities-<variant>.png``, ``topview.png``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from dualarm_qp.errors import DualArmError
from dualarm_qp.tools import plots
from dualarm_qp.tools.scenario import Scenario, ScenarioResult


def default_out(name: str, root: str | Path = "runs") -> Path:
    return Path(root) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def _umask() -> int:
    mask = os.umask(0)  # read once at import, before any thread exists: umask has no getter
    os.umask(mask)
    return mask


_UMASK = _umask()


def write_json_atomic(path: str | Path, data: object) -> Path:
    """Write JSON to a temp file in the same folder, then ``os.replace`` it into place: a
    reader never sees half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; the other outputs (plots, logs) are 0644 under the
        # usual umask, and so is this one.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, allow_nan=False, default=_jsonable)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def make_out_dir(out: Path) -> Path:
    """Create the output folder now, so a bad ``--out`` fails before a long run."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DualArmError(f"argument '--out': cannot create {out}: {exc.strerror}") from None
    return out


def _jsonable(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def plain_console(stderr: bool = False) -> Console:
    """A rich console that prints text as it is.

    Scenario names, descriptions, variant labels and paths are the user's own text and may hold
    square brackets (``[1 rev/s]``, ``runs/[test]``); with markup on, rich would take them for
    style tags and drop them. Styles go through ``style=`` arguments instead.
    """
    return Console(stderr=stderr, markup=False)


@contextmanager
def progress_bar(quiet: bool, console: Console | None = None) -> Iterator:
    """A rich progress bar; yields ``update(label, tick, ticks)`` (a no-op when quiet)."""
    if quiet:
        yield lambda label, k, n: None
        return
    bar = Progress(
        # markup=False: the label is a variant name (see plain_console).
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("ticks"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console or plain_console(stderr=True),
    )
    tasks: dict[str, int] = {}

    def update(label: str, k: int, n: int) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=n)
        bar.update(tasks[label], completed=k)

    with bar:
        yield update


def write_outputs(result: ScenarioResult, out: Path) -> list[Path]:
    """metrics.json, one npz log per variant and the PNG plots."""
    out.mkdir(parents=True, exist_ok=True)
    written = [write_json_atomic(out / "metrics.json", result.metrics)]
    for name, run in result.runs.items():
        path = out / f"log-{name}.npz"
        run.log.save(path)
        written.append(path)
    name = result.scenario.name
    written.append(plots.errors_plot(result.runs, out / "errors.png", title=name))
    for vname, run in result.runs.items():
        written.append(
            plots.velocities_plot(
                run, out / f"velocities-{vname}.png", title=f"{name} ({vname}): v / v_max"
            )
        )
    written.append(plots.topview_plot(result.runs, out / "topview.png", title=f"{name}: top view"))
    return written


def summary_title(result: ScenarioResult) -> str:
    """The summary's heading: the scenario's name, description and (if not kinematic) plant."""
    sc = result.scenario
    title = f"{sc.name}: {sc.description}"
    return title + (f" (plant: {sc.plant})" if sc.plant != "kinematic" else "")


def summary_table(result: ScenarioResult, width: int | None = None) -> Table:
    """The run's metrics, one row per variant; transposed (one row per metric, a column per
    variant) when that would not fit in ``width`` columns, so that no cell is cut to ``…``."""
    sc = result.scenario
    physical = sc.plant != "kinematic"
    cols = ["variant", "rel RMS mm", "rel max mm", "rot max deg", "ref RMS mm", "violations"]
    cols += ["unmet", "solve ms p50/p99"]
    if physical:
        cols += ["torque sat."]
    if sc.held_object is not None:
        cols += ["f internal RMS N", "tau internal RMS N m"]

    def f(x, fmt="{:.3g}"):
        return "-" if x is None else fmt.format(x)

    rows = []
    for name, run in result.runs.items():
        m = run.metrics
        row = [
            name,
            f(m["relative_position_rms_mm"]),
            f(m["relative_position_max_mm"]),
            f(m["relative_rotation_max_deg"]),
            f(m["reference_position_rms_mm"]),
            str(m["limit_violations"]),
            str(m["task_unmet_ticks"]),
            f"{m['solve_time_median_ms']:.3f} / {m['solve_time_p99_ms']:.3f}",
        ]
        if physical:
            row.append(str(m["torque_saturations"]))
        if sc.held_object is not None:
            row += [f(m["internal_force_rms_n"]), f(m["internal_torque_rms_nm"])]
        rows.append(row)
    table = Table()  # the title is its own line (summary_title): a narrow table would wrap it
    if width is None or _table_width(cols, rows) <= width:
        for col in cols:
            table.add_column(col, justify="right")
        for row in rows:
            table.add_row(*row)
        return table
    table.add_column("metric", justify="left")
    for row in rows:
        # A long variant name folds over lines; it is never cut.
        table.add_column(row[0], justify="right", overflow="fold")
    for k, col in enumerate(cols[1:], start=1):
        table.add_row(col, *(row[k] for row in rows))
    return table


def _table_width(heads: list[str], rows: list[list[str]]) -> int:
    """Columns a rich box table needs to show every cell whole: each column's widest cell plus
    its padding and border (3), and the last border."""
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(heads)]
    return sum(w + 3 for w in widths) + 1


def main(args) -> int:
    from dualarm_qp.tools.cli import plant_options

    scenario = Scenario.load(args.scenario)  # every ConfigError is raised here, before running
    plant = getattr(args, "plant", None)
    options = plant_options(getattr(args, "plant_option", None) or [])
    if plant is not None or options:
        scenario = scenario.with_plant(plant, options)
    if getattr(args, "seed", None) is not None:
        scenario = scenario.with_seed(args.seed)
    if scenario.plant != "network":  # fail on a bad plant option before writing anything
        scenario.make_plant().close()
    out = make_out_dir(Path(args.out) if args.out else default_out(scenario.name))
    console = plain_console()
    with progress_bar(args.quiet) as update:
        result = scenario.run(getattr(args, "variant", None), progress=update)
    write_outputs(result, out)
    console.print(summary_title(result), soft_wrap=True, style="italic")
    console.print(summary_table(result, width=console.width))
    for name, run in result.runs.items():
        if run.metrics.get("plant_fault"):
            console.print(f"{name}: the plant faulted: {run.metrics['plant_fault']}")
    console.print(
        f"wrote {out}/metrics.json, log-*.npz, errors.png, velocities-*.png, topview.png",
        soft_wrap=True,  # a path broken over two lines cannot be copied
    )
    return 0
