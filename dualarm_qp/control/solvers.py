"""One small interface over the QP backends.

Every backend solves::

    minimize    1/2 x^T H x + g^T x
    subject to  lo <= x <= hi            (box, always present)
                E x = e                  (n_eq rows, optional)
                cl <= C x <= cu          (n_in rows, optional)

A backend is built for fixed sizes ``(n, n_eq, n_in)`` and keeps its workspace between calls, so
each tick is a warm start. ``proxsuite`` (dense ProxQP), ``osqp`` and ``daqp`` are called through
their own APIs; any other name goes through qpsolvers (slower: it converts on every call).

Every answer is ``(x, status)``; x is None unless the backend certified it. The status says what
the caller may do next:

- ``"ok"``: x is the optimum;
- ``"infeasible: ..."``: the backend *proved* the QP infeasible (DAQP's exit flag -1). Final:
  another backend would only spend time proving it again. (OSQP's and ProxSuite's "primal
  infeasible" are tolerance tests, not proofs: with a slack coefficient of 1e-7 OSQP reports a
  feasible QP infeasible. They count as failures.);
- ``"timeout: ..."``: the iteration cap or the time limit stopped it (DAQP -4 or -7, ProxSuite
  "max iterations reached", OSQP's limits). Its x is whatever the iterate was (for DAQP
  ``|x| ~ 1e3``, outside the box): never command it. Past the time limit the tick is out of
  time; at an iteration cap, with time left, another kind of backend may still solve it;
- ``"failed: ..."``: a numerical failure (DAQP cycling -2 or an overdetermined active set -6,
  non-finite output, a raising backend). Another kind of backend may succeed on the same QP.

Every backend has an iteration cap (``iter_cap``) and reports the iterations of its last solve
(``iterations``); the caller may set ``time_limit`` (seconds, or None) before a solve, which DAQP
and OSQP honour natively. ProxSuite has no time limit: its cap bounds it, and the controller
starts it only when ``min_budget`` seconds of the tick remain.
"""

from __future__ import annotations

import contextlib
import io
import math
import time
from typing import ClassVar

import numpy as np

from dualarm_qp.jit import kernel

SOLVERS = ("proxsuite", "osqp", "daqp")

OK = "ok"
FAILED = "failed"
INFEASIBLE = "infeasible"
TIMEOUT = "timeout"
_EMPTY = np.zeros(0)


class _Discard(io.TextIOBase):
    """A stdout that keeps nothing (no growth over a long run)."""

    def write(self, text: str) -> int:
        return len(text)


_NULL = _Discard()


