import shutil

import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.resources import robots_dir
from dualarm_qp.robot import BASE_TYPES as BASES

PRESETS = tuple(dq.list_presets())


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
