"""System presets: TOML files in robots/ that name two robots and place them in the world.

A preset::

    name = "dual_ur5_omni"
    description = "..."

    [robot_a]                      # the reference robot (holds the workpiece)
    urdf = "ur5.urdf"              # path relative to the preset file
    ee_frame = "tool0"
    base = "omni"                  # fixed | omni | diff_drive
    base_urdf = "mobile_base.urdf" # optional, for the viewer
    placement = [0.0, 0.0, 0.0]    # the base's (x, y, yaw) in the world, m and rad
    mount = { xyz = [0, 0, 0.35], rpy = [0, 0, 0] }   # arm root in the base frame
    base_velocity = { linear = 0.5, angular = 1.0 }   # m/s, rad/s
    q_neutral = [0, -1.57, ...]    # optional arm start configuration (one value per controlled
                                   # joint, angles for continuous ones), or an SRDF group_state
    # For vendor URDFs (see dualarm_qp.robot.Robot and dualarm_qp.urdf):
    package_dirs = ["meshes"]      # folders holding packages for package:// URIs (relative)
    root_link = "base_link"        # the arm root {1} inside a larger URDF (default: its root)
    locked_joints = { finger = 0.04 }   # joints held still (others off the chain: 0, clipped)
    srdf = "robot.srdf"            # disable_collisions pairs; group_states for q_neutral

    [robot_b]                      # the tool robot, same keys

    [collision]                    # optional, read by the collision limit

A path (``urdf``, ``base_urdf``, ``srdf``) is relative to the preset file, or a ``package://``
URI resolved the way meshes are. ``extra = "robots"`` says which optional extra of dualarm-qp
provides the files (``pip install "dualarm-qp[robots]"`` for example-robot-data's robots).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from dualarm_qp.config_file import load_toml
from dualarm_qp.errors import ConfigError
from dualarm_qp.gripper import check_on_robot, parse_gripper
from dualarm_qp.resources import robots_dir
from dualarm_qp.robot import BASE_TYPES, Robot, make_base
from dualarm_qp.system import DualArmSystem

DEFAULT_PRESET = "dual_ur5_omni"
MAX_MAGNITUDE = 1e6  # |x| of a preset's numbers (m, rad, m/s): farther is a typo or an attack
ROBOT_KEYS = {
    "urdf",
    "ee_frame",
    "base",
    "base_urdf",
    "placement",
    "mount",
    "base_velocity",
    "q_neutral",
    "package_dirs",
    "root_link",
    "locked_joints",
    "srdf",
    "gripper",
}
TOP_KEYS = {"name", "description", "robot_a", "robot_b", "robot", "collision", "extra"}
ONE_ROBOT_KEYS = (ROBOT_KEYS - {"ee_frame", "gripper"}) | {"a", "b"}


def _extra_available(extra: str) -> bool:
    if extra == "robots":
        from dualarm_qp.urdf import robot_data_dir

        return robot_data_dir() is not None
    if extra == "sim":
        import importlib.util

        return importlib.util.find_spec("mujoco") is not None
    return True


def list_presets() -> list[str]:
    """The shipped presets' names ([`preset_info`][dualarm_qp.preset.preset_info] says which need an
    optional extra)."""
    return sorted(p.stem for p in robots_dir().glob("*.toml"))


def preset_info() -> list[dict[str, Any]]:
    """Every shipped preset: ``name``, ``description``, the ``extra`` it needs (or None),
    whether that extra is installed (``available``), and ``one_robot`` (one robot with two arms,
    rather than two robots)."""
    out = []
    for name in list_presets():
        path = robots_dir() / f"{name}.toml"
        try:
            cfg = read_toml(path)
        except ConfigError:
            cfg = {}
        extra = cfg.get("extra") if isinstance(cfg.get("extra"), str) else None
        out.append(
            {
                "name": name,
                "description": str(cfg.get("description", "")),
                "extra": extra,
                "available": extra is None or _extra_available(extra),
                "one_robot": "robot" in cfg,
            }
        )
    return out


def resolve_preset(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in str(name_or_path):
        if not p.is_file():
            raise ConfigError(p, None, "preset file not found")
        return p
    candidate = robots_dir() / f"{name_or_path}.toml"
    if not candidate.is_file():
        # Named after what the user typed, not the shipped folder's path (site-packages).
        raise ConfigError(
            f"preset '{name_or_path}'",
            None,
            f"unknown preset: neither a shipped one ({', '.join(list_presets())}; "
            "dualarm-qp presets describes them) nor a preset file",
        )
    return candidate


def read_toml(path: Path) -> dict[str, Any]:
    """A preset file's table
    ([`dualarm_qp.config_file.load_toml`][dualarm_qp.config_file.load_toml]: size, UTF-8, syntax,
    depth and integers checked, each a ConfigError naming the file)."""
    return load_toml(path, "preset file")


def _floats(path: Path, key: str, value: Any, n: int | None = None) -> np.ndarray:
    ok = isinstance(value, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
    )
    if not ok or (n is not None and len(value) != n):
        want = f"a list of {n} numbers" if n else "a list of numbers"
        raise ConfigError(path, key, f"expected {want}, got {value!r}")
    arr = np.array(value, dtype=float)
    if not np.all(np.abs(arr) <= MAX_MAGNITUDE):  # NaN and inf fail this too
        raise ConfigError(
            path, key, f"expected finite numbers within +-{MAX_MAGNITUDE:g}, got {value!r}"
        )
    return arr


def _positive(path: Path, key: str, value: Any) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not 0 < value <= MAX_MAGNITUDE:
        raise ConfigError(
            path, key, f"expected a positive number up to {MAX_MAGNITUDE:g}, got {value!r}"
        )
    return float(value)


def _file(path: Path, key: str, value: Any, package_dirs, what: str = "file") -> Path:
    """A path key: relative to the preset, or a package:// URI."""
    from dualarm_qp.urdf import resolve_uri

    if not isinstance(value, str):
        raise ConfigError(path, key, f"expected a string, got {value!r}")
    if value.startswith("package://"):
        try:
            return resolve_uri(value, path, package_dirs)
        except ConfigError as exc:
            raise ConfigError(path, key, f"{what} not found: {exc}") from None
    f = (path.parent / value).resolve()
    if not f.is_file():
        raise ConfigError(path, key, f"{what} not found: {f}")
    return f


