"""The control process: the control loop (`dualarm_qp.web.control_loop`) on its own
interpreter, fed through shared memory.

A control thread beside viser shares viser's GIL and showed p99 tick periods of ~5 ms; a
separate process (``multiprocessing``, spawn) does not. `run` is the process's entry
point: it attaches the two shared blocks, raises its priority
(`raise_priority`) and runs the loop until it is told to quit or
the viewer is gone.

`ControlProcess` is the viewer's side: it owns the shared memory, spawns the process,
writes commands under a lock and reads the state.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from dataclasses import fields, replace

import numpy as np

from dualarm_qp.web.control_loop import ControlLoop
from dualarm_qp.web.realtime import PRIORITIES, raise_priority
from dualarm_qp.web.settings import Settings, write_settings
from dualarm_qp.web.shared_state import (
    COMMAND_LAYOUT,
    DRAG_KEYS,
    RING,
    STATE_LAYOUT,
    Mirror,
    SharedBlock,
    set_text,
)

log = logging.getLogger("dualarm_qp.web.control")


def run(
    preset: str,
    rate: float,
    state_name: str,
    cmd_name: str,
    scenarios: list[str],
    priority: str = "realtime",
    plant: str = "kinematic",
    plant_options: dict | None = None,
    io: dict | None = None,
) -> None:
    """The control process's entry point (spawned by `ControlProcess`)."""
    logging.basicConfig(
        level=logging.INFO, format="dualarm-qp web [control] %(levelname)s: %(message)s"
    )
    # Ctrl-C in a terminal reaches the whole process group: the viewer stops this process
    # through the quit command (then terminate), so the loop ignores SIGINT itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    state = SharedBlock.attach(STATE_LAYOUT, state_name)
    cmd = SharedBlock.attach(COMMAND_LAYOUT, cmd_name)
    try:
        _mark(state, pid=os.getpid(), rate_target=rate, sched=raise_priority(priority))
        loop = ControlLoop(preset, rate, state, cmd, scenarios, plant, plant_options, io)
        loop.run()
    except Exception as exc:
        log.error("control process failed: %s\n%s", exc, traceback.format_exc())
        _mark(state, ready=0, error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        state.close()
        cmd.close()


def _mark(block: SharedBlock, **values) -> None:
    """Write a few fields under the seqlock (strings go through set_text)."""
    with block.write() as f:
        for name, value in values.items():
            if isinstance(value, str):
                set_text(getattr(f, name), value)
            else:
                getattr(f, name)[()] = value


class ControlProcess:
    """The viewer's handle on the control process: shared memory, spawn, commands, state."""

    def __init__(
        self,
        preset: str,
        rate: float = 1000.0,
        settings: Settings | None = None,
        scenarios: list[str] | None = None,
        priority: str = "realtime",
        plant: str = "kinematic",
        plant_options: dict | None = None,
        io: dict | None = None,
    ):
        from dualarm_qp.plants.registry import PLANTS

        self.io = dict(io or {})  # the input stream and recording options (ControlLoop)

        if plant not in PLANTS:
            from dualarm_qp.errors import DualArmError

            raise DualArmError(f"argument '--plant' must be one of {PLANTS}, got {plant!r}")
        self.plant = plant
        self.plant_options = dict(plant_options or {})
        if not (math.isfinite(rate) and 1.0 <= rate <= 10000.0):
            from dualarm_qp.errors import DualArmError

            raise DualArmError(f"argument '--rate' must be in [1, 10000] Hz, got {rate}")
        self.preset = str(preset)
        self.rate = float(rate)
        if priority not in PRIORITIES:
            from dualarm_qp.errors import DualArmError

            raise DualArmError(
                f"argument '--priority' must be one of {PRIORITIES}, got {priority!r}"
            )
        self.priority = priority
        self.scenarios = [str(p) for p in (scenarios or [])]
        self.state = SharedBlock.create(STATE_LAYOUT)
        self.cmd = SharedBlock.create(COMMAND_LAYOUT)
        self.settings = settings or Settings()
        self._lock = threading.Lock()
        self.mirror = Mirror(STATE_LAYOUT)
        self.process: mp.Process | None = None
        with self.commands() as f:
            write_settings(f, self.settings)
            f.ref_enabled[()] = 1
            f.scenario_index[()] = -1
            f.settings_version[()] = 1

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        ctx = mp.get_context("spawn")
        with self.commands() as f:
            f.quit[()] = 0
        with self.state.write() as s:
            s.ready[()] = 0
            s.tick[()] = 0
            s.pid[()] = 0
            s.heartbeat[()] = time.monotonic()
            set_text(s.error, "")
        self.process = ctx.Process(
            target=run,
            args=(
                self.preset,
                self.rate,
                self.state.name,
                self.cmd.name,
                self.scenarios,
                self.priority,
                self.plant,
                self.plant_options,
                self.io,
            ),
            name="dualarm-qp-control",
            daemon=True,
        )
        self.process.start()

    def wait_ready(self, timeout: float = 60.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.state.f.ready[()] and self.state.f.tick[()] > 0:
                return True
            if self.process is not None and not self.process.is_alive():
                return False
            time.sleep(0.02)
        return False

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    @property
    def exitcode(self) -> int | None:
        return None if self.process is None else self.process.exitcode

    def heartbeat_age(self) -> float:
        return time.monotonic() - float(self.state.f.heartbeat[()])

    def stop(self, timeout: float = 3.0) -> None:
        """Ask the loop to quit; terminate (then kill) it if it does not within ``timeout``."""
        p = self.process
        if p is None:
            return
        if p.is_alive():
            with self.commands() as f:
                f.quit[()] = 1
            p.join(timeout)
        if p.is_alive():
            p.terminate()
            p.join(1.0)
        if p.is_alive():
            p.kill()
            p.join(1.0)
        self.process = None

    def restart(self) -> None:
        self.stop()
        with self.commands() as f:
            f.reset[()] = 0
            f.hold[()] = 0
        self.start()

    def close(self) -> None:
        self.stop()
        self.state.close()
        self.cmd.close()

    # -- commands ------------------------------------------------------------------------------
    @contextlib.contextmanager
    def commands(self):
        """Write commands: ``with proc.commands() as f: f.hold[()] = 1``."""
        with self._lock, self.cmd.write() as f:
            yield f

    def set_relative_goal(self, pose7) -> None:
        with self.commands() as f:
            f.rel_goal[:] = pose7
            f.rel_version[()] += 1

    def set_reference_goal(self, pose7) -> None:
        with self.commands() as f:
            f.ref_goal[:] = pose7
            f.ref_version[()] += 1

    def set_drag(self, which: str, active: bool, alive: float | None = None) -> None:
        """A drag of gizmo ``which`` (one of DRAG_KEYS) began or ended; ``alive`` is the
        time.monotonic() of the dragging browser's last sign of life (default: now)."""
        i = DRAG_KEYS.index(which)
        with self.commands() as f:
            f.drag[i] = int(active)
            f.drag_alive[i] = time.monotonic() if alive is None else alive

    def set_alive(self, which: str, alive: float) -> None:
        """The browser dragging ``which`` was last heard from at ``alive`` (time.monotonic())."""
        i = DRAG_KEYS.index(which)
        with self.commands() as f:
            f.drag_alive[i] = alive

    def drag_lost(self, which: str) -> None:
        """The browser dragging ``which`` disconnected mid-drag: the drag is over, its input
        lost (the control process holds the target and says so)."""
        i = DRAG_KEYS.index(which)
        with self.commands() as f:
            f.drag[i] = 0
            f.drag_lost[i] += 1

    def set_base(self, i: int, goal=None, commanded: bool | None = None) -> None:
        with self.commands() as f:
            if goal is not None:
                f.base_goal[i] = goal
            if commanded is not None:
                f.base_cmd[i] = int(commanded)
            f.base_version[()] += 1

    def set_reference_enabled(self, on: bool) -> None:
        with self.commands() as f:
            f.ref_enabled[()] = int(on)

    def toggle_recording(self) -> None:
        """Start a recorded session, or stop the one under way (the control process says
        which in its notice and in ``state.recording``)."""
        with self.commands() as f:
            f.record[()] += 1

    def hold(self, on: bool) -> None:
        with self.commands() as f:
            f.hold[()] = int(on)

    def reset(self) -> None:
        with self.commands() as f:
            f.reset[()] += 1
            f.hold[()] = 0
            f.base_cmd[:] = 0
            f.scenario_play[()] = 0
            f.scenario_index[()] = -1

    def set_spin(self, rev_s: float) -> None:
        with self.commands() as f:
            f.spin[()] = rev_s

    def set_gripper(self, arm: int, value: float) -> None:
        """Command arm ``arm``'s (0: A, 1: B) gripper, 0 open .. 1 closed; the control loop
        checks the value again and applies it with ``ctrl.set_gripper``."""
        with self.commands() as f:
            f.gripper[arm] = value
            f.gripper_version[arm] += 1

    def update_settings(self, **changes) -> Settings:
        """Apply validated settings (names of `Settings`)."""
        known = {fl.name for fl in fields(Settings)}
        bad = set(changes) - known
        if bad:
            raise KeyError(f"unknown settings {sorted(bad)}")
        self.settings = replace(self.settings, **changes)
        with self.commands() as f:
            write_settings(f, self.settings)
            f.settings_version[()] += 1
        return self.settings

    def scenario(self, index: int, play: bool, restart: bool = False) -> None:
        with self.commands() as f:
            f.scenario_index[()] = index
            f.scenario_play[()] = int(play)
            if restart:
                f.scenario_restart[()] += 1

    # -- state ---------------------------------------------------------------------------------
    def read(self) -> Mirror:
        """A consistent copy of the state (the last good one if every try raced a write)."""
        self.state.read_into(self.mirror, retries=50, pause=5e-5)
        return self.mirror

    def periods(self, last: int = RING) -> np.ndarray:
        """The last ``last`` tick periods (s), oldest first, from a consistent copy."""
        m = self.read()
        n = int(m.f.ring_index[()])
        k = min(n, last, RING)
        idx = (np.arange(n - k, n)) % RING
        out = m.f.period_ring[idx].copy()
        return out[out > 0]


__all__ = ["ControlProcess", "run"]
