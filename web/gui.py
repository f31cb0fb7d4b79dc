"""The GUI panel and the gizmo callbacks: what a browser can send, validated, to the controller.

Every control is shared by all clients (``server.gui``), so every browser sees and drives the
same robot. Callbacks are ``async``: viser runs them in order on its event loop, so the phases
of a drag (start, updates, end) and fast slider moves reach the control process in the order
they were made. Every control and gizmo is registered with the `PanelGuard`,
which checks each raw value a browser sends before viser applies it (type, finiteness, range,
options, pose shape, unit quaternion, workspace) and drops, counts and reverts the bad ones;
so the callbacks here only ever see good values (and the control process checks again).
Text from outside (device ids, file and joint names, error messages) is escaped before it
goes into the panel's Markdown (`escape`).
"""

from __future__ import annotations

import inspect
import logging
import math

import numpy as np
import viser

from dualarm_qp import Controller
from dualarm_qp.control.tick_status import DEGRADED
from dualarm_qp.web.control_process import ControlProcess
from dualarm_qp.web.guard import PanelGuard, workspace_bounds
from dualarm_qp.web.liveness import Liveness
from dualarm_qp.web.markdown import escape
from dualarm_qp.web.scene import Scene, wxyz_yaw, yaw_wxyz
from dualarm_qp.web.settings import RANGES, SPIN_RANGE, Settings
from dualarm_qp.web.shared_state import (
    BASE_CHOICES,
    BASE_KINDS,
    DRAG_KEYS,
    DRAG_LABELS,
    FORM_LABELS,
    FORMS,
    HIERARCHIES,
    RING,
    SOLVERS,
    STATUS_CODES,
    Mirror,
    valid_pose7,
)

log = logging.getLogger("dualarm_qp.web")

PLOT_POINTS = 200  # samples per plot (20 s at 10 Hz)
STATUS_PERIOD = 0.2  # s between status-text refreshes
PLOT_PERIOD = 0.1  # s between plot refreshes
NOTICE_SECONDS = 10.0  # how long an event stays in the status text
DEAD_AFTER = 3.0  # s without a heartbeat before the viewer calls the controller unresponsive


def _solver_choices() -> tuple[str, ...]:
    try:
        from dualarm_qp.control.solvers import available_solvers

        have = set(available_solvers())
        return tuple(s for s in SOLVERS if s in have) or SOLVERS
    except Exception:
        return SOLVERS


