"""Limits: each yields velocity bounds (a box over v) and optionally inequality rows."""

from dualarm_qp.control.limits.base import Limit
from dualarm_qp.control.limits.collision import CollisionLimit
from dualarm_qp.control.limits.joint import (
    AccelerationLimit,
    BaseVelocityLimit,
    JointPositionLimit,
    JointVelocityLimit,
)

__all__ = [
    "AccelerationLimit",
    "BaseVelocityLimit",
    "CollisionLimit",
    "JointPositionLimit",
    "JointVelocityLimit",
    "Limit",
]
