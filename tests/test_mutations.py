"""Mutation check: for a handful of core behaviours, inject the bug and show the suite's test for
that behaviour fails.

A test that passes with its bug in place guards nothing (issue #32 found two: a reset that
went back to the pre-drag target, and a solver that rebuilt its workspace every tick). Each
mutant here is a small monkeypatch of one behaviour (reset, warm start, the tick motion, the
limits); the guarding test functions are loaded from their modules and run in-process with
the mutant applied, and each must fail with an AssertionError. Without the mutant they pass
(the suite runs them on their own), so a failure here means a guard went blind.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import dualarm_qp as dq
from dualarm_qp.control import tick_motion
from dualarm_qp.control.limits import joint
from dualarm_qp.control.solvers import ProxsuiteSolver

HERE = Path(__file__).parent
_MODULES = {}


def _test(module: str, name: str):
    """The test function ``name`` of ``tests/<module>.py`` (each module loaded once). A
    hypothesis test keeps its settings but does not shrink: the first failing example is the
    answer here, and shrinking it costs tens of seconds."""
    if module not in _MODULES:
        spec = importlib.util.spec_from_file_location(
            f"_mutation_{module}", next(HERE.rglob(f"{module}.py"))
        )
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        _MODULES[module] = mod
    fn = getattr(_MODULES[module], name)
    if hasattr(fn, "hypothesis"):
        quick = settings(fn._hypothesis_internal_use_settings, phases=[Phase.generate])
        fn = quick(given(data=st.data())(fn.hypothesis.inner_test))
    return fn


# -- the mutants: each a function of pytest's monkeypatch ---------------------------------------
def reset_keeps_the_targets(mp):
    """Controller.reset forgets the warm starts but not the targets (the robot goes on to the
    last dragged target)."""

    def reset(self):
        self.qp_solver.reset()
        self.v_prev[:] = 0.0

    mp.setattr(dq.Controller, "reset", reset)


def reset_restores_the_first_target(mp):
    """Controller.reset goes back to the first target it was given (before the drag)."""
    set_target, reset = dq.Controller.set_relative_target, dq.Controller.reset

    def remembering(self, T, *a, **k):
        if not hasattr(self, "_mutant_first"):
            self._mutant_first = T
        return set_target(self, T, *a, **k)

    def restoring(self):
        reset(self)
        if hasattr(self, "_mutant_first"):
            set_target(self, self._mutant_first)

    mp.setattr(dq.Controller, "set_relative_target", remembering)
    mp.setattr(dq.Controller, "reset", restoring)


def proxsuite_resets_before_every_solve(mp):
    """ProxQP's workspace is rebuilt every tick: no warm start."""
    solve = ProxsuiteSolver.solve

    def cold(self, *a, **k):
        self.reset()
        return solve(self, *a, **k)

    mp.setattr(ProxsuiteSolver, "solve", cold)


def tick_motion_is_first_order(mp):
    """The shipped "extrapolated" scheme silently uses first-order rows (weight 0)."""
    init = tick_motion.TickMotion.__init__

    def first(self, scheme="extrapolated"):
        init(self, scheme)
        self.weight = 0.0

    mp.setattr(tick_motion.TickMotion, "__init__", first)


def _python_position_bounds(gain_outside):
    def bounds(q_box, q, gain, rate, q_of_v, out):
        for i in range(out.shape[1]):
            j = q_of_v[i]
            lo = (q_box[0, j] - q[j]) * rate
            hi = (q_box[1, j] - q[j]) * rate
            if gain_outside:  # the gain's fraction of the violation, not all of it
                out[0, i], out[1, i] = gain * lo, gain * hi
            else:
                out[0, i], out[1, i] = max(gain * lo, lo), min(gain * hi, hi)

    return bounds


def position_limit_corrects_only_the_gain_from_outside(mp):
    """From outside a position limit only ``gain`` of the violation is corrected per tick."""
    mp.setattr(joint, "position_bounds", _python_position_bounds(gain_outside=True))


def position_limit_ignored(mp):
    """The joint position limit bounds nothing."""

    def bounds(self, kin, dt, v_prev):
        self.box[0], self.box[1] = -np.inf, np.inf
        return self.box

    mp.setattr(joint.JointPositionLimit, "bounds", bounds)


def velocity_limit_ignored(mp):
    """The joint velocity limit bounds nothing (its box is set once, at bind)."""
    bind = joint.JointVelocityLimit.bind

    def unbounded(self, system):
        bind(self, system)
        self.lo[:], self.hi[:] = -np.inf, np.inf

    mp.setattr(joint.JointVelocityLimit, "bind", unbounded)


# (mutant, [(module, test function, keyword arguments besides the fixtures)])
MUTANTS = [
    (reset_keeps_the_targets, [("test_faults", "test_reset_mid_drag_holds_the_current_pose", {})]),
    (
        reset_restores_the_first_target,
        [("test_faults", "test_reset_mid_drag_holds_the_current_pose", {})],
    ),
    (
        proxsuite_resets_before_every_solve,
        [("test_solvers", "test_warm_start_reuses_the_workspace", {})],
    ),
    (
        tick_motion_is_first_order,
        [
            (
                "test_controller",
                "test_circle_tracking_with_feed_forward_is_sub_millimetre",
                {"hierarchy": "weighted", "base": "omni"},
            ),
            ("test_tick_motion", "test_midpoint_jacobian_error_is_second_order", {}),
        ],
    ),
    (
        position_limit_corrects_only_the_gain_from_outside,
        [
            ("test_limits", "test_position_limit_gain_inside_and_full_correction_outside", {}),
            (
                "test_properties",
                "test_random_starts_outside_come_back_inside",
                {"hierarchy": "weighted"},
            ),
        ],
    ),
    (
        position_limit_ignored,
        [
            ("test_limits", "test_position_limit_gain_inside_and_full_correction_outside", {}),
            ("test_properties", "test_random_draws_hold_every_limit_strict", {}),
        ],
    ),
    (
        velocity_limit_ignored,
        [
            ("test_limits", "test_velocity_limits_cover_arms_and_bases", {}),
            ("test_soak", "test_a_short_soak_of_every_base_type", {"base": "fixed"}),
            ("test_properties", "test_random_draws_hold_every_limit", {"hierarchy": "weighted"}),
        ],
    ),
]


@pytest.mark.parametrize(("mutant", "guards"), MUTANTS, ids=[m.__name__ for m, _ in MUTANTS])
def test_the_guarding_tests_fail_with_the_bug_in(
    systems, fixed_systems, monkeypatch, mutant, guards
):
    """Each guarding test fails (an AssertionError, not a crash) with the mutant applied."""
    mutant(monkeypatch)
    for module, name, kw in guards:
        fn = _test(module, name)
        args = _fixtures(fn, systems, fixed_systems)
        with pytest.raises(AssertionError):
            fn(**args, **kw)


@pytest.fixture
def fixed_systems(systems):
    """The fixtures some guarding tests take besides ``systems``."""
    return {"fixed": systems["dual_ur5_omni", "fixed"], "omni": systems["dual_ur5_omni", "omni"]}


def _fixtures(fn, systems, extra):
    import inspect

    params = inspect.signature(fn).parameters
    args = {}
    if "systems" in params:
        args["systems"] = systems
    for name in ("fixed", "omni"):
        if name in params:
            args[name] = extra[name]
    return args
