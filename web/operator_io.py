"""The control process's operator I/O beyond the browser: device streams and session recording.

- `InputLink` runs the library's input stream inside the control loop: an
  [`InputServer`][dualarm_qp.teleop.input_server.InputServer] polled every tick and an
  [`InputArbiter`][dualarm_qp.teleop.arbiter.InputArbiter] that turns device messages into goals.
  The browser's gizmos are one more source: a drag takes its target (``take``), a device takes it
  back by engaging. While a device has a target, the gizmo is moved to follow its goal.
- `SessionLink` records the viewer's session
  ([`dualarm_qp.sessions.recorder`][dualarm_qp.sessions.recorder]): started by
  ``dualarm-qp web --record DIR`` or the panel's Record button, stopped by the button, and by
  anything a replay could not follow (a reset to the start pose, a new base type, a scenario taking
  the robot).

Both live in the control process, on its thread: the stream's messages and the recorder's
calls happen between ticks, never from the viewer's process.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from dualarm_qp.errors import DualArmError

log = logging.getLogger("dualarm_qp.web.control")

GIZMO = "gizmo"
# The gizmos (DRAG_KEYS order: rel, ref, base0, base1) and the stream's names for their targets.
DRAG_TARGETS = ("relative", "reference", "base_a", "base_b")
FOLLOW_PERIOD = 1.0 / 30.0  # s: how often a device-driven goal is shown on its gizmo


class InputLink:
    """The input stream in the control loop (see the module docstring)."""

    def __init__(
        self, host: str, port: int, token: str | None, stale: float = 0.2, max_age: float = 1.0
    ):
        from dualarm_qp.teleop.input_server import InputServer, LatencyStats

        # The age window on (max_age s, as in `dualarm-qp teleop`): a replayed capture is
        # refused; the poll is under the input stream's message budget (Hold stays prompt).
        self.server = InputServer(host=host, port=port, token=token, stale=stale, max_age=max_age)
        self.stale = stale
        # The last 1000 inputs per stage: the panel's percentiles (5 Hz) stay ~0.1 ms a stage.
        self.latency = LatencyStats(size=1000)
        self.arbiter = None
        self._shown = 0.0

    @property
    def endpoint(self) -> str:
        return self.server.endpoint

    def bind(self, loop) -> None:
        """A new controller (or system) in the loop: the arbiter drives that one."""
        from dualarm_qp.teleop.arbiter import (
            InputArbiter,
            available_targets,
            controller_goals,
            gripper_targets,
            speed_limits,
        )

        old = self.arbiter
        s = loop.settings
        targets = available_targets(loop.system)
        # A stream's gripper for an arm without one is left out and counted, as in teleop.
        self.server.grippers = gripper_targets(loop.system)
        goal_of = controller_goals(loop.ctrl, loop.system, lambda: loop.q)
        if old is not None and tuple(old.targets) == targets:
            # The same targets (a new solver, hierarchy or gains; the goals carried over):
            # whoever has a target keeps it, devices mid-motion included.
            old.controller, old.goal_of = loop.ctrl, goal_of
            self.set_speed(loop.system, s.max_lin_speed, s.max_ang_speed)
            return
        self.arbiter = InputArbiter(
            loop.ctrl,
            goal_of,
            loop.dt,
            stale=self.stale,
            speed_limits=speed_limits(loop.system, targets, s.max_lin_speed, s.max_ang_speed),
            targets=targets,
        )
        if old is not None:
            # Another system (a new base type): a gizmo's target stays the gizmo's; a
            # device's is re-taken when it next engages (it re-anchors, so nothing jumps).
            for t in targets:
                if t in old.targets and old.owner(t) == GIZMO:
                    self.arbiter.take(t, GIZMO)

    def set_speed(self, system, linear: float, angular: float) -> None:
        """The devices' twist caps: the pose targets' at the panel's speed caps (m/s, rad/s),
        the bases' at their velocity limits
        ([`speed_limits`][dualarm_qp.teleop.arbiter.speed_limits])."""
        from dualarm_qp.teleop.arbiter import speed_limits

        if self.arbiter is not None:
            targets = tuple(self.arbiter.targets)
            self.arbiter.speed_limits.update(speed_limits(system, targets, linear, angular))

    def owner(self, target: str) -> str | None:
        if self.arbiter is None or target not in self.arbiter.targets:
            return None
        return self.arbiter.owner(target)

    def device_has(self, target: str) -> bool:
        """True while a stream device (not the gizmo) has ``target``."""
        who = self.owner(target)
        return who is not None and who != GIZMO

    def take(self, target: str) -> None:
        """The browser's gizmo took ``target`` (a drag began, a goal came from it)."""
        if self.arbiter is not None and target in self.arbiter.targets:
            if self.arbiter.owner(target) != GIZMO:
                self.arbiter.take(target, GIZMO)

    def tick_inputs(self, loop, now: float, apply: bool) -> list:
        """Drain the stream and, when ``apply`` (the viewer's own controller drives the
        robot), hand the goals to the controller. Returns the messages used this tick."""
        msgs = self.server.poll(now)
        rec = loop.session.recorder if loop.session is not None else None
        for m in msgs:
            self.latency.add("transport", m.received_wall - m.stamp)
            if rec is not None:
                rec.input(m.raw, loop.sim_time)
            self.arbiter.offer(m)
        if not apply:
            return []
        return self.arbiter.update(now)

    def after_send(self, used: list, stepped: float, sent: float) -> None:
        """Latency of the messages a tick used: receipt to the controller's step that took
        their targets (``stepped``), that step to the command sent to the plant (``sent``).
        The stream is drained at the start of each tick, so the wait for the next tick is in
        the first stage (sender to receipt), not here."""
        for m in used:
            self.latency.add("wait", stepped - m.received)
            self.latency.add("tick", sent - stepped)
            self.latency.add("total", (m.received_wall - m.stamp) + (sent - m.received))

    def follow_gizmos(self, loop, now: float) -> None:
        """Show device-driven goals on their gizmos (at ~30 Hz)."""
        if now - self._shown < FOLLOW_PERIOD:
            return
        self._shown = now
        if self.device_has("relative"):
            loop.rel_goal_version += 1
            goal = loop.ctrl.relative_task.target.goal
            if goal is not None:
                loop.rel.reset(goal)  # a later gizmo drag starts from here
        if self.device_has("reference"):
            loop.ref_goal_version += 1
            goal = loop.ctrl.reference_task.target.goal
            if goal is not None:
                loop.ref.reset(goal)
        from dualarm_qp.teleop.options import base_task

        task = base_task(loop.ctrl)
        for i, t in enumerate(("base_a", "base_b")):
            if self.device_has(t) and task is not None and task.goals[i] is not None:
                loop.base_goal[i] = task.goals[i]
                loop.base_cmd[i] = True

    def panel_text(self, now: float) -> str:
        """Two lines for the panel: who has each target, and the latency per stage."""
        if self.arbiter is None:
            return ""
        from dualarm_qp.web.markdown import escape

        parts = []
        for name, st in self.arbiter.status(now).items():
            # Device ids and reasons come off the network: literal text, never markup.
            who = escape(st.owner or "nobody", limit=64)
            state = st.state if st.state != "external" else "drives it"
            why = f" ({escape(st.reason, limit=120)})" if st.reason and st.state == "hold" else ""
            parts.append(f"{escape(name)}: {who} {escape(state)}{why}")
        drops = sum(self.server.dropped.values())
        head = (
            f"**Inputs** {escape(self.endpoint)} · {self.server.accepted} accepted, {drops} dropped"
        )
        lat = []
        for stage, label in (("transport", "send→recv"), ("wait", "recv→tick"),
                             ("tick", "tick→plant")):  # fmt: skip
            p = self.latency.percentiles(stage)
            if p:
                lat.append(f"{label} {p[0] * 1e3:.2f}/{p[1] * 1e3:.2f}")
        lines = [head, "**Control** " + " · ".join(parts)]
        if lat:
            lines.append("**Input latency** p50/p99 ms " + " · ".join(lat))
        return "\n\n".join(lines)

    def close(self) -> None:
        self.server.close()


