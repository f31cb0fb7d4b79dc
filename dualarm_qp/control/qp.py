"""Assembles the QP of one tick from tasks and limits, into buffers allocated once.

Tasks are stacked by level into one matrix ``M`` (rows x nv) with right-hand side ``r`` and
per-row square-root weights ``s``. The weighted cost of a set of rows is

    1/2 || diag(s) (M v - r) ||^2   ->   H = (sM)^T (sM),   g = -(sM)^T (s r)

The box is the clipped intersection of every limit's box (see
[`dualarm_qp.control.limits`][dualarm_qp.control.limits]).

Always feasible. The box is never empty, and an inequality row ``cl <= C v <= cu`` never makes
the QP infeasible: a row that the box's point nearest zero, ``v0 = clip(0, lo, hi)``, meets is
kept hard, so ``v0`` meets every hard row at once; a row that ``v0`` violates (a collision pair
pushed apart, a motion the box imposes) gets a slack on its violated side,

    C_i v + s_i >= cl_i      (or  C_i v - s_i <= cu_i),     0 <= s_i <= s0_i,

with the exact penalty ``w s_i + mu/2 s_i^2`` in the cost
([`SoftRows`][dualarm_qp.control.qp.SoftRows]), where ``s0_i`` is the row's shortfall at ``v0`` plus
a margin (1 cm/s and 5 %). Then ``(v0, s0)`` is feasible, whatever the rows say, and no row is ever
met much worse than by ``v0``: a pair in penetration is pushed apart as far as the others allow, and
never driven deeper faster than 1 cm/s beyond what standing still would do. The penalty is exact:
when the hard rows are feasible and ``w`` exceeds their multipliers, the optimum has ``s = 0`` and
is the hard-row optimum.
"""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.jit import kernel


@kernel
def weighted_cost(
    M: np.ndarray, r: np.ndarray, s: np.ndarray, lm: float, H: np.ndarray, g: np.ndarray
) -> None:
    """``H = M^T diag(s^2) M + lm I`` and ``g = -M^T diag(s^2) r``, skipping zero entries.

    Row by row, as outer products: the posture, base and damping rows have one non-zero each,
    so the cost of the whole stack is about that of the two 6-row pose tasks.
    """
    m, n = M.shape
    H[:, :] = 0.0
    g[:] = 0.0
    for k in range(m):
        w = s[k] * s[k]
        if w == 0.0:
            continue
        for i in range(n):
            a = w * M[k, i]
            if a == 0.0:
                continue
            g[i] -= a * r[k]
            for j in range(i, n):
                H[i, j] += a * M[k, j]
    for i in range(n):
        H[i, i] += lm
        for j in range(i + 1, n):
            H[j, i] = H[i, j]


@kernel
def violated_at_v0(
    C: np.ndarray, cl: np.ndarray, cu: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    rows: np.ndarray, sign: np.ndarray, short: np.ndarray,
) -> int:  # fmt: skip
    """The rows that ``v0 = clip(0, lo, hi)`` violates into ``rows[:k]``; ``sign`` +1 where v0 is
    below ``cl``, -1 where it is above ``cu``; ``short`` by how much. Returns k."""
    k = 0
    for i in range(C.shape[0]):
        rate = 0.0
        for j in range(C.shape[1]):
            c = C[i, j]
            if c != 0.0:
                rate += c * min(max(0.0, lo[j]), hi[j])
        # Rows v0 meets by less than 1e-6 count too: hard, they would leave the QP's feasible
        # set a sliver around v0, where active-set steps degenerate.
        if rate < cl[i] + 1e-6:
            rows[k], sign[k], short[k] = i, 1.0, max(cl[i] - rate, 0.0)
            k += 1
        elif rate > cu[i] - 1e-6:
            rows[k], sign[k], short[k] = i, -1.0, max(rate - cu[i], 0.0)
            k += 1
    return k


