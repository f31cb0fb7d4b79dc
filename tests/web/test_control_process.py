"""The control process (dualarm_qp.web.control_process): the viewer's handle on it, and the
process itself (it never outlives a killed viewer).

Timings are never asserted here (the machine is shared); the handle's commands and reads are
exercised through the control loop's tests (tests/web/test_control_loop.py) and the app's.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.web.control_process import ControlProcess

from waiting import wait_for as _wait


def test_bad_plant_is_named():
    with pytest.raises(DualArmError, match="argument '--plant'"):
        ControlProcess("dual_ur5_omni", plant="gazebo")


ORPHAN_SCRIPT = """
import sys, time
from dualarm_qp.web.control_process import ControlProcess
if __name__ == "__main__":
    proc = ControlProcess("dual_ur5_omni", rate=500.0, priority="normal")
    proc.start()
    assert proc.wait_ready(60)
    print(proc.process.pid, flush=True)
    time.sleep(120)
"""


def test_control_process_never_outlives_a_killed_viewer(tmp_path):
    script = tmp_path / "viewer.py"
    script.write_text(ORPHAN_SCRIPT)
    viewer = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(viewer.stdout.readline())
        assert os.path.exists(f"/proc/{pid}")
        viewer.kill()  # SIGKILL: no cleanup, no quit command
        viewer.wait(10)
        _wait(lambda: not os.path.exists(f"/proc/{pid}"), 10.0, "the orphan to exit")
    finally:
        with contextlib.suppress(Exception):
            viewer.kill()
