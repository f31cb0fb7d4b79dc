"""Assembles the QP of one tick from tasks and limits, into buffers allocated once.

Tasks are stacked by level into one matrix ``M`` (rows x nv) with right-hand side ``r`` and
per-row square-root weights ``s``. The weighted cost of a set of rows is

    1/2 || diag(s) (M v - r) ||^2   ->   H = (sM)^T (sM),   g = -(sM)^T (s r)

The box is the clipped intersection of every limit's box (see :mod:`dualarm_qp.limits`).
"""

from __future__ import annotations

import numpy as np

from .jit import kernel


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
        for lim in self.limits:
            if hasattr(lim, "attach_box"):  # rows that must stay feasible within the box
                lim.attach_box(self.lo, self.hi)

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
        """Fill the inequality rows; after the box, which rows may need to stay feasible in."""
        row = 0
        for lim in self.limits:
            if lim.n_in:
                sl = slice(row, row + lim.n_in)
                lim.inequalities(kin, dt, self.C[sl], self.cl[sl], self.cu[sl])
                row += lim.n_in
