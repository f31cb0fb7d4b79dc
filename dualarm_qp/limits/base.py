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
        self.system = system
        self.lo = np.full(system.nv, -np.inf)
        self.hi = np.full(system.nv, np.inf)

    def bounds(self, kin, dt: float, v_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Return ``(lo, hi)`` (views of preallocated arrays), or None for no box."""
        return None

    def inequalities(self, kin, dt: float, C: np.ndarray, cl: np.ndarray, cu: np.ndarray) -> None:
        """Fill this limit's ``n_in`` rows of ``cl <= C v <= cu``."""
