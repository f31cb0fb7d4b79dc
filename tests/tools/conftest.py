"""Fixtures shared by the tests of dualarm_qp.tools: one short bench run, read by the tests of
the bench's tables (test_bench.py) and of its report (test_bench_report.py)."""

import contextlib
import io
import json

import pytest

from dualarm_qp.tools.cli import main as cli_main


@pytest.fixture(scope="session")
def bench_circle_ticks() -> int:
    """Ticks of the bench run's circle-tracking rows: past the relative task's rotation lag of
    the rocking tool (~30 mrad)."""
    return 1500


@pytest.fixture(scope="session")
def bench_result(bench_circle_ticks) -> dict:
    """One short ``dualarm-qp bench`` run through the CLI, every part on (``--json`` parsed
    back). Session-wide: the run is the expensive part, and every reader only reads it."""
    pytest.importorskip("pink")
    argv = ["bench", "--json", "--ticks", "8", "--warmup", "2", "--rounds", "2", "--memory"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli_main([*argv, "--memory-ticks", "50", "--circle-ticks", str(bench_circle_ticks)])
    assert code == 0
    return json.loads(out.getvalue())
