"""Playing scenarios (dualarm_qp.tools.scenario): the log and metrics of a run, the CLI's
outputs, and every shipped scenario doing what it is for."""

import dataclasses
import json
import math

import numpy as np
import pytest

from dualarm_qp.resources import scenarios_dir
from dualarm_qp.tools import cli
from dualarm_qp.tools.scenario import STATUSES, Scenario

from tiny_scenario import TINY, write


# -- playback -------------------------------------------------------------------------------------
def test_library_run_log_and_metrics(tmp_path):
    sc = Scenario.load(write(tmp_path, TINY))
    res = sc.run()
    run = res["default"]
    log = run.log
    n = sc.ticks
    assert n == 50 and log.q.shape == (n, 12) and log.v.shape == (n, 12)
    np.testing.assert_allclose(log.t, np.arange(n) * 0.01)
    # The spin is imposed exactly in its window, and nowhere else.
    j = log.velocity_names.index("A.joint6")
    inside = (log.t >= 0.1 - 1e-9) & (log.t < 0.4 - 1e-9)
    np.testing.assert_allclose(log.v[inside, j], 0.5 * math.pi)
    assert log.imposed[inside, j].all() and not log.imposed[~inside, j].any()
    # q follows v through system.integrate.
    np.testing.assert_allclose(log.q[1], sc.system.integrate(log.q[0], log.v[0], 0.01))
    m = run.metrics
    for key in (
        "relative_position_rms_mm",
        "relative_position_max_mm",
        "relative_rotation_rms_deg",
        "reference_position_rms_mm",
        "reference_rotation_max_deg",
        "limit_violations",
        "solve_time_median_ms",
        "solve_time_p99_ms",
    ):
        assert m[key] is not None, key
    assert m["imposed_components"] == ["A.joint6"]
    # The reported error is the error of the logged state against the logged target.
    T = sc.system.relative_pose(log.q[20])
    assert abs(np.linalg.norm(T.translation - log.relative_target[20, :3])) == pytest.approx(
        log.relative_position_error[20], abs=1e-12
    )
    assert m["relative_position_max_mm"] < 1.0  # a slow 2 cm line, tracked
    assert set(np.unique(log.status)) <= set(range(len(STATUSES)))
    assert res.metrics["runs"]["default"] is m


def test_cli_run_writes_outputs(tmp_path, capsys):
    p = write(tmp_path, TINY)
    out = tmp_path / "out"
    assert cli.main(["run", str(p), "--out", str(out), "--quiet"]) == 0
    names = {f.name for f in out.iterdir()}
    assert {"metrics.json", "log-default.npz", "errors.png", "topview.png"} <= names
    assert "velocities-default.png" in names
    assert not [n for n in names if n.endswith(".tmp")]
    # Every output has the same permissions (metrics.json was once 0600 from its temp file).
    modes = {f.name: f.stat().st_mode & 0o777 for f in out.iterdir()}
    assert len(set(modes.values())) == 1, modes
    data = json.loads((out / "metrics.json").read_text())
    assert data["scenario"] == "tiny" and "default" in data["runs"]
    log = np.load(out / "log-default.npz")
    assert log["q"].shape == (50, 12) and list(log["velocity_names"])[5] == "A.joint6"
    assert (out / "errors.png").read_bytes()[:4] == b"\x89PNG"


# -- every shipped scenario -----------------------------------------------------------------------
# (dt, duration) overrides to keep the suite fast; None keeps the file's value.
SHORT = {
    "handover_omni": (0.004, None),
    "diffdrive_turn": (0.004, None),
    "joint_limit_stress": (0.004, None),
    "unreachable": (0.004, None),
    "strict_vs_weighted": (0.004, None),
    "paper_mobile": (0.002, 7.0),
    "handover_panda_ur5": (0.004, None),  # vendor robots: needs the robots extra
    "handover_bimanual": (0.004, None),  # one robot with two arms
    "handover_pr2": (0.004, None),  # one robot with two arms, vendor: the robots extra
}
PAPER = {"paper_spin0", "paper_spin1", "paper_spin3"}  # run by tests/tools/test_paper.py
HELD = {"held_box", "held_box_mobile"}  # MuJoCo: run by tests/plants/test_mujoco.py
GRASP = {"pick_handover"}  # MuJoCo contacts: run by tests/test_grasping.py


def test_every_shipped_scenario_is_tested():
    shipped = {p.stem for p in scenarios_dir().glob("*.toml")}
    assert shipped == set(SHORT) | PAPER | HELD | GRASP


@pytest.fixture(scope="module")
def shipped_runs():
    cache = {}

    def get(name):
        if name not in cache:
            sc = Scenario.load(name)
            dt, dur = SHORT[name]
            sc = dataclasses.replace(sc, dt=dt or sc.dt, duration=dur or sc.duration)
            cache[name] = sc.run()
        return cache[name]

    return get


