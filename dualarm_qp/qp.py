"""Assembles the QP of one tick from tasks and limits, into buffers allocated once.

Tasks are stacked by level into one matrix ``M`` (rows x nv) with right-hand side ``r`` and
per-row square-root weights ``s``. The weighted cost of a set of rows is

    1/2 || diag(s) (M v - r) ||^2   ->   H = (sM)^T (sM),   g = -(sM)^T (s r)

The box is the clipped intersection of every limit's box (see :mod:`dualarm_qp.limits`).
"""

from __future__ import annotations

import numpy as np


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
        self._tmp = np.zeros((2, nv))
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
        np.multiply(self.M, self.s[:, None], out=self.sM)
        np.multiply(self.r, self.s, out=self.sr)

    def cost(self, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(H, g)`` of the weighted least squares over ``rows`` (all rows by default)."""
        sM = self.sM if rows is None else self.sM[rows]
        sr = self.sr if rows is None else self.sr[rows]
        np.matmul(sM.T, sM, out=self.H)
        np.matmul(sM.T, sr, out=self.g)
        np.negative(self.g, out=self.g)
        lm = self.lm(rows)
        if lm:
            self.H.flat[:: self.H.shape[0] + 1] += lm
        return self.H, self.g

    def lm(self, rows: slice | None = None) -> float:
        """Sum of the Levenberg-Marquardt damping of the tasks whose rows lie in ``rows``."""
        if rows is None:
            return sum(t.lm for t in self.tasks)
        total = 0.0
        for t, sl in zip(self.tasks, self.task_rows, strict=True):
            if rows is None or (sl.start >= rows.start and sl.stop <= rows.stop):
                total += t.lm
        return total

    @staticmethod
    def _intersect(cur: np.ndarray, new, tmp: np.ndarray, out: np.ndarray) -> None:
        """Clip the new box (2, nv) into the running one: never empty, the earlier box wins."""
        # Both rows in two raw ufunc calls: np.clip's wrapper costs more than the arithmetic.
        np.maximum(new, cur[0], out=tmp)
        np.minimum(tmp, cur[1], out=out)

    def _merge_constant_boxes(self, nv: int) -> list:
        """Runs of consecutive constant limits become one precomputed (2, nv) box stage."""
        stages: list = []
        for lim in self.limits:
            if lim.constant:
                box = np.array(lim.bounds(None, 1.0, None), dtype=float)
                if stages and isinstance(stages[-1], np.ndarray):
                    self._intersect(stages[-1], box, np.empty((2, nv)), stages[-1])
                else:
                    stages.append(box)
            else:
                stages.append(lim)
        return stages

    def compute_bounds(self, kin, dt: float, v_prev: np.ndarray) -> None:
        """The box: every limit's bounds, intersected in priority order."""
        box, tmp = self.box, self._tmp
        cur = None  # the running box; the first stage's own array until something is clipped
        for stage in self._stages:
            new = stage if isinstance(stage, np.ndarray) else stage.bounds(kin, dt, v_prev)
            if new is None:
                continue
            if cur is None:
                cur = new
                continue
            self._intersect(cur, new, tmp, box)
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
