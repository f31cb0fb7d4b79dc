"""Soak test: long runs of random teleoperation input, checking every limit on every tick.

``python -m dualarm_qp.tools.soak`` drives the default controller (``dt = 1e-3``) with a scripted
operator, one base type after another, and counts:

- limit violations: a velocity outside the velocity limits, a joint position outside its
  limits, or a non-finite velocity (each tick is checked exactly, with no tolerance for
  velocities and ``position_tolerance`` for positions);
- controller statuses (``ok``, ``task_unmet``, ``solver_failed``, ...);
- rejected inputs: the operator also sends a NaN/inf target now and then, which must raise a
  ``ValueError`` and leave the last valid target in place;
- memory: ``tracemalloc`` snapshots after a warm-up and at the end (Python heap growth), and
  the process's resident set size (native memory, e.g. solver workspaces).

The operator ([`Operator`][dualarm_qp.tools.soak.Operator]) drags the relative target (and sometimes
A's end-effector) like a mouse on a gizmo: drags at a random constant twist with jitter, pauses,
releases mid-drag, jumps of up to a metre and pi in one tick, and the occasional E-stop hold. The
targets stay within a ball around the start so the run keeps exercising the workspace rather than
pinning the robot at one saturated pose.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.control.controller import Controller
from dualarm_qp.preset import DEFAULT_PRESET, load_system
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.system import DualArmSystem
from dualarm_qp.tools.playback import write_json_atomic


def _rss_bytes() -> int:
    """Resident set size of this process (Linux), 0 where /proc is missing."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return pin.exp3(axis * rng.uniform(0.0, max_angle))


