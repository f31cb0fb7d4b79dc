"""The limit interface: a box on v, and optionally inequality rows.

The controller intersects the boxes of all limits in order of ``priority`` (0 first). Each new
box is clipped into the running intersection, so the result is never empty: when two limits
conflict, the earlier one wins. Velocity limits come first (they are physical), position
limits next, acceleration limits last.
"""

from __future__ import annotations

import numpy as np


class Limit:
    """Yields velocity bounds ``lo <= v <= hi`` (over nv) and/or rows ``cl <= C v <= cu``."""

    name = "limit"
    priority = 1
    n_in = 0  # number of inequality rows; fixed after bind
    # A constant box (the same every tick) is merged with its neighbours once, at bind time.
    constant = False

    def bind(self, system) -> None:
        """Size the limit for ``system`` (called once by the controller): ``self.box`` starts
        as the unbounded (2, nv) box; a limit with rows sets ``n_in`` here."""
        self.system = system
        # Rows lo and hi of one (2, nv) array: the QP intersects both rows in one ufunc call.
        self.box = np.empty((2, system.nv))
        self.box[0], self.box[1] = -np.inf, np.inf
        self.lo, self.hi = self.box

    def bounds(self, kin, dt: float, v_prev: np.ndarray) -> np.ndarray | None:
        """Return the box ``[lo; hi]`` (2, nv), usually ``self.box``, or None for no box.

        ``lo, hi = limit.bounds(...)`` unpacks it."""
        return None

    def inequalities(self, kin, dt: float, C: np.ndarray, cl: np.ndarray, cu: np.ndarray) -> None:
        """Fill this limit's ``n_in`` rows of ``cl <= C v <= cu``."""
