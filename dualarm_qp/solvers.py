"""One small interface over the QP backends.

Every backend solves::

    minimize    1/2 x^T H x + g^T x
    subject to  lo <= x <= hi            (box, always present)
                E x = e                  (n_eq rows, optional)
                cl <= C x <= cu          (n_in rows, optional)

A backend is built for fixed sizes ``(n, n_eq, n_in)`` and keeps its workspace between calls, so
each tick is a warm start. ``proxsuite`` (dense ProxQP), ``osqp`` and ``daqp`` are called through
their own APIs; any other name goes through qpsolvers (slower: it converts on every call).
"""

from __future__ import annotations

import contextlib
import io
import math
from typing import ClassVar

import numpy as np

from .jit import kernel

SOLVERS = ("proxsuite", "osqp", "daqp")

OK = "ok"
_EMPTY = np.zeros(0)


class _Discard(io.TextIOBase):
    """A stdout that keeps nothing (no growth over a long run)."""

    def write(self, text: str) -> int:
        return len(text)


_NULL = _Discard()
FAILED = "failed"


class QPSolver:
    """Base class. ``solve`` returns ``(x, status)``; ``x`` is None when the solve failed."""

    name = "base"

    def __init__(self, n: int, n_eq: int = 0, n_in: int = 0, tol: float = 1e-9):
        self.n, self.n_eq, self.n_in, self.tol = n, n_eq, n_in, tol

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the warm start (after a failure or a jump in the problem)."""


class ProxsuiteSolver(QPSolver):
    name = "proxsuite"

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9):
        super().__init__(n, n_eq, n_in, tol)
        import proxsuite

        self._proxqp = proxsuite.proxqp
        self._qp = None

    def _new(self):
        qp = self._proxqp.dense.QP(self.n, self.n_eq, self.n_in, box_constraints=True)
        qp.settings.eps_abs = self.tol
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        qp.settings.max_iter = 1000
        # A small proximal step: our Hessians are damped already, and the default (1e-6)
        # costs ~3x the iterations at 1e-9 accuracy on the 18-DoF tick.
        qp.settings.default_rho = 1e-8
        # Without the duality-gap test ProxQP may stop ~1e-5 inside an active bound.
        qp.settings.check_duality_gap = True
        qp.settings.eps_duality_gap_abs = self.tol
        qp.settings.eps_duality_gap_rel = 0.0
        return qp

    def solve(self, H, g, lo, hi, E=None, e=None, C=None, cl=None, cu=None):
        first = self._qp is None
        if first:
            self._qp = self._new()
            self._qp.init(H, g, E, e, C, cl, cu, lo, hi)
        else:
            # Keep the first tick's equilibration: recomputing it every tick doubles the cost.
            self._qp.update(H, g, E, e, C, cl, cu, lo, hi, update_preconditioner=False)
        self._qp.solve()
        res = self._qp.results
        if res.info.status != self._proxqp.QPSolverOutput.PROXQP_SOLVED and not first:
            # A warm start from a far previous solution can stall where a cold solve of the
            # same QP converges: retry once from scratch before reporting a failure.
            self._qp = self._new()
            self._qp.init(H, g, E, e, C, cl, cu, lo, hi)
            self._qp.solve()
            res = self._qp.results
            first = True
        if res.info.status != self._proxqp.QPSolverOutput.PROXQP_SOLVED:
            self.reset()
            return None, f"{FAILED}: proxsuite {res.info.status.name}"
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


class DaqpSolver(QPSolver):
    """DAQP, a dual active-set solver: exact and fast on small dense problems."""

    name = "daqp"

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
        x, _, flag, _ = self._daqp.solve(
            H, g, self._A, self._bu, self._bl, self._sense, primal_tol=1e-8, eps_prox=0
        )
        if flag < 1:
            # A singular Hessian: retry once with automatic proximal regularisation.
            x, _, flag, _ = self._daqp.solve(
                H, g, self._A, self._bu, self._bl, self._sense, primal_tol=1e-8, eps_prox=-1
            )
        # NaN and inf propagate into the sum; a Python sum of a short list beats numpy's
        # reductions here.
        if flag < 1 or not math.isfinite(sum(x.tolist())):
            return None, f"{FAILED}: daqp exitflag {flag}"
        return x, OK


class OsqpSolver(QPSolver):
    """OSQP on a dense sparsity pattern, set up once and updated in place."""

    name = "osqp"

    def __init__(self, n, n_eq=0, n_in=0, tol=1e-9):
        super().__init__(n, n_eq, n_in, tol)
        from scipy import sparse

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
                eps_abs=max(self.tol, 1e-7), eps_rel=0.0, max_iter=20000,
            )  # fmt: skip
        else:
            self._prob.update(q=g, l=self._l, u=self._u, Px=Px, Ax=Ax)
        # Polishing makes active bounds exact (ADMM alone stops ~1e-5 short); OSQP 1.x then
        # prints "Polishing not needed" through sys.stdout whatever `verbose` says.
        with contextlib.redirect_stdout(_NULL):
            res = self._prob.solve(raise_error=False)
        status = str(res.info.status)
        if "solved" not in status.lower() or "inaccurate" in status.lower():
            self.reset()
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
        self._prob = None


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


def make_solver(name: str, n: int, n_eq: int = 0, n_in: int = 0, tol: float = 1e-9) -> QPSolver:
    """The backend called ``name``, sized for one problem shape."""
    if name == "proxsuite":
        return ProxsuiteSolver(n, n_eq, n_in, tol)
    if name == "daqp":
        return DaqpSolver(n, n_eq, n_in, tol)
    if name == "osqp":
        return OsqpSolver(n, n_eq, n_in, tol)
    return QpsolversSolver(n, n_eq, n_in, tol, backend=name)


def available_solvers() -> list[str]:
    import qpsolvers

    return sorted(set(SOLVERS) | set(qpsolvers.available_solvers))
