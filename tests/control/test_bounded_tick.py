"""Every tick within its budget: always-feasible rows, solver caps, the deadline, and what the
robot does from a deep interpenetration (issue: the bounded tick).

Nothing here is timed: the caps are checked through the iteration counts each backend reports,
and the deadline through a budget that is spent before the solve can start.
"""

import numpy as np
import pinocchio as pin
import pytest

import dualarm_qp as dq
from dualarm_qp.control.controller import HOLD_DECAY, HOLD_TICKS
from dualarm_qp.control.limits.base import Limit
from dualarm_qp.control.solvers import SOLVERS, DaqpSolver, ProxsuiteSolver, make_solver
from dualarm_qp.robot import BASE_TYPES

# Random starts whose arms interpenetrate deeply (fixed bases): min distance -318, -164 and
# -283 mm. Before the soft rows, single ticks from these took 2.6-7.3 s.
SEEDS = (24, 25, 33)


def _interpenetrating(system, n, start=0, depth=-0.05):
    """The first ``n`` seeds from ``start`` whose random configuration interpenetrates."""
    found, seed = [], start
    while len(found) < n:
        q = system.random_configuration(np.random.default_rng(seed))
        if system.min_distance(q)[0] < depth:
            found.append(seed)
        seed += 1
    return found


def _run_bounded(system, ctrl, q, ticks):
    """Step ``ticks`` times; check every command and every solve; return the final q."""
    lo, hi = system.velocity_limits()
    for _ in range(ticks):
        v = ctrl.step(q)
        assert np.all(np.isfinite(v)) and np.all(v >= lo) and np.all(v <= hi)
        assert ctrl.last.solver_ok, ctrl.last.message
        # Every solve stays under its cap, but for OSQP: deep in penetration its ADMM needs up
        # to 1e5 iterations; its cap stops it and the DAQP fallback solves the QP.
        msg = ctrl.last.message
        assert ctrl.last.iteration_fraction < 1.0 or "daqp fallback" in msg, msg
        q = system.integrate(q, v, ctrl.dt)
    return q


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_the_three_seeds_solve_every_tick_under_the_caps(systems, seed, solver):
    system = systems["dual_ur5_omni", "fixed"]
    q = system.random_configuration(np.random.default_rng(seed))
    assert system.min_distance(q)[0] < -0.1  # they do interpenetrate
    # No deadline: what is checked is that the solves themselves finish under their caps.
    ctrl = dq.Controller(system, solver=solver, tick_budget=None)
    _run_bounded(system, ctrl, q, 150)


@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
@pytest.mark.parametrize("base", BASE_TYPES)
def test_a_sweep_of_interpenetrating_starts_on_every_base(systems, base, hierarchy):
    system = systems["dual_ur5_omni", base]
    for seed in _interpenetrating(system, 4):
        q = system.random_configuration(np.random.default_rng(seed))
        ctrl = dq.Controller(system, hierarchy=hierarchy, tick_budget=None)
        _run_bounded(system, ctrl, q, 120)


def test_from_a_deep_interpenetration_the_arms_push_apart_never_deeper(systems):
    """Push-apart rows ask each penetrating pair to separate at the damper's value at d = 0,
    xi d_s / (d_i - d_s) = 0.125 m/s, and let none go deeper than standing still would."""
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, tick_budget=None)
    cfg = ctrl.collision.config
    bound = cfg.xi * cfg.d_s / (cfg.d_i - cfg.d_s)
    for seed, recovers in ((33, True), (24, False)):
        q = system.random_configuration(np.random.default_rng(seed))
        ctrl.reset()
        d = [system.min_distance(q)[0]]
        for _ in range(12):  # 3 s, sampled every 0.25 s
            q = _run_bounded(system, ctrl, q, 250)
            d.append(system.min_distance(q)[0])
        d = np.array(d)
        assert np.all(np.diff(d) > -1e-3), d  # never deeper (1 mm: coal's tolerance on EPA)
        if recovers:  # seed 33: out at about the push-apart speed, then held at d_s
            assert d[-1] >= cfg.d_s - 2e-3, d
            out = np.argmax(d >= 0.0)  # samples until out of penetration
            assert 0 < out and (0.0 - d[0]) / (out * 0.25) >= 0.5 * bound, d
        else:  # seed 24: B's links inside B's own base, joints at their limits; it gains
            assert d[-1] - d[0] > 0.1, d


