"""Collision avoidance as QP inequality rows: one velocity damper per pair within ``d_i``.

For a pair at distance ``d`` with ``d_s < d_i`` (security and influence distances), the row is

    d_dot = n^T (J_p2 - J_p1) v  >=  -xi (d - d_s) / (d_i - d_s)

(Faverjon and Tournassoud's velocity damper, as in OpenSoT and mink): at ``d_i`` the pair may
approach at ``xi`` m/s, the allowed speed falls linearly to zero at ``d_s``, and below ``d_s`` the
row pushes the pair apart. ``d`` decays at most exponentially toward ``d_s``, so it never crosses it
in continuous time. Witness points, normals and Jacobians:
[`dualarm_qp.collision`][dualarm_qp.collision].

The QP has a fixed number of rows, ``n_in = max_pairs``; a row without a pair is
``-inf <= 0 v <= inf``, trivially satisfied.

Inside ``d_s`` the bound turns positive and pushes the pair apart, at most at its value at
``d = 0``, ``xi d_s / (d_i - d_s)`` (0.125 m/s with the defaults): a pair found interpenetrating,
however deep, separates at that bounded speed instead of being flung apart, and the rest of the
robot keeps its tasks as far as that allows.

Feasibility. A push-apart row is not met by zero velocity, and several of them, or a motion the
velocity box imposes, can conflict: [`SoftRows`][dualarm_qp.control.qp.SoftRows] gives every such
row a slack with an exact penalty, so the QP is feasible whatever the rows ask, and on a tick whose
rows can all be met the answer is the hard-row one. ``ctrl.last.row_slack`` reports the largest
shortfall.
"""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.collision import CollisionConfig, CollisionModel, check_config_override, read_config
from dualarm_qp.control.limits.base import Limit
from dualarm_qp.jit import kernel


@kernel
def damper_bounds(
    rows: np.ndarray, d: np.ndarray, d_s: float, scale: float, slots: np.ndarray,
    C: np.ndarray, cl: np.ndarray, cu: np.ndarray,
) -> None:  # fmt: skip
    """Fill ``cl <= C v <= cu``: row r of ``rows`` goes to ``slots[r]`` with the damper bound
    ``xi (d_s - max(d, 0)) / (d_i - d_s)`` (``scale = xi / (d_i - d_s)``): an allowed approach
    speed outside ``d_s``, a push-apart speed inside it, constant below ``d = 0``. Unused rows are
    ``-inf <= 0 v <= inf``."""
    C[:, :] = 0.0
    cl[:] = -np.inf
    cu[:] = np.inf
    n = rows.shape[1]
    for r in range(rows.shape[0]):
        s = slots[r]
        for c in range(n):
            C[s, c] = rows[r, c]
        cl[s] = scale * (d_s - max(d[r], 0.0))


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
        self._slots = np.zeros(0, int)

    @property
    def active_pairs(self) -> list[tuple[str, str]]:
        """Link-name pairs that got a row in the last tick, closest first."""
        return self.model.pair_names(self._active) if self.model is not None else []

    @property
    def active_rows(self) -> np.ndarray:
        """The row (of this limit's ``n_in``) each active pair got, in ``active_pairs`` order."""
        return self._slots.copy()

    @property
    def active_geometry(self) -> list[tuple[int, int]]:
        """The same pairs as indices into
        [`CollisionModel.shapes`][dualarm_qp.collision.CollisionModel.shapes] (for highlighting)."""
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
        self._rows = np.zeros((self.n_in, system.nv))
        self._slot_of = np.full(len(self.model.pairs), -1, dtype=np.int64)
        self._slot_buf = np.zeros(self.n_in, dtype=np.int64)
        self._taken = np.zeros(self.n_in, dtype=bool)
        self._scale = cfg.xi / (cfg.d_i - cfg.d_s)

    def forget(self) -> None:
        """Drop the last tick's pairs and their row assignment."""
        self._slot_of[:] = -1
        self._active = np.zeros(0, int)
        self._slots = np.zeros(0, int)
        self.distances = np.zeros(0)
        self.min_distance, self.min_pair = math.inf, None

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
        damper_bounds(rows, d, self.config.d_s, self._scale, slots, C, cl, cu)
        self._slots = slots