class Panel:
    """Builds the panel, wires every control and gizmo to the `ControlProcess`, and
    refreshes the status text and plots from the published state."""

    def __init__(
        self,
        server: viser.ViserServer,
        proc: ControlProcess,
        scene: Scene,
        entries,
        collision=None,
        guard: PanelGuard | None = None,
    ):
        """``guard``: the gate the controls are registered with (default: a new one without
        a token, installed on ``server``)."""
        self.collision = collision  # a CollisionView, or None
        self._has_collision = "collision" in inspect.signature(Controller).parameters
        self.server = server
        self.proc = proc
        self.scene = scene
        self.entries = entries
        self.bad_inputs = 0
        self.guard = guard if guard is not None else PanelGuard(server)
        self.guard.on_drop = lambda label, reason: self.count_bad()
        self.bounds = workspace_bounds(scene.system)
        self.dragging = dict.fromkeys(DRAG_KEYS, False)
        # Who drags each gizmo (a viser client id), and the liveness stamp last sent for it.
        self.drag_owner: dict[str, int | None] = dict.fromkeys(DRAG_KEYS)
        self._alive_sent = dict.fromkeys(DRAG_KEYS, 0.0)
        self.liveness = Liveness(server)
        self._seen_rel = -1
        self._seen_ref = -1
        self._last_status = 0.0
        self._last_plot = 0.0
        self._last_notice_id = 0
        self._notice = ("", 0.0)
        self._ring_seen = 0
        self._dead_reported = False
        self._timing = (0.0, 0.0)
        self._last_sim_time = 0.0
        self.hist_t = np.zeros(0)
        self.hist = {k: np.zeros(0) for k in ("rel_mm", "solve_ms", "solve_max_ms", "vel_pct")}
        gui = server.gui
        # No share button: viser's share link tunnels the viewer through a public server, and
        # anyone with the link could move the robot (the app refuses such requests too).
        gui.configure_theme(control_width="medium", dark_mode=False, show_share_button=False)
        # Docked, the panel sits beside the canvas instead of over the scene, and each browser
        # reports the size of the part it can see (the camera framing uses it). Phone-sized
        # screens get viser's bottom sheet instead, whatever this says (see .camera).
        gui.main_panel.dock_right()
        self.status = gui.add_markdown("**dualarm-qp** — starting the controller…")
        self._build_teleop(gui)
        self._build_scenarios(gui)
        self._build_controller(gui, proc.settings)
        self._build_plots(gui)
        self._wire_gizmos(scene)

    # -- validation: the guard checks, these wire what passed ---------------------------------
    def count_bad(self) -> None:
        """Count a value the guard dropped (also in the command block, for the loop's log)."""
        self.bad_inputs += 1
        with self.proc.commands() as f:
            f.bad_input[()] += 1

    def reject(self, what: str, value) -> None:
        """Log and count a request that passed the guard but cannot be served now."""
        log.warning("ignored bad GUI value %r for %s", value, what)
        self.count_bad()

    def _number(self, handle, what: str, lo: float, hi: float, apply) -> None:
        """Wire a numeric input; the guard lets through only finite numbers in [lo, hi]."""
        self.guard.number(handle, what, lo, hi)

        @handle.on_update
        async def _(event) -> None:
            apply(float(handle.value))

    def _choice(self, handle, what: str, options, apply) -> None:
        """Wire a dropdown; the guard lets through only its options."""
        self.guard.choice(handle, what, options)

        @handle.on_update
        async def _(event) -> None:
            apply(handle.value)

    def _checkbox(self, handle, what: str, apply) -> None:
        """Wire a checkbox; the guard lets through only real bools."""
        self.guard.boolean(handle, what)

        @handle.on_update
        async def _(event) -> None:
            apply(handle.value is True)

    def _button(self, handle, what: str):
        """Register a button with the guard (a click is ``true``); returns its on_click."""
        self.guard.button(handle, what)
        return handle.on_click

    # -- the panel -------------------------------------------------------------------------
    def _build_teleop(self, gui) -> None:
        proc = self.proc
        with gui.add_folder("Teleoperation"):
            self.hold_button = gui.add_button(
                "Hold (E-stop)", color="red", hint="Zero velocity at once, until released"
            )
            self.release_button = gui.add_button("Release hold", color="green")
            self.reset_button = gui.add_button(
                "Reset", hint="Back to the start pose; targets dropped"
            )
            self.record_button = gui.add_button(
                "Record / stop",
                hint="Record a session (inputs, targets, q and v per tick) to replay or export",
            )
            self.reference_box = gui.add_checkbox(
                "A's world target (secondary)",
                True,
                hint="A's end-effector pose in the world, the paper's secondary task",
            )
            self.base_boxes = [
                gui.add_checkbox("Command base A", False, hint="Follow base A's gizmo"),
                gui.add_checkbox("Command base B", False, hint="Follow base B's gizmo"),
            ]
            self.spin = gui.add_slider(
                "Spin A's joint six (rev/s)",
                min=-3.0,
                max=3.0,
                step=0.05,
                initial_value=0.0,
                hint="Impose a speed on A's joint six; try it with the 'no Psi' form",
            )
            self._build_grippers(gui)
            self.collision_box = gui.add_checkbox(
                "Show collision geometry",
                False,
                disabled=self.collision is None,
                hint="The shapes the QP's collision rows use; pairs within reach in red",
            )
            self.restart_button = gui.add_button(
                "Restart controller", hint="Start a new control process", visible=False
            )

        @self._button(self.hold_button, self.hold_button.label)
        async def _(event) -> None:
            proc.hold(True)

        @self._button(self.release_button, self.release_button.label)
        async def _(event) -> None:
            proc.hold(False)

        @self._button(self.record_button, self.record_button.label)
        async def _(event) -> None:
            proc.toggle_recording()

        @self._button(self.reset_button, self.reset_button.label)
        async def _(event) -> None:
            proc.reset()
            for box in self.base_boxes:
                box.value = False
            self._reset_grippers()

        @self._button(self.restart_button, self.restart_button.label)
        async def _(event) -> None:
            log.info("restarting the control process")
            self._dead_reported = False
            self.proc.restart()

        self._checkbox(self.reference_box, self.reference_box.label, self._set_reference)
        if self.collision is not None:
            self._checkbox(self.collision_box, self.collision_box.label, self.collision.set_visible)
        for i, box in enumerate(self.base_boxes):
            self._checkbox(box, box.label, lambda on, i=i: proc.set_base(i, commanded=on))
        lo, hi = max(SPIN_RANGE[0], self.spin.min), min(SPIN_RANGE[1], self.spin.max)
        self._number(self.spin, self.spin.label, lo, hi, proc.set_spin)

    def _build_grippers(self, gui) -> None:
        """A slider per arm that has a gripper (none for an arm without one): its command,
        0 open .. 1 closed, through the guard; and a line with each gripper's value."""
        from dualarm_qp.gripper import grippers

        self.grippers = grippers(self.scene.system)
        self.gripper_sliders: list = [None, None]
        for i, g in enumerate(self.grippers):
            if g is None:
                continue
            slider = gui.add_slider(
                f"Gripper {'AB'[i]} (0 open, 1 closed)",
                min=0.0,
                max=1.0,
                step=0.01,
                initial_value=float(g.start),
                hint=f"Close or open arm {'AB'[i]}'s fingers; they move at {g.speed:g} /s",
            )
            self._number(slider, slider.label, 0.0, 1.0, lambda x, i=i: self.proc.set_gripper(i, x))
            self.gripper_sliders[i] = slider
        self.gripper_text = gui.add_markdown("") if any(self.grippers) else None

    def _reset_grippers(self) -> None:
        """After a reset the grippers are back at their start: so are the sliders. (Setting a
        slider sends that start command, which the loop applies as it is: the same value.)"""
        for g, slider in zip(self.grippers, self.gripper_sliders, strict=True):
            if slider is not None:
                slider.value = float(g.start)

    def gripper_line(self, m: Mirror) -> str:
        """The panel's gripper line: each gripper's command and its value (the plant's
        measurement where it has one), 0 open .. 1 closed, and the first finger joint's value."""
        parts = []
        for i, g in enumerate(self.grippers):
            if g is None:
                continue
            cmd, val = float(m.f.gripper_command[i]), float(m.f.gripper_value[i])
            if not (math.isfinite(cmd) and math.isfinite(val)):
                parts.append(f"{'AB'[i]}: –")
                continue
            joint = g.joints[0]
            x = g.joint_values(val)[joint]
            slides = self.scene.robots[i].finger_is_prismatic(joint)
            unit = f"{x * 1000:.1f} mm" if slides else f"{x:.3f} rad"
            parts.append(f"{'AB'[i]}: {val:.2f} (command {cmd:.2f}; {escape(joint)} {unit})")
        return "**Grippers** " + " · ".join(parts)

    def _set_reference(self, on: bool) -> None:
        self.proc.set_reference_enabled(on)
        self.scene.reference_gizmo.visible = on

    def _build_scenarios(self, gui) -> None:
        with gui.add_folder("Scenarios"):
            labels = tuple(e.label for e in self.entries) or ("(none for these robots)",)
            self.scenario_menu = gui.add_dropdown("Scenario", labels, initial_value=labels[0])
            self.play_button = gui.add_button("Play", disabled=not self.entries, icon=None)
            self.pause_button = gui.add_button("Pause", disabled=not self.entries)
            self.stop_button = gui.add_button("Stop", disabled=not self.entries)
            self.scenario_text = gui.add_markdown("")
        self._scenario_labels = labels

        @self._button(self.play_button, "Scenario play")
        async def _(event) -> None:
            label = self.scenario_menu.value
            if label not in self._scenario_labels or not self.entries:
                self.reject("scenario", label)
                return
            self.proc.scenario(self._scenario_labels.index(label), play=True)

        @self._button(self.pause_button, "Scenario pause")
        async def _(event) -> None:
            m = self.proc.mirror
            self.proc.scenario(int(m.f.scenario_index[()]), play=False)

        @self._button(self.stop_button, "Scenario stop")
        async def _(event) -> None:
            self.proc.scenario(-1, play=False)

        self._choice(self.scenario_menu, "Scenario", labels, lambda x: None)

    def _build_controller(self, gui, s: Settings) -> None:
        proc = self.proc
        solvers = _solver_choices()
        with gui.add_folder("Controller", expand_by_default=False):
            hier = gui.add_dropdown("Hierarchy", HIERARCHIES, initial_value=s.hierarchy)
            form = gui.add_dropdown(
                "Jacobian", FORM_LABELS, initial_value=FORM_LABELS[FORMS.index(s.form)]
            )
            solver = gui.add_dropdown("Solver", solvers, initial_value=s.solver)
            base = gui.add_dropdown("Base type", BASE_CHOICES, initial_value=s.base)
            accel = gui.add_checkbox("Acceleration limit", s.acceleration_limit)
            coll = gui.add_checkbox(
                "Collision avoidance",
                s.collision,
                hint="Collision rows in the QP (arms, bases, self); off to compare",
            )
            sliders = {}
            specs = {
                "rel_gain": ("Relative gain (1/s)", 0.5),
                "ref_gain": ("Secondary gain (1/s)", 0.1),
                "max_lin_speed": ("Target speed cap (m/s)", 0.01),
                "max_ang_speed": ("Target turn cap (rad/s)", 0.05),
                "velocity_scale": ("Velocity limits (×)", 0.05),
                "stale_timeout": ("Lost input hold (s)", 0.05),
            }
            for name, (label, step) in specs.items():
                lo, hi, _ = RANGES[name]
                sliders[name] = gui.add_slider(
                    label, min=lo, max=hi, step=step, initial_value=getattr(s, name)
                )
        self.controls = {"hierarchy": hier, "form": form, "solver": solver, "base": base}
        self.controls.update(sliders)
        self._choice(hier, "Hierarchy", HIERARCHIES, lambda x: proc.update_settings(hierarchy=x))
        self._choice(
            form,
            "Jacobian",
            FORM_LABELS,
            lambda x: proc.update_settings(form=FORMS[FORM_LABELS.index(x)]),
        )
        self._choice(solver, "Solver", solvers, lambda x: proc.update_settings(solver=x))
        self._choice(base, "Base type", BASE_CHOICES, lambda x: proc.update_settings(base=x))
        self._checkbox(accel, accel.label, lambda on: proc.update_settings(acceleration_limit=on))
        self._checkbox(coll, coll.label, lambda on: proc.update_settings(collision=on))
        for name, handle in sliders.items():
            lo, hi, _ = RANGES[name]
            self._number(
                handle, handle.label, lo, hi, lambda x, name=name: proc.update_settings(**{name: x})
            )

    def _build_plots(self, gui) -> None:
        t = np.zeros(2)
        z = np.zeros(2)
        # x is seconds since start, not a date (uPlot's default time axis read "1/1/70"); the
        # y axis gets room for its numbers and its label, which were clipped at the top.
        axes = ({"label": "t (s)"}, {"size": 56, "labelSize": 24})
        common = {"aspect": 2.2, "legend": {"show": True}, "axes": axes}
        x_scale = {"x": {"time": False}}
        with gui.add_folder("Plots"):
            self.plot_err = gui.add_uplot(
                (t, z),
                ({"label": "t (s)"}, {"label": "relative error (mm)", "stroke": "#1f9bb0"}),
                title="Relative position error",
                scales=x_scale,
                **common,
            )
            self.plot_solve = gui.add_uplot(
                (t, z, z),
                (
                    {"label": "t (s)"},
                    {"label": "median (ms)", "stroke": "#555"},
                    {"label": "max (ms)", "stroke": "#e07020"},
                ),
                title="QP solve time per 100 ms",
                scales=x_scale,
                **common,
            )
            self.plot_vel = gui.add_uplot(
                (t, z, z),
                (
                    {"label": "t (s)"},
                    {"label": "max |v|/limit (%)", "stroke": "#c03070"},
                    {"label": "limit", "stroke": "#999", "dash": (4.0, 4.0)},
                ),
                title="Largest joint velocity vs its limit",
                scales={**x_scale, "y": {"auto": False, "range": (0.0, 110.0)}},
                **common,
            )

    # -- gizmos ----------------------------------------------------------------------------
    def _wire_gizmos(self, scene: Scene) -> None:
        proc = self.proc

        guard, bounds = self.guard, self.bounds
        guard.gizmo(scene.relative_gizmo, DRAG_LABELS[0], "relative", bounds)
        guard.gizmo(scene.reference_gizmo, DRAG_LABELS[1], "world", bounds)
        for i, gizmo in enumerate(scene.base_gizmos):
            guard.gizmo(gizmo, DRAG_LABELS[2 + i], "base", bounds)

        def pose_handler(gizmo, key: str, send) -> None:
            @gizmo.on_update
            async def _(event) -> None:
                self._drag_event(key, event)
                send(np.r_[gizmo.position, gizmo.wxyz])  # the guard checked it
                if event.phase == "end":
                    self._drag_ended(key, event)

        pose_handler(scene.relative_gizmo, "rel", proc.set_relative_goal)

        def send_reference(x) -> None:
            if not self.reference_box.value:
                self.reference_box.value = True  # grabbing the gizmo turns the task on
            proc.set_reference_goal(x)

        pose_handler(scene.reference_gizmo, "ref", send_reference)

        for i, gizmo in enumerate(scene.base_gizmos):

            def base_handler(gizmo=gizmo, i=i) -> None:
                key = f"base{i}"

                @gizmo.on_update
                async def _(event) -> None:
                    self._drag_event(key, event)
                    p, wxyz = gizmo.position, gizmo.wxyz  # the guard checked them
                    goal = (float(p[0]), float(p[1]), wxyz_yaw(wxyz))
                    if not self.base_boxes[i].value:
                        self.base_boxes[i].value = True  # grabbing it commands the base
                    proc.set_base(i, goal=goal, commanded=True)
                    if event.phase == "end":
                        self._drag_ended(key, event)

            base_handler()

    def _drag_event(self, key: str, event) -> None:
        """Every phase of a drag is a sign of life of the browser dragging; the start also
        tells the control process who drags what."""
        self.liveness.heard(event.client_id)
        if event.phase == "start":
            self.dragging[key] = True
            self.drag_owner[key] = event.client_id
            now = self.liveness.clock()
            self._alive_sent[key] = now
            self.proc.set_drag(key, True, alive=now)

    def _drag_ended(self, key: str, event) -> None:
        """End of a drag: released, or (viser says "end" for it) its browser disconnected."""
        self.dragging[key] = False
        owner = self.drag_owner[key]
        self.drag_owner[key] = None
        gone = owner is not None and owner not in self.server.get_clients()
        if gone:
            log.warning(
                "the browser dragging %s disconnected mid-drag: holding the target",
                DRAG_LABELS[DRAG_KEYS.index(key)],
            )
            self.liveness.forget(owner)
            self.proc.drag_lost(key)
        else:
            self.proc.set_drag(key, False)

    def refresh_liveness(self) -> None:
        """Ping each browser that holds a drag and pass its latest sign of life on to the
        control process (its watchdog holds a drag whose browser is lost)."""
        for key, owner in self.drag_owner.items():
            if owner is None:
                continue
            self.liveness.ping(owner)
            alive = self.liveness.last(owner)
            if alive is not None and alive > self._alive_sent[key]:
                self._alive_sent[key] = alive
                self.proc.set_alive(key, alive)

    def sync_gizmos(self, m: Mirror) -> None:
        """Put the gizmos where the controller's goals are, unless the user is dragging them:
        after a reset, a scenario tick, or when an unreachable target was pulled back."""
        f = m.f
        sc = self.scene
        v = int(f.rel_goal_version[()])
        if v != self._seen_rel and not self.dragging["rel"] and valid_pose7(f.rel_goal):
            sc.relative_gizmo.position = tuple(f.rel_goal[:3])
            sc.relative_gizmo.wxyz = tuple(f.rel_goal[3:])
            self._seen_rel = v
        v = int(f.ref_goal_version[()])
        if v != self._seen_ref and not self.dragging["ref"] and valid_pose7(f.ref_goal):
            sc.reference_gizmo.position = tuple(f.ref_goal[:3])
            sc.reference_gizmo.wxyz = tuple(f.ref_goal[3:])
            self._seen_ref = v
        for i, gizmo in enumerate(sc.base_gizmos):
            if self.dragging[f"base{i}"]:
                continue
            pose = f.base_goal[i] if f.base_cmd[i] else f.base_pose[i]
            gizmo.position = (float(pose[0]), float(pose[1]), 0.02)
            gizmo.wxyz = yaw_wxyz(float(pose[2]))
            mobile = BASE_KINDS[int(f.base_kind[i])] != "fixed"
            mobile = mobile and not (i == 1 and sc.system.one_robot)  # one base: A's
            if self.base_boxes[i].disabled == mobile:
                self.base_boxes[i].disabled = not mobile

    # -- live status -----------------------------------------------------------------------
    def update(self, m: Mirror, now: float) -> None:
        """Refresh status text (5 Hz) and plots (10 Hz) from the state ``m``."""
        f = m.f
        self.refresh_liveness()
        if f.notice_id[()] != self._last_notice_id:
            self._last_notice_id = int(f.notice_id[()])
            self._notice = (m.text("notice"), now)
        if now - self._last_plot >= PLOT_PERIOD and f.ready[()]:
            self._last_plot = now
            self._update_plots(m)
        if now - self._last_status >= STATUS_PERIOD:
            self._last_status = now
            self.status.content = self.status_text(m, now)
            if self.gripper_text is not None and f.ready[()]:
                self.gripper_text.content = self.gripper_line(m)
            self._update_scenario_text(m)

    def _ring_window(self, m: Mirror, ring: str, since: int) -> np.ndarray:
        n = int(m.f.ring_index[()])
        k = max(0, min(n - since, RING))
        idx = np.arange(n - k, n) % RING
        return getattr(m.f, ring)[idx]

    def _update_plots(self, m: Mirror) -> None:
        f = m.f
        t = float(f.sim_time[()])
        if t < self._last_sim_time:  # reset: start the plots afresh
            self.hist_t = np.zeros(0)
            self.hist = {k: np.zeros(0) for k in self.hist}
            self.scene.reset_trails(m)
        self._last_sim_time = t
        n = int(f.ring_index[()])
        solves = self._ring_window(m, "solve_ring", self._ring_seen) * 1e3
        self._ring_seen = n
        med = float(np.median(solves)) if solves.size else 0.0
        mx = float(solves.max()) if solves.size else 0.0
        sample = {
            "rel_mm": float(f.rel_pos_err[()]) * 1e3,
            "solve_ms": med,
            "solve_max_ms": mx,
            "vel_pct": float(f.vel_ratio[()]) * 100.0,
        }
        self.hist_t = np.r_[self.hist_t, t][-PLOT_POINTS:]
        for k, val in sample.items():
            self.hist[k] = np.r_[self.hist[k], val][-PLOT_POINTS:]
        if self.hist_t.size < 2:
            return
        tt = self.hist_t
        self.plot_err.data = (tt, self.hist["rel_mm"])
        self.plot_solve.data = (tt, self.hist["solve_ms"], self.hist["solve_max_ms"])
        self.plot_vel.data = (tt, self.hist["vel_pct"], np.full(tt.size, 100.0))

    def timing(self, m: Mirror) -> tuple[float, float]:
        """(p50, p99) of the tick period over the last second, in seconds."""
        n = int(m.f.ring_index[()])
        rate = float(m.f.rate_target[()]) or 1000.0
        per = self._ring_window(m, "period_ring", n - int(rate))
        per = per[per > 0]
        if per.size < 10:
            return self._timing
        self._timing = (float(np.percentile(per, 50)), float(np.percentile(per, 99)))
        return self._timing

    def status_text(self, m: Mirror, now: float) -> str:
        f = m.f
        proc = self.proc
        lines = []
        if not proc.alive:
            code = proc.exitcode
            lines.append(
                "### ⛔ Control process stopped"
                + (f" (exit code {code})" if code is not None else "")
                + "\nThe robot is not being controlled. Press **Restart controller**."
            )
            self._report_dead(
                "the control process stopped" + (f" (exit code {code})" if code is not None else "")
            )
        elif not f.ready[()]:
            lines.append("**Starting the controller…**")
        elif proc.heartbeat_age() > DEAD_AFTER:
            lines.append(f"### ⚠ Control process not responding ({proc.heartbeat_age():.0f} s)")
            self._report_dead("the control process is not responding")
        if self.restart_button.visible == proc.alive:
            self.restart_button.visible = not proc.alive
        if f.ready[()]:
            p50, p99 = self.timing(m)
            status = (
                STATUS_CODES[int(f.status[()])] if 0 <= f.status[()] < len(STATUS_CODES) else "?"
            )
            lines.append(
                f"**Tick** {f.rate_hz[()]:.0f} Hz (target {f.rate_target[()]:.0f}) · "
                f"period p50 {p50 * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms · {escape(m.text('sched'))}"
            )
            fault = m.text("plant_fault")
            plant = f"**Plant** {escape(m.text('plant'))} · {f.plant_rate[()]:.0f} Hz"
            sat = int(f.saturations[()])
            plant += f" · ⚠ torque saturations {sat}" if sat else " · no torque saturation"
            lines.append(plant)
            if fault:
                lines.append(f"### ⚠ Plant fault: {escape(fault)}")
            lines.append(qp_line(f, status))
            lines.append(
                f"**Relative error** {f.rel_pos_err[()] * 1e3:.2f} mm · "
                f"{math.degrees(f.rel_rot_err[()]):.2f}°"
            )
            if f.ref_enabled[()]:
                lines.append(
                    f"**A's world error** {f.ref_pos_err[()] * 1e3:.2f} mm · "
                    f"{math.degrees(f.ref_rot_err[()]):.2f}°"
                )
            nv = int(f.nv[()])
            active = [i for i in range(nv) if f.active[i]]
            names_now = _velocity_names(m, self.scene)
            act = ", ".join(escape(names_now[i]) for i in active[:8]) or "none"
            if len(active) > 8:
                act += f" (+{len(active) - 8})"
            lines.append(f"**Active limits** {act}")
            j = int(f.vel_ratio_index[()])
            jn = names_now[j] if 0 <= j < len(names_now) else "?"
            lines.append(f"**Largest |v|/limit** {f.vel_ratio[()] * 100:.0f} % ({escape(jn)})")
            rows = int(f.collision_rows[()])
            if rows >= 0:
                d = float(f.min_distance[()])
                dist = f"{d * 1e3:.0f} mm" if math.isfinite(d) else "none near"
                lines.append(f"**Collision avoidance** on · closest {dist} · {rows} rows")
            elif self._has_collision:
                lines.append("**Collision avoidance** off")
            if self.collision is not None and self.collision.summary:
                lines.append(self.collision.summary)
            if f.hold[()]:
                lines.append("### 🛑 HOLD: zero velocity commanded")
            if f.stale[()]:
                mask = int(f.stale_mask[()])
                which = ", ".join(lab for i, lab in enumerate(DRAG_LABELS) if mask >> i & 1)
                lines.append(
                    f"**⚠ Teleop input lost**: no sign of life from the browser dragging "
                    f"{which or 'a gizmo'}, holding its last target"
                )
            if f.unreachable[()]:
                err = np.linalg.norm(f.rel_goal[:3] - f.rel_pose[:3]) * 1e3
                lines.append(
                    f"**⚠ Target out of reach**: moving as close as the limits allow "
                    f"({err:.0f} mm short); released, the target moves to the reachable pose"
                )
            io = m.text("io_text")
            if io:
                lines.append(io)
            err = m.text("error")
            if err:
                lines.append(f"**Controller error** {escape(err)}")
        guarded = self.guard.summary()
        if guarded:
            lines.append(guarded)
        text, t0 = self._notice
        if text and now - t0 < NOTICE_SECONDS:
            lines.append(f"*{escape(text)}*")
        return "\n\n".join(lines)

    def _report_dead(self, what: str) -> None:
        if self._dead_reported:
            return
        self._dead_reported = True
        log.error("%s: the viewer keeps running; press 'Restart controller'", what)
        for client in self.server.get_clients().values():
            try:
                client.add_notification(
                    title="Controller stopped",
                    body=f"{what}. Press 'Restart controller'.",
                    color="red",
                    with_close_button=True,
                )
            except Exception:  # a client that left mid-call is not our problem
                pass

    def _update_scenario_text(self, m: Mirror) -> None:
        f = m.f
        idx = int(f.scenario_index[()])
        if idx < 0 or idx >= len(self.entries):
            self.scenario_text.content = ""
            return
        e = self.entries[idx]
        if f.scenario_playing[()] and self.scenario_menu.value != e.label:
            self.scenario_menu.value = e.label  # every browser shows what is playing
        state = (
            "finished"
            if f.scenario_done[()]
            else ("playing" if f.scenario_playing[()] else "paused")
        )
        self.scenario_text.content = (
            f"**{escape(e.label)}** {state}: "
            f"{f.scenario_time[()]:.1f} / {f.scenario_duration[()]:.1f} s"
            + (f"\n\n{escape(e.description, limit=1000)}" if e.description else "")
        )


