"""The MuJoCo plant's options for what its hands touch, checked: the free boxes to grasp, the
static table and the held box of the springs (or weld) grasp. Each bad value is a
[`DualArmError`][dualarm_qp.errors.DualArmError] naming the argument
(``objects[0].size``, ``table.position``, ``held_object.grasp`` ...), before a model is built.
"""

from __future__ import annotations

import math

import numpy as np

from dualarm_qp.errors import DualArmError
from dualarm_qp.plants.plant import GRASP_STIFFNESS, GRASPS


def positive(name: str, value, upper: float = math.inf) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise DualArmError(f"argument '{name}' must be a number, got {value!r}") from None
    if not (0.0 < x < upper):
        raise DualArmError(f"argument '{name}' must be in (0, {upper:.4g}), got {value!r}")
    return x


def _vec(name: str, value, n: int) -> np.ndarray:
    try:
        x = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        x = None
    if x is None or x.shape != (n,) or not np.isfinite(x).all() or np.abs(x).max() > 1e3:
        raise DualArmError(f"argument '{name}' must be {n} finite numbers (m), got {value!r}")
    return x


def check_box(name: str, box) -> dict:
    """A free box of ``objects``: name, size (m), mass (kg), position (m, its centre in the
    world), yaw (rad), friction (sliding, against the pads)."""
    if not isinstance(box, dict):
        raise DualArmError(
            f"argument '{name}' must be a table (name, size, mass, ...), got {box!r}"
        )
    keys = {"name", "size", "mass", "position", "yaw", "friction"}
    unknown = set(box) - keys
    if unknown:
        raise DualArmError(
            f"argument '{name}': unknown keys {sorted(unknown)}; expected {sorted(keys)}"
        )
    label = box.get("name", name.replace("[", "").replace("]", ""))
    if not isinstance(label, str) or not label.isidentifier():
        raise DualArmError(f"argument '{name}.name' must be an identifier, got {label!r}")
    size = _vec(f"{name}.size", box.get("size", (0.05, 0.05, 0.05)), 3)
    if (size <= 0).any():
        raise DualArmError(f"argument '{name}.size' must be 3 positive lengths, got {size}")
    return {
        "name": label,
        "size": size,
        "mass": positive(f"{name}.mass", box.get("mass", 0.1), 1e3),
        "position": _vec(f"{name}.position", box.get("position", (0.0, 0.0, 0.0)), 3),
        "yaw": float(_vec(f"{name}.yaw", [box.get("yaw", 0.0)], 1)[0]),
        "friction": positive(f"{name}.friction", box.get("friction", 1.0), 10.0),
    }


def check_table(table) -> dict:
    """The static table: size (m) and position (m, the centre of its top face)."""
    if not isinstance(table, dict):
        raise DualArmError(f"argument 'table' must be a table (size, position), got {table!r}")
    unknown = set(table) - {"size", "position", "friction"}
    if unknown:
        raise DualArmError(
            f"argument 'table': unknown keys {sorted(unknown)}; expected friction, position, size"
        )
    size = _vec("table.size", table.get("size", (0.6, 0.8, 0.04)), 3)
    if (size <= 0).any():
        raise DualArmError(f"argument 'table.size' must be 3 positive lengths, got {size}")
    return {
        "size": size,
        "position": _vec("table.position", table.get("position", (0.6, 0.0, 0.4)), 3),
        "friction": positive("table.friction", table.get("friction", 0.5), 10.0),
    }


def check_held_object(held):
    if held is None:
        return None
    if not isinstance(held, dict):
        raise DualArmError(f"argument 'held_object' must be a table (mass, size), got {held!r}")
    keys = {"mass", "size", "grasp", "grasp_stiffness"}
    unknown = set(held) - keys
    if unknown:
        raise DualArmError(
            f"argument 'held_object': unknown keys {sorted(unknown)}; expected {sorted(keys)}"
        )
    mass = positive("held_object.mass", held.get("mass", 1.0))
    size = np.asarray(held.get("size", (0.1, 0.06, 0.06)), dtype=float)
    if size.shape != (3,) or not np.isfinite(size).all() or (size <= 0).any():
        raise DualArmError(f"argument 'held_object.size' must be 3 positive lengths, got {size}")
    grasp = held.get("grasp", "compliant")
    if grasp not in GRASPS:
        raise DualArmError(f"argument 'held_object.grasp' must be one of {GRASPS}, got {grasp!r}")
    k = np.asarray(held.get("grasp_stiffness", GRASP_STIFFNESS), dtype=float)
    if k.shape != (2,) or not np.isfinite(k).all() or (k <= 0).any():
        raise DualArmError(
            "argument 'held_object.grasp_stiffness' must be 2 positive numbers "
            f"(N/m, N m/rad), got {held.get('grasp_stiffness')!r}"
        )
    return {
        "mass": mass,
        "size": tuple(size.tolist()),
        "grasp": grasp,
        "grasp_stiffness": tuple(k.tolist()),
    }
