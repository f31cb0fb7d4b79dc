"""dualarm-qp: two arms on two mobile bases, teleoperated as one robot through the relative
Jacobian and a whole-body differential-IK QP."""

from pathlib import Path as _Path

from . import limits, source_tree, tasks
from .controller import Controller, StepInfo
from .errors import ConfigError, DualArmError
from .preset import list_presets, load_system, preset_info
from .robot import Robot
from .system import DualArmSystem, Kinematics

__all__ = [
    "ConfigError",
    "Controller",
    "DualArmError",
    "DualArmSystem",
    "Kinematics",
    "Robot",
    "Scenario",
    "StepInfo",
    "limits",
    "list_presets",
    "load_system",
    "preset_info",
    "tasks",
]
__version__ = "0.1.0"

source_tree.install(_Path(__file__).resolve().parent)  # python -m dualarm_qp web from a clone


def __getattr__(name: str):
    # Scenario playback pulls in SciPy's interpolators: load it only when asked for.
    if name == "Scenario":
        from .scenario import Scenario

        return Scenario
    raise AttributeError(f"module 'dualarm_qp' has no attribute {name!r}")