# Bounds on the runs above (at SHORT's dt), from the measured figures (mm; each run
# of this file at 0fd913d, and again with TickMotion.weight forced to 0):
#   relative max, shipped second-order tick motion / first-order rows:
#     handover_omni 0.0012 / 0.026, handover_panda_ur5 0.00047 / 0.012,
#     handover_bimanual 0.0041 / 0.024, handover_pr2 0.00027 / 0.016, diffdrive_turn 0.025 / 0.088
#   reference max (the tick motion does not change it): 49.9, 19.2, 14.5, 9.8, 107.5; since the
#     bases' boxes are checked edge by edge (B's base now blocks A's turn instead of being
#     driven through), diffdrive_turn's is 176.4.
# Each relative bound sits 2-11x above its figure and at least 2x below the first-order rows'
# (a lost second-order tick motion fails); each reference bound 20% above its figure (the
# reference task trades against the relative one and the posture: a fifth worse is a
# regression to look at, not noise, as these runs are deterministic without a tick budget).
RELATIVE_MAX_MM = {
    "handover_omni": 0.006,
    "handover_panda_ur5": 0.003,
    "handover_bimanual": 0.01,
    "handover_pr2": 0.003,
    "diffdrive_turn": 0.05,
}
REFERENCE_MAX_MM = {
    "handover_omni": 60.0,
    "handover_panda_ur5": 23.0,
    "handover_bimanual": 17.5,
    "handover_pr2": 12.0,
    "diffdrive_turn": 212.0,
}


def _clean(m):
    assert m["limit_violations"] == 0, m["violating_components"]
    assert m["solver_failures"] == 0, m["status_counts"]
    assert m["collision_breach_ticks"] == 0, m["min_distance_mm"]


def test_handover_omni(shipped_runs):
    m = shipped_runs("handover_omni")["default"].metrics
    _clean(m)
    assert m["relative_position_max_mm"] < RELATIVE_MAX_MM["handover_omni"]
    assert m["base_a_travel_m"] > 0.5 and m["base_b_travel_m"] > 0.5  # both bases drove
    assert m["reference_position_max_mm"] < REFERENCE_MAX_MM["handover_omni"]


def test_handover_panda_ur5(shipped_runs):
    from dualarm_qp.urdf import robot_data_dir

    if robot_data_dir() is None:
        pytest.skip("example-robot-data is missing: pip install 'dualarm-qp[robots]'")
    m = shipped_runs("handover_panda_ur5")["default"].metrics
    _clean(m)
    assert m["relative_position_max_mm"] < RELATIVE_MAX_MM["handover_panda_ur5"]
    assert m["base_a_travel_m"] > 0.2 and m["base_b_travel_m"] > 0.2  # both bases drove
    assert m["reference_position_max_mm"] < REFERENCE_MAX_MM["handover_panda_ur5"]


@pytest.mark.parametrize("name", ["handover_bimanual", "handover_pr2"])
def test_one_robot_hand_overs(shipped_runs, name):
    from dualarm_qp.urdf import robot_data_dir

    if name == "handover_pr2" and robot_data_dir() is None:
        pytest.skip("example-robot-data is missing: pip install 'dualarm-qp[robots]'")
    res = shipped_runs(name)["default"]
    m = res.metrics
    _clean(m)
    assert m["relative_position_max_mm"] < RELATIVE_MAX_MM[name] and m["task_unmet_ticks"] == 0
    assert m["base_a_travel_m"] > 0.3  # the shared base carried A's end-effector
    assert m["reference_position_max_mm"] < REFERENCE_MAX_MM[name]
    q = res.log.q
    lift = 3  # [base x, y, yaw, torso lift, ...]
    assert q[:, lift].max() - q[:, lift].min() > 0.02  # and the lift moved


def test_diffdrive_turn(shipped_runs):
    res = shipped_runs("diffdrive_turn")["default"]
    m = res.metrics
    _clean(m)
    assert m["base_a_yaw_change_deg"] > 45.0  # it had to turn
    assert m["relative_position_max_mm"] < RELATIVE_MAX_MM["diffdrive_turn"]
    # Backing through the turn with non-holonomic bases and collision avoidance on, A's
    # end-effector follows the 1 m arc to within 0.18 m (88 mm RMS at full length): where
    # the bases' boxes meet, B's base blocks A's turn. (Before the boxes were checked corner
    # by corner, the bases drove 230 mm into each other here, every tick "ok", and A tracked
    # to 48 mm RMS.)
    assert m["reference_position_max_mm"] < REFERENCE_MAX_MM["diffdrive_turn"]
    assert m["min_distance_mm"] >= 19.0 and m["ticks_inside_d_s"] == 0
    assert m["collision_breach_ticks"] == 0
    # Non-holonomic: no sideways motion of either base.
    for base in (res.log.base_a, res.log.base_b):
        d = np.diff(base[:, :2], axis=0)
        yaw = base[:-1, 2] + 0.5 * np.diff(base[:, 2])  # chord direction of an arc
        lateral = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        assert np.abs(lateral).max() < 1e-9


