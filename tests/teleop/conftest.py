"""The ``loop`` fixture of the input-stream tests (their helpers: tests/input_harness.py)."""

import pytest

from input_harness import make_loop, run


@pytest.fixture
def loop():
    """A teleop loop on fixed bases, 50 ticks in (at rest), closed after the test."""
    lp = make_loop()
    try:
        run(lp, 50)
        yield lp
    finally:
        lp.close()