def _parts(path: Path, section: str, cfg: Any, keys: set[str], base_override: str | None) -> dict:
    """The keys one robot's table shares in both formats, checked (errors name the key)."""
    if not isinstance(cfg, dict):
        raise ConfigError(path, section, "expected a table")
    unknown = set(cfg) - keys
    if unknown:
        raise ConfigError(
            path,
            f"{section}.{sorted(unknown)[0]}",
            f"unknown key; expected one of {sorted(keys)}",
        )
    if not isinstance(cfg.get("urdf"), str):
        raise ConfigError(path, f"{section}.urdf", "missing, or not a string")
    dirs = cfg.get("package_dirs", [])
    if not isinstance(dirs, list) or not all(isinstance(d, str) for d in dirs):
        raise ConfigError(
            path, f"{section}.package_dirs", f"expected a list of paths, got {dirs!r}"
        )
    package_dirs = [(path.parent / d).resolve() for d in dirs]
    for d in package_dirs:
        if not d.is_dir():
            raise ConfigError(path, f"{section}.package_dirs", f"not a folder: {d}")
    urdf = _file(path, f"{section}.urdf", cfg["urdf"], package_dirs, "URDF file")
    kind = base_override or cfg.get("base", "fixed")
    if kind not in BASE_TYPES:
        raise ConfigError(path, f"{section}.base", f"expected one of {BASE_TYPES}, got {kind!r}")
    placement = _floats(path, f"{section}.placement", cfg.get("placement", [0.0, 0.0, 0.0]), 3)
    bv = cfg.get("base_velocity", {"linear": 0.5, "angular": 1.0})
    if not isinstance(bv, dict) or set(bv) - {"linear", "angular"}:
        raise ConfigError(
            path, f"{section}.base_velocity", "expected { linear = .., angular = .. }"
        )
    linear = _positive(path, f"{section}.base_velocity.linear", bv.get("linear", 0.5))
    angular = _positive(path, f"{section}.base_velocity.angular", bv.get("angular", 1.0))
    mount_cfg = cfg.get("mount", {})
    if not isinstance(mount_cfg, dict) or set(mount_cfg) - {"xyz", "rpy"}:
        raise ConfigError(path, f"{section}.mount", "expected { xyz = [..], rpy = [..] }")
    xyz = _floats(path, f"{section}.mount.xyz", mount_cfg.get("xyz", [0.0, 0.0, 0.0]), 3)
    rpy = _floats(path, f"{section}.mount.rpy", mount_cfg.get("rpy", [0.0, 0.0, 0.0]), 3)
    base_urdf = srdf = None
    if "base_urdf" in cfg:
        base_urdf = _file(path, f"{section}.base_urdf", cfg["base_urdf"], package_dirs)
    if "srdf" in cfg:
        srdf = _file(path, f"{section}.srdf", cfg["srdf"], package_dirs, "SRDF file")
    root_link = cfg.get("root_link")
    if root_link is not None and not isinstance(root_link, str):
        raise ConfigError(path, f"{section}.root_link", f"expected a link name, got {root_link!r}")
    return {
        "urdf": urdf,
        "package_dirs": package_dirs,
        "base": make_base(kind, placement, linear, angular),
        "mount": pin.SE3(pin.rpy.rpyToMatrix(*rpy), xyz),
        "base_urdf": base_urdf,
        "srdf": srdf,
        "root_link": root_link,
        "locked": _locked(path, f"{section}.locked_joints", cfg.get("locked_joints", {})),
    }