class QPSolver:
    """Base class. ``solve`` returns ``(x, status)``; ``x`` is None unless the solve succeeded
    (statuses: [the module docstring][dualarm_qp.control.solvers])."""

    name = "base"
    # Seconds of the tick that must remain for the controller to start this backend.
    min_budget = 0.0
    # How the controller scales soft rows' slacks for it (dualarm_qp.control.qp.SoftRows): "unit"
    # (DAQP, ProxSuite), or "weight" for ADMM (OSQP), whose duals must otherwise grow to the
    # penalty weight over thousands of iterations.
    slack_scale = "weight"
    # One slack per inequality row (held at 0 where the row is hard) instead of one per soft
    # row: for backends whose workspace is set up, and warm-started, per problem size.
    fixed_slacks = False

    def __init__(self, n: int, n_eq: int = 0, n_in: int = 0, tol: float = 1e-9):
        self.n, self.n_eq, self.n_in, self.tol = n, n_eq, n_in, tol
        self.iterations = 0  # of the last solve
        self.iter_cap = 0  # 0: the backend's own (qpsolvers backends)
        self.time_limit: float | None = None  # s, for the next solve; None: no limit

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the warm start (after a failure or a jump in the problem)."""


class ProxsuiteSolver(QPSolver):
    """Dense ProxQP, warm-started from the previous tick.

    ProxQP never reports infeasibility on these QPs (it runs to its cap) and has no time limit,
    so it is capped at ``max_iter`` outer and ``max_iter_in`` inner iterations per outer one.
    A time limit is emulated: each solve's outer cap is what the time left allows at the
    measured time per outer iteration of this QP shape (its running mean). On the tick's QPs
    it converges in a few outer iterations; the controller starts it only with ``min_budget``
    left.
    """

    name = "proxsuite"
    slack_scale = "unit"  # measured: "weight" needs up to 7,700 inner iterations in penetration
    fixed_slacks = True
    max_iter = 80
    max_iter_in = 20
    min_budget = 2e-4

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9):
        super().__init__(n, n_eq, n_in, tol)
        import proxsuite

        self._proxqp = proxsuite.proxqp
        self._qp = None
        self.iter_cap = self.max_iter * self.max_iter_in
        self._t_outer = 5e-5  # s per outer iteration, a running mean; a first guess

    def _new(self):
        qp = self._proxqp.dense.QP(self.n, self.n_eq, self.n_in, box_constraints=True)
        # Its dual residual bottoms out near 4e-9 on QPs with soft rows (slack costs of order
        # 1e7 next to Hessian entries of 1e4) and never meets 1e-9: measured deep in
        # penetration, 1e-8 stops after 19 outer iterations with v equal to DAQP's to 5e-14.
        tol = max(self.tol, 1e-8)
        qp.settings.eps_abs = tol
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        qp.settings.max_iter = self.max_iter
        qp.settings.max_iter_in = self.max_iter_in
        # A small proximal step: our Hessians are damped already, and the default (1e-6)
        # costs ~3x the iterations at 1e-9 accuracy on the 18-DoF tick.
        qp.settings.default_rho = 1e-8
        # Without the duality-gap test ProxQP may stop ~1e-5 inside an active bound.
        qp.settings.check_duality_gap = True
        qp.settings.eps_duality_gap_abs = tol
        qp.settings.eps_duality_gap_rel = 0.0
        return qp

    def _run(self, deadline: float | None):
        """Solve the set-up QP, its outer iterations capped by the time left to ``deadline``."""
        cap = self.max_iter
        if deadline is not None:
            left = deadline - time.perf_counter()
            cap = int(min(cap, max(1.0, left / self._t_outer)))
        self._qp.settings.max_iter = cap
        t = time.perf_counter()
        self._qp.solve()
        res = self._qp.results
        if res.info.iter_ext:
            # A running mean: one outer iteration costs 50-300 us here, depending on how much
            # its inner loop changes; the slowest recent one instead made it give up on a
            # third of the adversarial ticks.
            per = (time.perf_counter() - t) / res.info.iter_ext
            self._t_outer = 0.8 * self._t_outer + 0.2 * per
        return res

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        t0 = time.perf_counter()
        deadline = None if self.time_limit is None else t0 + self.time_limit
        first = self._qp is None
        if first:
            self._qp = self._new()
            self._qp.init(H, g, E, e, C, cl, cu, lo, hi)
        else:
            # Keep the first tick's equilibration: recomputing it every tick doubles the cost.
            self._qp.update(H, g, E, e, C, cl, cu, lo, hi, update_preconditioner=False)
        res = self._run(deadline)
        self.iterations = res.info.iter
        solved = self._proxqp.QPSolverOutput.PROXQP_SOLVED
        if res.info.status != solved and not first:
            # A warm start from a far previous solution can stall where a cold solve of the
            # same QP converges: retry once from scratch, if the tick has time for it.
            left = None if self.time_limit is None else self.time_limit - (time.perf_counter() - t0)
            if left is not None and left < self.min_budget:
                self.reset()
                why = f"{res.info.status.name}, no time for a cold retry"
                return None, f"{TIMEOUT}: proxsuite {why}"
            self._qp = self._new()
            self._qp.init(H, g, E, e, C, cl, cu, lo, hi)
            res = self._run(deadline)
            self.iterations += res.info.iter
            first = True
        if res.info.status != solved:
            self.reset()
            name = res.info.status.name
            # Its infeasibility report is a tolerance test, not a proof: a failure like any
            # other, which DAQP then proves or solves.
            kind = TIMEOUT if "MAX_ITER" in name else FAILED
            return None, f"{kind}: proxsuite {name}"
        if first:
            # Warm-start every later tick from this solution.
            self._qp.settings.initial_guess = (
                self._proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
        return res.x, OK

    def reset(self):
        self._qp = None


@kernel
def daqp_bounds(
    lo: np.ndarray, hi: np.ndarray, cl: np.ndarray, cu: np.ndarray, e: np.ndarray,
    bl: np.ndarray, bu: np.ndarray,
) -> None:  # fmt: skip
    """DAQP's stacked bounds ``[box; rows; equalities]``, infinities as +-1e30 (its own
    convention: an infinite bound confuses the active set)."""
    n, ni = lo.shape[0], cl.shape[0]
    for i in range(n):
        bl[i] = max(lo[i], -1e30)
        bu[i] = min(hi[i], 1e30)
    for i in range(ni):
        bl[n + i] = max(cl[i], -1e30)
        bu[n + i] = min(cu[i], 1e30)
    for i in range(e.shape[0]):
        bl[n + ni + i] = bu[n + ni + i] = e[i]


# DAQP's exit flags (https://darnstrom.github.io/daqp/parameters).
DAQP_INFEASIBLE = -1
DAQP_LIMITS = {-4: "iteration limit", -7: "time limit"}
DAQP_NUMERICAL = {-2: "cycling", -3: "unbounded", -5: "non-convex", -6: "overdetermined active set"}


class DaqpSolver(QPSolver):
    """DAQP, a dual active-set solver: exact and fast on small dense problems.

    Its cap is four iterations per variable and constraint: an active set changes by one
    constraint per iteration, and the tick's QPs need at most about one per row (measured:
    the adversarial bench's worst feasible tick, in docs).
    """

    name = "daqp"
    slack_scale = "unit"
    # (set up anew every call: one slack per soft row, the fewest variables and iterations)

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9):
        super().__init__(n, n_eq, n_in, tol)
        import ctypes

        import daqp

        self._daqp = daqp
        m = n_eq + n_in
        self._A = np.zeros((m, n))
        self._bu = np.empty(n + m)
        self._bl = np.empty(n + m)
        self._sense = np.zeros(n + m, dtype=ctypes.c_int)
        self._sense[n + n_in :] = 5  # equality rows
        self.iter_cap = 4 * (n + m)
        self._lam: np.ndarray | None = None  # the last multipliers: the next solve's start

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        ni = self.n_in
        if ni:
            self._A[:ni] = C
        if self.n_eq:
            self._A[ni:] = E
        daqp_bounds(
            lo, hi, cl if ni else _EMPTY, cu if ni else _EMPTY, e if self.n_eq else _EMPTY,
            self._bl, self._bu,
        )  # fmt: skip
        # DAQP reads time_limit = 0 as "no limit".
        limit = 0.0 if self.time_limit is None else max(self.time_limit, 1e-9)
        # Warm start: the last tick's multipliers give the initial active set (their signs);
        # on neighbouring ticks that is most of the final one, so the solve takes a few
        # iterations instead of one per active constraint (measured: 5 instead of 70 deep in
        # penetration). The optimum is the same: the QP is strictly convex. A primal start
        # does not do this: its "nearly active" test misses constraints once the QP moved.
        x, _, flag, info = self._daqp.solve(
            H, g, self._A, self._bu, self._bl, self._sense, primal_tol=1e-8, eps_prox=0,
            iter_limit=self.iter_cap, time_limit=limit, dual_start=self._lam,
        )  # fmt: skip
        self.iterations = info["iterations"]
        if flag in DAQP_NUMERICAL and self._lam is not None:
            # A start whose active set does not suit this QP (overdetermined, cycling): cold.
            self._lam = None
            x, _, flag, info = self._daqp.solve(
                H, g, self._A, self._bu, self._bl, self._sense, primal_tol=1e-8, eps_prox=0,
                iter_limit=max(self.iter_cap - self.iterations, 1), time_limit=limit,
            )  # fmt: skip
            self.iterations += info["iterations"]
        if flag in (-5, -6):
            # A singular Hessian or a dependent active set: retry once with DAQP's automatic
            # proximal regularisation, within what is left of the cap.
            x, _, flag, info = self._daqp.solve(
                H, g, self._A, self._bu, self._bl, self._sense, primal_tol=1e-8, eps_prox=-1,
                iter_limit=max(self.iter_cap - self.iterations, 1), time_limit=limit,
            )  # fmt: skip
            self.iterations += info["iterations"]
        if flag < 1:
            self._lam = None
        if flag == DAQP_INFEASIBLE:
            return None, f"{INFEASIBLE}: daqp exitflag -1"
        if flag in DAQP_LIMITS:
            return None, f"{TIMEOUT}: daqp exitflag {flag} ({DAQP_LIMITS[flag]})"
        # NaN and inf propagate into the sum; a Python sum of a short list beats numpy's
        # reductions here.
        if flag < 1 or not math.isfinite(sum(x.tolist())):
            why = DAQP_NUMERICAL.get(flag, "non-finite output" if flag >= 1 else "")
            self._lam = None
            return None, f"{FAILED}: daqp exitflag {flag} ({why})"
        self._lam = info["lam"]
        return x, OK

    def reset(self):
        self._lam = None


class OsqpSolver(QPSolver):
    """OSQP on a dense sparsity pattern, set up once and updated in place.

    Capped at ``max_iter`` ADMM iterations and at the caller's ``time_limit``."""

    name = "osqp"
    fixed_slacks = True
    max_iter = 4000

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9):
        super().__init__(n, n_eq, n_in, tol)
        from scipy import sparse

        self.iter_cap = self.max_iter
        self._limit = 0.0  # the time limit last given to OSQP (0: none)
        self._sparse = sparse
        self._prob = None
        m = n + n_in + n_eq
        self._A = np.zeros((m, n))
        self._A[:n] = np.eye(n)
        self._l = np.empty(m)
        self._u = np.empty(m)
        iu = np.triu_indices(n)
        # CSC order of the upper triangle: column-major.
        order = np.lexsort((iu[0], iu[1]))
        self._P_rows, self._P_cols = iu[0][order], iu[1][order]
        ai, aj = np.nonzero(np.ones((m, n)))
        order = np.lexsort((ai, aj))
        self._A_rows, self._A_cols = ai[order], aj[order]

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        n, ni = self.n, self.n_in
        self._l[:n], self._u[:n] = lo, hi
        if ni:
            self._A[n : n + ni] = C
            self._l[n : n + ni], self._u[n : n + ni] = cl, cu
        if self.n_eq:
            self._A[n + ni :] = E
            self._l[n + ni :], self._u[n + ni :] = e, e
        Px = H[self._P_rows, self._P_cols]
        Ax = self._A[self._A_rows, self._A_cols]
        if self._prob is None:
            import osqp

            sp = self._sparse
            P = sp.csc_matrix((Px, (self._P_rows, self._P_cols)), shape=(n, n))
            A = sp.csc_matrix((Ax, (self._A_rows, self._A_cols)), shape=self._A.shape)
            self._prob = osqp.OSQP()
            self._prob.setup(
                P, g, A, self._l, self._u, verbose=False, warm_starting=True, polishing=True,
                eps_abs=max(self.tol, 1e-7), eps_rel=0.0, max_iter=self.max_iter,
            )  # fmt: skip
            self._limit = 0.0
        else:
            self._prob.update(q=g, l=self._l, u=self._u, Px=Px, Ax=Ax)
        limit = 0.0 if self.time_limit is None else max(self.time_limit, 1e-9)
        if limit != self._limit:  # OSQP reads 0 as "no limit"
            self._prob.update_settings(time_limit=limit)
            self._limit = limit
        # Polishing makes active bounds exact (ADMM alone stops ~1e-5 short); OSQP 1.x then
        # prints "Polishing not needed" through sys.stdout whatever `verbose` says.
        with contextlib.redirect_stdout(_NULL):
            res = self._prob.solve(raise_error=False)
        self.iterations = res.info.iter
        status = str(res.info.status)
        low = status.lower()
        if "solved" not in low or "inaccurate" in low:
            self.reset()
            if "maximum iterations" in low or "time limit" in low:
                return None, f"{TIMEOUT}: osqp {status}"
            return None, f"{FAILED}: osqp {status}"
        if not self._kkt_holds(H, g, res.x, res.y):
            # Polishing guesses the active set from the ADMM iterate; a wrong guess can give a
            # feasible but suboptimal point that OSQP still calls solved (measured: 0.2 rad/s
            # off, stationarity residual 2.5e-3, with ten collision rows active).
            self.reset()
            return None, f"{FAILED}: osqp answer fails the KKT check (wrong polished active set)"
        return res.x, OK

    def _kkt_holds(self, H, g, x: np.ndarray, y: np.ndarray) -> bool:
        """Stationarity ``Hx + g + A^T y = 0`` and the multipliers' signs at their bounds."""
        if np.abs(H.dot(x) + g + self._A.T.dot(y)).max() > 1e-5:
            return False
        Ax = self._A.dot(x)
        slack = 1e-6 * (1.0 + np.abs(Ax))
        push_up = (y > 1e-6) & (Ax < self._u - slack)  # y > 0 only on an active upper bound
        push_down = (y < -1e-6) & (Ax > self._l + slack)
        return not (push_up.any() or push_down.any())

    def reset(self):
        """Start the next solve cold, keeping the factorised workspace: setting OSQP up again
        costs a few ms, more than a tick, and would make one failure the next tick's too."""
        if self._prob is not None:
            self._prob.warm_start(x=np.zeros(self.n), y=np.zeros(self._A.shape[0]))


