"""The package's import graph: no cycle, and the layers import only downwards.

The graph is read from the source with ``ast``, not by importing: every ``import`` and
``from ... import`` anywhere in a module (at module level, inside functions and methods, under
``if TYPE_CHECKING``), relative or absolute, plus ``importlib.import_module("...")`` with a
literal name. ``import a.b`` is an edge to ``a.b``; ``from a import b`` is an edge to ``a.b``
when ``b`` is a submodule, else to ``a``. An edge goes to the module named, not to the packages
above it (their ``__init__`` runs first, but a module that imports ``dualarm_qp.errors`` does
not depend on what ``dualarm_qp/__init__.py`` re-exports).

The modules are those of pyproject's ``packages`` under their ``package-dir`` folders, so
``web/`` is ``dualarm_qp.web``. A function-level import still closes a cycle: it only defers
the failure to the first call, and the two modules cannot be understood (or split) apart.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "dualarm_qp"


def package_dirs() -> dict[str, Path]:
    """Each package pyproject lists, and its folder (``package-dir``, else its dotted path)."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = meta.get("package-dir", {})
    out = {}
    for pkg in meta["packages"]:
        # The nearest mapped ancestor decides the folder (dualarm_qp.web -> web/).
        parts = pkg.split(".")
        for k in range(len(parts), 0, -1):
            head = ".".join(parts[:k])
            if head in mapped:
                out[pkg] = ROOT / mapped[head] / Path(*parts[k:])
                break
        else:
            out[pkg] = ROOT / Path(*parts)
    return out


def modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file (a package's is its ``__init__.py``)."""
    out = {}
    for pkg, folder in package_dirs().items():
        for f in sorted(folder.glob("*.py")):
            out[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return out


def _resolve(name: str, known: set[str]) -> str | None:
    """The module of ours that ``name`` (a module or a module's attribute) is, if any."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(modname: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ours that ``modname`` (at ``path``) imports, anywhere in it."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    here = modname if is_pkg else modname.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from a import b``: a.b if b is a submodule, else a itself.
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        elif (
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and (
                (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                or (
                    isinstance(node.func, ast.Name)
                    and node.func.id in ("import_module", "__import__")
                )
            )
        ):
            targets = [node.args[0].value]
        for t in targets:
            if t == PACKAGE or t.startswith(PACKAGE + "."):
                m = _resolve(t, known)
                if m is not None and m != modname:
                    out.add(m)
    return out


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (read once per test session; not mutated)."""
    mods = modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle path (first module repeated at the end) per strongly connected component of
    more than one module: Tarjan's algorithm, then a shortest cycle through the component's
    first module (sorted), so the report is stable."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        # Iterative: a deep import chain must not hit the recursion limit.
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for comp in sorted(comps):
        start, members = comp[0], set(comp)
        prev = {start: None}
        queue = [start]
        found = None
        while queue and found is None:
            nxt = []
            for u in queue:
                for w in sorted(graph[u] & members):
                    if w == start:
                        found = u
                        break
                    if w not in prev:
                        prev[w] = u
                        nxt.append(w)
                if found is not None:
                    break
            queue = nxt
        path = [start]
        u = found
        while u is not None and u != start:
            path.append(u)
            u = prev[u]
        path = [start, *reversed(path[1:]), start]
        out.append(path)
    return out


def paths_into(graph: dict[str, set[str]], sources: set[str], banned) -> list[list[str]]:
    """For each module of ``sources`` that reaches a module ``banned(name)`` accepts, through
    modules it imports, one shortest path from it to the first such module."""
    out = []
    for s in sorted(sources):
        prev = {s: None}
        queue = [s]
        hit = None
        while queue and hit is None:
            nxt = []
            for u in queue:
                for w in sorted(graph[u]):
                    if w in prev:
                        continue
                    prev[w] = u
                    if banned(w):
                        hit = w
                        break
                    nxt.append(w)
                if hit:
                    break
            queue = nxt
        if hit:
            path = [hit]
            while prev[path[-1]] is not None:
                path.append(prev[path[-1]])
            out.append(path[::-1])
    return out


def _tangle(graph: dict[str, set[str]], cycle: list[str]) -> list[str]:
    """The other modules on some cycle through ``cycle[0]`` (its strongly connected component
    less the path's modules)."""
    start = cycle[0]

    def reach(edges) -> set[str]:
        seen, todo = {start}, [start]
        while todo:
            for w in edges(todo.pop()):
                if w not in seen:
                    seen.add(w)
                    todo.append(w)
        return seen

    forward = reach(lambda u: graph[u])
    backward = reach(lambda u: [v for v in graph if u in graph[v]])
    return sorted((forward & backward) - set(cycle))


def _under(name: str, *packages: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def test_the_walk_sees_every_kind_of_import(tmp_path):
    """The reader itself: each import form yields its edge, and only to our modules."""
    known = {"dualarm_qp", "dualarm_qp.a", "dualarm_qp.b", "dualarm_qp.c", "dualarm_qp.g"}
    known |= {"dualarm_qp.sub", "dualarm_qp.sub.d", "dualarm_qp.sub.e", "dualarm_qp.sub.f"}
    src = tmp_path / "e.py"
    src.write_text(
        "import numpy\n"
        "import dualarm_qp.a\n"
        "from dualarm_qp import b\n"  # a submodule
        "from dualarm_qp.c import thing\n"  # a name in a module
        "from . import d\n"
        "from .f import x\n"
        "def later():\n"
        "    from dualarm_qp.g import y\n"
        "    import importlib\n"
        "    importlib.import_module('dualarm_qp.sub.d')\n"
        "from dualarm_qp import __version__\n"  # a name in the package
    )
    got = imports_of("dualarm_qp.sub.e", src, known)
    assert got == {
        "dualarm_qp", "dualarm_qp.a", "dualarm_qp.b", "dualarm_qp.c", "dualarm_qp.sub.d",
        "dualarm_qp.sub.f", "dualarm_qp.g",
    }  # fmt: skip
    graph = {"x": {"y"}, "y": {"z"}, "z": {"x", "w"}, "w": set(), "u": {"u2"}, "u2": {"u"}}
    assert cycles(graph) == [["u", "u2", "u"], ["x", "y", "z", "x"]]
    assert cycles({"x": {"y"}, "y": set()}) == []
    layered = {"lib": {"mid"}, "mid": {"web.x"}, "web.x": set(), "ok": {"mid2"}, "mid2": set()}
    assert paths_into(layered, {"lib", "ok"}, lambda m: m.startswith("web")) == [
        ["lib", "mid", "web.x"]
    ]


def test_every_package_folder_is_walked():
    """A subpackage missing from pyproject would be neither shipped nor walked here."""
    mods = modules()
    assert {
        "dualarm_qp.control.controller",
        "dualarm_qp.web.app",
        "dualarm_qp.plants.registry",
    } <= set(mods)
    folders = {p.parent for p in mods.values()}
    for init in (ROOT / PACKAGE).rglob("__init__.py"):
        if "__pycache__" not in init.parts:
            assert init.parent in folders, f"{init.parent} is a package pyproject does not list"


def test_no_import_cycle():
    """Every cycle in the package's import graph, each as a path ``a -> b -> ... -> a``."""
    graph = import_graph()
    found = cycles(graph)
    # Each path, and the whole tangle when more modules than the path's are in it.
    report = "\n".join(
        " -> ".join(c) + (f"   (with {', '.join(extra)})" if (extra := _tangle(graph, c)) else "")
        for c in found
    )
    assert not found, f"{len(found)} import cycle(s):\n{report}"


def test_the_library_never_imports_the_viewer():
    """Nothing outside dualarm_qp.web and dualarm_qp.tools reaches dualarm_qp.web, directly or
    through what it imports: the library runs without the viewer."""
    graph = import_graph()
    library = {m for m in graph if not _under(m, "dualarm_qp.web", "dualarm_qp.tools")}
    bad = paths_into(graph, library, lambda m: _under(m, "dualarm_qp.web"))
    report = "\n".join(" -> ".join(p) for p in bad)
    assert not bad, f"the library imports the viewer:\n{report}"


def test_the_controller_imports_no_outer_layer():
    """dualarm_qp.control depends on the model only: never on the plants, the operator inputs,
    the sessions, the tools or the viewer (directly or through what it imports)."""
    graph = import_graph()
    control = {m for m in graph if _under(m, "dualarm_qp.control")}
    outer = ("dualarm_qp.teleop", "dualarm_qp.sessions", "dualarm_qp.tools", "dualarm_qp.web",
             "dualarm_qp.plants")  # fmt: skip
    bad = paths_into(graph, control, lambda m: _under(m, *outer))
    report = "\n".join(" -> ".join(p) for p in bad)
    assert not bad, f"dualarm_qp.control imports an outer layer:\n{report}"


# Below the tools, the modules that may import dualarm_qp.tools, and why: the package's own
# entry points, the devices' ``python -m`` entry (the CLI parses their flags), and the scenario
# export, which loads the file it wrote back through the scenario runner to check it.
TOOLS_USERS = {
    "dualarm_qp": "dq.Scenario, imported when asked for",
    "dualarm_qp.__main__": "python -m dualarm_qp",
    "dualarm_qp.teleop.devices.keyboard": "python -m ... keyboard",
    "dualarm_qp.teleop.devices.spacemouse": "python -m ... spacemouse",
    "dualarm_qp.sessions.export_scenario": "reads the exported file back",
}


def test_only_the_entry_points_below_the_tools_import_them():
    """The library's layers (the model, control, plants, transport, teleop, sessions) import
    dualarm_qp.tools only where TOOLS_USERS says why: a command's body lives in tools/."""
    graph = import_graph()
    users = {
        m
        for m, deps in graph.items()
        if not _under(m, "dualarm_qp.tools", "dualarm_qp.web")
        and any(_under(d, "dualarm_qp.tools") for d in deps)
    }
    assert users <= set(TOOLS_USERS), (
        f"imports dualarm_qp.tools: {sorted(users - set(TOOLS_USERS))}"
    )
