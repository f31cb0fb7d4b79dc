"""A URDF as vendors ship it: its joint tree, its meshes found the ROS way, and the text the
other tools build from.

Mesh resolution. A ``package://NAME/rest`` URI resolves through, in order:

1. the preset's ``package_dirs`` (paths relative to the preset);
2. the folders of ``ROS_PACKAGE_PATH``;
3. an ancestor folder of the URDF named ``NAME``;
4. the data folder of an installed ``example-robot-data`` (``cmeel.prefix/share`` in
   site-packages, where its packages install).

A folder ``D`` of 1, 2 or 4 holds the package when ``D/NAME/rest`` exists, or when ``D`` is itself
named ``NAME`` and ``D/rest`` exists. A plain relative filename is relative to the URDF's folder,
and ``file://`` is a path. Pinocchio and coal ([`Urdf.text`][dualarm_qp.urdf.Urdf.text]), the viewer
(yourdfpy, through [`Urdf.filename_handler`][dualarm_qp.urdf.Urdf.filename_handler]) and MuJoCo
([`Urdf.resolved_file`][dualarm_qp.urdf.Urdf.resolved_file]) all use this one resolution. A mesh
that cannot be found is a [`ConfigError`][dualarm_qp.errors.ConfigError] naming the URDF, the link,
the URI and the folders searched.

Continuous joints. A ``continuous`` joint becomes a ``revolute`` joint without limits in the text
Pinocchio reads: ``q`` then holds its angle, ``nq == nv``, and integration, neutral and random
configurations, position limits (none), finite differences, logs, playback and the viewer
treat it like any other revolute joint. (Pinocchio's own continuous joint keeps ``(cos, sin)`` in
``q``, so nq != nv.) `Urdf.continuous` names them.
"""

from __future__ import annotations

import hashlib
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from dualarm_qp.config_file import parse_xml
from dualarm_qp.errors import ConfigError

MOVABLE = ("revolute", "prismatic", "continuous")
_UNBOUNDED = 1e9  # rad: the limits written for a continuous joint, set to +-inf after parsing


@dataclass(frozen=True)
class Joint:
    """One URDF joint: its kind, its parent and child links, and (movable joints) its limits."""

    name: str
    kind: str  # revolute | prismatic | continuous | fixed | floating | planar
    parent: str
    child: str
    lower: float = -math.inf
    upper: float = math.inf
    velocity: float = math.inf
    mimic: tuple[str, float, float] | None = None  # (master, multiplier, offset)


