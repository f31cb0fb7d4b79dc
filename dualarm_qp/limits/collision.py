"""Collision avoidance as QP inequality rows: one velocity damper per pair within ``d_i``.

For a pair at distance ``d`` with ``d_s < d_i`` (security and influence distances), the row is

    d_dot = n^T (J_p2 - J_p1) v  >=  -xi (d - d_s) / (d_i - d_s)

(Faverjon and Tournassoud's velocity damper, as in OpenSoT and mink): at ``d_i`` the pair may
approach at ``xi`` m/s, the allowed speed falls linearly to zero at ``d_s``, and below ``d_s`` the
row pushes the pair apart. ``d`` decays at most exponentially toward ``d_s``, so it never crosses
it in continuous time. Witness points, normals and Jacobians: :mod:`dualarm_qp.collision`.

The QP has a fixed number of rows, ``n_in = max_pairs``; a row without a pair is
``-inf <= 0 v <= inf``, trivially satisfied.

Feasibility. The rows are hard: a hard relative task in conflict with them is relaxed through
its slack and reported unmet (``ctrl.last.relative_task_met``). They yield to the velocity box
of the other limits, as later limits do: when ``box`` holds the QP's box (``(lo, hi)`` arrays the
controller updates in place before the rows are filled), each row's bound is lowered to the
largest ``d_dot`` the box allows, so a motion the box imposes (recovering a joint limit, an
imposed joint speed) slows the approach as much as it can but never makes the QP infeasible
on its own. Without a box, a row whose Jacobian vanishes only forbids approach (``cl <= 0``).
"""

from __future__ import annotations

import math

import numpy as np

from ..collision import CollisionConfig, CollisionModel, check_config_override, read_config
from .base import Limit

_BIG = 1e6  # stands in for an infinite side of the box


