import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.resources import robots_dir
from dualarm_qp.robot import BASE_TYPES as BASES

# No tick deadline by default in the tests: they check answers, and this shared 2-core machine
# slows ticks for reasons that are not the controller's. The deadline's own tests pass an
# explicit tick_budget (tests/control/test_bounded_tick.py).
os.environ["DUALARM_TICK_BUDGET"] = "none"
# The tests' helper modules (waiting, session_script, the sender processes) sit in tests/, beside
# the folders that mirror the package's subpackages.
sys.path.insert(0, str(Path(__file__).resolve().parent))
# A token in the user's environment would gate every viewer and input stream the tests start
# (their clients would be view-only or refused); the tests that need a token pass their own.
os.environ.pop("DUALARM_QP_TOKEN", None)

# The bundled presets (primitive geometry, no extra needed); those with vendor robots, which
# need the robots extra, have tests of their own (tests/test_real_robots.py).
PRESETS = tuple(p["name"] for p in dq.preset_info() if p["extra"] is None and not p["one_robot"])
REAL_PRESETS = tuple(p["name"] for p in dq.preset_info() if p["extra"] == "robots")


@pytest.fixture(scope="session")
def systems():
    """Every (preset, base) pair, loaded once."""
    return {(p, b): dq.load_system(p, base=b) for p in PRESETS for b in BASES}


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def preset_dir(tmp_path):
    """A folder holding copies of the shipped URDFs, to write test presets next to."""
    for f in robots_dir().glob("*.urdf"):
        shutil.copy(f, tmp_path)
    return tmp_path


def _drag_distances(system, target, ticks: int) -> dict[bool, np.ndarray]:
    """Closest-pair distance per tick while B's tool is dragged to ``target`` at dt = 10 ms
    (velocity and position limits), with collision avoidance on (True) and off (False);
    every solve must succeed."""
    from dualarm_qp.collision import CollisionModel
    from dualarm_qp.control.limits import BaseVelocityLimit, JointPositionLimit, JointVelocityLimit

    out = {}
    for on in (True, False):
        limits = [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]
        ctrl = dq.Controller(system, dt=1e-2, limits=limits, collision=on)
        q = system.neutral()
        ctrl.set_relative_target(target)
        cm = CollisionModel(system)
        dist = []
        for _ in range(ticks):
            v = ctrl.step(q)
            assert ctrl.last.solver_ok, ctrl.last.message
            q = system.integrate(q, v, 1e-2)
            dist.append(cm.closest(q)[0])
        out[on] = np.array(dist)
    return out


@pytest.fixture
def drag_distances():
    """:func:`_drag_distances`: the drag-through-the-other-arm tests of both robot kinds."""
    return _drag_distances