def robot_data_dir() -> Path | None:
    """The folder holding the packages of an installed ``example-robot-data``, or None."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        return None
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    return share if (share / "example-robot-data").is_dir() else None


def _ros_folders() -> list[Path]:
    return [Path(d) for d in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if d]


def package_candidates(name: str, rest: str, base: Path, package_dirs=()) -> list[Path]:
    """Where ``package://name/rest`` may be, in the resolution order of
    [the module docstring][dualarm_qp.urdf]."""
    out: list[Path] = []
    for folder in [*(Path(d) for d in package_dirs), *_ros_folders()]:
        out.append(folder / name / rest)
        if folder.name == name:
            out.append(folder / rest)
    out += [a / rest for a in base.resolve().parents if a.name == name]
    data = robot_data_dir()
    if data is not None:
        out.append(data / name / rest)
    return out


def resolve_uri(uri: str, base: Path, package_dirs=(), link: str | None = None) -> Path:
    """The file a URDF's ``filename`` names (see [the module docstring][dualarm_qp.urdf]); ``base``
    is the URDF's path. Raises a ConfigError naming the URDF, the link, the URI and the folders
    searched."""
    where = f"link '{link}': " if link else ""
    if uri.startswith("package://"):
        name, _, rest = uri[len("package://") :].partition("/")
        for c in package_candidates(name, rest, base, package_dirs):
            if c.is_file():
                return c.resolve()
        data = robot_data_dir()
        searched = [str(Path(d)) for d in package_dirs] + [str(d) for d in _ros_folders()]
        searched.append(f"ancestors of {base.parent} named '{name}'")
        searched.append(str(data) if data else "example-robot-data (not installed)")
        raise ConfigError(
            base,
            None,
            f"{where}mesh '{uri}' not found; searched {searched} (set the preset's "
            "package_dirs or ROS_PACKAGE_PATH, or install the package)",
        )
    path = Path(uri[len("file://") :]) if uri.startswith("file://") else Path(uri)
    if not path.is_absolute():
        path = base.parent / path
    if not path.is_file():
        raise ConfigError(base, None, f"{where}mesh '{uri}' not found (looked at {path})")
    return path.resolve()


def _number(urdf: Path, key: str, elem, attr: str, default: float) -> float:
    raw = elem.get(attr)
    if raw is None:
        return default
    try:
        return float(raw)
    except ValueError:
        raise ConfigError(urdf, key, f"<limit {attr}> must be a number, got {raw!r}") from None


class Urdf:
    """One URDF file, parsed and checked once.

    ``joints`` (by name, file order), ``links``, ``root`` (the root link), and for each link the
    joint above it (``parent_joint``). Its meshes resolve when [`text`][dualarm_qp.urdf.Urdf.text]
    is first asked for, so a kinematics-only use never needs them.
    """

    def __init__(self, path: str | Path, package_dirs=()):
        self.path = Path(path)
        self.package_dirs = tuple(Path(d) for d in package_dirs)
        if not self.path.is_file():
            raise ConfigError(self.path, None, "URDF file not found")
        self.tree = parse_xml(self.path, "URDF")  # size and syntax: one ConfigError
        root = self.tree.getroot()
        if root.tag != "robot":
            raise ConfigError(
                self.path, None, f"malformed URDF: root element is <{root.tag}>, not <robot>"
            )
        self.name = root.get("name", self.path.stem)
        # Direct children only: <transmission> elements hold <joint> elements of their own.
        self.links = [link.get("name", "") for link in root.findall("link")]
        self.joints: dict[str, Joint] = {}
        for j in root.findall("joint"):
            joint = self._joint(j)
            self.joints[joint.name] = joint
        self.parent_joint = {j.child: j for j in self.joints.values()}
        roots = [name for name in self.links if name not in self.parent_joint]
        if len(roots) != 1:
            raise ConfigError(self.path, None, f"malformed URDF: {len(roots)} root links {roots}")
        self.root = roots[0]
        self.continuous = [j.name for j in self.joints.values() if j.kind == "continuous"]
        self._text: str | None = None

    def _joint(self, j) -> Joint:
        name, kind = j.get("name", "?"), j.get("type", "?")
        key = f"joint {name}"
        parent, child = j.find("parent"), j.find("child")
        parent = parent.get("link", "") if parent is not None else ""
        child = child.get("link", "") if child is not None else ""
        mimic = j.find("mimic")
        mim = None
        if mimic is not None:
            mim = (
                mimic.get("joint", ""),
                _number(self.path, key, mimic, "multiplier", 1.0),
                _number(self.path, key, mimic, "offset", 0.0),
            )
        if kind not in MOVABLE:
            return Joint(name, kind, parent, child, mimic=mim)
        limit = j.find("limit")
        if limit is None and kind != "continuous":
            raise ConfigError(self.path, key, f"{kind} joint has no <limit>")
        lo, hi = -math.inf, math.inf
        if kind != "continuous":
            lo = _number(self.path, key, limit, "lower", math.nan)
            hi = _number(self.path, key, limit, "upper", math.nan)
            for attr, val in (("lower", lo), ("upper", hi)):
                if not math.isfinite(val):
                    raise ConfigError(
                        self.path, key,
                        f"<limit {attr}> must be a finite number, got {limit.get(attr)!r}",
                    )  # fmt: skip
            if lo > hi:
                raise ConfigError(self.path, key, f"<limit> lower {lo} > upper {hi}")
        # Checked where it matters: a joint the controller drives needs a positive, finite one
        # (wheels and casters often have none).
        vel = math.inf if limit is None else _number(self.path, key, limit, "velocity", math.inf)
        if vel < 0:
            raise ConfigError(self.path, key, f"<limit velocity> must be >= 0, got {vel}")
        axis = j.find("axis")
        if axis is not None:
            try:
                xyz = [float(x) for x in axis.get("xyz", "1 0 0").split()]
            except ValueError:
                xyz = []
            if len(xyz) != 3 or not any(abs(x) > 1e-12 for x in xyz):
                raise ConfigError(
                    self.path, key,
                    f"<axis xyz> must be a non-zero 3-vector, got {axis.get('xyz')!r}",
                )  # fmt: skip
        return Joint(name, kind, parent, child, lo, hi, vel, mim)

    # -- the tree ------------------------------------------------------------------------------
    def ancestors(self, link: str) -> list[str]:
        """The links from ``link`` up to the root, ``link`` first."""
        out = [link]
        while out[-1] in self.parent_joint:
            out.append(self.parent_joint[out[-1]].parent)
        return out

    def descendants(self, link: str) -> set[str]:
        """``link`` and every link below it."""
        children: dict[str, list[str]] = {}
        for j in self.joints.values():
            children.setdefault(j.parent, []).append(j.child)
        out, todo = set(), [link]
        while todo:
            n = todo.pop()
            out.add(n)
            todo += children.get(n, [])
        return out

    def chain(self, root_link: str, tip_link: str) -> list[Joint]:
        """The joints from ``root_link`` down to ``tip_link`` (root first); ``root_link`` must
        be an ancestor of ``tip_link`` (the caller checks)."""
        joints = []
        link = tip_link
        while link != root_link:
            j = self.parent_joint[link]
            joints.append(j)
            link = j.parent
        return joints[::-1]

    # -- the text the tools read ---------------------------------------------------------------
    def meshes(self) -> list[tuple[str, str, Path]]:
        """``(link, uri, file)`` of every mesh, resolved (raises on the first one missing)."""
        out = []
        for link in self.tree.getroot().findall("link"):
            for mesh in link.iter("mesh"):
                uri = mesh.get("filename", "")
                out.append((link.get("name", ""), uri, self.resolve(uri, link.get("name"))))
        return out

    def resolve(self, uri: str, link: str | None = None) -> Path:
        return resolve_uri(uri, self.path, self.package_dirs, link)

    def text(self) -> str:
        """The URDF with absolute mesh paths and continuous joints as unbounded revolute ones:
        what Pinocchio and coal build from."""
        if self._text is None:
            root = ET.fromstring(ET.tostring(self.tree.getroot()))
            for link in root.iter("link"):
                for mesh in link.iter("mesh"):
                    mesh.set(
                        "filename", str(self.resolve(mesh.get("filename", ""), link.get("name")))
                    )
            for j in root.iter("joint"):
                if j.get("type") == "continuous":
                    j.set("type", "revolute")
                    limit = j.find("limit")
                    limit.set("lower", str(-_UNBOUNDED))
                    limit.set("upper", str(_UNBOUNDED))
            self._text = ET.tostring(root, encoding="unicode")
        return self._text

    def kinematic_text(self) -> str:
        """The URDF for kinematics only: continuous joints unbounded, meshes untouched (so no
        mesh needs to be found)."""
        root = ET.fromstring(ET.tostring(self.tree.getroot()))
        return ET.tostring(_unbounded(root), encoding="unicode")

    def resolved_file(self, cache: Path | None = None) -> Path:
        """The resolved text ([`text`][dualarm_qp.urdf.Urdf.text]) as a file, for tools that read a
        path (MuJoCo), kept in the cache folder under its content's hash."""
        text = self.text()
        folder = cache or cache_dir() / "urdf"
        folder.mkdir(parents=True, exist_ok=True)
        out = folder / f"{self.path.stem}-{hashlib.sha256(text.encode()).hexdigest()[:16]}.urdf"
        if not out.is_file():
            tmp = out.with_suffix(".tmp")
            tmp.write_text(text)
            os.replace(tmp, out)
        return out

    def filename_handler(self, fname: str) -> str:
        """yourdfpy's ``filename_handler``: the same resolution as
        [`text`][dualarm_qp.urdf.Urdf.text]."""
        return str(self.resolve(fname))


def _unbounded(root):
    """Continuous joints as revolute ones with limits of +-1e9 rad (set to +-inf once parsed)."""
    for j in root.findall("joint"):
        if j.get("type") == "continuous":
            j.set("type", "revolute")
            limit = j.find("limit")
            if limit is None:
                limit = ET.SubElement(j, "limit", effort="0", velocity="0")
            limit.set("lower", str(-_UNBOUNDED))
            limit.set("upper", str(_UNBOUNDED))
    return root


def cache_dir() -> Path:
    """Where dualarm-qp keeps what it derives from robot files (hulls, resolved URDFs):
    ``$DUALARM_CACHE``, else ``$XDG_CACHE_HOME/dualarm-qp``, else ``~/.cache/dualarm-qp``."""
    env = os.environ.get("DUALARM_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dualarm-qp"
