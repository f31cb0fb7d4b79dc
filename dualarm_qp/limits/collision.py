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
from ..jit import kernel
from .base import Limit

_BIG = 1e6  # stands in for an infinite side of the box


@kernel
def damper_bounds(
    rows: np.ndarray, d: np.ndarray, d_s: float, scale: float, lo: np.ndarray, hi: np.ndarray,
    has_box: bool, slots: np.ndarray, C: np.ndarray, cl: np.ndarray, cu: np.ndarray,
    cap: np.ndarray,
) -> None:  # fmt: skip
    """Fill ``cl <= C v <= cu``: row r of ``rows`` goes to ``slots[r]`` with the damper bound
    ``-xi (d - d_s) / (d_i - d_s)`` (``scale = xi / (d_i - d_s)``), kept feasible within the box
    (see the module docstring). Unused rows are ``-inf <= 0 v <= inf``. ``cap[r]``: the bound
    that the box's point nearest zero, v0, satisfies with a margin."""
    C[:, :] = 0.0
    cl[:] = -np.inf
    cu[:] = np.inf
    n = rows.shape[1]
    for r in range(rows.shape[0]):
        low = (d[r] - d_s) * -scale
        rate = 0.0  # the row's d_dot at v0
        if has_box:
            for c in range(n):
                rate += rows[r, c] * min(max(0.0, lo[c]), hi[c])
        cap[r] = rate - (1e-3 + 0.02 * abs(rate))  # a margin the solvers resolve
        if 0.0 <= d[r] < d_s:
            # A push-apart row just inside d_s undoes the tick's linearisation error: capped at
            # what the box can reach on its own.
            if has_box:
                reach = 0.0
                for c in range(n):
                    b = rows[r, c]
                    reach += max(b, 0.0) * min(hi[c], _BIG) + min(b, 0.0) * max(lo[c], -_BIG)
                low = min(low, reach - 1e-3 - 0.05 * abs(reach))
        else:
            # Every other row is met by v0: the QP stays feasible whatever the others do.
            low = min(low, cap[r])
        s = slots[r]
        for c in range(n):
            C[s, c] = rows[r, c]
        cl[s] = low


@kernel
def assign_slots(active: np.ndarray, slot_of: np.ndarray, slots: np.ndarray, taken: np.ndarray):
    """The QP row of each active pair into ``slots``: a pair keeps last tick's row, new pairs
    take the free rows in order. ``slot_of`` (per pair, -1 for none) is updated in place."""
    taken[:] = False
    for r in range(active.shape[0]):
        s = slot_of[active[r]]
        slots[r] = s
        if s >= 0:
            taken[s] = True
    slot_of[:] = -1
    free = 0
    for r in range(active.shape[0]):
        if slots[r] < 0:
            while taken[free]:
                free += 1
            slots[r] = free
            taken[free] = True
        slot_of[active[r]] = slots[r]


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
        return self._slots.copy() if self._cl is not None else np.zeros(0, int)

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
        self._cap = np.zeros(self.n_in)
        self._slot_of = np.full(len(self.model.pairs), -1, dtype=np.int64)
        self._slot_buf = np.zeros(self.n_in, dtype=np.int64)
        self._taken = np.zeros(self.n_in, dtype=bool)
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
        # With no active pair the same calls clear every row and every slot.
        rows = self._rows[:k]
        d = self.distances = cm.rows(kin, rows)
        # A pair keeps its row from tick to tick, so the solver's warm start (its dual values
        # per row) stays attached to the same pair; new pairs take the free rows.
        slots = self._slot_buf[:k]
        assign_slots(act, self._slot_of, slots, self._taken)
        lo, hi = self.box if self.box is not None else (self._v0, self._v0)
        cap = self._cap[:k]
        damper_bounds(
            rows, d, self.config.d_s, self._scale, lo, hi, self.box is not None, slots, C, cl,
            cu, cap,
        )  # fmt: skip
        self._cl, self._slots, self._v0_cap = cl, slots, cap

    def relax(self) -> bool:
        """Lower the push-apart rows of the last tick to what v0 satisfies, so the QP is
        feasible for certain; True if anything changed (the controller then solves again)."""
        if self._cl is None:
            return False
        cur = self._cl[self._slots]
        changed = bool(np.any(cur > self._v0_cap))
        self._cl[self._slots] = np.minimum(cur, self._v0_cap)
        return changed