@kernel
def augment(
    H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, C: np.ndarray,
    rows: np.ndarray, cols: np.ndarray, sign: np.ndarray, short: np.ndarray, w: float,
    scale: float, Ha: np.ndarray, ga: np.ndarray, loa: np.ndarray, hia: np.ndarray,
    Ca: np.ndarray,
) -> None:  # fmt: skip
    """The QP over ``[v; t]`` with ``t = scale s`` (see
    [`SoftRows`][dualarm_qp.control.qp.SoftRows]): copy the v blocks; soft row ``rows[r]`` gets
    slack column ``cols[r]`` with its +-1/scale, its cost ``w/scale`` and its cap, scale times the
    row's shortfall at v0. A slack column no soft row has is held at 0 (a fixed-size layout).
    ``Ha``'s slack block and ``loa``'s are set once."""
    n = H.shape[0]
    for i in range(n):
        for j in range(n):
            Ha[i, j] = H[i, j]
        ga[i] = g[i]
        loa[i] = lo[i]
        hia[i] = hi[i]
    for i in range(n, Ha.shape[0]):
        ga[i] = 0.0
        hia[i] = 0.0
    for i in range(C.shape[0]):
        for j in range(n):
            Ca[i, j] = C[i, j]
        for j in range(n, Ca.shape[1]):
            Ca[i, j] = 0.0
    for r in range(rows.shape[0]):
        col = n + cols[r]
        Ca[rows[r], col] = sign[r] / scale
        ga[col] = w / scale
        # A margin keeps (v0, shortfall) strictly inside and the caps mostly inactive: where
        # v0's box bounds and many slack caps are active at once, DAQP's active set cycles and
        # ProxSuite stalls (measured deep in penetration: 40 % of its ticks at a 1 mm/s margin,
        # under 1 % at 1 cm/s + 5 %).
        hia[col] = scale * (short[r] * 1.05 + 1e-2)


class SoftRows:
    """Slacks for the inequality rows that zero velocity cannot meet
    ([the module docstring][dualarm_qp.control.qp]).

    ``weight`` ``w`` is the exact penalty's linear weight, in cost units per unit of row
    violation (m/s for collision rows). It must exceed the rows' multipliers on feasible ticks:
    measured up to 6e4 with the default gains (the hard relative task, weighted 1e4, pressing
    into the other arm), so 1e7 leaves room for gains ten times the default. ``curvature``
    ``mu`` keeps the Hessian positive definite (DAQP needs it); it only shapes how several rows
    that cannot all be met share the shortfall.

    The QP's variables are ``[v; t]`` with ``t = c s`` (``c``: ``scale``): the cost
    ``(w/c) t + mu/(2 c^2) t^2``, the row coefficient ``+-1/c``. Each backend takes the scale
    that suits it (`slack_scale`). With ``c = 1`` the
    multiplier of a slack's bound is of the order of ``w``, which ADMM (OSQP) needs thousands
    of iterations to grow to; with ``c = w`` it is below 1 (measured on a pressed drag-through
    tick: OSQP 400 iterations instead of its cap of 4000, ProxSuite 16 instead of 22-41, the
    same v to 1e-12). DAQP, an exact active set, wants ``c = 1``: scaled, its dual's tiny
    entries make it report deep-penetration QPs infeasible.

    After `select`, ``k`` rows are soft; [`qp`][dualarm_qp.control.qp.SoftRows.qp] gives the QP over
    ``[v; t]`` from the v-only one, into buffers made once per k.
    """

    def __init__(self, nv: int, n_in: int, weight: float = 1e7, curvature: float = 1e6):
        self.nv, self.n_in = nv, n_in
        self.weight, self.curvature = float(weight), float(curvature)
        self.rows = np.zeros(n_in, dtype=np.int64)
        self.sign = np.zeros(n_in)
        self.short = np.zeros(n_in)  # each soft row's shortfall at v0: its slack's cap
        self.k = 0
        self.enabled = True  # False: every row stays hard (for comparison)
        self.slack = np.zeros(0)  # s of the last solution, per soft row (row units)
        self._buffers: dict[tuple[int, int, float], tuple] = {}
        self._compact = np.arange(n_in, dtype=np.int64)  # soft row r -> slack r
        if n_in:
            # Load the kernel that only rows zero velocity cannot meet reach (a few ms in a
            # fresh process), now rather than on the first such tick.
            z = np.zeros(nv)
            self.k = 1
            self.qp(np.eye(nv), z, z, z, None, np.zeros((n_in, nv)))
            self.k = 0

    def select(self, C, cl, cu, lo, hi) -> int:
        on = self.enabled and self.n_in
        self.k = violated_at_v0(C, cl, cu, lo, hi, self.rows, self.sign, self.short) if on else 0
        return self.k

    def slacks(self, fixed: bool) -> int:
        """The QP's number of slack variables this tick: k, or, with ``fixed`` and any soft
        row, one per row (a backend then keeps two workspaces: without slacks and with)."""
        return self.n_in if fixed and self.k else self.k

    def _buffer(self, m: int, n_eq: int, c: float) -> tuple:
        buf = self._buffers.get((m, n_eq, c))
        if buf is None:
            n = self.nv + m
            Ha = np.zeros((n, n))
            Ha[self.nv :, self.nv :] = self.curvature / c**2 * np.eye(m)
            ga = np.zeros(n)
            loa = np.zeros(n)  # the slacks' lower bound stays 0
            hia = np.zeros(n)
            Ea = np.zeros((n_eq, n))
            buf = self._buffers[(m, n_eq, c)] = (Ha, ga, loa, hia, np.zeros((self.n_in, n)), Ea)
        return buf

    def scale(self, kind: str) -> float:
        """``c`` for a backend's `slack_scale`."""
        return self.weight if kind == "weight" else 1.0

    def qp(self, H, g, lo, hi, E, C, c: float = 1.0, fixed: bool = False):
        """``(H, g, lo, hi, E, C)`` over ``[v; t]``; the row bounds and ``e`` are unchanged.

        ``fixed``: one slack per row, those of hard rows held at 0, so the QP's size never
        changes (for backends whose workspace is set up per size); else one per soft row."""
        k = self.k
        n_eq = 0 if E is None else E.shape[0]
        Ha, ga, loa, hia, Ca, Ea = self._buffer(self.slacks(fixed), n_eq, c)
        rows, sign, short = self.rows[:k], self.sign[:k], self.short[:k]
        cols = rows if fixed else self._compact[:k]
        augment(H, g, lo, hi, C, rows, cols, sign, short, self.weight, c, Ha, ga, loa, hia, Ca)
        if E is not None:
            Ea[:, : self.nv] = E
        return Ha, ga, loa, hia, (None if E is None else Ea), Ca

    def take(self, t: np.ndarray, c: float, fixed: bool) -> None:
        """Keep the slacks ``s`` of a solution's slack part ``t``, per soft row."""
        self.slack = (t[self.rows[: self.k]] if fixed else t) / c


