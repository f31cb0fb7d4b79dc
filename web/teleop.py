"""The viewer's teleoperation inputs, now in the library (kept here for old imports)."""

from dualarm_qp.control.goal_interpolator import GoalInterpolator
from dualarm_qp.control.tasks.base_pose import BasePoseTask, wrap_angle

__all__ = ["BasePoseTask", "GoalInterpolator", "wrap_angle"]
