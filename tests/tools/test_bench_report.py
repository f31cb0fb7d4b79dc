"""The bench's report (dualarm_qp.tools.bench_report), on a real run's result (conftest.py's).
Its brackets-as-text guard is in test_cli.py, beside the other printing modules'."""

from dualarm_qp.tools import bench_report


def test_printed_tables(bench_result, capsys):
    """The terminal tables and the Markdown of a real run: every row of the result is a
    Markdown row, under its table's header."""
    bench_report.print_tables(bench_result)
    out = capsys.readouterr().out
    assert "pink daqp" in out and "Scaling" in out and "AGREE" in out and "Goals" in out
    md = bench_report.markdown(bench_result)
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    # header + 11 rows, header + 6 scaling rows, header + 4 tracking rows
    n = (
        len(bench_result["rows"])
        + len(bench_result["scaling"])
        + len(bench_result["tracking"]["rows"])
    )
    assert len(rows) == 3 + n
    assert "agree." in md