def _locked(path: Path, key: str, locked: Any) -> dict[str, float]:
    if not isinstance(locked, dict):
        raise ConfigError(path, key, "expected { joint = value, ... }")
    for jname, value in locked.items():
        _floats(path, f"{key}.{jname}", [value], 1)
    return {k: float(v) for k, v in locked.items()}


def _gripper(path: Path, section: str, table: Any, parts: dict, locked: dict):
    """(the gripper of ``[<section>.gripper]``, the locked joint values with its finger joints
    at its start command). Reads the URDF into ``parts`` once, for the robot to reuse."""
    from dualarm_qp.gripper import check_not_locked
    from dualarm_qp.urdf import Urdf

    if not isinstance(parts["urdf"], Urdf):
        try:
            parts["urdf"] = Urdf(parts["urdf"], parts["package_dirs"])
        except ConfigError as exc:
            raise ConfigError(path, f"{section}.{exc.key or 'urdf'}", str(exc)) from None
    key = f"{section}.gripper"
    gripper = parse_gripper(path, key, table, parts["urdf"])
    check_not_locked(path, key, gripper, f"{section}.locked_joints", locked)
    return gripper, {**locked, **gripper.joint_values(gripper.start)}


def _make(path: Path, section: str, parts: dict, ee_frame, q_neutral, locked=None) -> Robot:
    try:
        return Robot(
            section, parts["urdf"], ee_frame, parts["base"], parts["mount"], q_neutral,
            parts["base_urdf"], parts["root_link"],
            locked if locked is not None else parts["locked"], parts["package_dirs"],
            parts["srdf"],
        )  # fmt: skip
    except ConfigError as exc:
        # Name the preset key as well as the file the problem is in.
        raise ConfigError(path, f"{section}.{exc.key or 'urdf'}", str(exc)) from None