class CollisionLimit(Limit):
    """Avoid collisions between the arms, the bases and each arm itself.

    Args (each overrides the preset's ``[collision]`` table; None keeps it):
        d_s: security distance in m (default 0.02).
        d_i: influence distance in m (default 0.10).
        xi: damper speed in m/s (default 0.5).
        max_pairs: number of QP rows, the closest pairs first (default 20).

    After each tick: ``active_pairs`` (link-name pairs with a row, closest first),
    ``distances`` (their distances, m), ``min_distance`` (closest distance among the pairs the
    broad phase kept; ``inf`` when no pair is within reach of ``d_i``) and ``min_pair``.
    """

    name = "collision"
    priority = 1

    def __init__(
        self,
        d_s: float | None = None,
        d_i: float | None = None,
        xi: float | None = None,
        max_pairs: int | None = None,
    ):
        self._overrides = {
            "d_s": check_config_override("d_s", d_s),
            "d_i": check_config_override("d_i", d_i),
            "xi": check_config_override("xi", xi),
            "max_pairs": check_config_override("max_pairs", max_pairs, int),
        }
        self.model: CollisionModel | None = None
        self.config: CollisionConfig | None = None
        self.distances = np.zeros(0)
        self.min_distance = math.inf
        self.min_pair: tuple[str, str] | None = None
        self._active = np.zeros(0, int)
        self.box: tuple[np.ndarray, np.ndarray] | None = None
        self._cl: np.ndarray | None = None
        self._slots = np.zeros(0, int)

    @property
    def active_pairs(self) -> list[tuple[str, str]]:
        """Link-name pairs that got a row in the last tick, closest first."""
        return self.model.pair_names(self._active) if self.model is not None else []

    @property
    def active_rows(self) -> np.ndarray:
        """The row (of this limit's ``n_in``) each active pair got, in ``active_pairs`` order."""
        return self._slots if self._cl is not None else np.zeros(0, int)

    @property
    def active_geometry(self) -> list[tuple[int, int]]:
        """The same pairs as indices into :meth:`CollisionModel.shapes` (for highlighting)."""
        cm = self.model
        if cm is None:
            return []
        return [(cm.pairs[k].g1, cm.pairs[k].g2) for k in self._active.tolist()]

    def bind(self, system) -> None:
        super().bind(system)
        cfg = read_config(system)
        given = {k: v for k, v in self._overrides.items() if v is not None}
        if given:
            from dataclasses import replace

            cfg = replace(cfg, **given).validated("<argument>", prefix="")
        self.config = cfg
        self.model = CollisionModel(system, cfg)
        self.n_in = cfg.max_pairs
        self._v0 = np.zeros(system.nv)
        self._rows = np.zeros((self.n_in, system.nv))
        self._low = np.zeros(self.n_in)
        self._slot_of: dict[int, int] = {}
        self._scale = cfg.xi / (cfg.d_i - cfg.d_s)

    def attach_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Take the QP's box arrays (updated in place before the rows are filled each tick)."""
        self.box = (lo, hi)

    def inequalities(self, kin, dt, C, cl, cu) -> None:
        cm = self.model
        act = cm.compute(kin.q)
        k = act.size
        self.min_distance, self.min_pair = cm.min_distance, cm.min_pair
        self._active = act
        C[:] = 0.0
        cl[:] = -np.inf
        cu[:] = np.inf
        if k == 0:
            self.distances = cm.active_distance
            self._slot_of = {}
            self._cl = None
            return
        rows, low = self._rows[:k], self._low[:k]
        d = self.distances = cm.rows(kin, rows)
        np.multiply(d - self.config.d_s, -self._scale, out=low)
        # v0: the point of the box nearest to zero (zero unless a limit imposes motion).
        if self.box is not None:  # raw ufuncs: np.clip's wrapper costs more on a scalar
            np.minimum(np.maximum(0.0, self.box[0], out=self._v0), self.box[1], out=self._v0)
        if self._v0.any():
            v0_rate = rows @ self._v0
            cap = v0_rate - (1e-3 + 0.02 * np.abs(v0_rate))  # a margin the solvers resolve
        else:
            cap = -1e-3
        # Rows that v0 satisfies keep the QP feasible whatever the others do: every row except
        # the push-apart rows of pairs just inside d_s (0 <= d < d_s), which undo the tick's
        # linearisation error; those are capped at what the box can reach on its own.
        band = (d >= 0.0) & (d < self.config.d_s)
        np.minimum(low, cap, out=low, where=~band)
        if band.any() and self.box is not None:
            lo, hi = self.box
            b = rows[band]
            reach = np.maximum(b, 0.0) @ np.minimum(hi, _BIG)
            reach += np.minimum(b, 0.0) @ np.maximum(lo, -_BIG)
            low[band] = np.minimum(low[band], reach - 1e-3 - 0.05 * np.abs(reach))
        # A pair keeps its row from tick to tick, so the solver's warm start (its dual values
        # per row) stays attached to the same pair; new pairs take the free rows.
        slots = self._assign_slots(act.tolist())
        C[slots] = rows
        cl[slots] = low
        self._cl, self._slots, self._v0_cap = cl, slots, cap

    def _assign_slots(self, pairs: list[int]) -> np.ndarray:
        prev = self._slot_of
        slots = [prev.get(p, -1) for p in pairs]
        taken = set(slots)
        free = (s for s in range(self.n_in) if s not in taken)
        slots = [s if s >= 0 else next(free) for s in slots]
        self._slot_of = dict(zip(pairs, slots, strict=True))
        return np.array(slots)

    def relax(self) -> bool:
        """Lower the push-apart rows of the last tick to what v0 satisfies, so the QP is
        feasible for certain; True if anything changed (the controller then solves again)."""
        if self._cl is None:
            return False
        cur = self._cl[self._slots]
        changed = bool(np.any(cur > self._v0_cap))
        self._cl[self._slots] = np.minimum(cur, self._v0_cap)
        return changed
