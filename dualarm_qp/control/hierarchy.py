"""Solving one tick's rows for a hierarchy: the QP(s), the backends, their fallback and the
tick's deadline.

[`HierarchySolver`][dualarm_qp.control.hierarchy.HierarchySolver] takes the rows `Problem` computed
this tick and returns the velocity, or None with a status that says why:

- ``"weighted"``: one QP over every task's weighted rows
  ([`HierarchySolver.solve`][dualarm_qp.control.hierarchy.HierarchySolver.solve]);
- ``"strict"``: the levels one QP at a time, each keeping the optimum of the levels above as
  equality rows, and every limit; with ``secondary="projected"``, level 2 is eq. (18)'s
  secondary (``||v - A2^+ b2||``), first tried in one QP with level 1 as equality rows;
- ``"eq18"``: eq. (18) itself, ``v = A1^+ b1 + (I - A1^+ A1) A2^+ b2``, no limits
  ([`HierarchySolver.solve_eq18`][dualarm_qp.control.hierarchy.HierarchySolver.solve_eq18]).

One backend per QP shape keeps its warm start (a second one for strict mode's one-QP
shortcut). A named backend that fails numerically gets one retry with a backend of the other
kind within the tick's deadline (``deadline``, thread CPU time, set by the controller each
tick); a QP proven infeasible, or a tick out of time, is not retried.
"""

from __future__ import annotations

import time

import numpy as np

from dualarm_qp.control.qp import Problem
from dualarm_qp.control.solvers import FAILED, OK, SOLVER_CLASSES, TIMEOUT, QPSolver, make_solver