@kernel
def intersect(cur: np.ndarray, new: np.ndarray, out: np.ndarray) -> None:
    """Clip box ``new`` (2, nv) into ``cur``: ``out = min(max(new, cur_lo), cur_hi)`` row-wise.

    Never empty, and the earlier box wins where they conflict. ``out`` may alias ``cur``.
    """
    for i in range(new.shape[1]):
        lo, hi = cur[0, i], cur[1, i]
        out[0, i] = min(max(new[0, i], lo), hi)
        out[1, i] = min(max(new[1, i], lo), hi)


class Problem:
    def __init__(self, system, tasks, limits):
        self.system = system
        nv = system.nv
        # Stable sort by level: rows of one level are contiguous, level 1 first.
        self.tasks = sorted(tasks, key=lambda t: t.level)
        sizes = [t.bind(system) for t in self.tasks]
        m = int(sum(sizes))
        self.M = np.zeros((m, nv))
        self.r = np.zeros(m)
        self.s = np.zeros(m)
        self.sM = np.zeros((m, nv))
        self.sr = np.zeros(m)
        self._versions: list[int] = []
        self.task_rows: list[slice] = []
        row = 0
        for t, n in zip(self.tasks, sizes, strict=True):
            sl = slice(row, row + n)
            t.attach(self.M[sl], self.r[sl])
            self.task_rows.append(sl)
            row += n
        self.levels: dict[int, slice] = {}
        for t, sl in zip(self.tasks, self.task_rows, strict=True):
            prev = self.levels.get(t.level)
            self.levels[t.level] = slice(prev.start if prev else sl.start, sl.stop)
        self.limits = sorted(limits, key=lambda lim: lim.priority)
        for lim in self.limits:
            lim.bind(system)
        self._stages = self._merge_constant_boxes(nv)
        self.n_in = int(sum(lim.n_in for lim in self.limits))
        self.C = np.zeros((self.n_in, nv))
        self.cl = np.zeros(self.n_in)
        self.cu = np.zeros(self.n_in)
        self.box = np.zeros((2, nv))
        self.lo, self.hi = self.box  # views: rows of the box
        self.H = np.zeros((nv, nv))
        self.g = np.zeros(nv)
        self.soft = SoftRows(nv, self.n_in)

    def compute_rows(self, kin, dt: float) -> None:
        for t in self.tasks:
            t.compute(kin, dt)
        self.refresh_weights()

    def refresh_weights(self) -> None:
        """Copy each task's row weights into ``s`` when a task's weights have changed."""
        versions = [t.weight_version for t in self.tasks]
        if versions != self._versions:
            for t, sl in zip(self.tasks, self.task_rows, strict=True):
                self.s[sl] = t.sqrt_weight
            self._versions = versions

    def scale_rows(self) -> None:
        """``sM = diag(s) M`` and ``sr = diag(s) r``, the weighted rows the strict levels use."""
        np.multiply(self.M, self.s[:, None], out=self.sM)
        np.multiply(self.r, self.s, out=self.sr)

    def cost(self, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(H, g)`` of the weighted least squares over ``rows`` (all rows by default)."""
        if rows is None:
            weighted_cost(self.M, self.r, self.s, self.lm(), self.H, self.g)
        else:
            weighted_cost(self.M[rows], self.r[rows], self.s[rows], self.lm(rows), self.H, self.g)
        return self.H, self.g

    def lm(self, rows: slice | None = None) -> float:
        """Sum of the Levenberg-Marquardt damping of the tasks whose rows lie in ``rows``."""
        total = 0.0
        if rows is None:
            for t in self.tasks:  # a plain loop: a generator costs more on five tasks
                total += t.lm
            return total
        for t, sl in zip(self.tasks, self.task_rows, strict=True):
            if rows is None or (sl.start >= rows.start and sl.stop <= rows.stop):
                total += t.lm
        return total

    def _merge_constant_boxes(self, nv: int) -> list:
        """Runs of consecutive constant limits become one precomputed (2, nv) box stage."""
        stages: list = []
        for lim in self.limits:
            if lim.constant:
                box = np.array(lim.bounds(None, 1.0, None), dtype=float)
                if stages and isinstance(stages[-1], np.ndarray):
                    intersect(stages[-1], box, stages[-1])
                else:
                    stages.append(box)
            else:
                stages.append(lim)
        return stages

    def compute_bounds(self, kin, dt: float, v_prev: np.ndarray) -> None:
        """The box: every limit's bounds, intersected in priority order."""
        box = self.box
        cur = None  # the running box; the first stage's own array until something is clipped
        for stage in self._stages:
            new = stage if isinstance(stage, np.ndarray) else stage.bounds(kin, dt, v_prev)
            if new is None:
                continue
            if cur is None:
                cur = new
                continue
            intersect(cur, new, box)
            cur = box
        if cur is None:
            box[0], box[1] = -np.inf, np.inf
        elif cur is not box:
            box[:] = cur

    def compute_inequalities(self, kin, dt: float) -> None:
        """Fill the inequality rows; after the box, which decides the rows that get a slack."""
        row = 0
        for lim in self.limits:
            if lim.n_in:
                sl = slice(row, row + lim.n_in)
                lim.inequalities(kin, dt, self.C[sl], self.cl[sl], self.cu[sl])
                row += lim.n_in
        self.soft.select(self.C, self.cl, self.cu, self.lo, self.hi)


# -- the tick's checks of a solution, on the same rows and box ---------------------------------
@kernel
def clip_into(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, out: np.ndarray) -> bool:
    """``out = min(max(v, lo), hi)``; False if v has a non-finite entry."""
    finite = True
    for i in range(v.shape[0]):
        x = v[i]
        finite = finite and math.isfinite(x)
        out[i] = min(max(x, lo[i]), hi[i])
    return finite


@kernel
def residual(M: np.ndarray, r: np.ndarray, s: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """``(max |M_i v - r_i| over the rows of non-zero weight, max |r_i|)``."""
    res = 0.0
    rmax = 0.0
    for i in range(M.shape[0]):
        rmax = max(rmax, abs(r[i]))
        if s[i] > 0.0:
            acc = -r[i]
            for j in range(M.shape[1]):
                acc += M[i, j] * v[j]
            res = max(res, abs(acc))
    return res, rmax