def _pairs_pressed(system):
    """B's tool target 12 cm behind A's flange, through A's wrist: pressed against d_s."""
    T = system.relative_pose(system.neutral())
    return pin.SE3(T.rotation, np.array([0.0, 0.0, -0.12]))


@pytest.mark.parametrize("base", BASE_TYPES)
def test_soft_rows_equal_hard_rows_on_feasible_ticks(systems, base):
    """Pressed against d_s, the push-apart rows that zero velocity cannot meet get a slack. On
    every tick on which the hard rows are feasible, the slack stays 0 and v is the hard-row
    answer to 1e-9 (DAQP, an exact active set)."""
    system = systems["dual_ur5_omni", base]
    dt = 1e-2
    soft = dq.Controller(system, dt=dt, tick_budget=None)
    hard = dq.Controller(system, dt=dt, tick_budget=None, soft_rows=False)
    q = system.neutral()
    target = _pairs_pressed(system)
    compared = 0
    for _ in range(150):
        for c in (soft, hard):
            c.set_relative_target(target)
        v = soft.step(q)
        v_hard = hard.step(q)  # the same q, targets and history: the same rows
        if soft.last.soft_rows and hard.last.solver_ok:
            assert soft.last.row_slack <= 1e-9
            assert np.abs(v - v_hard).max() <= 1e-9
            compared += 1
        q = system.integrate(q, v, dt)
    assert compared >= 10, "no tick had a soft row with feasible hard rows"


class _Impossible(Limit):
    """One hard row no velocity in the box can meet: A's first joint faster than 5 rad/s."""

    name = "impossible"
    n_in = 1

    def bind(self, system):
        super().bind(system)
        self.col = system.v_arm_a.start

    def bounds(self, kin, dt, v_prev):
        return None

    def inequalities(self, kin, dt, C, cl, cu):
        C[:] = 0.0
        C[0, self.col] = 1.0
        cl[0], cu[0] = 5.0, np.inf


def test_soft_rows_keep_an_impossible_row_feasible(systems):
    system = systems["dual_ur5_omni", "fixed"]
    ctrl = dq.Controller(system, limits=[*_default_limits(), _Impossible()], tick_budget=None)
    v = ctrl.step(system.neutral())
    assert ctrl.last.solver_ok and ctrl.last.soft_rows == 1
    _, hi = system.velocity_limits()
    col = system.v_arm_a.start
    assert v[col] == pytest.approx(hi[col])  # as close to the row as the box allows
    assert ctrl.last.row_slack == pytest.approx(5.0 - hi[col])
    assert "relaxed" in ctrl.last.message


def _default_limits():
    from dualarm_qp.control.limits import BaseVelocityLimit, JointPositionLimit, JointVelocityLimit

    return [JointVelocityLimit(), BaseVelocityLimit(), JointPositionLimit()]


def test_a_proven_infeasible_qp_is_not_sent_to_a_second_backend(systems, monkeypatch):
    """DAQP proves the hard impossible row infeasible (exit flag -1): that is final. Only a
    numerical failure goes to the fallback backend."""
    system = systems["dual_ur5_omni", "fixed"]
    calls = []
    inner = ProxsuiteSolver.solve
    monkeypatch.setattr(
        ProxsuiteSolver, "solve", lambda self, *a: calls.append(1) or inner(self, *a)
    )
    ctrl = dq.Controller(
        system, limits=[*_default_limits(), _Impossible()], soft_rows=False, tick_budget=None
    )
    calls.clear()  # the warm-up tick at construction
    v = ctrl.step(system.neutral())
    assert ctrl.last.status == "solver_failed" and "infeasible" in ctrl.last.message
    assert np.all(v == 0.0) and not calls  # no ProxSuite attempt
    # A numerical failure of DAQP does get ProxSuite.
    monkeypatch.setattr(DaqpSolver, "solve", lambda self, *a: (None, "failed: daqp exitflag -2"))
    ctrl = dq.Controller(system, collision=False, tick_budget=None)
    calls.clear()
    ctrl.step(system.neutral())
    assert ctrl.last.solver_ok and calls and "fallback" in ctrl.last.message


