"""The headless teleoperation loop: devices in over the input stream, the teleop controller,
a plant, at a fixed rate. ``dualarm-qp teleop`` runs it
([`dualarm_qp.tools.teleop`][dualarm_qp.tools.teleop]).

Every tick (``dt = 1 / rate``; 1 kHz by default)::

    messages = server.wait(deadline)   # drain inputs as they arrive while waiting
    arbiter.offer(m) for each          # who has which target, anchors, holds
    q, v_measured, t = plant.read()
    arbiter.update()                   # goals -> ctrl.set_*_target / set_base_goal
    v = ctrl.step(q)                   # (ctrl.stop(q, fault) while the plant has a fault)
    plant.send(v); plant.send_gripper(ctrl.last.gripper_command)
    recorder.tick(...)
    plant.advance(dt)

The loop sleeps to absolute deadlines (``start + k dt``; more than 10 periods behind, the schedule
starts over from now) and measures its tick periods. It never stops for a solver failure (the
controller commands a safe stop and tries again next tick), a goal the controller refuses (that
target holds, and the status says so) or a plant fault (safe stop, reported); it stops at
``duration``, on SIGINT (Ctrl-C) or SIGTERM, or on [`stop`][dualarm_qp.teleop.loop.TeleopLoop.stop],
and then sends the plant zero velocity and closes everything, the recorder too, also when an
exception ends it.

Once a second it prints one status line (about 100 characters), e.g.::

  teleop 10.0 s 1000/s late 3 | relative: keyboard following twist | in 904 drop 0 | p99 1.3 ms | ok
  teleop 12.0 s 2/s late 9 | in 0 drop 0 | p99 - | STOP solver_timeout 2 (total 26)

the ticks counted in the last second (not 1 / a period: a stalled loop shows its real rate), the
ticks that started more than a period late, each target someone has (idle ones are left out), the
inputs accepted and dropped, the p99 latency from a sender's stamp to the command sent, and the
verdict of [`TickWindow`][dualarm_qp.control.tick_status.TickWindow]: ``ok`` only when no tick in
the last second was a safe stop, else the safe stops by kind in that second and in total. The
summary printed at the end has every counter and the latency per stage.

Latency stages, for every accepted input that reaches the controller (all s, reported in ms):
``transport`` sender stamp (its ``time.time()``) -> drained here (loopback: the same clock; across
machines it includes their clock offset); ``wait`` drained -> the start of the tick whose controller
first uses the goal derived from it; ``tick`` that tick's start -> its command sent to the plant;
``total`` stamp -> sent. A pose stream's goal also trails the device by one sample interval by
design (the [`GoalInterpolator`][dualarm_qp.control.goal_interpolator.GoalInterpolator]'s
first-order hold); that smoothing is not in these stages.

Recorder (duck-typed; [`dualarm_qp.sessions.recorder`][dualarm_qp.sessions.recorder] provides one):
``ctrl = recorder.tape(ctrl)`` at the start, and the returned object takes every call on the
controller (setters, step, stop, hold, reset); ``recorder.input(msg, received)`` for each accepted
input (the decoded map); ``recorder.tick(t, q, v, v_measured)`` after each ``plant.send(v)``;
``recorder.event(kind, **fields)``: ``"latency"`` once a second, ``"options"`` when the options
change; and ``recorder.close()`` at the end. ``t`` and ``received`` are on one clock: the loop's
monotonic clock in s since the loop started (``received`` < the ``t`` of the tick that used it). A
recorder that fails (a full disk) stops recording and says so itself; the loop goes on, its status
line says ``rec STOPPED``, its summary has the recorder's ``summary()`` under ``recording``, and
``close()`` keeps the recorder's error there instead of raising it.
"""

from __future__ import annotations

import gc
import math
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dualarm_qp.control.tick_status import TickWindow
from dualarm_qp.errors import DualArmError, printable
from dualarm_qp.teleop.arbiter import (
    InputArbiter,
    available_targets,
    controller_goals,
    gripper_targets,
    speed_limits,
)
from dualarm_qp.teleop.input_server import DEFAULT_MAX_AGE, InputServer, LatencyStats
from dualarm_qp.teleop.messages import (
    DEFAULT_INPUT_PORT,
    InputMessage,
)
from dualarm_qp.teleop.options import TeleopOptions, apply_options, build_controller, session_meta