SAFE_STOP_HELP = (
    "*A safe stop: a tick whose QP failed or ran past its deadline (a solver timeout) sends "
    "zero velocity, so the robot holds still for that tick. A few at start-up or under load "
    'are the deadline at work; see docs/viewer.md, "The panel".*'
)


def qp_line(f, status: str) -> str:
    """The panel's QP line. It shows the last tick's status only when no tick of the last
    second was a safe stop (the control process counts them with
    [`TickWindow`][dualarm_qp.control.tick_status.TickWindow]); else the stops in that second and in
    total, so a line never reads ``ok`` across stops between two refreshes. The total names
    how many were solver timeouts, and once there is one the line says what a safe stop is."""
    timing = f"solve {f.solve_time[()] * 1e3:.2f} ms · tick {f.tick_time[()] * 1e3:.2f} ms"
    stops, total = int(f.stops_window[()]), int(f.stops_total[()])
    timeouts = int(f.timeouts_total[()])
    counted = f"safe stops {total}" + (f" (solver timeouts {timeouts})" if timeouts else "")
    help_ = f"\n\n{SAFE_STOP_HELP}" if total else ""
    if stops:
        k = int(f.stop_kind[()])
        kind = STATUS_CODES[k] if 0 <= k < len(STATUS_CODES) else "?"
        if kind in DEGRADED:
            return (
                f"**QP** ⚠ `{kind}`: {stops} ticks in the last second, the robot moving on "
                f"({counted}) · " + timing + help_
            )
        return (
            f"**QP** ⚠ `{kind}`: {stops} safe stops in the last second ({counted} in total) · "
            + timing
            + help_
        )
    return f"**QP** `{status}` · {timing} · {counted}" + help_


def _velocity_names(m: Mirror, scene: Scene) -> list[str]:
    """Names of v's components for the base kinds in force."""
    out = []
    kinds = [BASE_KINDS[int(k)] for k in m.f.base_kind]
    base_names = {"fixed": (), "omni": ("vx", "vy", "w_yaw"), "diff_drive": ("v_forward", "w_yaw")}
    system = scene.system
    if system.one_robot:  # [base, trunk, A's own, B's own]
        nt = len(system.shared)
        return (
            [f"base.{n}" for n in base_names[kinds[0]]]
            + list(system.shared)
            + [f"A.{n}" for n in system.robot_a.joint_names[nt:]]
            + [f"B.{n}" for n in system.robot_b.joint_names[nt:]]
        )
    for tag, kind, robot in (
        ("A", kinds[0], scene.system.robot_a),
        ("B", kinds[1], scene.system.robot_b),
    ):
        out += [f"{tag}.{n}" for n in base_names[kind]]
        out += [f"{tag}.{n}" for n in robot.joint_names]
    return out


__all__ = ["Panel"]
