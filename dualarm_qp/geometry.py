"""One robot's collision geometry, from its URDF's ``<collision>`` elements, at real-time cost.

Boxes, cylinders and spheres stay as they are. A mesh becomes its convex hull (coal's
``Convex``): a distance between two hulls costs 1-3 us here, between two triangle meshes
45-170 us. A hull contains its mesh, so it is conservative: a pair never comes closer than the
hulls say. Hulls are cached on disk (``cache_dir()/hulls``) under the hash of the mesh file's
bytes and its scale, so a robot loads from the cache without reading any mesh again.

The geometry objects hang on the links' frames of the robot's (reduced, re-rooted) model, so
locked joints and a ``root_link`` need nothing more here.

One hull per body ([`merge_bodies`][dualarm_qp.geometry.merge_bodies], the
``[collision] merge_bodies`` option, on by default): every object a moving joint carries (a link and
its covers, a wrist and the locked hand and fingers on it) becomes the convex hull of them all,
which contains them all. A TIAGo hand alone has 30 collision objects; merged, the wrist and hand are
one, and the pairs to check fall from thousands to hundreds. The root body (joint 0: a mobile base,
a torso column) keeps its objects apart: a hull of a base and the column above it would fill the
space the arm works in.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from dualarm_qp.errors import ConfigError
from dualarm_qp.urdf import Urdf, cache_dir


@dataclass
class GeometryReport:
    """What loading one robot's collision geometry did."""

    primitives: int = 0
    meshes: int = 0
    hulls_cached: int = 0  # read from the cache
    hulls_built: int = 0  # computed (and written to the cache)
    links_without_frame: list[str] = field(default_factory=list)


def _floats(urdf: Urdf, link: str, elem, attr: str, n: int, default) -> np.ndarray:
    raw = elem.get(attr)
    if raw is None:
        return np.array(default, dtype=float)
    try:
        vals = [float(x) for x in raw.split()]
    except ValueError:
        vals = []
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise ConfigError(
            urdf.path, f"link {link}", f"<{elem.tag} {attr}> needs {n} numbers, got {raw!r}"
        )
    return np.array(vals)


def _origin(urdf: Urdf, link: str, col) -> pin.SE3:
    o = col.find("origin")
    if o is None:
        return pin.SE3.Identity()
    xyz = _floats(urdf, link, o, "xyz", 3, [0.0, 0.0, 0.0])
    rpy = _floats(urdf, link, o, "rpy", 3, [0.0, 0.0, 0.0])
    return pin.SE3(pin.rpy.rpyToMatrix(*rpy), xyz)


def hull_points(mesh: Path, scale: np.ndarray, report: GeometryReport | None = None) -> np.ndarray:
    """The vertices of the convex hull of ``mesh`` scaled by ``scale`` (n, 3), from the cache or
    computed (coal's loader and qhull) and cached."""
    import coal

    h = hashlib.sha256(mesh.read_bytes())
    h.update(np.asarray(scale, dtype=float).tobytes())
    folder = cache_dir() / "hulls"
    path = folder / f"{h.hexdigest()[:24]}.npy"
    if path.is_file():
        try:
            pts = np.load(path)
            if pts.ndim == 2 and pts.shape[1] == 3 and pts.shape[0] >= 4:
                if report is not None:
                    report.hulls_cached += 1
                return pts
        except (OSError, ValueError):
            pass  # a damaged cache entry is computed again
    try:
        bvh = coal.MeshLoader().load(str(mesh), np.asarray(scale, dtype=float))
        bvh.buildConvexHull(False, "Qt")
        cvx = bvh.convex
        pts = np.array(cvx.points(), dtype=float)
    except Exception as exc:  # coal and assimp raise plain RuntimeErrors
        raise ConfigError(mesh, None, f"cannot load the mesh or its convex hull: {exc}") from None
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
    np.save(tmp, pts)
    os.replace(tmp, path)
    if report is not None:
        report.hulls_built += 1
    return pts


def convex(points: np.ndarray):
    """A coal ``Convex`` from hull vertices."""
    import coal

    vec = coal.StdVec_Vec3s()
    for p in np.asarray(points, dtype=float):
        vec.append(p)
    return coal.Convex.convexHull(vec, False, "")


def _shape(urdf: Urdf, link: str, geom, report: GeometryReport):
    import coal

    kind = geom.tag
    if kind == "box":
        size = _floats(urdf, link, geom, "size", 3, None)
        report.primitives += 1
        return coal.Box(*size)
    if kind == "cylinder":
        r, length = (float(geom.get(a, "nan")) for a in ("radius", "length"))
        report.primitives += 1
        return coal.Cylinder(r, length)
    if kind == "sphere":
        report.primitives += 1
        return coal.Sphere(float(geom.get("radius", "nan")))
    if kind == "capsule":
        r, length = (float(geom.get(a, "nan")) for a in ("radius", "length"))
        report.primitives += 1
        return coal.Capsule(r, length)
    if kind == "mesh":
        mesh = urdf.resolve(geom.get("filename", ""), link)
        scale = _floats(urdf, link, geom, "scale", 3, [1.0, 1.0, 1.0])
        report.meshes += 1
        pts = hull_points(mesh, scale, report)
        # Centred on its bounding box, so that the broad phase's sphere sits at the geometry's
        # own origin (one translation per geometry and tick, no rotation): the offset moves to
        # the geometry's placement.
        center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        return convex(pts - center), center
    raise ConfigError(urdf.path, f"link {link}", f"unknown collision geometry <{kind}>")


