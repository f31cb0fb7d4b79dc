"""Base against base: two boxes facing each other flat, on bases that turn.

The reproduction of issue 23, item 12: two xArm7s on differential-drive bases, a hand-over with
free bases. The bases' boxes met face to face; coal's one witness point on the face switched
corner to corner from tick to tick, the one damper row linearised there saw a yaw as free, and
the QP yawed the bases back and forth (+0.3 / -0.3 rad/s) while the pair closed to 60 mm of
penetration against d_s = 20 mm, every tick ``ok``. Now each box's vertical edges get rows
against the other box (:func:`dualarm_qp.collision_scene.box_edges`), and a tick that finds a pair
inside d_s by more than a millimetre says so (``collision_breach``).
"""

import math

import coal
import numpy as np
import pytest

import dualarm_qp as dq
from dualarm_qp.collision import CollisionModel
from dualarm_qp.control.controller import BREACH_TOLERANCE
from dualarm_qp.resources import robots_dir
from dualarm_qp.tools.scenario import load_scenario
from dualarm_qp.urdf import robot_data_dir

ERD = "package://example-robot-data/robots/xarm_description"
# A's tool 0.5 m ahead of its arm root and 0.25 m up, pointing at B (IK of the xArm7).
XARM_Q = [-0.3323, 0.2636, 0.34, 0.949, 3.1375, 0.8706, -0.0843]


def _xarm7_preset(tmp_path, gap: float = 0.24) -> str:
    """Two xArm7s on diff-drive bases facing each other, the tools ``gap`` apart."""
    arm = f"""urdf = "{ERD}/urdf/xarm7.urdf"
srdf = "{ERD}/srdf/xarm7.srdf"
ee_frame = "link_eef"
q_neutral = {XARM_Q}
base = "diff_drive"
base_urdf = "{robots_dir() / "mobile_base.urdf"}"
mount = {{ xyz = [0.0, 0.0, 0.35] }}
base_velocity = {{ linear = 0.5, angular = 1.0 }}"""
    text = f"""name = "xarm7_diff"
[robot_a]
{arm}
placement = [0.0, 0.0, 0.0]
[robot_b]
{arm}
placement = [{1.0 + gap}, 0.0, {math.pi}]
[collision]
d_s = 0.02
d_i = 0.10
"""
    path = tmp_path / "xarm7_diff.toml"
    path.write_text(text)
    return str(path)


def _handover(tmp_path, duration: float = 6.0) -> str:
    """handover_omni's targets (A's hand carried sideways at 1.5 m per 8.5 s, B's tool closing
    in along its axis) on the xArm7 pair: the diff-drive bases cannot move sideways, so they
    turn into each other."""
    text = f"""name = "handover_xarm7_diff"
system = "{_xarm7_preset(tmp_path)}"
base = "diff_drive"
dt = 0.002
duration = {duration}
[controller]
hierarchy = "weighted"
[relative]
[[relative.segments]]
type = "line"
start = 0.5
end = 3.5
to = [0.0, 0.0, -0.18]
[[relative.segments]]
type = "hold"
start = 3.5
end = {duration}
[reference]
[[reference.segments]]
type = "line"
start = 0.5
end = {duration}
to = [0.0, {1.5 * (duration - 0.5) / 8.5}, 0.0]
"""
    path = tmp_path / "handover.toml"
    path.write_text(text)
    return str(path)


needs_xarm = pytest.mark.skipif(
    robot_data_dir() is None,
    reason="example-robot-data is missing: pip install 'dualarm-qp[robots]'",
)


@needs_xarm
def test_turning_bases_in_a_handover_stay_out_of_d_s(tmp_path):
    """The reproduction: the bases meet face to face while they turn. The closest pair stays at
    d_s (within the breach tolerance), no tick reports a breach, and the yaw commands do not
    chatter (the broken rows flipped them about 2000 times in 5000 ticks)."""
    sc = load_scenario(_handover(tmp_path))
    run = next(iter(sc.run().runs.values()))
    m = run.metrics
    assert m["min_distance_mm"] is not None  # the bases did come within d_i
    assert m["min_distance_mm"] >= (0.02 - BREACH_TOLERANCE) * 1e3
    assert m["min_distance_mm"] < 25.0  # and they were pressed against d_s, not kept away
    assert m["ticks_inside_d_s"] == 0 and m["collision_breach_ticks"] == 0
    assert m["solver_failures"] == 0 and m["limit_violations"] == 0
    assert m["relative_position_max_mm"] < 1.0  # the hand-over itself is kept
    yaw = np.round(run.log.v[:, [1, 10]], 3)  # A.w_yaw, B.w_yaw
    flips = (np.diff(np.sign(yaw), axis=0) != 0).sum(axis=0)
    assert flips.max() < 50, flips


