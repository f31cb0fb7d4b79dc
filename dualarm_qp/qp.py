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
        self.s_version: dict[int, int] = {}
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
        self.lo = np.zeros(nv)
        self.hi = np.zeros(nv)
        self._tmp = np.zeros(nv)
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
        for t, sl in zip(self.tasks, self.task_rows, strict=True):
            if self.s_version.get(id(t)) != t.weight_version:
                self.s[sl] = t.sqrt_weight
                self.s_version[id(t)] = t.weight_version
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
        total = 0.0
        for t, sl in zip(self.tasks, self.task_rows, strict=True):
            if rows is None or (sl.start >= rows.start and sl.stop <= rows.stop):
                total += t.lm
        return total

    @staticmethod
    def _intersect(lo, hi, box_lo, box_hi, tmp) -> None:
        """Clip the new box into the running one: never empty, the earlier box wins."""
        # Raw ufuncs: np.clip's Python wrapper costs more than the arithmetic here.
        np.maximum(box_lo, lo, out=tmp)
        np.minimum(tmp, hi, out=tmp)
        np.maximum(box_hi, lo, out=lo)
        np.minimum(lo, hi, out=hi)
        lo[:] = tmp

    def _merge_constant_boxes(self, nv: int) -> list:
        """Runs of consecutive constant limits become one precomputed (lo, hi) stage."""
        stages: list = []
        for lim in self.limits:
            if lim.constant:
                box = lim.bounds(None, 1.0, None)
                if stages and isinstance(stages[-1], tuple):
                    self._intersect(*stages[-1], box[0], box[1], np.empty(nv))
                else:
                    stages.append((np.array(box[0], float), np.array(box[1], float)))
            else:
                stages.append(lim)
        return stages

    def compute_bounds(self, kin, dt: float, v_prev: np.ndarray) -> None:
        """The box: every limit's bounds, intersected in priority order."""
        lo, hi, tmp = self.lo, self.hi, self._tmp
        first = True
        for stage in self._stages:
            box = stage if isinstance(stage, tuple) else stage.bounds(kin, dt, v_prev)
            if box is None:
                continue
            if first:  # nothing to intersect with yet
                lo[:] = box[0]
                hi[:] = box[1]
                first = False
            else:
                self._intersect(lo, hi, box[0], box[1], tmp)
        if first:
            lo[:] = -np.inf
            hi[:] = np.inf

    def compute_inequalities(self, kin, dt: float) -> None:
        """Fill the inequality rows; after the box, which rows may need to stay feasible in."""
        row = 0
        for lim in self.limits:
            if lim.n_in:
                sl = slice(row, row + lim.n_in)
                lim.inequalities(kin, dt, self.C[sl], self.cl[sl], self.cu[sl])
                row += lim.n_in
