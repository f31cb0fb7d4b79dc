"""Property-based tests (hypothesis) over the library API.

Each example draws a system (both presets x every base type), a configuration (inside the
limits, on them, or slightly outside), a relative target (near, far, rotated by up to pi) and
optionally a reference target and an imposed joint velocity, a hierarchy, a solver, a period
and the optional acceleration limit, then runs a few ticks. For every draw:

- ``step()`` returns finite velocities within the velocity limits (except a component imposed
  with ``set_joint_velocity``, which overrides its limits by design);
- integrated positions never leave the limits when the robot started inside them, and move
  back in (never further out) when it started outside;
- the QP never fails: the hard relative task is slack-relaxed and the bounds are never empty,
  so a solver failure on valid input is a bug (a failure is still a safe stop, checked too);
- only non-finite input raises, always a ValueError naming the argument, and after a rejected
  target the controller keeps tracking the last valid one.

The drawn controllers run without collision avoidance (``collision=False``): uniform random
joint angles put the arms into each other often, and that is the collision limit's job
(with it on, this search finds PROXQP_PRIMAL_INFEASIBLE ticks; see tests/control/test_faults.py).

Examples are derandomized, so a failure reproduces run after run. The default run draws 50
examples per test; set ``DUALARM_PROPERTY_EXAMPLES=1000`` for a long search, and
``DUALARM_PROPERTY_SOLVERS=proxsuite,daqp`` to draw from fewer backends.
"""

import os

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dualarm_qp as dq
from dualarm_qp.robot import BASE_TYPES

PRESETS = tuple(  # bundled two-robot presets (one robot with two arms: test_one_robot.py)
    p["name"] for p in dq.preset_info() if p["extra"] is None and not p["one_robot"]
)
KEYS = [(p, b) for p in PRESETS for b in BASE_TYPES]
SOLVERS = tuple(os.environ.get("DUALARM_PROPERTY_SOLVERS", "proxsuite,osqp,daqp").split(","))
MAX_ARM = 7  # the largest arm shipped (SRS7)
# Positions: a step that reaches a limit may overshoot it by rounding only.
POSITION_TOL = 1e-12

SETTINGS = settings(
    max_examples=int(os.environ.get("DUALARM_PROPERTY_EXAMPLES", "50")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

unit = st.floats(0.0, 1.0)
unit_vectors = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


@st.composite
def configurations(draw, system, kinds=("inside", "on", "outside")):
    """(q, kind): arm joints inside, on, or slightly outside their limits; bases anywhere."""
    lo, hi = system.position_limits()
    kind = draw(st.sampled_from(kinds))
    q = system.neutral()
    arm = np.flatnonzero(np.isfinite(lo))
    u = np.array(draw(st.lists(unit, min_size=len(arm), max_size=len(arm))))
    q[arm] = lo[arm] + u * (hi[arm] - lo[arm])
    if kind != "inside":
        picked = draw(st.lists(st.sampled_from(arm.tolist()), min_size=1, max_size=4))
        for j in picked:
            upper = draw(st.booleans())
            beyond = draw(st.floats(1e-6, 0.1)) if kind == "outside" else 0.0
            q[j] = hi[j] + beyond if upper else lo[j] - beyond
    for sl, robot in ((system.q_base_a, system.robot_a), (system.q_base_b, system.robot_b)):
        if robot.base.nq:
            dx, dy = draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3))
            q[sl] += [dx, dy, draw(st.floats(-np.pi, np.pi))]
    return q, kind


def rotation(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float)
    return pin.exp3(axis / np.linalg.norm(axis) * angle)


@st.composite
def poses_near(draw, T: pin.SE3):
    """A pose near (up to 5 cm) or far (0.3-3 m) from T, rotated by up to pi."""
    far = draw(st.booleans())
    dist = draw(st.floats(0.3, 3.0)) if far else draw(st.floats(0.0, 0.05))
    d = np.asarray(draw(unit_vectors))
    angle = draw(st.floats(0.0, np.pi))
    R = T.rotation @ rotation(draw(unit_vectors), angle)
    return pin.SE3(R, T.translation + dist * d / np.linalg.norm(d))


