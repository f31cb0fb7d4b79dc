"""dualarm-qp: two arms on two mobile bases, teleoperated as one robot through the relative
Jacobian and a whole-body differential-IK QP."""

from pathlib import Path as _Path

from dualarm_qp import source_tree
from dualarm_qp.control import limits, tasks
from dualarm_qp.control.controller import Controller, StepInfo
from dualarm_qp.errors import ConfigError, DualArmError
from dualarm_qp.preset import list_presets, load_system, preset_info
from dualarm_qp.robot import Robot
from dualarm_qp.system import DualArmSystem, Kinematics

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
        from dualarm_qp.tools.scenario import Scenario

        return Scenario
    raise AttributeError(f"module 'dualarm_qp' has no attribute {name!r}")
