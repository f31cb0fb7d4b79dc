"""dualarm-qp: two arms on two mobile bases, teleoperated as one robot through the relative
Jacobian and a whole-body differential-IK QP."""

from .errors import ConfigError, DualArmError
from .preset import list_presets, load_system
from .robot import Robot
from .system import DualArmSystem, Kinematics

__all__ = [
    "ConfigError",
    "DualArmError",
    "DualArmSystem",
    "Kinematics",
    "Robot",
    "list_presets",
    "load_system",
]
__version__ = "0.1.0"