@st.composite
def scenarios(draw, systems, hierarchy, kinds=("inside", "on", "outside"), acceleration=None):
    key = draw(st.sampled_from(KEYS))
    system = systems[key]
    q, kind = draw(configurations(system, kinds))
    ctrl = dq.Controller(
        system,
        dt=draw(st.sampled_from([1e-3, 5e-3, 1e-2])),
        hierarchy=hierarchy,
        solver=draw(st.sampled_from(SOLVERS)),
        acceleration_limit=draw(st.booleans()) if acceleration is None else acceleration,
        # Random configurations are often in self-collision; the collision limit is
        # tested on its own (tests/test_collision.py, tests/control/test_faults.py).
        collision=False,
        # The properties are about the answers; the deadline is tested on its own
        # (tests/control/test_bounded_tick.py), and a hypothesis run is not a real-time loop.
        tick_budget=None,
    )
    ctrl.set_relative_target(draw(poses_near(system.relative_pose(q))))
    if draw(st.booleans()):
        ctrl.set_reference_target(draw(poses_near(system.reference_pose(q))))
    imposed = None
    if draw(st.integers(0, 4)) == 0:  # now and then, the paper's spinning joint
        names = [n for n in system.velocity_names if ".joint" in n]
        imposed = system.velocity_names.index(draw(st.sampled_from(names)))
        vmax = system.velocity_limits()[1][imposed]
        ctrl.set_joint_velocity(imposed, draw(st.floats(-vmax, vmax)))
    return key, system, ctrl, q, kind, imposed


def run_and_check(system, ctrl, q, kind, imposed, ticks=25, back_in=False):
    """Run ``ticks`` ticks from ``q`` checking the properties; True if the "back inside" one
    was checked (an outside start without the acceleration limit; ``back_in`` runs the ticks
    it needs)."""
    lo, hi = system.position_limits()
    vlo, vhi = system.velocity_limits()
    free_v = np.ones(system.nv, dtype=bool)
    free_q = np.ones(system.nq, dtype=bool)
    if imposed is not None:
        free_v[imposed] = False
        # The imposed joint's position: v index -> q index (arm joints are 1:1, offset by
        # the difference of base nq and nv).
        j = imposed + (system.robot_a.base.nq - system.robot_a.base.nv)
        if imposed >= system.robot_a.nv:
            j += system.robot_b.base.nq - system.robot_b.base.nv
        free_q[j] = False
    outside0 = np.maximum(np.maximum(lo - q, q - hi), 0.0)
    outside = outside0.copy()
    # From outside, each tick corrects the whole violation, capped at the velocity limit: back
    # in after ``due`` ticks at the slowest joint's limit (one more for rounding). The
    # acceleration limit, when drawn, slows the first ticks, and the check is skipped.
    need = outside0[free_q].max() / vhi[np.isfinite(vhi)].min()
    due = int(np.ceil(need / ctrl.dt)) + 1
    check = kind == "outside" and ctrl.acceleration is None
    if check and back_in:
        ticks = max(ticks, due + 3)
    checked = False
    for k in range(ticks):
        v = ctrl.step(q)
        assert ctrl.last.status not in ("solver_failed", "solver_timeout"), ctrl.last.message
        assert v.shape == (system.nv,)
        assert np.all(np.isfinite(v))
        assert np.all(v[free_v] <= vhi[free_v]) and np.all(v[free_v] >= vlo[free_v])
        q = system.integrate(q, v, ctrl.dt)
        now = np.maximum(np.maximum(lo - q, q - hi), 0.0)
        # Inside stays inside; outside never moves further out.
        assert np.all(now[free_q] <= outside[free_q] + POSITION_TOL)
        outside = np.minimum(outside, now)
        if check and k + 1 >= due:
            # A correction of only part of the violation per tick (the gain's) is still out.
            assert np.all(now[free_q] <= POSITION_TOL), (k, due, now[free_q].max())
            checked = True
    return checked


@pytest.mark.parametrize("hierarchy", ["weighted"])
@SETTINGS
@given(data=st.data())
def test_random_draws_hold_every_limit(systems, hierarchy, data):
    _, system, ctrl, q, kind, imposed = data.draw(scenarios(systems, hierarchy))
    run_and_check(system, ctrl, q, kind, imposed)