class SessionLink:
    """Session recording for the control loop (see the module docstring)."""

    def __init__(self, folder: str | Path | None):
        self.folder = Path(folder) if folder is not None else Path("runs") / "sessions"
        self.recorder = None
        self.path: Path | None = None
        self.started = 0.0

    @property
    def active(self) -> bool:
        return self.recorder is not None

    def start(self, loop) -> str:
        """Begin a session: the controller is rebuilt (a replay starts from a new one) where
        the robot is, and taped from its first call."""
        from dualarm_qp.sessions.recorder import SessionRecorder
        from dualarm_qp.teleop.options import session_meta
        from dualarm_qp.web.settings import teleop_options

        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.folder / f"session-{stamp}"
        k = 1
        while path.exists():
            k += 1
            path = self.folder / f"session-{stamp}-{k}"
        s = loop.settings
        meta = session_meta(
            preset=loop.preset, base=None if s.base == "preset" else s.base, dt=loop.dt,
            controller=teleop_options(s).to_dict(), plant=loop.plant_name,
            plant_options=loop.plant_options, q0=loop.q, source="web",
        )  # fmt: skip
        # A failure (a full disk) is logged the moment it happens; the panel then says it.
        self.recorder = SessionRecorder(path, meta=meta, report=lambda line: log.error("%s", line))
        self.path = path
        self.started = loop.sim_time
        loop.build(carry=True)  # taped inside build, before its first call
        return str(path)

    def tape(self, ctrl, options):
        return self.recorder.tape(ctrl, options) if self.recorder is not None else ctrl

    def stop(self, why: str = "") -> str | None:
        """End the session (flushed and closed); returns what to tell the user."""
        rec, self.recorder = self.recorder, None
        if rec is None:
            return None
        try:
            rec.close()
        except (DualArmError, OSError) as exc:
            log.error("closing the recording %s failed: %s", self.path, exc)
            return f"recording {self.path} failed to close: {exc}"
        ticks = rec.ticks
        return f"recording stopped{' (' + why + ')' if why else ''}: {self.path}, {ticks} ticks"

    def panel_text(self, loop) -> str:
        if self.recorder is None:
            return ""
        t = loop.sim_time - self.started
        mb = self.recorder.bytes_written / 1e6
        from dualarm_qp.web.markdown import escape

        if self.recorder.error is not None:
            return (
                f"**⏹ Recording stopped** ({escape(str(self.recorder.error))}); {mb:.1f} MB "
                f"written in {escape(str(self.path))} load; press Record to close it"
            )
        return f"**⏺ Recording** {escape(str(self.path))} · {t:.1f} s · {mb:.1f} MB written"
