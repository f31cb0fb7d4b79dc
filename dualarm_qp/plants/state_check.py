"""The plausibility of measured states: one layer every plant whose state comes from outside
(a driver's encoders, through [`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant]) runs.

[`StateCheck`][dualarm_qp.plants.state_check.StateCheck] says, per state, whether it is broken, goes
back in time, is past a limit or jumps further than the velocity limits allow, and once a tick
whether the robot moves as commanded (``frozen``, ``drift``); the rules, the thresholds and why they
are what they are are in its docstring. Units are those of q and v (rad, m, s); bases' displacements
are compared in their own frame ([`dualarm_qp.robot`][dualarm_qp.robot]).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from dualarm_qp.errors import DualArmError

IMPLAUSIBLE = ("length", "nonfinite", "stamp", "limits", "jump", "frozen", "drift")


def _check_option(value: object, option: str, unit: str, positive: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = np.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        bound = "> 0" if positive else ">= 0"
        raise DualArmError(
            f"plant option '{option}' must be a number {bound} ({unit}), got {value!r}"
        )
    return value


class StateCheck:
    """One plausibility layer for the states a plant measures (a driver's encoders, say).

    A plant that does not compute its own state (the network plant) feeds every state it receives to
    [`state`][dualarm_qp.plants.state_check.StateCheck.state] and every command it sends to
    [`command`][dualarm_qp.plants.state_check.StateCheck.command], and calls
    [`motion`][dualarm_qp.plants.state_check.StateCheck.motion] once a tick. Each returns ``None``
    for a plausible state, or the reason ``"<kind>: <detail>"`` (``kind`` one of `IMPLAUSIBLE`,
    counted in `rejected`); the plant then faults, and the state is not applied.

    Per state, against the previous plausible one (``stamp`` is the plant's clock, s):

    - ``length``/``nonfinite``: q of nq and v of nv finite numbers;
    - ``stamp``: a stamp earlier than the previous one;
    - ``limits``: a joint more than ``limit_margin`` (rad or m) past its position limit;
    - ``jump``: an entry moved more than ``speed_factor * v_max * (elapsed + jump_margin) +
      jump_slack``, with ``v_max`` the system's velocity limit of that entry (for a base, the
      norm of its linear limits on the planar displacement, its angular limit on the yaw),
      ``elapsed`` the stamps' difference. ``jump_margin`` (default 20 ms) covers a driver
      whose stamps jitter against its measurements (a state stamped when published rather
      than when read); message loss needs none, since the stamps carry the time that passed.
      With a UR5's 3.15 rad/s and a driver at 1 kHz, a jump over 0.074 rad is caught on the
      state that carries it; a smaller one by the motion check.

    Per tick ([`motion`][dualarm_qp.plants.state_check.StateCheck.motion], the plant's local clock
    ``t``), over the trailing ``window`` s: the displacement measured in each velocity coordinate (a
    base's in its own frame at the window's mean yaw) against the integral of the commands sent
    (clipped to the velocity limits, as the driver applies them). Each end of the window is aligned
    with the commands through the newest command its state reflects
    ([`motion`][dualarm_qp.plants.state_check.StateCheck.motion]'s ``sent``: the echo); that command
    applied for between 0 and the state's age ``a``. They differ by more than ``motion_tolerance +
    motion_relative * (commanded path) + sum over both ends of (a / 2 + motion_lag) * |command
    then|`` (``motion_lag``, 20 ms: the driver's tick and the command's transport) for

    - ``frozen``: less motion than commanded (an encoder that stopped updating, a robot that
      does not follow);
    - ``drift``: more (motion while commanded zero: pushed, a brake slipping, an encoder
      drifting).

    The window restarts (nothing compared across) when commands stop for more than ``command_gap`` s
    (the driver may have held the robot meanwhile) and on
    [`restart`][dualarm_qp.plants.state_check.StateCheck.restart] (e.g. the driver says it held).
    Thresholds are in the units of q and v (rad, m, s).
    """

    def __init__(
        self,
        system,
        jump_margin: float = 0.02,
        speed_factor: float = 1.1,
        jump_slack: float = 1e-3,
        limit_margin: float = 0.1,
        window: float = 0.2,
        motion_tolerance: float = 0.01,
        motion_relative: float = 0.5,
        motion_lag: float = 0.02,
        command_gap: float = 0.05,
    ):
        self.system = system
        self.jump_margin = _check_option(jump_margin, "jump_margin", "s")
        self.speed_factor = _check_option(speed_factor, "speed_factor", "1", positive=True)
        self.jump_slack = _check_option(jump_slack, "jump_slack", "rad or m")
        self.limit_margin = _check_option(limit_margin, "limit_margin", "rad or m")
        self.window = _check_option(window, "motion_window", "s", positive=True)
        self.motion_tolerance = _check_option(motion_tolerance, "motion_tolerance", "rad or m")
        self.motion_relative = _check_option(motion_relative, "motion_relative", "1")
        self.motion_lag = _check_option(motion_lag, "motion_lag", "s")
        self.command_gap = _check_option(command_gap, "command_gap", "s", positive=True)
        self.q_names = system.position_names
        self.v_names = list(system.velocity_names)
        lo, hi = system.velocity_limits()
        self.v_lo, self.v_hi = lo, hi
        self.v_max = np.maximum(np.abs(lo), np.abs(hi))
        self.q_lo, self.q_hi = system.position_limits()
        self._q_lo_m = self.q_lo - self.limit_margin
        self._q_hi_m = self.q_hi + self.limit_margin
        self.jq, self.jv = system.joint_q, system.joint_v
        self._v_joint = self.v_max[self.jv][None, :]
        # (q slice, v slice, diff-drive?, linear limit of the planar displacement, angular)
        self.bases = []
        for base, qs, vs in system.bases:
            if base.nq:
                lin = self.v_max[vs.start : vs.stop - 1]
                self.bases.append(
                    (qs, vs, base.nv == 2, float(np.hypot.reduce(lin)), self.v_max[vs.stop - 1])
                )
        self.rejected = dict.fromkeys(IMPLAUSIBLE, 0)
        self._q: np.ndarray | None = None  # the previous plausible state
        self._stamp = 0.0
        self._cmd = np.zeros(system.nv)  # the command applying now (clipped)
        self._t_cmd: float | None = None  # when it was sent
        self._E = np.zeros(system.nv)  # commanded displacement since start, up to _t_cmd
        self._C = np.zeros(system.nv)  # commanded path length, likewise
        self._samples: deque = deque()  # (t, q, E, C, uncertainty of E) once a tick
        self._sent: deque = deque()  # (t, E, C, command) at each command sent

    def reject(self, kind: str, detail: str) -> str:
        """Count a state of ``kind`` (`IMPLAUSIBLE`) found implausible elsewhere (e.g. by
        the wire protocol's checks), and the reason the check would give."""
        self.rejected[kind] += 1
        return f"{kind}: {detail}"

    def start(self, q: np.ndarray, stamp: float, t: float) -> str | None:
        """Take ``q`` (at ``stamp``) as the first state, with the robot commanded still since
        ``t``; the reason if it is implausible in itself (lengths, values, limits)."""
        self._q = None
        reason = self._static(q, None)
        if reason is None:
            self._q, self._stamp = np.array(q, float), float(stamp)
        self._cmd[:] = 0.0
        self._t_cmd = t
        self.restart()
        return reason

    def restart(self) -> None:
        """Start the motion window over (nothing before now is compared with what follows)."""
        self._samples.clear()
        self._sent.clear()
        self._E[:] = 0.0
        self._C[:] = 0.0
        if self._t_cmd is not None:
            self._sent.append((self._t_cmd, self._E.copy(), self._C.copy(), self._cmd.copy()))

    def _static(self, q, v) -> str | None:
        """Lengths, values and limits of one state (None: fine)."""
        q = np.asarray(q, float)
        if q.shape != (self.system.nq,) or (v is not None and np.shape(v) != (self.system.nv,)):
            n = np.shape(v) if v is not None else "-"
            return self.reject(
                "length",
                f"q of {q.shape}, v of {n}; this system has nq {self.system.nq}, "
                f"nv {self.system.nv}",
            )
        if not np.isfinite(q).all() or (v is not None and not np.isfinite(v).all()):
            return self.reject("nonfinite", "NaN or inf in q or v")
        return self._limits(q[None, :], 0)

    def _limits(self, Q: np.ndarray, row: int) -> str | None:
        past = np.maximum(self.q_lo - Q[row], Q[row] - self.q_hi)
        bad = np.flatnonzero(past > self.limit_margin)
        if not bad.size:
            return None
        i = bad[np.argmax(past[bad])]
        q = Q[row]
        return self.reject(
            "limits",
            f"{self.q_names[i]} at {q[i]:.4f}, {past[i]:.4f} past its limits "
            f"[{self.q_lo[i]:.4f}, {self.q_hi[i]:.4f}] (margin {self.limit_margin:g})",
        )

    def state(self, q: np.ndarray, v: np.ndarray, stamp: float) -> str | None:
        """Check a received state against the previous plausible one; accept it (``None``)
        or give the reason it is implausible (counted)."""
        reason = self._static(q, v)
        if reason is not None:
            return reason
        if not np.isfinite(stamp):
            return self.reject("nonfinite", f"stamp {stamp}")
        _, reason = self.states(np.asarray(q, float)[None, :], np.array([float(stamp)]))
        return reason

    def states(self, Q: np.ndarray, stamps: np.ndarray) -> tuple[int, str | None]:
        """Check a batch of received states, oldest first (``Q`` (m, nq) finite, ``stamps``
        (m,)), each against the one before: ``(n, reason)``, the first ``n`` plausible (the
        last of them is the new reference) and ``reason`` why row ``n`` is not (None: all are).
        One set of array operations for the batch, whatever its size."""
        m = len(Q)
        if self._q is None:
            self._q, self._stamp = Q[0].copy(), float(stamps[0])
            if m == 1:
                return 1, None
            n, reason = self.states(Q[1:], stamps[1:])
            return n + 1, reason
        P = np.concatenate((self._q[None, :], Q[:-1]))
        before = np.empty(m)
        before[0] = self._stamp
        before[1:] = stamps[:-1]
        elapsed = stamps - before
        allow = self.speed_factor * (np.maximum(elapsed, 0.0) + self.jump_margin)
        dj = np.abs(Q[:, self.jq] - P[:, self.jq])
        over = dj - (self._v_joint * allow[:, None] + self.jump_slack)
        jumped = (over > 0).any(axis=1)
        base_d = []
        for qs, _, _, lin, ang in self.bases:
            i = qs.start
            d = Q[:, i : i + 3] - P[:, i : i + 3]
            dxy = np.hypot(d[:, 0], d[:, 1])
            dyaw = np.abs((d[:, 2] + math.pi) % (2 * math.pi) - math.pi)
            base_d.append((i, dxy, dyaw, lin, ang))
            jumped |= dxy > lin * allow + self.jump_slack
            jumped |= dyaw > ang * allow + self.jump_slack
        outside = ((Q < self._q_lo_m) | (Q > self._q_hi_m)).any(axis=1)
        bad = np.flatnonzero(outside | (elapsed < 0) | jumped)
        n = int(bad[0]) if bad.size else m
        if n:
            self._q, self._stamp = Q[n - 1].copy(), float(stamps[n - 1])
        if n == m:
            return n, None
        if outside[n]:
            return n, self._limits(Q, n)
        if elapsed[n] < 0:
            return n, self.reject(
                "stamp", f"the stamp went back {1e3 * -elapsed[n]:.3f} ms from the previous state's"
            )
        a = allow[n]
        worst, what = 0.0, None
        if over.size and over[n].max() > 0:
            k = int(np.argmax(over[n]))
            worst = over[n, k]
            what = (self.q_names[self.jq[k]], dj[n, k], self.v_max[self.jv[k]], "rad")
        for i, dxy, dyaw, lin, ang in base_d:
            for name, dist, vmax, unit in (
                (self.q_names[i][:-2] + " x, y", dxy[n], lin, "m"),
                (self.q_names[i + 2], dyaw[n], ang, "rad"),
            ):
                if dist - (vmax * a + self.jump_slack) > worst:
                    worst = dist - (vmax * a + self.jump_slack)
                    what = (name, dist, vmax, unit)
        name, dist, vmax, unit = what
        return n, self.reject(
            "jump",
            f"{name} moved {dist:.4f} {unit} in {1e3 * elapsed[n]:.1f} ms of the driver's "
            f"stamps; its velocity limit {vmax:g} {unit}/s allows {vmax * a + self.jump_slack:.4f}"
            f" (x {self.speed_factor:g}, + {1e3 * self.jump_margin:g} ms margin, "
            f"+ {self.jump_slack:g})",
        )

    def command(self, v: np.ndarray, t: float) -> None:
        """The command sent at ``t`` (plant clock, s), applying from then on."""
        if self._t_cmd is not None:
            dt = t - self._t_cmd
            if dt > self.command_gap:
                self.restart()  # the loop stalled: the driver may have held meanwhile
                self._sent.clear()
            elif dt > 0:
                self._E += self._cmd * dt
                self._C += np.abs(self._cmd) * dt
        np.clip(v, self.v_lo, self.v_hi, out=self._cmd)
        self._t_cmd = t
        self._sent.append((t, self._E.copy(), self._C.copy(), self._cmd.copy()))

    def _at(self, t: float):
        """``(E, C, command)`` at ``t``: the commanded displacement and path up to ``t`` and the
        command applying then (None if ``t`` is before the window's history)."""
        for ts, E, C, cmd in reversed(self._sent):
            if ts <= t:
                dt = t - ts
                return E + cmd * dt, C + np.abs(cmd) * dt, cmd
        return None

    def _displacement(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """``q1 - q0`` in velocity coordinates (a base's in its frame at the mean yaw)."""
        d = np.zeros(self.system.nv)
        d[self.jv] = q1[self.jq] - q0[self.jq]
        for qs, vs, diff, _, _ in self.bases:
            i = qs.start
            dyaw = math.remainder(q1[i + 2] - q0[i + 2], 2 * math.pi)
            yaw = q0[i + 2] + 0.5 * dyaw
            c, s = math.cos(yaw), math.sin(yaw)
            dx, dy = q1[i] - q0[i], q1[i + 1] - q0[i + 1]
            fwd, lat = c * dx + s * dy, -s * dx + c * dy
            if diff:
                d[vs.start], d[vs.start + 1] = fwd, dyaw
            else:
                d[vs.start], d[vs.start + 1], d[vs.start + 2] = fwd, lat, dyaw
        return d

    def motion(
        self, q: np.ndarray, t: float, sent: float | None = None, arrival: float | None = None
    ) -> str | None:
        """Once a tick: the newest plausible ``q`` against the commands over the trailing
        window; ``None``, or the reason (``frozen``/``drift``). ``t`` is now (plant clock).

        ``sent`` is when the newest command the state reflects was sent (a driver's echo of
        it) and ``arrival`` when the state came: the state then holds the commands up to that
        one, and that one applied for between 0 and ``arrival - sent`` s, so a state delayed
        by a busy machine or network widens the tolerance rather than raising a fault. Without
        them the state is taken as of now, and ``motion_lag`` covers the delay."""
        if self._t_cmd is None:
            return None
        if t - self._t_cmd > self.command_gap:
            self.restart()
            return None
        ref = t if sent is None else sent
        if t - ref > self.window:
            return None  # a state too old to judge by; the watchdog and the driver's own
            # staleness check deal with a link that lags this much
        while len(self._sent) > 1 and self._sent[1][0] <= t - 2 * self.window:
            self._sent.popleft()
        at = self._at(ref)
        if at is None:
            return None
        E, C, cmd = at
        held = 0.0 if sent is None else max((arrival if arrival is not None else t) - sent, 0.0)
        # The echoed command applied for held/2 +- held/2
        E = E + 0.5 * held * cmd
        unc = (0.5 * held + self.motion_lag) * np.abs(cmd)
        s = self._samples
        s.append((t, np.array(q, float), E, C, unc))
        while len(s) > 1 and s[1][0] <= t - self.window:
            s.popleft()
        t0, q0, E0, C0, unc0 = s[0]
        if t0 >= t:
            return None
        D = self._displacement(q0, s[-1][1])
        Ew = E - E0
        tol = self.motion_tolerance + self.motion_relative * np.abs(C - C0) + unc0 + unc
        off = np.abs(D - Ew) - tol
        k = int(np.argmax(off))
        if off[k] <= 0:
            return None
        kind = "frozen" if abs(D[k]) < abs(Ew[k]) else "drift"
        why = (
            "an encoder that stopped updating, or a robot that does not follow its commands"
            if kind == "frozen"
            else "motion that was not commanded (pushed, a brake slipping, an encoder drifting)"
        )
        return self.reject(
            kind,
            f"{self.v_names[k]} moved {D[k]:+.4f} over the last {t - t0:.3f} s, "
            f"commanded {Ew[k]:+.4f} (tolerance {tol[k]:.4f}): {why}",
        )