class QpsolversSolver(QPSolver):
    """Any solver that qpsolvers knows, through its generic (converting) interface."""

    # Each backend names its tolerance differently; ask for the same accuracy as ours.
    _TOLERANCES: ClassVar[dict[str, dict]] = {
        "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
        "osqp": {"eps_abs": 1e-7, "eps_rel": 0.0, "polishing": True},
        "clarabel": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9},
        "scs": {"eps_abs": 1e-7, "eps_rel": 1e-7},
    }

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9, backend="quadprog"):
        super().__init__(n, n_eq, n_in, tol)
        import qpsolvers

        if backend not in qpsolvers.available_solvers:
            raise ValueError(
                f"argument 'solver': unknown or unavailable QP solver '{backend}'; "
                f"available: {sorted(set(SOLVERS) | set(qpsolvers.available_solvers))}"
            )
        self._qpsolvers = qpsolvers
        self.name = backend

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        G = h = None
        if self.n_in:
            G = np.vstack([C, -C])
            h = np.concatenate([cu, -cl])
        x = self._qpsolvers.solve_qp(
            H, g, G=G, h=h, A=E, b=e, lb=lo, ub=hi, solver=self.name, verbose=False,
            **self._TOLERANCES.get(self.name, {}),
        )  # fmt: skip
        if x is None or not np.all(np.isfinite(x)):
            return None, f"{FAILED}: {self.name} found no solution"
        return x, OK


SOLVER_CLASSES: dict[str, type[QPSolver]] = {
    "proxsuite": ProxsuiteSolver,
    "daqp": DaqpSolver,
    "osqp": OsqpSolver,
}


def make_solver(name: str, n: int, n_eq: int = 0, n_in: int = 0, tol: float = 1e-9) -> QPSolver:
    """The backend called ``name``, sized for one problem shape."""
    cls = SOLVER_CLASSES.get(name)
    if cls is not None:
        return cls(n, n_eq, n_in, tol)
    return QpsolversSolver(n, n_eq, n_in, tol, backend=name)


def available_solvers() -> list[str]:
    import qpsolvers

    return sorted(set(SOLVERS) | set(qpsolvers.available_solvers))