def test_a_tick_whose_budget_is_spent_before_the_solve_commands_the_safe_stop(systems):
    """Every tick out of time from the start: HOLD_TICKS ticks hold the last command (zero
    here), reported as ``deadline_hold``; then each is a safe stop, ``solver_timeout``."""
    system = systems["dual_ur5_omni", "omni"]
    q = system.neutral()
    ctrl = dq.Controller(system, tick_budget=1e-7)  # gone before the rows are built
    T = system.relative_pose(q)
    ctrl.set_relative_target(pin.SE3(T.rotation, T.translation + np.array([0.05, 0, 0])))
    for k in range(HOLD_TICKS + 3):
        v = ctrl.step(q)
        held = k < HOLD_TICKS
        assert ctrl.last.status == ("deadline_hold" if held else "solver_timeout")
        assert not ctrl.last.solver_ok
        assert "budget spent before" in ctrl.last.message
        assert np.all(v == 0.0) and ctrl.last.iterations == 0  # no solve started
        assert ctrl.last.deadline_holds == min(k + 1, HOLD_TICKS)
        assert ctrl.last.timeouts == ctrl.last.failures == max(0, k + 1 - HOLD_TICKS)
    # With the acceleration limit, the safe stop is the fastest allowed deceleration.
    ctrl = dq.Controller(system, tick_budget=None, acceleration_limit=True)
    ctrl.set_relative_target(pin.SE3(T.rotation, T.translation + np.array([0.2, 0, 0])))
    for _ in range(30):
        v = ctrl.step(q)
        q = system.integrate(q, v, ctrl.dt)
    moving = np.abs(v).max()
    assert moving > 0.1
    ctrl.tick_budget = 1e-7
    step = ctrl.acceleration.max_change(ctrl.dt)
    for k in range(HOLD_TICKS + 2):
        v2 = ctrl.step(q)
        late = "deadline_hold" if k < HOLD_TICKS else "solver_timeout"
        assert ctrl.last.status == late
        assert np.all(np.abs(v2 - v) <= step + 1e-12) and np.abs(v2).max() < np.abs(v).max()
        q = system.integrate(q, v2, ctrl.dt)
        v = v2


def _moving(system, **kw):
    """A controller driving B's tool 5 cm away for 40 ticks (no deadline), and its last q, v."""
    ctrl = dq.Controller(system, tick_budget=None, **kw)
    q = system.neutral()
    T = system.relative_pose(q)
    ctrl.set_relative_target(pin.SE3(T.rotation, T.translation + np.array([0.05, 0.03, 0])))
    for _ in range(40):
        v = ctrl.step(q)
        q = system.integrate(q, v, ctrl.dt)
    assert ctrl.last.status == "ok" and np.abs(v).max() > 0.05
    return ctrl, q, v