def _unit_sphere_points() -> np.ndarray:
    """Vertices of a geodesic sphere (42 points) pushed out so that its hull contains the unit
    sphere (scaled by one over the hull's inradius)."""
    t = (1 + 5**0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]  # fmt: skip
    v = np.array(v, dtype=float)
    v /= np.linalg.norm(v, axis=1)[:, None]
    # One subdivision: the midpoints of the 30 edges (the nearest neighbours).
    d = np.linalg.norm(v[:, None] - v[None], axis=2)
    edge = d[d > 1e-9].min()
    mids = [(v[i] + v[j]) / 2 for i in range(12) for j in range(i + 1, 12) if d[i, j] < edge * 1.01]
    pts = np.vstack([v, mids])
    pts /= np.linalg.norm(pts, axis=1)[:, None]
    from scipy.spatial import ConvexHull

    inradius = -ConvexHull(pts).equations[:, 3].max()  # the nearest face plane to the centre
    return pts / inradius


_SPHERE = None


def _points(geom) -> np.ndarray:
    """Points (n, 3) in the geometry's frame whose convex hull contains the geometry."""
    import coal

    global _SPHERE
    if _SPHERE is None:
        _SPHERE = _unit_sphere_points()
    if isinstance(geom, coal.Box):
        h = np.asarray(geom.halfSide, dtype=float)
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    if isinstance(geom, coal.Sphere):
        return _SPHERE * geom.radius
    if isinstance(geom, (coal.Cylinder, coal.Capsule)):
        n = 16  # a circumscribed 16-gon: its hull contains the circle
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        r = geom.radius / np.cos(np.pi / n)
        ring = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(n)])
        up = np.array([0.0, 0.0, geom.halfLength])
        if isinstance(geom, coal.Cylinder):
            return np.vstack([ring + up, ring - up])
        return np.vstack([_SPHERE * geom.radius + up, _SPHERE * geom.radius - up])
    if hasattr(geom, "num_points"):  # a Convex
        return np.array(geom.points(), dtype=float)
    raise ValueError(f"no hull for a {type(geom).__name__}")


def merge_bodies(gm: pin.GeometryModel, model: pin.Model) -> pin.GeometryModel:
    """One convex hull per moving body (see [the module docstring][dualarm_qp.geometry]): the
    objects on each joint > 0, merged; named after the joint's own link (the body frame nearest the
    joint)."""
    by_joint: dict[int, list] = {}
    for obj in gm.geometryObjects:
        by_joint.setdefault(int(obj.parentJoint), []).append(obj)
    out = pin.GeometryModel()
    for j, objs in by_joint.items():
        if j == 0 or len(objs) == 1:
            for obj in objs:
                out.addGeometryObject(obj)
            continue
        pts = np.vstack([_points(o.geometry) @ o.placement.rotation.T + o.placement.translation
                         for o in objs])  # fmt: skip
        center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        # The frame of the object nearest the joint (the joint's own link) names the body.
        first = min(objs, key=lambda o: o.parentFrame)
        placement = pin.SE3(np.eye(3), center)
        name = f"{model.frames[first.parentFrame].name}_merged"
        out.addGeometryObject(
            pin.GeometryObject(name, j, first.parentFrame, placement, convex(pts - center))
        )
    return out


def collision_geometry(
    model: pin.Model, urdf: Urdf, links: set[str] | None = None
) -> tuple[pin.GeometryModel, GeometryReport]:
    """The URDF's collision geometry on ``model`` (built from the same URDF, maybe reduced and
    re-rooted): one object per ``<collision>``, named ``<link>_<k>``, on the link's frame;
    only for ``links``, if given."""
    gm = pin.GeometryModel()
    report = GeometryReport()
    frames = {}
    for i, f in enumerate(model.frames):
        if f.type == pin.BODY:
            frames.setdefault(f.name, i)
    for link in urdf.tree.getroot().findall("link"):
        name = link.get("name", "")
        cols = link.findall("collision")
        if not cols or (links is not None and name not in links):
            continue
        fid = frames.get(name)
        if fid is None:
            report.links_without_frame.append(name)
            continue
        frame = model.frames[fid]
        for k, col in enumerate(cols):
            geom = col.find("geometry")
            if geom is None or len(geom) == 0:
                raise ConfigError(urdf.path, f"link {name}", "<collision> without a <geometry>")
            shape = _shape(urdf, name, geom[0], report)
            placement = frame.placement * _origin(urdf, name, col)
            if isinstance(shape, tuple):
                shape, center = shape
                placement = placement * pin.SE3(np.eye(3), center)
            obj = pin.GeometryObject(f"{name}_{k}", frame.parentJoint, fid, placement, shape)
            gm.addGeometryObject(obj)
    return gm, report