class HierarchySolver:
    """The QP side of [`Controller`][dualarm_qp.control.controller.Controller].

    Args:
        problem: the controller's rows, box and inequality rows (filled each tick).
        nv: the number of velocities.
        hierarchy: ``"weighted"``, ``"strict"`` or ``"eq18"``.
        solver: a backend name or a [`QPSolver`][dualarm_qp.control.solvers.QPSolver] factory
            ``f(n, n_eq, n_in)`` (used as it is, without the fallback).
        secondary: ``"projected"`` or ``"lexicographic"``, for ``"strict"``.
        strict_epsilon: the regularisation of each strict level's Hessian.
        info: the [`StepInfo`][dualarm_qp.control.controller.StepInfo] whose ``iterations`` and
            ``iteration_fraction`` each solve adds to.
    """

    def __init__(
        self,
        problem: Problem,
        nv: int,
        hierarchy: str,
        solver,
        secondary: str,
        strict_epsilon: float,
        info,
    ):
        self.problem = problem
        self.nv = nv
        self.hierarchy = hierarchy
        self.solver_arg = solver
        self.secondary = secondary
        self.strict_epsilon = strict_epsilon
        self.info = info
        self.tick_budget: float | None = None  # s of CPU time, set with deadline each tick
        self.deadline = float("inf")  # thread CPU time by which this tick's solves must start
        self.note = ""  # what this tick's solve did beyond the plain QP (a fallback, a level)
        self._solvers: dict[tuple, QPSolver] = {}
        self._fallback_solvers: dict[tuple, QPSolver] = {}
        self._one_skip = 0  # ticks left without trying strict mode's one-QP shortcut
        levels = problem.levels
        self._l1, self._l2, self._l3 = levels.get(1), levels.get(2), levels.get(3)
        self._eye = np.eye(nv)

    def begin(self, deadline: float, tick_budget: float | None) -> None:
        """A new tick: its deadline (``time.thread_time()`` units) and budget (s, or None)."""
        self.deadline, self.tick_budget = deadline, tick_budget
        self.note = ""

    def reset(self, shortcut: bool = False) -> None:
        """Forget every backend's warm start; ``shortcut`` also lets strict mode try its
        one-QP shortcut again at once."""
        for s in self._solvers.values():
            s.reset()
        if shortcut:
            self._one_skip = 0

    def skip_shortcut(self, ticks: int = 1) -> None:
        """Solve strict mode level by level for the next ``ticks`` ticks."""
        self._one_skip = ticks

    def _solver(self, n: int, n_eq: int, n_in: int, tag: str, fallback: bool) -> QPSolver:
        """The backend for one QP shape; ``tag`` keeps a second warm start for the same shape."""
        pool = self._fallback_solvers if fallback else self._solvers
        s = pool.get((n, n_eq, n_in, tag))
        if s is None:
            arg = self._fallback_name if fallback else self.solver_arg
            s = make_solver(arg, n, n_eq, n_in) if isinstance(arg, str) else arg(n, n_eq, n_in)
            pool[(n, n_eq, n_in, tag)] = s
        return s

    @property
    def _fallback_name(self) -> str:
        return "proxsuite" if self.solver_arg == "daqp" else "daqp"

    def solve(self):
        """The QP(s) of this tick (weighted or strict): ``(v, status)``, v None on failure.
        Never raises."""
        try:
            if self.hierarchy == "weighted":
                return self._qp(*self.problem.cost())
            return self._solve_strict()
        except Exception as exc:  # a backend or a level that raises is a failed solve
            return None, f"{FAILED}: {type(exc).__name__}: {exc}"

    def _qp(self, H, g, E=None, e=None, tag: str = "", fallback: bool = True):
        """One QP over v with this tick's box and rows: ``(v, status)``.

        Rows that zero velocity cannot meet become soft
        ([`SoftRows`][dualarm_qp.control.qp.SoftRows]). A named backend that fails numerically or
        stops at its iteration cap gets one retry with the fallback backend, within the tick's
        deadline; a QP it proved infeasible, or a tick out of time, does not.
        """
        retry = fallback and isinstance(self.solver_arg, str)
        v, status = self._attempt(H, g, E, e, tag, fallback=False, reserve=retry)
        if v is None and retry and status.startswith((FAILED, TIMEOUT)) and "budget" not in status:
            # An iterative backend that stalls on a degenerate QP (every bound active, a
            # singular pose) or returns a wrong polished active set gets DAQP's exact active
            # set; DAQP, whose active set can cycle on linearly dependent rows, gets ProxSuite's
            # augmented Lagrangian, which does not mind them.
            first = status
            v, status = self._attempt(H, g, E, e, tag, fallback=True, reserve=False)
            if v is not None:
                note = f"{first}; solved by the {self._fallback_name} fallback"
                self.note = "; ".join(n for n in (self.note, note) if n)
        return v, status

    def _attempt(self, H, g, E, e, tag: str, fallback: bool, reserve: bool):
        """One backend's solve of one QP, if the tick's deadline leaves it time; ``reserve``
        keeps a tenth of the budget (or the fallback's ``min_budget``) out of its time limit,
        for the fallback."""
        p = self.problem
        soft = p.soft
        nv = self.nv
        C, cl, cu = (p.C, p.cl, p.cu) if p.n_in else (None, None, None)
        lo, hi = p.lo, p.hi
        n_eq = 0 if E is None else E.shape[0]
        solver, fixed = self._backend(soft, n_eq, tag, fallback)
        if self.tick_budget is None:
            solver.time_limit = None
        else:
            left = self.deadline - time.thread_time()
            if left <= solver.min_budget:
                used = (self.tick_budget - left) * 1e3
                return None, (
                    f"{TIMEOUT}: tick budget spent before the {solver.name} solve "
                    f"({used:.2f} of {self.tick_budget * 1e3:.2f} ms of CPU time)"
                )
            if reserve:  # the fallback's class, not an instance: none is made unless needed
                other = SOLVER_CLASSES.get(self._fallback_name, QPSolver)
                left -= max(other.min_budget, 0.1 * self.tick_budget)
            # Wall time to the backends: at least the CPU time.
            solver.time_limit = max(left, 1e-6)
        c = 1.0
        n = nv + soft.slacks(fixed)
        if n > nv:
            c = soft.scale(solver.slack_scale)
            H, g, lo, hi, E, C = soft.qp(H, g, lo, hi, E, C, c, fixed)
        try:
            x, status = solver.solve(H, g, lo, hi, E, e, C, cl, cu)
        except Exception as exc:  # a backend that raises is a failed solve, not a crash
            return None, f"{FAILED}: {type(exc).__name__}: {exc}"
        info = self.info
        info.iterations += solver.iterations
        if solver.iter_cap:
            used = solver.iterations / solver.iter_cap
            info.iteration_fraction = max(info.iteration_fraction, used)
        if x is None:
            return None, status
        # A backend's malformed answer is a failure too, not a crash.
        if not (type(x) is np.ndarray and x.dtype == np.float64):
            try:
                x = np.asarray(x, dtype=float)
            except (TypeError, ValueError):
                return None, f"{FAILED}: solver returned {type(x).__name__}, not a vector"
        if x.shape != (n,):
            return None, f"{FAILED}: solver returned shape {x.shape}, not ({n},)"
        if n > nv:
            soft.take(x[nv:], c, fixed)
            x = x[:nv]
        return x, status

    def _backend(self, soft, n_eq: int, tag: str, fallback: bool) -> tuple[QPSolver, bool]:
        """The backend for this tick's QP shape, and whether it takes one slack per row
        ([`qp`][dualarm_qp.control.qp.SoftRows.qp]): its class says so; a factory's backend and a
        qpsolvers one take one per soft row."""
        arg = self._fallback_name if fallback else self.solver_arg
        cls = SOLVER_CLASSES.get(arg) if isinstance(arg, str) else None
        fixed = cls is not None and cls.fixed_slacks
        n = self.nv + soft.slacks(fixed)
        return self._solver(n, n_eq, self.problem.n_in, tag, fallback), fixed

    def _rows(self, level_slice):
        """Weighted rows of one level, without the rows whose weight is zero."""
        p = self.problem
        keep = p.s[level_slice] > 0
        if keep.all():  # the common case: views, no copies
            return p.sM[level_slice], p.sr[level_slice]
        return p.sM[level_slice][keep], p.sr[level_slice][keep]

    @staticmethod
    def _least_norm(A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``A^+ b`` for a wide ``A`` (eq. 18's secondary), by damped normal equations.

        ``A^T (A A^T + lam I)^-1 b`` with ``lam = 1e-12 trace(A A^T)``: the pseudo-inverse to
        rounding wherever ``A`` is not within 1e-6 of singular, and bounded (the damped
        least-squares gain) where it is, at a third of the cost of an SVD.
        """
        G = A.dot(A.T)
        G.flat[:: G.shape[0] + 1] += 1e-12 * G.trace() + 1e-300
        return A.T.dot(np.linalg.solve(G, b))

    def _solve_strict(self):
        p = self.problem
        nv = self.nv
        eps = self.strict_epsilon
        if self.secondary == "projected" and self._l1 is not None and self._l2 is not None:
            v = self._strict_projected_in_one()
            if v is not None:
                return v, OK
        eq_A = eq_b = None
        v = None
        best = None  # the solution of the last level that solved: feasible for every limit
        for level in (self._l1, self._l2, self._l3):
            if level is None:
                continue
            A, b = self._rows(level)
            if A.shape[0] == 0:
                continue
            if level is self._l2 and self.secondary == "projected":
                # eq. (18): the secondary's own least-norm solution, projected onto level 1.
                H, g = self._eye, -self._least_norm(A, b)
            else:
                H = A.T.dot(A)
                H.flat[:: nv + 1] += eps + p.lm(level)
                g = -A.T.dot(b)
            # Below the first level that solved, a failure only means keeping the level above:
            # no time for a fallback backend.
            v, status = self._qp(H, g, eq_A, eq_b, fallback=best is None)
            if v is None:
                if best is None:
                    return None, status
                # A lower level that cannot keep the levels above it numerically: keep the
                # level above's solution, which already meets every limit.
                self.note = f"strict: a lower level failed ({status}); kept the level above"
                return best, OK
            # Freeze this level's optimum as the solver left it, clipped into the box: a bound
            # overshot by the solver tolerance would make the next level's equality infeasible.
            v = np.minimum(np.maximum(v, p.lo), p.hi)
            best = v
            if level is self._l2 and self.secondary == "projected":
                return v, OK  # unique: nothing is left for level 3
            eq_A = A if eq_A is None else np.vstack([eq_A, A])
            eq_b = A.dot(v) if eq_b is None else np.concatenate([eq_b, A.dot(v)])
        if best is None:  # no task has rows: stand still within the box
            best = np.minimum(np.maximum(np.zeros(nv), p.lo), p.hi)
        return best, OK

    def _strict_projected_in_one(self):
        """The common case of the projected hierarchy in one QP, or None to solve level by level.

        When level 1 can be met exactly within the limits (its rows undamped), its optimum
        satisfies ``A1 v = b1``, so level 2 may keep ``A1 v = b1`` directly instead of
        ``A1 v = A1 v1``: the same solution, without solving level 1 first. If the limits do not
        allow it, this QP is infeasible and the levels are solved one by one. A backend that
        cannot prove infeasibility (ProxSuite, OSQP) spends its cap on it; so after a failed
        attempt the next ten ticks go level by level directly.
        """
        p = self.problem
        if p.lm(self._l1) != 0.0:
            return None
        if self._one_skip > 0:
            self._one_skip -= 1
            return None
        A1, b1 = self._rows(self._l1)
        A2, b2 = self._rows(self._l2)
        if A1.shape[0] == 0 or A2.shape[0] == 0:
            return None
        target = self._least_norm(A2, b2)
        # Its own warm start ("one"): a failed attempt must not cost the level-by-level solves
        # theirs; and no fallback backend: its failure only means "level by level".
        v, _ = self._qp(self._eye, -target, A1, b1, tag="one", fallback=False)
        if v is None:
            self._one_skip = 10
            return None
        return np.minimum(np.maximum(v, p.lo), p.hi)

    def solve_eq18(self, imposed: dict[int, float]):
        """``v = A1^+ b1 + (I - A1^+ A1) A2^+ b2`` over the components not ``imposed``
        (index -> velocity), eq. (18)."""
        nv = self.nv
        v = np.zeros(nv)
        free = np.ones(nv, dtype=bool)
        for i, val in imposed.items():
            v[i] = val
            free[i] = False
        A1, b1 = self._rows(self._l1) if self._l1 else (np.zeros((0, nv)), np.zeros(0))
        A2, b2 = self._rows(self._l2) if self._l2 else (np.zeros((0, nv)), np.zeros(0))
        b1 = b1 - A1 @ v
        b2 = b2 - A2 @ v
        A1f, A2f = A1[:, free], A2[:, free]
        P1 = np.linalg.pinv(A1f, rcond=1e-10)
        x = P1 @ b1
        if A2f.shape[0]:
            x += (np.eye(A1f.shape[1]) - P1 @ A1f) @ (np.linalg.pinv(A2f, rcond=1e-10) @ b2)
        v[free] = x
        return v, OK