STATUS_PERIOD = 1.0  # s between status lines and "latency" events


class TeleopLoop:
    """The loop (see [the module docstring][dualarm_qp.teleop.loop]).

    Args:
        system: preset name or path (``dq.load_system``).
        base: override both bases (``fixed``, ``omni``, ``diff_drive``), None: the preset's.
        rate: Hz, 1 to 10000.
        plant: ``kinematic``, ``mujoco`` or ``network``
            ([`make_plant`][dualarm_qp.plants.registry.make_plant]), with ``plant_options``.
        options: the controller's [`TeleopOptions`][dualarm_qp.teleop.options.TeleopOptions].
        input_host: where [`InputServer`][dualarm_qp.teleop.input_server.InputServer] binds
            (loopback by default; any other address needs a token).
        input_port: its port (0: any free one).
        token: its shared secret (default: the ``DUALARM_QP_TOKEN`` environment variable).
        stale: s without input from a target's owner before its goal holds.
        max_age: s, the input stream's age window on the senders' stamps (None: off; see
            [`InputServer`][dualarm_qp.teleop.input_server.InputServer]).
        q0: the start configuration (default: the preset's neutral one).
        recorder: a recorder object (see [the module docstring][dualarm_qp.teleop.loop]), or
        record_dir: a folder for
            [`dualarm_qp.sessions.recorder.SessionRecorder`][dualarm_qp.sessions.recorder.SessionRecorder].
        status: called with each status line (default: print it).
    """

    def __init__(
        self,
        system: str = "dual_ur5_omni",
        base: str | None = None,
        rate: float = 1000.0,
        plant: str = "kinematic",
        plant_options: dict[str, Any] | None = None,
        options: TeleopOptions | None = None,
        input_host: str = "127.0.0.1",
        input_port: int = DEFAULT_INPUT_PORT,
        token: str | None = None,
        stale: float = 0.2,
        max_age: float | None = DEFAULT_MAX_AGE,
        q0: np.ndarray | None = None,
        recorder=None,
        record_dir=None,
        status: Callable[[str], None] | None = None,
    ):
        import dualarm_qp as dq
        from dualarm_qp.plants.registry import make_plant

        if not isinstance(rate, (int, float)) or not 1.0 <= rate <= 10000.0:
            raise DualArmError(f"argument 'rate' must be a number of Hz in [1, 10000], got {rate}")
        if recorder is not None and record_dir is not None:
            raise DualArmError("arguments 'recorder' and 'record_dir': give one, not both")
        self.preset = str(system)
        self.base = base
        self.rate = float(rate)
        self.dt = 1.0 / self.rate
        self.options = options if options is not None else TeleopOptions()
        self.plant_name = plant
        self.plant_options = dict(plant_options or {})
        self.status_out = status if status is not None else (lambda s: print(s, flush=True))
        self.system = dq.load_system(system, base=base)
        self.targets = available_targets(self.system)
        # The raw controller: read for goals and status; every call goes through self.ctrl.
        self.controller = build_controller(self.system, self.dt, self.options)
        self.plant = None
        self.server = None
        self.recorder = None
        try:
            self.plant = make_plant(plant, self.system, self.dt, **self.plant_options)
            self.plant.reset(self.system.neutral() if q0 is None else self.system.check_q(q0))
            self.q, self.v_measured, _ = self.plant.read()
            self.q0 = self.q.copy()
            self.v = np.zeros(self.system.nv)
            self.server = InputServer(
                input_host,
                input_port,
                token=token,
                stale=stale,
                targets=self.targets,
                max_age=max_age,
                grippers=gripper_targets(self.system),
            )
            if record_dir is not None:
                recorder = _session_recorder(record_dir, self._meta())
            self.recorder = recorder
            self.ctrl = recorder.tape(self.controller) if recorder is not None else self.controller
        except BaseException:
            self._close_parts()
            raise
        self.arbiter = InputArbiter(
            self.ctrl,
            controller_goals(self.controller, self.system, lambda: self.q),
            self.dt,
            stale=stale,
            speed_limits=self._speed_limits(),
            targets=self.targets,
        )
        self.latency = LatencyStats()
        self.periods = LatencyStats(stages=("period",))
        self.stopping = False
        self.ticks = 0
        self.late_ticks = 0
        self.schedule_restarts = 0
        self.step_errors = 0
        self.last_error = ""
        self.window = TickWindow(STATUS_PERIOD)  # the status line's rate and safe stops
        self.record_error: str | None = None  # why the recorder's close() failed
        self._t0: float | None = None
        self._last_start: float | None = None
        self._next_status = 0.0
        self._closed = False

    # -- set-up -------------------------------------------------------------------------------
    def _meta(self) -> dict[str, Any]:
        return session_meta(
            preset=self.preset, base=self.base, dt=self.dt, controller=self.options.to_dict(),
            plant=self.plant_name, plant_options=self.plant_options, q0=self.q0,
            source="teleop",
        )  # fmt: skip

    def _speed_limits(self) -> dict[str, tuple[float, float]]:
        o = self.options
        return speed_limits(self.system, self.targets, o.max_lin_speed, o.max_ang_speed)

    @property
    def endpoint(self) -> str:
        """Where the input stream listens (the bound port, for ``input_port=0``)."""
        return self.server.endpoint

    def set_options(self, options: TeleopOptions) -> None:
        """New gains, speed caps or velocity scale while running (a ``"options"`` event for
        the recorder); options that need a new controller (hierarchy, form, solver,
        acceleration limit, collision) are refused."""
        if options.structural() != self.options.structural():
            raise DualArmError(
                "argument 'options': hierarchy, form, solver, acceleration_limit and collision "
                "need a new controller; restart the loop with them"
            )
        apply_options(self.controller, options)
        self.options = options
        self.arbiter.speed_limits.update(self._speed_limits())
        if self.recorder is not None:
            self.recorder.event("options", **options.to_dict())

    # -- running ------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask [`run`][dualarm_qp.teleop.loop.TeleopLoop.run] to end after the current tick (from a
        signal or another thread)."""
        self.stopping = True

    def run(self, duration: float | None = None) -> dict[str, Any]:
        """Tick in real time until ``duration`` s, [`stop`][dualarm_qp.teleop.loop.TeleopLoop.stop],
        SIGINT or SIGTERM; then stop the plant and close (see
        [the module docstring][dualarm_qp.teleop.loop]). Returns
        [`summary`][dualarm_qp.teleop.loop.TeleopLoop.summary]."""
        if duration is not None and not (
            isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0
        ):
            raise DualArmError(f"argument 'duration' must be a positive number of s: {duration}")
        restore = self._install_signals()
        gc.collect()
        gc.freeze()  # start-up's objects out of the collector's way: shorter pauses
        try:
            start = deadline = time.monotonic()
            self._start(start)
            # The duration is checked before the wait, so every message drained gets its tick.
            while not self.stopping and (duration is None or deadline - start < duration):
                msgs = self.server.wait(deadline)
                now = time.monotonic()
                if now > deadline + self.dt:
                    self.late_ticks += 1
                    if now > deadline + 10 * self.dt:
                        deadline = now  # far behind: start the schedule over
                        self.schedule_restarts += 1
                self._tick(now, msgs)
                deadline += self.dt
            summary = self.summary()
        except BaseException:
            self._close(quiet=True)  # the error that ended the loop is the one to see
            raise
        finally:
            gc.unfreeze()
            for sig, handler in restore:
                signal.signal(sig, handler)
        self.close()
        if "recording" in summary:  # as closed: the last chunk written, or why not
            summary["recording"] = self._recording_summary()
        return summary

    def step(self, messages: list[InputMessage] | None = None, now: float | None = None) -> None:
        """One tick now, without waiting, with ``messages`` (default: what has arrived, from a
        non-blocking poll of the server): for tests and offline drivers. The caller closes."""
        now = time.monotonic() if now is None else now
        if self._t0 is None:
            self._start(now)
        self._tick(now, self.server.poll() if messages is None else messages)

    def _start(self, now: float) -> None:
        self._t0 = now
        self._next_status = now + STATUS_PERIOD

    def _install_signals(self) -> list:
        if threading.current_thread() is not threading.main_thread():
            return []
        restore = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            restore.append((sig, signal.getsignal(sig)))
            signal.signal(sig, lambda signum, frame: self.stop())
        return restore

    def _tick(self, now: float, msgs: list[InputMessage]) -> None:
        t0 = self._t0
        if self._last_start is not None:
            self.periods.add("period", now - self._last_start)
        self._last_start = now
        rec, lat, arb, ctrl = self.recorder, self.latency, self.arbiter, self.ctrl
        for m in msgs:
            lat.add("transport", m.received_wall - m.stamp)
            if rec is not None:
                rec.input(m.raw, m.received - t0)
            arb.offer(m)
        q, vm, _ = self.plant.read()
        self.q, self.v_measured = q, vm
        used: list[InputMessage] = []
        fault = self.plant.fault
        if fault is not None:
            v = ctrl.stop(q, f"plant fault: {fault}")
            outcome = "plant_fault"
        else:
            used = arb.update(now)
            try:
                v = ctrl.step(q)  # a solver failure is a safe stop inside, never a raise
                outcome = self.controller.last.status
            except DualArmError as exc:  # e.g. a measured q with NaN from the plant
                self.step_errors += 1
                self.last_error = str(exc)
                outcome = "step_refused"
                try:
                    v = ctrl.stop(q, f"step refused: {exc}")
                except DualArmError:
                    v = np.zeros(self.system.nv)
        self.window.add(now, outcome)
        self.plant.send(v)
        # The command, not the rate-limited value: a plant moves its fingers at their own speed.
        self.plant.send_gripper(self.controller.last.gripper_command)
        sent = time.monotonic()
        self.v = v
        for m in used:
            lat.add("wait", now - m.received)
            lat.add("tick", sent - now)
            lat.add("total", (m.received_wall - m.stamp) + (sent - m.received))
        if rec is not None:
            rec.tick(now - t0, q, v, vm)
        self.plant.advance(self.dt)
        self.ticks += 1
        if now >= self._next_status:
            self._next_status += STATUS_PERIOD
            if self._next_status <= now:
                self._next_status = now + STATUS_PERIOD
            self.status_out(self.status_line(now))
            if rec is not None:
                rec.event("latency", **self.latency.summary(), dropped=self.server.drop_counts())

    # -- reports ------------------------------------------------------------------------------
    def status_line(self, now: float | None = None) -> str:
        """One short line (see [the module docstring][dualarm_qp.teleop.loop]): time, ticks counted
        in the last second, late ticks, the targets someone has, inputs, p99 latency, and ``ok``
        only when no tick of the last second was a safe stop."""
        now = time.monotonic() if now is None else now
        t = now - self._t0 if self._t0 is not None else 0.0
        w = self.window
        parts = [f"teleop {t:.1f} s {w.rate(now):.0f}/s late {self.late_ticks}"]
        parts += [s.short() for s in self.arbiter.status(now).values() if s.state != "idle"]
        drops = {k: n for k, n in self.server.dropped.items() if n}
        inputs = f"in {self.server.accepted} drop {sum(drops.values())}"
        if drops:
            worst = max(drops, key=drops.get)
            inputs += f" ({worst} {drops[worst]}" + (", ..." if len(drops) > 1 else "") + ")"
        parts.append(inputs)
        p = self.latency.percentiles("total")
        parts.append(f"p99 {p[1] * 1e3:.1f} ms" if p else "p99 -")
        rec = self._recording_summary()
        if rec is not None and (rec["state"] == "stopped" or any(rec["cut"].values())):
            line = f"rec {rec['state'].upper()}" if rec["state"] == "stopped" else "rec"
            cut = {k: n for k, n in rec["cut"].items() if n and k != "bytes"}
            if cut:
                line += " cut " + ",".join(f"{k}={n}" for k, n in cut.items())
            parts.append(line)
        verdict = w.verdict(now)
        if self.plant.fault and not verdict.startswith("STOP"):
            verdict = "STOP plant_fault"  # the fault is present even if no tick ran since
        parts.append(verdict)
        # Device ids come off the network: a terminal escape in one is shown, never obeyed.
        return printable(" | ".join(parts))

    def _recording_summary(self) -> dict[str, Any] | None:
        rec = self.recorder
        if rec is None or not hasattr(rec, "summary"):
            return None
        out = rec.summary()
        if self.record_error is not None and not out.get("error"):
            out["error"] = self.record_error
        return out

    def summary(self) -> dict[str, Any]:
        """Counters, latency, periods and each target's status, as plain data (JSON-ready)."""
        now = time.monotonic()
        per = self.periods.summary()["period"]
        q = self.q
        s = self.system
        a, a0 = s.reference_pose(q).translation, s.reference_pose(self.q0).translation
        b, b0 = s.tool_pose(q).translation, s.tool_pose(self.q0).translation
        moved = {
            "A_end_effector_m": float(np.linalg.norm(a - a0)),
            "B_tool_m": float(np.linalg.norm(b - b0)),
        }
        return {
            "ticks": self.ticks,
            "seconds": (now - self._t0) if self._t0 is not None else 0.0,
            "rate_hz": self.rate,  # the target; what ran: ticks / seconds, and the last second's
            "ticks_last_second": round(self.window.rate(now) * self.window.window),
            "period": per,
            "late_ticks": self.late_ticks,
            "schedule_restarts": self.schedule_restarts,
            "inputs": {
                "accepted": self.server.accepted,
                "dropped": self.server.drop_counts(),
                "ignored_grippers": self.server.ignored_grippers,
                **self.arbiter.counters(),
            },
            "latency": self.latency.summary(),
            "targets": {
                k: {"owner": v.owner, "state": v.state, "reason": v.reason}
                for k, v in self.arbiter.status(now).items()
            },
            "controller": {
                "status": self.controller.last.status,
                "failures": self.controller.last.failures,
                "step_errors": self.step_errors,
                # Counted by the tick window, which keeps the DEGRADED kinds (deadline_hold,
                # collision_breach) apart from the stops.
                "safe_stops": dict(self.window.totals),
                "deadline_holds": self.controller.last.deadline_holds,
                "collision_breaches": self.controller.last.breaches,
            },
            "plant_fault": self.plant.fault,
            "moved": moved,
            **({"recording": rec} if (rec := self._recording_summary()) is not None else {}),
        }

    # -- closing ------------------------------------------------------------------------------
    def close(self) -> None:
        """Zero velocity to the plant, then close the plant, the input server and the
        recorder (each even if another fails)."""
        self._close(quiet=False)

    def _close(self, quiet: bool) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_parts(quiet)

    def _close_parts(self, quiet: bool = True) -> None:
        errors = []
        if self.plant is not None:
            try:
                self.plant.send(np.zeros(self.system.nv))
            except Exception as exc:  # a plant already gone: closing it still matters
                errors.append(exc)
        for part in (self.plant, self.server, self.recorder):
            if part is None:
                continue
            try:
                part.close()
            except Exception as exc:
                if part is self.recorder:
                    # Said when it happened and in the summary; closing the rest and printing
                    # the summary matter more than raising it again.
                    self.record_error = str(exc)
                else:
                    errors.append(exc)
        if errors and not quiet:
            raise errors[0]

    def __enter__(self) -> TeleopLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _session_recorder(record_dir, meta: dict):
    try:
        from dualarm_qp.sessions.recorder import SessionRecorder
    except ImportError as exc:
        raise DualArmError(
            "argument 'record_dir': session recording needs dualarm_qp.sessions.recorder, "
            f"which this installation lacks ({exc})"
        ) from None
    return SessionRecorder(record_dir, meta=meta)