def _robot(path: Path, section: str, cfg: Any, base_override: str | None) -> Robot:
    parts = _parts(path, section, cfg, ROBOT_KEYS, base_override)
    if not isinstance(cfg.get("ee_frame"), str):
        raise ConfigError(path, f"{section}.ee_frame", "missing, or not a string")
    q_neutral = None
    if "q_neutral" in cfg:
        if isinstance(cfg["q_neutral"], str):
            if "srdf" not in cfg:
                raise ConfigError(
                    path, f"{section}.q_neutral",
                    f"'{cfg['q_neutral']}' names an SRDF group_state, but the robot has no srdf",
                )  # fmt: skip
            q_neutral = cfg["q_neutral"]
        else:
            q_neutral = _floats(path, f"{section}.q_neutral", cfg["q_neutral"])
    gripper, locked = None, None
    if "gripper" in cfg:
        try:
            gripper, locked = _gripper(path, section, cfg["gripper"], parts, parts["locked"])
        except ConfigError:
            # A fault of the URDF or of the arm's chain is reported before the gripper's.
            _make(path, section, parts, cfg["ee_frame"], None)
            raise
    robot = _make(
        path, section, parts, cfg["ee_frame"], q_neutral if isinstance(q_neutral, str) else None,
        locked,
    )  # fmt: skip
    if gripper is not None:
        check_on_robot(path, f"{section}.gripper", gripper, robot)
        robot.gripper = gripper
    if q_neutral is not None and not isinstance(q_neutral, str):
        if q_neutral.shape != (robot.nq_arm,):
            raise ConfigError(
                path,
                f"{section}.q_neutral",
                f"expected {robot.nq_arm} numbers (one per controlled joint "
                f"{robot.joint_names}), got {q_neutral.size}",
            )
        outside = (q_neutral < robot.arm_lower) | (q_neutral > robot.arm_upper)
        if outside.any():
            raise ConfigError(
                path,
                f"{section}.q_neutral",
                f"outside the joint limits at {np.flatnonzero(outside).tolist()}",
            )
        robot.q_arm_neutral = q_neutral
    return robot


def _one_robot(path: Path, cfg: Any, base_override: str | None) -> tuple[Robot, Robot, list]:
    """``[robot]`` with ``[robot.a]`` and ``[robot.b]``: one robot with two arms (see
    [`DualArmSystem`][dualarm_qp.system.DualArmSystem]). Returns the two chains and the shared
    joints."""
    parts = _parts(path, "robot", cfg, ONE_ROBOT_KEYS, base_override)
    from dualarm_qp.urdf import Urdf

    try:  # read once, for both chains
        parts["urdf"] = Urdf(parts["urdf"], parts["package_dirs"])
    except ConfigError as exc:
        raise ConfigError(path, f"robot.{exc.key or 'urdf'}", str(exc)) from None
    state: dict[str, float] | str = {}
    raw = cfg.get("q_neutral", {})
    if isinstance(raw, str):
        if parts["srdf"] is None:
            raise ConfigError(
                path, "robot.q_neutral", f"'{raw}' names an SRDF group_state, but there is no srdf"
            )
        from dualarm_qp.srdf import load_srdf

        try:
            state = load_srdf(parts["srdf"]).state(raw)
        except ConfigError as exc:
            raise ConfigError(path, "robot.q_neutral", str(exc)) from None
    else:
        state = _locked(path, "robot.q_neutral", raw)
    chains = []
    fingers: dict[str, float] = {}  # every gripper's finger joints at its start command
    for tag in ("a", "b"):
        sub = cfg.get(tag)
        key = f"robot.{tag}"
        if not isinstance(sub, dict):
            raise ConfigError(path, key, "missing, or not a table (the end point's ee_frame)")
        unknown = set(sub) - {"ee_frame", "locked_joints", "gripper"}
        if unknown:
            raise ConfigError(path, f"{key}.{sorted(unknown)[0]}", "unknown key; expected "
                              "one of ['ee_frame', 'gripper', 'locked_joints']")  # fmt: skip
        if not isinstance(sub.get("ee_frame"), str):
            raise ConfigError(path, f"{key}.ee_frame", "missing, or not a string")
        locked = {
            **parts["locked"],
            **_locked(path, f"{key}.locked_joints", sub.get("locked_joints", {})),
        }
        gripper = None
        if "gripper" in sub:
            try:
                gripper, _ = _gripper(path, key, sub["gripper"], parts, locked)
            except ConfigError:
                _make(path, key, parts, sub["ee_frame"], dict(state), locked)  # its fault first
                raise
            fingers.update(gripper.joint_values(gripper.start))
        chains.append((key, sub["ee_frame"], locked, gripper))
    for key, _, locked, _ in chains:
        for name in fingers:
            if name in locked:
                raise ConfigError(path, f"{key}.locked_joints.{name}",
                                  "is a finger joint of a gripper: drop it here")  # fmt: skip
    # Each chain's model holds both hands (the other arm's locked): both at their start command.
    built = [_make(path, key, parts, ee, dict(state), {**locked, **fingers})
             for key, ee, locked, _ in chains]  # fmt: skip
    for robot, (key, _, _, gripper) in zip(built, chains, strict=True):
        if gripper is not None:
            check_on_robot(path, f"{key}.gripper", gripper, robot)
            robot.gripper = gripper
    ra, rb = built
    shared = []
    for na, nb in zip(ra.joint_names, rb.joint_names, strict=False):
        if na != nb:
            break
        shared.append(na)
    if len(shared) in (ra.nv_arm, rb.nv_arm):
        raise ConfigError(
            path, "robot.b.ee_frame",
            "the two end points need arms of their own: one chain holds the other",
        )  # fmt: skip
    # Each chain carries the collision geometry of its own links: A the base, the trunk and its
    # arm; B its own arm (the links below its first joint of its own).
    src = ra.source
    b_first = src.joints[rb.joint_names[len(shared)]].child
    own_b = src.descendants(b_first)
    ra.geometry_links = set(src.links) - own_b
    rb.geometry_links = own_b
    return ra, rb, shared