@pytest.fixture(scope="module")
def diff():
    return dq.load_system("dual_ur5_omni", base="diff_drive")


def _base_q(system, xb: float, yb: float, yaw_b: float, yaw_a: float = 0.0) -> np.ndarray:
    q = system.neutral()
    ia, ib = system.q_index_a[0], system.q_index_b[0]
    q[ia : ia + 3] = (0.0, 0.0, yaw_a)
    q[ib : ib + 3] = (xb, yb, yaw_b)
    return q


def test_base_boxes_are_checked_edge_by_edge(diff):
    """The box-box pair of the two bases is replaced by each box's four vertical edges against
    the other box, and the smallest of those is the boxes' own distance (coal's), for
    footprints apart at any yaw."""
    cm = CollisionModel(diff)
    base_pairs = [p for p in cm.pairs if {p.name1, p.name2} == {"A.base", "B.base"}]
    assert len(base_pairs) == 8
    assert all(cm.geoms[p.g1].edge != cm.geoms[p.g2].edge for p in base_pairs)
    c = cm.counts
    assert c["edges"] == 1
    dropped = ("rigid", "allowed_pairs", "adjacent", "srdf", "no_self", "edges", "touching_at_rest")
    assert c["all"] - sum(c[k] for k in dropped) == c["checked"] == len(cm.pairs)
    assert "1 box pair(s) checked edge by edge" in diff.describe()
    assert cm.kinds.count("edge") == 8  # four per box, no shape for a viewer to draw
    boxes = [g for g in range(cm.n_geom) if cm.kinds[g] == "box"]
    assert len(boxes) == 2
    ks = [cm.pairs.index(p) for p in base_pairs]
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(60):
        q = _base_q(
            diff, *rng.uniform((0.6, -0.5, -math.pi), (1.2, 0.5, math.pi)), rng.uniform(-1, 1)
        )
        shapes = cm.shapes(q)
        g1, g2 = (cm.geom.geometryObjects[b].geometry for b in boxes)
        T1, T2 = (
            coal.Transform3s(shapes[b].placement[:3, :3], shapes[b].placement[:3, 3]) for b in boxes
        )
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        d_box = coal.distance(g1, T1, g2, T2, req, res)
        if d_box <= 0.0:
            continue  # overlapping footprints: no corner-to-box minimum to compare
        d_edges = min(cm.exact(k) for k in ks)
        assert d_edges == pytest.approx(d_box, abs=1e-6)
        checked += 1
    assert checked > 20


def test_a_pair_inside_d_s_is_a_reported_breach_and_pushed_apart(diff):
    """Bases started 10 mm apart, one behind the other (d_s = 20 mm): the tick is
    ``collision_breach``, not ``ok``, names the pair and counts it, and the command separates
    the bases."""
    ctrl = dq.Controller(diff, dt=1e-3)
    q = _base_q(diff, -0.75, 0.0, 0.0)  # B behind A, boxes 0.74 m long: a 10 mm gap
    assert diff.min_distance(q)[0] == pytest.approx(0.01, abs=1e-6)
    ctrl.set_relative_target(diff.relative_pose(q))
    ctrl.set_reference_target(diff.reference_pose(q))
    v = ctrl.step(q)
    info = ctrl.last
    assert info.status == "collision_breach" and info.status != "ok"
    assert "collision breach" in info.message and "A.base - B.base" in info.message
    assert info.breaches == 1 and info.solver_ok
    q1 = diff.integrate(q, v, 1e-3)
    assert diff.min_distance(q1)[0] > diff.min_distance(q)[0]
    # Outside the tolerance the tick is as before.
    q_ok = _base_q(diff, -0.77, 0.0, 0.0)  # 30 mm
    ctrl.set_relative_target(diff.relative_pose(q_ok))
    ctrl.set_reference_target(diff.reference_pose(q_ok))
    ctrl.step(q_ok)
    assert ctrl.last.status != "collision_breach" and ctrl.last.breaches == 1
