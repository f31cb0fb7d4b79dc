"""Tasks: each yields weighted rows ``A v ~= b`` from the tick's shared kinematics."""

from dualarm_qp.control.tasks.base import Task
from dualarm_qp.control.tasks.base_pose import BasePoseTask
from dualarm_qp.control.tasks.pose import FramePoseTask, PoseTarget, RelativePoseTask
from dualarm_qp.control.tasks.regularization import BaseRegularizationTask, DampingTask, PostureTask

__all__ = [
    "BasePoseTask",
    "BaseRegularizationTask",
    "DampingTask",
    "FramePoseTask",
    "PoseTarget",
    "PostureTask",
    "RelativePoseTask",
    "Task",
]