@SETTINGS
@given(data=st.data())
def test_random_draws_hold_every_limit_strict(systems, data):
    _, system, ctrl, q, kind, imposed = data.draw(scenarios(systems, "strict"))
    run_and_check(system, ctrl, q, kind, imposed)


NONFINITE = st.sampled_from([np.nan, np.inf, -np.inf])


@SETTINGS
@given(data=st.data())
def test_only_nonfinite_input_raises_and_the_last_target_is_kept(systems, data):
    key = data.draw(st.sampled_from(KEYS))
    system = systems[key]
    q, _ = data.draw(configurations(system))
    q = np.clip(q, *system.position_limits())
    ctrl = dq.Controller(system, dt=1e-2, solver=data.draw(st.sampled_from(SOLVERS)))
    good = data.draw(poses_near(system.relative_pose(q)))
    ctrl.set_relative_target(good)  # valid input: never raises
    ctrl.step(q)
    kept = pin.SE3(ctrl.relative_task.target.goal)
    what = data.draw(st.sampled_from(["translation", "rotation", "twist", "reference", "q"]))
    bad_value = data.draw(NONFINITE)
    index = data.draw(st.integers(0, 8))
    with pytest.raises(ValueError) as info:
        if what == "translation":
            bad = pin.SE3(good)
            p = bad.translation.copy()
            p[index % 3] = bad_value
            bad.translation = p
            ctrl.set_relative_target(bad)
        elif what == "rotation":
            bad = pin.SE3(good)
            R = bad.rotation.copy()
            R.flat[index] = bad_value
            bad.rotation = R
            ctrl.set_relative_target(bad)
        elif what == "twist":
            tw = np.zeros(6)
            tw[index % 6] = bad_value
            ctrl.set_relative_target(good, twist=tw)
        elif what == "reference":
            bad = pin.SE3(system.reference_pose(q))
            p = bad.translation.copy()
            p[index % 3] = bad_value
            bad.translation = p
            ctrl.set_reference_target(bad)
        else:
            q_bad = q.copy()
            q_bad[index % system.nq] = bad_value
            ctrl.step(q_bad)
    msg = str(info.value)
    assert isinstance(info.value, dq.DualArmError)
    assert "non-finite" in msg or "NaN" in msg, msg
    expected_name = {"twist": "twist", "q": "q", "reference": "T02"}.get(what, "T23")
    assert f"'{expected_name}'" in msg, msg
    # The rejected input changed nothing: same goal, and the controller keeps going.
    assert ctrl.relative_task.target.goal.isApprox(kept, 0.0)
    for _ in range(3):
        v = ctrl.step(q)
        assert np.all(np.isfinite(v))
        q = system.integrate(q, v, ctrl.dt)


def test_target_rotated_by_exactly_pi_is_finite(systems):
    """log6 is not unique at pi: the rows must still be finite and the arm must move."""
    system = systems["dual_ur5_omni", "fixed"]
    for axis in np.eye(3):
        ctrl = dq.Controller(system, dt=1e-2)
        q = system.neutral()
        T = system.relative_pose(q)
        ctrl.relative_task.target.max_speed = None
        ctrl.set_relative_target(pin.SE3(T.rotation @ rotation(axis, np.pi), T.translation))
        errs = []
        for _ in range(100):
            v = ctrl.step(q)
            assert np.all(np.isfinite(v)) and np.all(np.isfinite(ctrl.problem.M))
            q = system.integrate(q, v, 1e-2)
            errs.append(ctrl.last.relative_rotation_error)
        assert errs[-1] < errs[0] - 1.0, (axis, errs[0], errs[-1])


# The draws above start outside their limits in a third of the examples, and their 25 ticks
# rarely give the time to get back (measured: the check ran in 1 of 50 weighted and 0 of 50
# strict examples). These start outside by construction, without the acceleration limit, and
# run the ticks the return needs, so every example checks it.
@pytest.mark.parametrize("hierarchy", ["weighted", "strict"])
@SETTINGS
@given(data=st.data())
def test_random_starts_outside_come_back_inside(systems, hierarchy, data):
    _, system, ctrl, q, kind, imposed = data.draw(
        scenarios(systems, hierarchy, kinds=("outside",), acceleration=False)
    )
    assert run_and_check(system, ctrl, q, kind, imposed, back_in=True)