class Operator:
    """A scripted teleoperator: what a person dragging the viewer's gizmos sends each tick.

    ``command(ctrl, t)`` calls the controller's setters (or not, during a pause) and returns
    the number of non-finite inputs it sent this tick (each must be rejected).
    """

    def __init__(
        self,
        system: DualArmSystem,
        q0: np.ndarray,
        rng: np.random.Generator,
        dt: float,
        radius: float = 0.35,
        reference_radius: float = 0.5,
    ):
        self.rng = rng
        self.dt = dt
        self.rel0 = system.relative_pose(q0)
        self.ref0 = system.reference_pose(q0)
        self.rel = pin.SE3(self.rel0)
        self.ref = pin.SE3(self.ref0)
        self.radius = radius
        self.reference_radius = reference_radius
        self.mobile = any(b != "fixed" for b in system.base_types)
        self.mode = "pause"
        self.left = 0  # ticks left in the current mode
        self.twist = np.zeros(6)
        self.drag_reference = False
        self.hold_left = 0
        self.bad_inputs = 0
        self.jumps = 0
        self.drags = 0
        self.holds = 0

    def _next_mode(self) -> None:
        rng = self.rng
        u = rng.uniform()
        if u < 0.55:
            self.mode = "drag"
            self.drags += 1
            self.left = int(rng.uniform(0.2, 3.0) / self.dt)
            lin = rng.normal(size=3)
            ang = rng.normal(size=3)
            self.twist[:3] = lin / np.linalg.norm(lin) * rng.uniform(0.0, 0.4)
            self.twist[3:] = ang / np.linalg.norm(ang) * rng.uniform(0.0, 1.5)
            self.drag_reference = rng.uniform() < 0.3
        elif u < 0.65:
            self.mode = "jump"
            self.left = 1
        else:
            # A pause, or a drag that stopped mid-way: no input at all, the target must hold.
            self.mode = "pause"
            self.left = int(rng.uniform(0.05, 1.0) / self.dt)

    def _clamp(self, T: pin.SE3, T0: pin.SE3, radius: float) -> pin.SE3:
        d = T.translation - T0.translation
        n = np.linalg.norm(d)
        if n > radius:
            T.translation = T0.translation + d * (radius / n)
            self.twist[:3] *= -1.0  # bounce back into the ball
        return T

    def command(self, ctrl: Controller) -> int:
        """Send this tick's input to ``ctrl``; returns the number of rejected (bad) inputs."""
        rng = self.rng
        if self.hold_left:
            self.hold_left -= 1
            if self.hold_left == 0:
                ctrl.hold(False)
        elif rng.uniform() < 2e-5:  # an E-stop press of 0.05-0.5 s
            self.holds += 1
            self.hold_left = int(rng.uniform(0.05, 0.5) / self.dt)
            ctrl.hold(True)
        if self.left <= 0:
            self._next_mode()
        self.left -= 1
        rejected = 0
        if self.mode == "jump":
            self.jumps += 1
            off = rng.uniform(-1.0, 1.0, size=3)
            R = _random_rotation(rng, np.pi)
            goal = pin.SE3(R @ self.rel.rotation, self.rel.translation + off)
            # The goal may sit a metre away: the target's max_speed must rate-limit it.
            ctrl.set_relative_target(goal)
            self.rel = self._clamp(pin.SE3(goal), self.rel0, self.radius)
        elif self.mode == "drag":
            jitter = rng.normal(scale=0.05, size=6)
            step = pin.exp6((self.twist + jitter) * self.dt)
            if self.drag_reference and self.mobile:
                self.ref = self._clamp(self.ref * step, self.ref0, self.reference_radius)
                ctrl.set_reference_target(self.ref)
            else:
                self.rel = self._clamp(self.rel * step, self.rel0, self.radius)
                ctrl.set_relative_target(self.rel)
        if rng.uniform() < 1e-3:
            rejected += self._bad_input(ctrl)
        return rejected

    def _bad_input(self, ctrl: Controller) -> int:
        """A NaN/inf target: must raise ValueError and leave the tracked target unchanged."""
        rng = self.rng
        bad = pin.SE3(self.rel)
        p = bad.translation.copy()
        p[rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        bad.translation = p
        before = ctrl.relative_task.target.goal
        try:
            ctrl.set_relative_target(bad)
        except ValueError:
            self.bad_inputs += 1
            after = ctrl.relative_task.target.goal
            if before is not None and (after is None or not after.isApprox(before, 0.0)):
                raise AssertionError("a rejected target replaced the last valid one") from None
            return 1
        raise AssertionError("a NaN/inf target was accepted")


@dataclass
class SoakResult:
    preset: str
    base: str
    nv: int
    ticks: int
    dt: float
    seed: int
    velocity_violations: int = 0
    position_violations: int = 0
    nonfinite_velocities: int = 0
    max_velocity_excess: float = 0.0  # max over ticks of max(v - vhi, vlo - v), <= 0 is fine
    max_position_excess: float = 0.0  # rad, beyond the joint limits
    statuses: dict = field(default_factory=dict)
    rejected_inputs: int = 0
    drags: int = 0
    jumps: int = 0
    holds: int = 0
    max_relative_error: float = 0.0  # m, against the (rate-limited) tracked target
    median_tick_us: float = 0.0
    p99_tick_us: float = 0.0
    tracemalloc_growth_bytes: int = 0  # Python heap, end minus after warm-up
    tracemalloc_growth_first_half: int = 0
    tracemalloc_growth_second_half: int = 0
    tracemalloc_top: list = field(default_factory=list)
    rss_growth_bytes: int = 0  # resident set, end minus after warm-up
    rss_growth_second_half: int = 0  # a leak keeps growing; allocator warm-up does not
    wall_s: float = 0.0

    @property
    def violations(self) -> int:
        return self.velocity_violations + self.position_violations + self.nonfinite_velocities


def run(
    base: str,
    ticks: int = 100_000,
    preset: str = DEFAULT_PRESET,
    seed: int = 0,
    dt: float = 1e-3,
    warmup: int = 2000,
    position_tolerance: float = 1e-12,
    trace_memory: bool = True,
    progress=None,
    controller_factory=None,
) -> SoakResult:
    """Soak one base type for ``ticks`` ticks after ``warmup`` ticks (not counted).

    ``controller_factory(system, dt)`` replaces the default controller (tests use it to check
    that a misbehaving controller is caught); ``progress(done, total)`` is called now and then.
    """
    system = load_system(preset, base=base)
    rng = np.random.default_rng(seed)
    # No deadline: the soak checks limits, failures and memory under tracemalloc, which slows
    # every allocation; the deadline's own behaviour is the worst-case bench's business.
    ctrl = (controller_factory or (lambda s, d: Controller(s, dt=d, tick_budget=None)))(system, dt)
    q = system.neutral()
    qlo, qhi = system.position_limits()
    vlo, vhi = system.velocity_limits()
    op = Operator(system, q, rng, dt)
    res = SoakResult(preset=preset, base=base, nv=system.nv, ticks=ticks, dt=dt, seed=seed)
    # Written now, so its pages count in the resident set before the warm-up snapshot.
    tick_times = np.full(ticks, np.nan)
    statuses: dict[str, int] = {}
    t_wall = time.perf_counter()
    snap0 = snap_mid = None
    rss0 = rss_mid = 0
    total = warmup + ticks
    for k in range(total):
        if k == warmup:
            gc.collect()
            if trace_memory:
                tracemalloc.start()
                snap0 = tracemalloc.take_snapshot()
            rss0 = _rss_bytes()
        elif k == warmup + ticks // 2:
            gc.collect()
            if trace_memory:
                snap_mid = tracemalloc.take_snapshot()
            rss_mid = _rss_bytes()
        rejected = op.command(ctrl)
        v = ctrl.step(q)
        counted = k >= warmup
        if counted:
            i = k - warmup
            res.rejected_inputs += rejected
            tick_times[i] = ctrl.last.tick_time
            statuses[ctrl.last.status] = statuses.get(ctrl.last.status, 0) + 1
        imposed = list(ctrl._imposed)  # none in the soak, but never count them as violations
        free_v = np.delete(v, imposed) if imposed else v
        if not np.all(np.isfinite(free_v)):
            res.nonfinite_velocities += 1
            v = np.zeros_like(v)
        else:
            exc_v = max(
                float(np.max(v - vhi, initial=-np.inf)), float(np.max(vlo - v, initial=-np.inf))
            )
            if counted:
                res.max_velocity_excess = max(res.max_velocity_excess, exc_v) if i else exc_v
            if exc_v > 0.0:
                res.velocity_violations += 1
        q = system.integrate(q, v, dt)
        exc_q = max(float(np.max(q - qhi)), float(np.max(qlo - q)))
        if counted:
            res.max_position_excess = max(res.max_position_excess, exc_q) if i else exc_q
            if ctrl.last.status != "hold":
                res.max_relative_error = max(
                    res.max_relative_error, ctrl.last.relative_position_error
                )
        if exc_q > position_tolerance:
            res.position_violations += 1
        if progress is not None and k % 5000 == 0:
            progress(k, total)
    gc.collect()
    if trace_memory:
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
        size = lambda s: sum(st.size for st in s.statistics("filename"))  # noqa: E731
        res.tracemalloc_growth_bytes = size(snap1) - size(snap0)
        if snap_mid is not None:
            res.tracemalloc_growth_first_half = size(snap_mid) - size(snap0)
            res.tracemalloc_growth_second_half = size(snap1) - size(snap_mid)
        res.tracemalloc_top = [
            str(st) for st in snap1.compare_to(snap0, "lineno")[:5] if st.size_diff > 0
        ]
    rss1 = _rss_bytes()
    res.rss_growth_bytes = rss1 - rss0
    res.rss_growth_second_half = rss1 - rss_mid
    res.statuses = statuses
    res.drags, res.jumps, res.holds = op.drags, op.jumps, op.holds
    res.median_tick_us = float(np.median(tick_times) * 1e6)
    res.p99_tick_us = float(np.percentile(tick_times, 99) * 1e6)
    res.wall_s = time.perf_counter() - t_wall
    return res


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dualarm_qp.tools.soak",
        description="Random teleoperation soak: counts limit violations and memory growth.",
    )
    parser.add_argument("--ticks", type=int, default=100_000, help="ticks per base type")
    parser.add_argument("--bases", nargs="+", default=list(BASE_TYPES), choices=BASE_TYPES)
    parser.add_argument("--preset", default=DEFAULT_PRESET)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    parser.add_argument("--no-tracemalloc", action="store_true", help="skip heap tracing")
    args = parser.parse_args(argv)
    results = []
    failed = False
    for base in args.bases:
        t0 = time.perf_counter()

        def progress(done, total, base=base, t0=t0):
            el = time.perf_counter() - t0
            print(f"  {base}: {done}/{total} ticks, {el:.0f} s", file=sys.stderr, flush=True)

        r = run(
            base,
            ticks=args.ticks,
            preset=args.preset,
            seed=args.seed,
            dt=args.dt,
            trace_memory=not args.no_tracemalloc,
            progress=progress,
        )
        results.append(asdict(r))
        failed |= r.violations > 0
        print(
            f"{r.preset} {r.base:<10} nv={r.nv:<3} ticks={r.ticks} violations={r.violations} "
            f"(velocity {r.velocity_violations}, position {r.position_violations}, "
            f"non-finite {r.nonfinite_velocities}) max excess v={r.max_velocity_excess:.2e} "
            f"q={r.max_position_excess:.2e} statuses={r.statuses} "
            f"rejected={r.rejected_inputs} drags={r.drags} jumps={r.jumps} holds={r.holds} "
            f"heap growth={r.tracemalloc_growth_bytes} B "
            f"(halves {r.tracemalloc_growth_first_half}/{r.tracemalloc_growth_second_half}) "
            f"rss growth={r.rss_growth_bytes} B (second half {r.rss_growth_second_half}) "
            f"tick median={r.median_tick_us:.0f} us "
            f"p99={r.p99_tick_us:.0f} us wall={r.wall_s:.0f} s",
            flush=True,
        )
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(args.out, results)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
