"""The input stream's arbiter (dualarm_qp.teleop.arbiter): who moves what and how.

End to end, a device process drives a teleop loop ticked by the test (tests/input_harness.py):
engage without a jump, re-clutch, deadman, stale input, a base target, two devices at once, the
gizmo taking a target and a device taking it back. Alone, on a fake controller that logs its
calls: twists and their frames, pose frames, bases, the stale hold, ownership on a clutch edge,
a refused goal, superseded messages, the bounded clutch memory, and the speed limits. Every
wait is bounded; no assertion is on a duration.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pinocchio as pin
import pytest

from dualarm_qp.errors import DualArmError
from dualarm_qp.teleop.arbiter import InputArbiter, compose_base, compose_pose
from dualarm_qp.teleop.messages import InputMessage, se3_from7, se3_to7
from dualarm_qp.teleop.options import base_task

from input_harness import ee, make_loop, pose, receive, ref, rel, run, sender, settle, status

pytestmark = pytest.mark.timeout(300)


# -- engage, re-clutch, deadman, stale: end to end -------------------------------------------------
def test_engage_without_jump_follow_and_reclutch(loop):
    server = loop.server
    with sender(server) as send:
        before = run(loop, 200)
        assert before < 1e-9  # at rest before anything is sent
        rel0 = rel(loop)
        # Engage with the device 3 m away and turned: the goal is the target's goal, not that.
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        jump = run(loop, 400, receive(server, 1))
        assert jump < 1e-6, f"engaging moved an end point by {jump:.2e} m"
        st = status(loop, "relative")
        assert (st.owner, st.state, st.mode) == ("hand", "following", "pose")
        # The device moves 5 cm along x of its fixed frame = {2}'s axes: {3} follows in {2}.
        send(op="pose", device="hand", target="relative", values=pose(x=0.05), clutch=True)
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.05, 0, 0], atol=1e-4)
        # Disengage, move the device a long way, engage again: no jump.
        send(op="pose", device="hand", target="relative", values=pose(x=0.05), clutch=False)
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.3, 0.2), clutch=False)
        moved = run(loop, 300, receive(server, 2))
        assert moved < 1e-6
        st = status(loop, "relative")
        assert (st.owner, st.state, st.reason) == ("hand", "hold", "disengaged")
        rel1 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.3, 0.2))
        jump = run(loop, 400, receive(server, 1))
        assert jump < 1e-6, f"re-engaging moved an end point by {jump:.2e} m"
        # Only the motion since the re-engage counts: 2 cm, not the 0.5 m moved while off.
        send(op="pose", device="hand", target="relative", values=pose(0.55, 0.32, 0.2))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel1, [0, 0.02, 0], atol=1e-4)
    lat = loop.latency
    assert lat.count("transport") >= 5  # every accepted message
    used = lat.count("wait")
    assert used >= 4 and lat.count("tick") == used == lat.count("total")
    assert (lat.samples("wait") >= 0).all() and (lat.samples("tick") >= 0).all()


def test_deadman_release_holds_then_reanchors(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # Deadman released while the device moves on: the goal holds still.
        send(op="pose", device="hand", target="relative", values=pose(y=0.1), deadman=False)
        send(op="pose", device="hand", target="relative", values=pose(y=0.2), deadman=False)
        moved = run(loop, 600, receive(server, 2))
        assert moved < 1e-6
        st = status(loop, "relative")
        assert (st.state, st.reason) == ("hold", "deadman released")
        # Pressed again: anchored where the device is now, so no jump, then only new motion.
        send(op="pose", device="hand", target="relative", values=pose(y=0.2))
        assert run(loop, 400, receive(server, 1)) < 1e-6
        send(op="pose", device="hand", target="relative", values=pose(y=0.2, z=0.03))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0, 0, 0.03], atol=1e-4)


def test_twist_moves_while_engaged_and_deadman_release_holds(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        tw = [0.02, 0, 0, 0, 0, 0]  # m/s along {2}'s x
        send(op="twist", device="mouse", target="relative", values=tw)
        run(loop, 250, receive(server, 1))  # 0.25 s of control time: the goal moves 5 mm
        send(op="twist", device="mouse", target="relative", values=tw, deadman=False)
        run(loop, 1, receive(server, 1))
        settle(loop)
        assert status(loop, "relative").reason == "deadman released"
        np.testing.assert_allclose(rel(loop) - rel0, [0.02 * 0.25, 0, 0], atol=2e-4)
        # Held: the twist keeps coming with the deadman released, nothing moves.
        send(op="twist", device="mouse", target="relative", values=tw, deadman=False)
        assert run(loop, 500, receive(server, 1)) < 1e-6


def test_stale_input_holds_and_says_so():
    loop = make_loop(stale=0.2)
    server = loop.server

    def run_from(msgs, n):
        """``n`` ticks timed from the arrival of ``msgs`` (their ``received`` stamp), not by the
        wall clock: a round trip to the sender process that takes longer than ``stale`` on a
        loaded machine cannot make the device stale between its messages."""
        t0 = msgs[-1].received
        x0, worst = ee(loop), 0.0
        for k in range(n):
            loop.step(messages=msgs if k == 0 else [], now=t0 + k * loop.dt)
            worst = max(worst, float(np.abs(ee(loop) - x0).max()))
        return worst

    try:
        with sender(server) as send:
            rel0 = rel(loop)
            send(op="pose", device="vr", target="relative", values=pose(), clutch=True)
            run_from(receive(server, 1), 5)
            send(op="pose", device="vr", target="relative", values=pose(x=0.02), clutch=True)
            last = receive(server, 1)
            run_from(last, 5)
            # Longer than stale after the last message (a lower bound: later is as good), with
            # nothing arriving meanwhile; the clock stays the real one from here on.
            while time.monotonic() < last[-1].received + 0.5:
                time.sleep(0.05)
            loop.step(messages=[])
            st = status(loop, "relative")
            assert st.state == "hold" and st.reason.startswith("stale: nothing from vr for")
            assert "relative: vr hold (stale" in loop.status_line()
            settle(loop)  # the goal held is the last one the device sent
            np.testing.assert_allclose(rel(loop) - rel0, [0.02, 0, 0], atol=1e-4)
            # The tracking comes back with the device elsewhere: anchored again, no jump.
            send(op="pose", device="vr", target="relative", values=pose(x=0.4), clutch=True)
            jump = run_from(receive(server, 1), 3)
            assert jump < 1e-6
            assert status(loop, "relative").state == "following"
    finally:
        loop.close()


def test_a_base_target_on_mobile_bases():
    loop = make_loop(base="omni")
    server = loop.server
    try:
        run(loop, 20)
        qs = loop.system.bases[0][1]
        xy0 = loop.plant.read()[0][qs].copy()
        assert loop.targets == ("relative", "reference", "base_a", "base_b")
        with sender(server) as send:
            send(op="pose", device="pad", target="base_a", values=[7.0, -3.0, 1.0])
            assert run(loop, 300, receive(server, 1)) < 1e-6
            send(op="pose", device="pad", target="base_a", values=[7.1, -3.0, 1.0])
            run(loop, 1, receive(server, 1))
            run(loop, 4000)
        # 10 cm along the world's x (the base task, gain 2/s, weighted against the bases'
        # regularisation: within a mm after 4 s)
        np.testing.assert_allclose(loop.plant.read()[0][qs] - xy0, [0.1, 0, 0], atol=2e-3)
        goal = base_task(loop.controller).goals[0]
        np.testing.assert_allclose(goal - xy0, [0.1, 0, 0], atol=1e-12)  # exactly the device's
        assert status(loop, "base_a").owner == "pad"
    finally:
        loop.close()


# -- two devices, and the gizmo --------------------------------------------------------------------
def test_two_devices_command_the_two_targets_at_once(loop):
    server = loop.server
    with sender(server) as send:
        rel0, ref0 = rel(loop), ref(loop)
        ref_goal0 = loop.controller.reference_task.target.goal.translation.copy()
        send(op="pose", device="left", target="relative", values=pose(), clutch=True)
        send(op="pose", device="right", target="reference", values=pose(), clutch=True)
        assert run(loop, 300, receive(server, 2)) < 1e-6
        send(op="pose", device="left", target="relative", values=pose(x=0.03))
        send(op="pose", device="right", target="reference", values=pose(z=0.03))
        run(loop, 1, receive(server, 2))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.03, 0, 0], atol=1e-4)
        # The reference goal moved 3 cm up the world's z; the weighted QP trades the last
        # fraction of a mm of it for the posture task.
        ref_goal = loop.controller.reference_task.target.goal.translation
        np.testing.assert_allclose(ref_goal - ref_goal0, [0, 0, 0.03], atol=1e-12)
        np.testing.assert_allclose(ref(loop) - ref0, [0, 0, 0.03], atol=1e-3)
        st = loop.arbiter.status()
        assert (st["relative"].owner, st["relative"].state) == ("left", "following")
        assert (st["reference"].owner, st["reference"].state) == ("right", "following")
        line = loop.status_line()
        assert "relative: left following pose" in line and "reference: right following" in line


def test_the_gizmo_takes_a_target_and_a_device_takes_it_back(loop):
    server = loop.server
    with sender(server) as send:
        rel0 = rel(loop)
        send(op="pose", device="hand", target="relative", values=pose(), clutch=True)
        run(loop, 10, receive(server, 1))
        # A drag starts in the browser: the viewer takes the target and sets its goals.
        loop.arbiter.take("relative", source="gizmo")
        goal = loop.controller.relative_task.target.goal
        gizmo = goal.translation + np.array([0, 0.02, 0])
        loop.ctrl.set_relative_target(pin.SE3(goal.rotation, gizmo))
        # The device, clutch still held, moves: ignored, the gizmo has it.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0, 0.02, 0], atol=1e-4)
        st = status(loop, "relative")
        assert (st.owner, st.state) == ("gizmo", "external")
        assert loop.arbiter.counters()["ignored"]["relative"] == 1
        # Re-clutching takes it back, anchored to the gizmo's goal: no jump.
        send(op="pose", device="hand", target="relative", values=pose(x=0.1), clutch=False)
        send(op="pose", device="hand", target="relative", values=pose(x=0.1))
        assert run(loop, 400, receive(server, 2)) < 1e-6
        assert status(loop, "relative").owner == "hand"
        send(op="pose", device="hand", target="relative", values=pose(x=0.11))
        run(loop, 1, receive(server, 1))
        settle(loop)
        np.testing.assert_allclose(rel(loop) - rel0, [0.01, 0.02, 0], atol=1e-4)


# -- the arbiter alone -----------------------------------------------------------------------------
class FakeController:
    """Logs the setter calls; its goals are what ``goal_of`` reads."""

    def __init__(self):
        self.calls: list[tuple] = []
        self.goals = {
            "relative": pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.24])),
            "reference": pin.SE3(pin.rpy.rpyToMatrix(0, 0, math.pi / 2), np.array([0.5, 0, 0.7])),
            "base_a": np.array([1.0, 2.0, math.pi / 2]),
            "base_b": np.array([0.0, 0.0, 0.0]),
        }
        self.refuse = False

    def set_relative_target(self, T, twist=None):
        self._set("relative", T, twist)

    def set_reference_target(self, T, twist=None):
        self._set("reference", T, twist)

    def set_base_goal(self, i, goal):
        self._set(("base_a", "base_b")[i], np.array(goal), None)

    def _set(self, target, goal, twist):
        if self.refuse:
            raise DualArmError("argument 'T23' has a rotation that is not orthonormal")
        self.calls.append((target, goal, None if twist is None else np.array(twist)))
        self.goals[target] = goal


def arbiter(**kw):
    c = FakeController()
    return c, InputArbiter(c, lambda t: c.goals[t], dt=1e-3, **kw)


def message(device="d", target="relative", t=0.0, session=1, **kw) -> InputMessage:
    kw.setdefault("clutch", True)
    kw.setdefault("deadman", True)
    if "pose" not in kw and "twist" not in kw:
        kw["twist"] = (0.0,) * (3 if target.startswith("base") else 6)
    return InputMessage(device, target, session, 0, time.time(), received=t, **kw)


def test_arbiter_twist_integrates_with_feed_forward_and_clips():
    c, arb = arbiter(speed_limits={"relative": (0.5, 2.0)})
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0), t=0.0))
    for k in range(100):
        arb.update(now=k * 1e-3)
    target, goal, twist = c.calls[-1]
    assert target == "relative" and len(c.calls) == 100
    np.testing.assert_allclose(goal.translation, [0.1 * 0.1, 0, 0.24], atol=1e-12)
    np.testing.assert_allclose(twist, [0.1, 0, 0, 0, 0, 0])
    # Too fast: clipped to the target's speed limits, each half by its norm.
    arb.offer(message(twist=(3.0, 4.0, 0, 0, 0, 10.0), t=0.1))
    arb.update(now=0.1)
    np.testing.assert_allclose(c.calls[-1][2], [0.3, 0.4, 0, 0, 0, 2.0])


def test_arbiter_twist_in_the_targets_own_axes():
    c, arb = arbiter()
    # The reference goal is turned 90 deg about z: its own x is the world's y.
    arb.offer(message(target="reference", twist=(0.1, 0, 0, 0, 0, 0), frame="target"))
    for k in range(10):
        arb.update(now=k * 1e-3)
    np.testing.assert_allclose(c.calls[-1][1].translation, [0.5, 0.1 * 0.01, 0.7], atol=1e-12)
    np.testing.assert_allclose(c.calls[-1][2], [0, 0.1, 0, 0, 0, 0], atol=1e-12)


def test_arbiter_pose_frames():
    g0 = pin.SE3(pin.rpy.rpyToMatrix(0, 0, math.pi / 2), np.array([1.0, 0, 0]))
    d0 = pin.SE3(pin.rpy.rpyToMatrix(0.3, 0, 0), np.array([5.0, 5, 5]))
    step = pin.SE3(pin.rpy.rpyToMatrix(0, 0.1, 0), np.array([0.1, 0, 0]))
    d1 = d0 * step  # the device moved 10 cm along its own x and pitched
    same = compose_pose(g0, d0, d0, "parent")
    assert np.allclose(same.homogeneous, g0.homogeneous, atol=1e-15)
    t = compose_pose(g0, d0, d1, "target")
    assert np.allclose(t.homogeneous, (g0 * step).homogeneous, atol=1e-12)
    p = compose_pose(g0, d0, d1, "parent")
    np.testing.assert_allclose(p.translation, g0.translation + d1.translation - d0.translation)
    np.testing.assert_allclose(p.rotation, d1.rotation @ d0.rotation.T @ g0.rotation)
    # Bases: planar.
    step = np.array([0.1, 0, 0.2])
    b = compose_base(np.array([1.0, 2, math.pi / 2]), np.zeros(3), step, "target")
    np.testing.assert_allclose(b, [1.0, 2.1, math.pi / 2 + 0.2], atol=1e-12)
    b = compose_base(np.array([1.0, 2, 3.1]), np.zeros(3), step, "parent")
    np.testing.assert_allclose(b, [1.1, 2.0, 3.3 - 2 * math.pi], atol=1e-12)
    T = se3_from7(se3_to7(g0))
    assert np.allclose(T.homogeneous, g0.homogeneous)


def test_arbiter_bases_pose_and_twist():
    c, arb = arbiter(speed_limits={"base_a": (0.5, 1.0)})
    arb.offer(message(target="base_a", pose=(5.0, 5.0, 0.0)))
    arb.update(now=0.0)
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.0, math.pi / 2])  # no jump
    arb.offer(message(target="base_a", pose=(5.1, 5.0, 0.0), frame="target", t=0.01))
    arb.update(now=0.01)
    # The frame changed (parent -> target): anchored again, so this sample moves nothing ...
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.0, math.pi / 2], atol=1e-12)
    arb.offer(message(target="base_a", pose=(5.2, 5.0, 0.0), frame="target", t=0.02))
    arb.update(now=0.02)
    # ... the next one does: 10 cm along the base's own x, which faces world +y.
    np.testing.assert_allclose(c.calls[-1][1], [1.0, 2.1, math.pi / 2], atol=1e-12)
    n = len(c.calls)
    arb.update(now=0.03)
    assert len(c.calls) == n  # nothing new: no call
    arb.offer(message(target="base_b", twist=(2.0, 0.0, 5.0), t=0.03, device="e"))
    arb.update(now=0.03)
    assert c.calls[-1][0] == "base_b"
    np.testing.assert_allclose(c.calls[-1][1], [2.0e-3, 0, 5.0e-3])  # no limits for base_b


def test_arbiter_stale_hold_is_reported_and_handed_over_once():
    c, arb = arbiter(stale=0.2)
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0), t=0.0))
    arb.update(now=0.1)
    arb.update(now=0.35)  # 0.35 s after the last message
    st = arb.status(now=0.35)["relative"]
    assert st.state == "hold" and st.reason == "stale: nothing from d for 0.35 s"
    assert c.calls[-1][2] is None  # the hold: the feed-forward twist dropped
    n = len(c.calls)
    arb.update(now=0.4)
    assert len(c.calls) == n


def test_arbiter_takes_ownership_on_a_rising_clutch_edge_only():
    _, arb = arbiter()
    arb.offer(message("a"))
    arb.offer(message("b", clutch=False))
    assert arb.owner("relative") == "a"
    arb.offer(message("b"))  # b engages: b has it
    assert arb.owner("relative") == "b"
    arb.offer(message("a"))  # a's clutch was never released: no edge
    assert arb.owner("relative") == "b" and arb.counters()["ignored"]["relative"] == 2
    arb.take("relative", "gizmo")
    assert arb.status()["relative"].state == "external"
    arb.offer(message("b", t=1.0))  # still held: nothing
    assert arb.owner("relative") == "gizmo"
    arb.offer(message("b", session=2, t=1.1))  # a restarted b: its first engaged message
    assert arb.owner("relative") == "b"
    with pytest.raises(DualArmError, match="argument 'target'"):
        arb.take("base_c")


def test_arbiter_survives_a_refused_goal():
    c, arb = arbiter()
    arb.offer(message(twist=(0.1, 0, 0, 0, 0, 0)))
    c.refuse = True
    arb.update(now=0.0)
    st = arb.status(now=0.0)["relative"]
    assert st.state == "hold" and "refused" in st.reason
    assert arb.errors == 1 and "orthonormal" in arb.last_error


def test_arbiter_counts_superseded_messages():
    _, arb = arbiter()
    for k in range(3):
        arb.offer(message(twist=(0.01 * k, 0, 0, 0, 0, 0), t=k * 1e-4))
    used = arb.update(now=1e-3)
    assert len(used) == 1 and used[0].twist[0] == 0.02 and arb.superseded == 2


def test_arbiter_clutch_memory_is_bounded():
    _, arb = arbiter()
    for k in range(4096):
        arb.offer(message(f"d{k}", clutch=False, t=0.0))
    arb.offer(message("held", t=30.0))  # engaged at 30 s: it has the target
    arb.offer(message("late", clutch=False, t=61.0))  # past the bound: the silent ones go
    assert len(arb._clutch) == 2 and arb.owner("relative") == "held"
    arb.offer(message("held", t=61.5))  # still held: no edge, nothing forgotten
    assert arb.status(now=61.5)["relative"].state == "following"


def test_speed_limits_cap_pose_targets_at_the_rate_limit_and_bases_at_their_own():
    """One rule for the headless loop and the viewer (``arbiter.speed_limits``)."""
    import dualarm_qp as dq
    from dualarm_qp.teleop.arbiter import available_targets, speed_limits

    system = dq.load_system("dual_ur5_omni")  # omni bases
    lim = speed_limits(system, available_targets(system), 0.3, 1.5)
    assert lim["relative"] == lim["reference"] == (0.3, 1.5)
    for name, (base, _, _) in zip(("base_a", "base_b"), system.bases, strict=True):
        assert lim[name] == (base.max_linear, base.max_angular)
    fixed = dq.load_system("dual_ur5_omni", base="fixed")
    assert set(speed_limits(fixed, available_targets(fixed), 0.3, 1.5)) == {"relative", "reference"}
