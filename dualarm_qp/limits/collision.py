"""Collision avoidance as QP inequality rows: one velocity damper per pair within ``d_i``.

For a pair at distance ``d`` with ``d_s < d_i`` (security and influence distances), the row is

    d_dot = n^T (J_p2 - J_p1) v  >=  -xi (d - d_s) / (d_i - d_s)

(Faverjon and Tournassoud's velocity damper, as in OpenSoT and mink): at ``d_i`` the pair may
approach at ``xi`` m/s, the allowed speed falls linearly to zero at ``d_s``, and below ``d_s`` the
row pushes the pair apart. ``d`` decays at most exponentially toward ``d_s``, so it never crosses
it in continuous time. Witness points, normals and Jacobians: :mod:`dualarm_qp.collision`.

The QP has a fixed number of rows, ``n_in = max_pairs``; a row without a pair is
``-inf <= 0 v <= inf``, trivially satisfied. A row whose pair cannot be moved apart
(a zero Jacobian row, e.g. at a singularity) only forbids approach (``cl <= 0``), so the rows
alone never make the QP infeasible. The rows are hard: a hard relative task in conflict with
them is relaxed through its slack and reported unmet (``ctrl.last.relative_task_met``).
"""

from __future__ import annotations

import math

import numpy as np

from ..collision import CollisionConfig, CollisionModel, check_config_override, read_config
from .base import Limit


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

    @property
    def active_pairs(self) -> list[tuple[str, str]]:
        """Link-name pairs that got a row in the last tick, closest first."""
        return self.model.pair_names(self._active) if self.model is not None else []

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
        self._scale = cfg.xi / (cfg.d_i - cfg.d_s)

    def inequalities(self, kin, dt, C, cl, cu) -> None:
        cm = self.model
        act = cm.compute(kin.q)
        k = act.size
        C[k:] = 0.0
        cl[k:] = -np.inf
        cu[:] = np.inf
        self.min_distance, self.min_pair = cm.min_distance, cm.min_pair
        d = cm.rows(kin, C)
        self.distances = d
        self._active = act
        if k == 0:
            return
        np.multiply(d - self.config.d_s, -self._scale, out=cl[:k])
        # A row that cannot push its pair apart may still forbid approach: keep it feasible.
        stuck = np.einsum("ij,ij->i", C[:k], C[:k]) < 1e-12
        if stuck.any():
            cl[:k][stuck] = np.minimum(cl[:k][stuck], 0.0)