def load_system(preset: str | Path = DEFAULT_PRESET, base: str | None = None) -> DualArmSystem:
    """Load a system preset by shipped name or path. ``base`` overrides both base types."""
    if base is not None and base not in BASE_TYPES:
        raise ConfigError("<argument>", "base", f"expected one of {BASE_TYPES}, got {base!r}")
    path = resolve_preset(preset)
    cfg = read_toml(path)
    unknown = set(cfg) - TOP_KEYS
    if unknown:
        raise ConfigError(
            path, sorted(unknown)[0], f"unknown key; expected one of {sorted(TOP_KEYS)}"
        )
    for key in ("name", "description"):
        if key in cfg and not isinstance(cfg[key], str):
            raise ConfigError(path, key, f"expected a string, got {cfg[key]!r}")
    extra = cfg.get("extra")
    if extra is not None:
        if not isinstance(extra, str):
            raise ConfigError(path, "extra", f"expected the name of an extra, got {extra!r}")
        if not _extra_available(extra):
            raise ConfigError(
                path, "extra",
                f"this preset needs the '{extra}' extra: pip install 'dualarm-qp[{extra}]'",
            )  # fmt: skip
    name = str(cfg.get("name", path.stem))
    if "robot" in cfg:
        if "robot_a" in cfg or "robot_b" in cfg:
            raise ConfigError(path, "robot", "either [robot] (one robot, two arms) or [robot_a] "
                              "and [robot_b] (two robots), not both")  # fmt: skip
        ra, rb, shared = _one_robot(path, cfg["robot"], base)
        system = DualArmSystem(ra, rb, name=name, source=path, shared=shared)
        system.config = cfg
        return _checked(system)
    for section in ("robot_a", "robot_b"):
        if section not in cfg:
            raise ConfigError(path, section, "missing section")
    ra = _robot(path, "robot_a", cfg["robot_a"], base)
    rb = _robot(path, "robot_b", cfg["robot_b"], base)
    system = DualArmSystem(ra, rb, name=name, source=path)
    system.config = cfg  # the raw table, for optional sections such as [collision]
    return _checked(system)


def _checked(system: DualArmSystem) -> DualArmSystem:
    """The optional [collision] table checked now, not when a controller (maybe in another
    process) is built: a bad value is an error of loading the preset."""
    from dualarm_qp.collision import read_config

    read_config(system)
    return system