def test_joint_limit_stress(shipped_runs):
    res = shipped_runs("joint_limit_stress")["default"]
    m = res.metrics
    _clean(m)
    assert m["task_unmet"]  # the roll asked for more than the wrists have
    assert m["max_velocity_fraction"] == pytest.approx(1.0, abs=1e-6)  # velocity limits bound
    sys_ = Scenario.load("joint_limit_stress").system
    lo, hi = sys_.position_limits()
    margin = np.minimum(res.log.q - lo, hi - res.log.q)[:, np.isfinite(lo)]
    assert margin.min() >= -1e-9 and margin.min() < 0.05  # a position limit was reached


def test_unreachable(shipped_runs):
    m = shipped_runs("unreachable")["default"].metrics
    _clean(m)
    assert m["task_unmet"] and m["task_unmet_ticks"] > 100
    assert m["final_relative_position_mm"] > 300.0  # it cannot get there ...
    # ... but keeps the tool facing A (collision rows, on by default, take a little of the
    # arms' freedom as they stretch past their bases: 11 deg at the worst tick)
    assert m["relative_rotation_max_deg"] < 15.0


def test_strict_vs_weighted(shipped_runs):
    res = shipped_runs("strict_vs_weighted")
    s, w = res["strict"].metrics, res["weighted"].metrics
    _clean(s)
    _clean(w)
    assert s["hierarchy"] == "strict" and w["hierarchy"] == "weighted"
    # Strict priority keeps the relative task at least as well and gives the reference less.
    # Over the run (RMS): the worst tick is strict's, where the over-reaching reference drives
    # A's stretched elbow to bang-bang between its velocity limits, and both hierarchies stay
    # within 0.001 deg there. (With first-order rows, weighted's discretisation error was 8x
    # strict's and ruled the maximum too.)
    assert s["relative_rotation_rms_deg"] < w["relative_rotation_rms_deg"]
    assert s["relative_position_rms_mm"] < w["relative_position_rms_mm"]
    assert max(s["relative_rotation_max_deg"], w["relative_rotation_max_deg"]) < 1e-3
    assert s["reference_position_max_mm"] > w["reference_position_max_mm"]
    assert s["relative_position_max_mm"] < 0.5 and w["relative_position_max_mm"] < 0.5


def test_paper_mobile(shipped_runs):
    res = shipped_runs("paper_mobile")
    ex, pr = res["exact"], res["paper"]
    _clean(ex.metrics)
    _clean(pr.metrics)
    assert ex.metrics["imposed_components"] == [
        "A.vx",
        "A.vy",
        "A.w_yaw",
        "B.vx",
        "B.vy",
        "B.w_yaw",
    ]
    assert ex.metrics["relative_position_max_mm"] < 0.05
    t = pr.log.t
    before = (t > 1.0) & (t < 5.0)  # driving straight: eq. (13) is exact for translations
    after = t > 5.5  # turning: its base-yaw columns are wrong
    e = pr.log.relative_position_error * 1e3
    assert e[before].max() < 0.05
    assert e[after].max() > 100 * ex.metrics["relative_position_max_mm"]
    assert e[after].max() > 5.0


# -- the file and the scenario that plays it ------------------------------------------------------
def test_load_gives_a_scenario_that_stays_one(tmp_path):
    """``Scenario`` is the ``ScenarioFile`` that runs: loading, ``dataclasses.replace`` and
    ``with_plant`` all give back a ``Scenario`` (a ``ScenarioFile`` alone has no ``run``)."""
    import dualarm_qp as dq
    from dualarm_qp.tools.scenario import load_scenario
    from dualarm_qp.tools.scenario_file import ScenarioFile

    p = write(tmp_path, TINY)
    assert dq.Scenario is Scenario
    sc = Scenario.load(p)
    assert type(sc) is Scenario and type(load_scenario(p)) is Scenario
    assert type(dataclasses.replace(sc, duration=0.1)) is Scenario
    assert type(sc.with_plant("kinematic", {})) is Scenario
    plain = ScenarioFile.load(p)
    assert type(plain) is ScenarioFile and not hasattr(plain, "run")
    assert [f.name for f in dataclasses.fields(plain)] == [f.name for f in dataclasses.fields(sc)]
    assert (plain.ticks, plain.spins, plain.variants) == (sc.ticks, sc.spins, sc.variants)
