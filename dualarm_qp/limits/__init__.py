"""Limits: each yields velocity bounds (a box over v) and optionally inequality rows."""

from .base import Limit
from .collision import CollisionLimit
from .joint import AccelerationLimit, BaseVelocityLimit, JointPositionLimit, JointVelocityLimit

__all__ = [
    "AccelerationLimit",
    "BaseVelocityLimit",
    "CollisionLimit",
    "JointPositionLimit",
    "JointVelocityLimit",
    "Limit",
]
