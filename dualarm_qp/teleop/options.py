"""The teleoperation controller: one definition shared by the viewer, ``dualarm-qp teleop``
and session replay, so a recorded session rebuilds exactly the controller that drove it.

The tasks, by level (eq. 18's hierarchy, or weighted): the relative pose ``2T3`` (eq. 13 or its
mobile form), A's world pose ``0T2`` (the reference task), a posture, the bases' regularisation,
damping, and, with a mobile base, [`BasePoseTask`][dualarm_qp.control.tasks.base_pose.BasePoseTask]
for the base targets. [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions] holds every option
an operator can change while it runs; [`apply_options`][dualarm_qp.teleop.options.apply_options]
applies those that need no new controller.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from dualarm_qp.control.controller import Controller
from dualarm_qp.control.tasks import (
    BasePoseTask,
    BaseRegularizationTask,
    DampingTask,
    FramePoseTask,
    PostureTask,
    RelativePoseTask,
)
from dualarm_qp.errors import DualArmError
from dualarm_qp.system import DualArmSystem

HIERARCHIES = ("weighted", "eq18", "strict")
FORMS = ("exact", "paper")


@dataclass
class TeleopOptions:
    """The teleoperation controller's options (the viewer's Settings panel).

    ``rel_gain`` / ``ref_gain``: the pose tasks' gains K (1/s); ``max_lin_speed`` (m/s) and
    ``max_ang_speed`` (rad/s): how fast a target may move toward a new goal (the gizmo's and
    the devices' rate limit); ``velocity_scale``: a fraction of every velocity limit.
    """

    hierarchy: str = "weighted"
    form: str = "exact"
    solver: str = "daqp"
    acceleration_limit: bool = False
    collision: bool = True
    rel_gain: float = 20.0
    ref_gain: float = 10.0
    max_lin_speed: float = 0.5
    max_ang_speed: float = 2.0
    velocity_scale: float = 1.0

    def structural(self) -> tuple:
        """The options that need a new controller when they change."""
        return (self.hierarchy, self.form, self.solver, self.acceleration_limit, self.collision)

    def to_dict(self) -> dict[str, Any]:
        """The options as a plain dict (a session's ``controller`` entry;
        [`from_dict`][dualarm_qp.teleop.options.TeleopOptions.from_dict] reads it back)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], what: str = "controller options") -> TeleopOptions:
        """From a dict (a session's ``controller`` entry); an unknown key or a wrong type is an
        error that names it."""
        known = {f.name: f for f in fields(cls)}
        out = {}
        for k, val in d.items():
            if k not in known:
                raise DualArmError(f"{what}: unknown key {k!r} (known: {sorted(known)})")
            default = known[k].default
            if isinstance(default, bool):
                ok = isinstance(val, bool)
            elif isinstance(default, float):
                ok = isinstance(val, (int, float)) and not isinstance(val, bool)
                ok = ok and math.isfinite(val)
                val = float(val) if ok else val
            else:
                ok = isinstance(val, str)
            if not ok:
                raise DualArmError(f"{what}: {k!r} must be a {type(default).__name__}, got {val!r}")
            out[k] = val
        opts = cls(**out)
        if opts.hierarchy not in HIERARCHIES:
            raise DualArmError(f"{what}: 'hierarchy' must be one of {HIERARCHIES}")
        if opts.form not in FORMS:
            raise DualArmError(f"{what}: 'form' must be one of {FORMS}")
        return opts


def build_controller(system: DualArmSystem, dt: float, options: TeleopOptions) -> Controller:
    """The teleoperation controller for ``system`` at period ``dt`` (s), with ``options`` applied
    ([`apply_options`][dualarm_qp.teleop.options.apply_options]). Its
    [`BasePoseTask`][dualarm_qp.control.tasks.base_pose.BasePoseTask], if any:
    [`base_task`][dualarm_qp.teleop.options.base_task]."""
    tasks = [
        RelativePoseTask(form=options.form),
        FramePoseTask(),
        PostureTask(),
        BaseRegularizationTask(),
        DampingTask(),
    ]
    if system.robot_a.base.nq or system.robot_b.base.nq:
        tasks.append(BasePoseTask())
    ctrl = Controller(
        system,
        dt=dt,
        tasks=tasks,
        hierarchy=options.hierarchy,
        solver=options.solver,
        form=options.form,
        acceleration_limit=options.acceleration_limit,
        collision=options.collision,
    )
    apply_options(ctrl, options)
    return ctrl


def base_task(ctrl: Controller) -> BasePoseTask | None:
    """The controller's base-goal task (None on fixed bases)."""
    return next((t for t in ctrl.tasks if isinstance(t, BasePoseTask)), None)


def apply_options(ctrl: Controller, options: TeleopOptions) -> None:
    """Apply the options that need no new controller: gains, target speed caps, and the
    velocity scale (the velocity limits' boxes, bound at construction, scaled in place from
    their nominal values, so applying twice does not compound)."""
    from dualarm_qp.control.limits import BaseVelocityLimit, JointVelocityLimit

    ctrl.relative_task.gain = options.rel_gain
    ctrl.reference_task.gain = options.ref_gain
    for task in (ctrl.relative_task, ctrl.reference_task):
        task.target.max_speed = (options.max_lin_speed, options.max_ang_speed)
    for lim in ctrl.limits:
        if isinstance(lim, (JointVelocityLimit, BaseVelocityLimit)):
            if not hasattr(lim, "_nominal_box"):
                lim._nominal_box = (lim.lo.copy(), lim.hi.copy())
            lo, hi = lim._nominal_box
            np.multiply(lo, options.velocity_scale, out=lim.lo)
            np.multiply(hi, options.velocity_scale, out=lim.hi)


def session_meta(
    *,
    preset: str,
    base: str | None,
    dt: float,
    controller: dict[str, Any],
    plant: str,
    plant_options: dict[str, Any],
    q0,
    source: str,
) -> dict[str, Any]:
    """The ``meta`` a teleoperation loop gives
    [`SessionRecorder`][dualarm_qp.sessions.recorder.SessionRecorder] (the viewer's and ``dualarm-qp
    teleop``'s). A plant's ``token`` is left out: a secret never
    goes into a recording."""
    options = {k: v for k, v in plant_options.items() if k != "token"}
    return {
        "preset": str(preset),
        "base": base,
        "dt": float(dt),
        "controller": dict(controller),
        "plant": {"name": plant, "options": options},
        "q0": [float(x) for x in q0],
        "source": source,
    }
