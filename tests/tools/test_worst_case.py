"""``dualarm-qp bench --worst`` (dualarm_qp.tools.worst_case) on a few short episodes: its rows,
its floor row timed after every controller tick, its report. Never timings."""

import pytest

from dualarm_qp.tools import worst_case
from dualarm_qp.tools.cli import main as cli_main


@pytest.fixture(scope="module")
def result():
    return worst_case.run(ticks=3, solvers=("daqp", "osqp"), hierarchies=("weighted",),
                          bases=("fixed",))  # fmt: skip


def test_rows_floor_and_machine(result):
    n_ep = len(result["episodes"])
    assert n_ep >= 4 and {e["case"] for e in result["episodes"]} >= {
        "interpenetrating",
        "through the arm",
        "singular",
        "outside limits",
    }
    assert [r["name"] for r in result["rows"]] == ["weighted daqp", "weighted osqp"]
    for r in result["rows"]:
        assert r["ticks"] == 3 * n_ep
        assert 0 < r["median_us"] <= r["p99_us"] <= r["p999_us"] <= r["max_us"]
    # The jitter floor runs once after every controller tick of every row.
    assert result["floor"]["ticks"] == sum(r["ticks"] for r in result["rows"])
    assert result["floor"]["name"] == "floor fixed work (machine jitter)"
    assert result["machine"]["cpus"] >= 1
    assert set(result["goals"]) == {"no_tick_over_5ms", "p999_le_1ms", "max_le_3x_floor_max"}


def test_report(result, capsys):
    md = worst_case.markdown(result)
    assert md.splitlines()[0].endswith(f"{result['machine']['cpus']} CPUs, load average " +
        ", ".join(f"{x:.1f}" for x in result["machine"]["loadavg"]))  # fmt: skip
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + len(result["rows"]) + 1  # header, rows, the floor
    worst_case._print(result)
    out = capsys.readouterr().out
    assert "weighted osqp" in out and "floor fixed work" in out


def test_bad_tick_count_is_one_line_and_exit_2(capsys):
    assert cli_main(["bench", "--worst", "--worst-ticks", "0"]) == 2
    err = capsys.readouterr().err
    assert "--worst-ticks" in err and err.count("\n") == 1