def test_a_missed_deadline_holds_the_last_command_decaying_then_resumes(systems):
    """A forced miss (a budget no solve can meet: deterministic, no timing) holds the last
    command scaled by HOLD_DECAY per tick, counted apart from the failures, never ``ok``; the
    first tick with time again solves, and the hold count starts over."""
    system = systems["dual_ur5_omni", "omni"]
    ctrl, q, v = _moving(system)
    ctrl.tick_budget = 1e-9
    for k in range(1, 4):
        q_before = q
        v_k = ctrl.step(q)
        info = ctrl.last
        assert info.status == "deadline_hold" and not info.solver_ok
        assert info.deadline_holds == k and info.failures == 0 and info.timeouts == 0
        assert f"({k} of {HOLD_TICKS} ticks)" in info.message
        np.testing.assert_allclose(v_k, HOLD_DECAY**k * v, rtol=0, atol=1e-12)
        q = system.integrate(q_before, v_k, ctrl.dt)
    ctrl.tick_budget = None
    ctrl.step(q)
    assert ctrl.last.status == "ok" and ctrl.last.deadline_holds == 3
    ctrl.tick_budget = 1e-9
    ctrl.step(q)
    assert "(1 of" in ctrl.last.message  # a new run of misses
    # Persisting misses: HOLD_TICKS holds in all, then stops.
    for _ in range(HOLD_TICKS + 2):
        v_k = ctrl.step(q)
    assert ctrl.last.status == "solver_timeout" and np.all(v_k == 0.0)
    assert f"missed {HOLD_TICKS + 1} ticks in a row" in ctrl.last.message
    assert ctrl.last.deadline_holds == 3 + HOLD_TICKS


def test_a_held_command_keeps_the_position_limits_of_its_own_tick(systems):
    """The held command is clipped into this tick's box: a joint that reached its upper limit
    is not driven past it by the command it had when it got there."""
    system = systems["dual_ur5_omni", "fixed"]
    ctrl, q, v = _moving(system)
    j = int(np.argmax(np.abs(v)))
    lo, hi = system.position_limits()
    qj = system.velocity_names[j]
    iq = system.position_names.index(qj)
    q_at = q.copy()
    q_at[iq] = hi[iq] if v[j] > 0 else lo[iq]  # at the limit the command moves toward
    ctrl.tick_budget = 1e-9
    v_h = ctrl.step(q_at)
    assert ctrl.last.status == "deadline_hold"
    assert abs(v_h[j]) <= 1e-12 < abs(v[j])  # the box at the limit allows no further motion
    others = np.arange(system.nv) != j
    np.testing.assert_allclose(v_h[others], HOLD_DECAY * v[others], rtol=0, atol=1e-9)


def test_a_held_command_that_breaks_a_collision_row_is_a_stop(systems):
    """Bases 25 mm apart (d_s 20 mm, damper allowing ~3 cm/s of approach) and a last command
    driving B's base at A's at 0.3 m/s: holding it would break this tick's collision row, so
    the missed tick stops instead, and says why."""
    system = systems["dual_ur5_omni", "omni"]
    ctrl = dq.Controller(system, tick_budget=None)
    q = system.neutral()
    ib = system.q_index_b[0]
    q[ib : ib + 3] = (-0.765, 0.0, 0.0)  # B behind A: a 25 mm gap between the boxes
    assert system.min_distance(q)[0] == pytest.approx(0.025, abs=1e-6)
    ctrl.set_relative_target(system.relative_pose(q))
    ctrl.set_reference_target(system.reference_pose(q))
    ctrl.step(q)
    assert ctrl.last.status == "ok"
    vb = system.velocity_names.index("B.vx")
    ctrl.v_prev[:] = 0.0
    ctrl.v_prev[vb] = 0.3  # as if the last command drove B's base at A's
    ctrl.tick_budget = 1e-9
    v = ctrl.step(q)
    assert ctrl.last.status == "solver_timeout" and np.all(v == 0.0)
    assert "the held command would break" in ctrl.last.message
    assert ctrl.last.deadline_holds == 0 and ctrl.last.failures == 1
    # The same command driving B's base away is held.
    ctrl.v_prev[vb] = -0.3
    v = ctrl.step(q)
    assert ctrl.last.status == "deadline_hold" and v[vb] == pytest.approx(-0.3 * HOLD_DECAY)


