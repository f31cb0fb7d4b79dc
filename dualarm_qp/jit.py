"""The one numba decorator of the package, for the per-tick kernels.

The control tick's arithmetic on 3x3 rotations, 6x6 operators and 6 x nv Jacobians is a few
thousand flops spread over a hundred tiny arrays: through numpy every one of them is a call of
0.3-1 us, so the tick would be Python overhead. Compiled with numba, each concept's kernel is
one call. Kernels fill preallocated float64 arrays (their own few temporaries are 3x3 and
4x4 scratch that never reach Python).

``cache=True`` keeps the machine code next to the module: the first import on a machine
compiles (a few seconds), later ones load it.
"""

from __future__ import annotations

import numba

kernel = numba.njit(cache=True, nogil=True, error_model="numpy")
