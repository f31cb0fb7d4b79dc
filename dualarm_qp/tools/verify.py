"""Numerical checks of the kinematics: finite differences of the relative pose.

``dualarm-qp check`` prints the worst disagreement per preset, base type and Jacobian form.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from dualarm_qp.preset import load_system, preset_info
from dualarm_qp.robot import BASE_TYPES
from dualarm_qp.system import FORMS, DualArmSystem


def finite_difference_twist_jacobian(
    system: DualArmSystem, pose: Callable[[np.ndarray], pin.SE3], q: np.ndarray, h: float = 1e-6
) -> np.ndarray:
    """Central differences of ``pose(q)`` over ``integrate``, column by column.

    Linear rows: ``(p(q+) - p(q-)) / 2h``. Angular rows: ``log3(R(q+) R(q-)^T) / 2h``, the
    angular velocity in the pose's parent frame: the ``[d/dt p; w]`` representation of
    ``relative_jacobian`` ({2} axes) and ``reference_jacobian`` (world axes).
    """
    J = np.zeros((6, system.nv))
    dv = np.zeros(system.nv)
    for i in range(system.nv):
        dv[:] = 0.0
        dv[i] = h
        Tp = pose(system.integrate(q, dv, 1.0))
        Tm = pose(system.integrate(q, -dv, 1.0))
        J[:3, i] = (Tp.translation - Tm.translation) / (2 * h)
        J[3:, i] = pin.log3(Tp.rotation @ Tm.rotation.T) / (2 * h)
    return J


def finite_difference_relative_jacobian(
    system: DualArmSystem, q: np.ndarray, h: float = 1e-6
) -> np.ndarray:
    """Finite-difference ``JRT``: B's tool {3} relative to A's end-effector {2}."""
    return finite_difference_twist_jacobian(system, system.relative_pose, q, h)


def finite_difference_reference_jacobian(
    system: DualArmSystem, q: np.ndarray, h: float = 1e-6
) -> np.ndarray:
    """Finite-difference reference Jacobian: A's end-effector in the world."""
    return finite_difference_twist_jacobian(system, system.reference_pose, q, h)


def jacobian_report(samples: int = 20, seed: int = 0) -> list[dict]:
    """Worst |J_form - J_fd| per (preset, base type, form) over random configurations."""
    rng = np.random.default_rng(seed)
    rows = []
    for preset in [p["name"] for p in preset_info() if p["available"]]:
        for base in BASE_TYPES:
            system = load_system(preset, base=base)
            worst = dict.fromkeys(FORMS, 0.0)
            worst_ref = 0.0
            for _ in range(samples):
                q = system.random_configuration(rng)
                J_fd = finite_difference_relative_jacobian(system, q)
                for form in FORMS:
                    err = np.abs(system.relative_jacobian(q, form) - J_fd).max()
                    worst[form] = max(worst[form], float(err))
                J_ref_fd = finite_difference_reference_jacobian(system, q)
                worst_ref = max(
                    worst_ref, float(np.abs(system.reference_jacobian(q) - J_ref_fd).max())
                )
            rows.append(
                {"preset": preset, "base": base, "nv": system.nv, **worst, "reference": worst_ref}
            )
    return rows