def test_the_default_budget_scales_with_dt(systems, monkeypatch):
    monkeypatch.delenv("DUALARM_TICK_BUDGET")  # the suite's own override (conftest.py)
    system = systems["dual_ur5_omni", "fixed"]
    assert dq.Controller(system, dt=1e-3).tick_budget == pytest.approx(8e-4)
    assert dq.Controller(system, dt=1e-2).tick_budget == pytest.approx(8e-3)
    assert dq.Controller(system, tick_budget=None).tick_budget is None
    for bad in (0.0, -1.0, float("nan"), "soon"):
        with pytest.raises(dq.DualArmError, match="tick_budget"):
            dq.Controller(system, tick_budget=bad)
    monkeypatch.setenv("DUALARM_TICK_BUDGET", "0.002")
    assert dq.Controller(system).tick_budget == pytest.approx(2e-3)
    monkeypatch.setenv("DUALARM_TICK_BUDGET", "none")
    assert dq.Controller(system).tick_budget is None
    assert dq.Controller(system, tick_budget=1e-3).tick_budget == 1e-3  # an argument wins
    monkeypatch.setenv("DUALARM_TICK_BUDGET", "soon")
    with pytest.raises(dq.DualArmError, match="DUALARM_TICK_BUDGET"):
        dq.Controller(system)


def test_a_capped_daqp_answer_is_never_commanded(systems, monkeypatch):
    """DAQP stopped by its iteration cap (exit flag -4) returns a garbage iterate. It is never
    commanded: ProxSuite solves the QP again if the tick has time (named backends), else the
    controller stops safely and reports a timeout (a solver factory has no fallback)."""
    system = systems["dual_ur5_omni", "fixed"]
    q = system.neutral()
    # The impossible row takes DAQP a few iterations (its slack, then its bound): over a cap of 1.
    limits = [*_default_limits(), _Impossible()]
    ref = dq.Controller(system, limits=limits, collision=False, tick_budget=None)
    v_ref = ref.step(q)
    assert ref.last.iterations > 1
    monkeypatch.setattr(DaqpSolver, "__init__", _capped_daqp_init)
    ctrl = dq.Controller(system, limits=limits, collision=False, tick_budget=None)
    v = ctrl.step(q)
    assert ctrl.last.solver_ok and "iteration limit" in ctrl.last.message
    assert "proxsuite fallback" in ctrl.last.message and np.abs(v - v_ref).max() < 1e-6
    ctrl = dq.Controller(
        system, limits=limits, collision=False, tick_budget=None,
        solver=lambda n, ne, ni: DaqpSolver(n, ne, ni),
    )  # fmt: skip
    v = ctrl.step(q)
    # Out of iterations is out of time: the last command (zero, on a first tick) is held.
    assert ctrl.last.status == "deadline_hold" and "iteration limit" in ctrl.last.message
    assert np.all(v == 0.0)


_daqp_init = DaqpSolver.__init__


def _capped_daqp_init(self, *a, **k):
    _daqp_init(self, *a, **k)
    self.iter_cap = 1


def test_backend_statuses_say_what_the_caller_may_do():
    """``infeasible`` (proved: DAQP only), ``timeout`` (capped) and ``ok``, per backend."""
    H, g = np.eye(2), np.zeros(2)
    lo, hi = -np.ones(2), np.ones(2)
    E, e = np.array([[1.0, 0.0]]), np.array([5.0])
    x, status = make_solver("daqp", 2, 1, 0).solve(H, g, lo, hi, E, e)
    assert x is None and status.startswith("infeasible"), status
    s = make_solver("daqp", 2, 0, 1)
    s.iter_cap = 1
    C, cl, cu = np.array([[1.0, 1.0]]), np.array([0.5]), np.array([np.inf])
    x, status = s.solve(H, g + np.array([1.0, -3.0]), lo, hi, None, None, C, cl, cu)
    assert x is None and status.startswith("timeout") and s.iterations <= 1
    for name in SOLVERS:
        s = make_solver(name, 2, 0, 1)
        x, status = s.solve(H, g + np.array([1.0, -3.0]), lo, hi, None, None, C, cl, cu)
        assert status == "ok" and 0 < s.iterations < s.iter_cap, name
