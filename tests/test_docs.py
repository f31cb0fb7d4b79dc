"""The documentation stays true: the site builds in strict mode, every public name has a
docstring, every runnable example runs, every relative link and anchor resolves, every figure
has its command. How the pages are organised: docs/development.md."""

from __future__ import annotations

import ast
import html
import importlib
import importlib.util
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted([ROOT / "README.md", *DOCS.rglob("*.md")])
RUNNABLE = "<!-- runnable -->"


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


md = _load(DOCS / "hooks.py", "docs_hooks")  # the Markdown reader the site's hook uses


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


# -- the site ---------------------------------------------------------------------------------
API = DOCS / "api"
# A Sphinx role as it reads once rendered (":class:`Foo`" becomes ":class:Foo" in the text).
ROLE_KINDS = r"class|meth|func|mod|data|attr|exc|obj|const|property|type|ref|doc|term"
RAW_ROLE = re.compile(r":(?:py:)?(?:" + ROLE_KINDS + r"):[~.\w]")
DOCSTRING_ROLE = re.compile(r":(?:py:)?(?:" + ROLE_KINDS + r"):`")
DIRECTIVE = re.compile(r"^::: *([\w.]+)\s*$", re.M)
# Not on the API pages: the viewer application (docs/viewer.md; the library never imports it,
# and nothing in it is called from outside), and the package's `python -m` entry point.
UNDOCUMENTED = ("dualarm_qp.web", "dualarm_qp.__main__")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site, built once for this module's checks: ``(build process, site folder)``."""
    for module in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed: pip install '.[docs]' (the test extra has it)")
    out = tmp_path_factory.mktemp("site") / "site"
    config = str(ROOT / "mkdocs.yml")
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", config, "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    return run, out


def _built(site) -> Path:
    """The site folder, or a failure saying the build failed (test_mkdocs_build_strict says
    why)."""
    run, out = site
    if not (out / "index.html").is_file():
        pytest.fail(f"the site did not build:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
    return out


def _html_of(page: Path, out: Path) -> Path:
    rel = page.relative_to(DOCS).with_suffix("")
    if rel.name == "README":
        rel = rel.parent
    return out / rel / "index.html"


def _text(html_source: str) -> str:
    """A page's visible text: no script or style, tags stripped, entities decoded, one space
    between words."""
    body = re.sub(r"(?is)<(script|style)\b.*?</\1>", " ", html_source)
    body = re.sub(r"<[^>]+>", "", body)
    return " ".join(html.unescape(body).split())


@pytest.mark.timeout(600)
def test_mkdocs_build_strict(site):
    """``mkdocs build --strict``: a broken link or anchor, a page missing from nav, an API
    directive naming nothing, a docstring griffe cannot parse, a cross-reference to nothing
    all fail it."""
    run, out = site
    # (not --quiet: it hides the warnings that --strict counts)
    assert run.returncode == 0, f"mkdocs build --strict failed:\n{run.stdout}\n{run.stderr}"
    assert (out / "index.html").is_file()  # docs/README.md became the index
    assert (out / "api" / "controller" / "index.html").is_file()


def test_no_raw_role_on_the_site(site):
    """A Sphinx role renders as its raw text: docstrings cross-reference in the mkdocstrings
    style (docs/README.md)."""
    out = _built(site)
    bad = []
    for page in sorted(out.rglob("*.html")):
        text = _text(page.read_text(encoding="utf-8"))
        for m in RAW_ROLE.finditer(text):
            where = page.relative_to(out).as_posix()
            bad.append(f"{where}: ...{text[max(0, m.start() - 60) : m.end() + 40]}...")
    assert not bad, "raw roles in the built site:\n" + "\n".join(bad)


def _docstring_strings(path: Path):
    """(line, text) of each string statement of a module: its docstrings, attribute ones too."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            yield node.lineno, node.value.value


def test_no_role_in_any_docstring():
    """The same at the source, for the modules no API page renders (the viewer's) and so
    that the message names the line."""
    bad = []
    for path in sorted([*(ROOT / "dualarm_qp").rglob("*.py"), *(ROOT / "web").rglob("*.py")]):
        for line, text in _docstring_strings(path):
            bad += [f"{_rel(path)}:{line}: {m.group(0)}" for m in DOCSTRING_ROLE.finditer(text)]
    assert not bad, "Sphinx roles in docstrings (write [`Y`][dualarm_qp.x.Y]):\n" + "\n".join(bad)


def _module_file(name: str) -> Path | None:
    parts = name.split(".")
    if parts[:2] == ["dualarm_qp", "web"]:
        parts = parts[1:]
    base = ROOT.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _package_modules() -> set[str]:
    out = set()
    for path in (ROOT / "dualarm_qp").rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        if any(p.startswith("_") for p in parts):
            continue  # private modules, and __main__
        name = ".".join(parts)
        if not any(name == u or name.startswith(u + ".") for u in UNDOCUMENTED):
            out.add(name)
    return out


def _directives() -> dict[Path, list[str]]:
    return {
        page: DIRECTIVE.findall(page.read_text(encoding="utf-8"))
        for page in sorted(API.glob("*.md"))
    }


def _first_sentence(docstring: str) -> str:
    """A docstring's first sentence as the site shows it: Markdown links as their text, no
    code or emphasis marks, one space between words."""
    para = inspect.cleandoc(docstring).split("\n\n", 1)[0]
    text = " ".join(para.split())
    text = re.split(r"(?<=[.!?])\s", text, maxsplit=1)[0]
    text = re.sub(r"\[([^\]]*)\]\[[^\]]*\]", r"\1", text)  # [text][identifier]
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # [text](url)
    return " ".join(text.replace("`", "").replace("**", "").split())


def test_every_api_page_shows_its_module_docstrings(site):
    """Each API page names modules (one ``:::`` each), and its built page shows each one's
    docstring: they carry the design (what the module is for, its frames, its rules)."""
    out = _built(site)
    bad = []
    for page, names in _directives().items():
        if not names:
            bad.append(f"{_rel(page)}: no ':::' directive")
        text = _text(_html_of(page, out).read_text(encoding="utf-8"))
        for name in names:
            path = _module_file(name)
            if path is None:
                bad.append(f"{_rel(page)}: '::: {name}' is not a module (one ':::' per module)")
                continue
            doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")), clean=False)
            if not (doc or "").strip():
                bad.append(f"{_rel(path)}: no module docstring (shown on {_rel(page)})")
            elif _first_sentence(doc) not in text:
                bad.append(
                    f"{_rel(page)}: {name}'s docstring is not shown: {_first_sentence(doc)!r}"
                )
    assert not bad, "\n".join(bad)


def test_every_module_is_on_an_api_page():
    """A module split off or added (dualarm_qp/**.py) gets its ':::' on its subpackage's page."""
    on_pages = {name for names in _directives().values() for name in names}
    missing = sorted(_package_modules() - on_pages)
    assert not missing, f"modules on no API page (docs/api/*.md): {missing}"


def test_repository_file_links_are_links_on_the_site(site):
    """A page's link to a repository file outside docs/ becomes ``<repo_url>/blob/main/<path>``
    in the built page (docs/hooks.py), not plain text."""
    from mkdocs.config import load_config

    out = _built(site)
    repo_url = load_config(str(ROOT / "mkdocs.yml"))["repo_url"].rstrip("/")
    assert repo_url, "mkdocs.yml sets no repo_url: file links would render as plain text"
    seen, bad = 0, []
    for page in sorted(DOCS.rglob("*.md")):
        html_source = _html_of(page, out).read_text(encoding="utf-8")
        for no, link in md.links(page.read_text(encoding="utf-8")):
            target = link.group(3)
            if md.EXTERNAL.match(target) or target.startswith(("#", "/")):
                continue
            dest = (page.parent / target.split("#", 1)[0]).resolve()
            if not dest.exists() or dest.is_relative_to(DOCS):
                continue
            kind = "tree" if dest.is_dir() else "blob"
            href = f'href="{repo_url}/{kind}/main/{_rel(dest)}"'
            seen += 1
            if href not in html_source:
                bad.append(f"{_rel(page)}:{no}: {target} is not {href}")
    assert seen, "no page links a repository file: this test checks nothing"
    assert not bad, "\n".join(bad)


# -- docstrings -------------------------------------------------------------------------------
# Modules whose __all__ is the public API, and modules whose public classes and functions are.
ALL_MODULES = ("dualarm_qp", "dualarm_qp.control.tasks", "dualarm_qp.control.limits")
CLASS_MODULES = (
    "dualarm_qp.plants.plant",
    "dualarm_qp.plants.registry",
    "dualarm_qp.plants.kinematic",
    "dualarm_qp.plants.state_check",
    "dualarm_qp.plants.mujoco",
    "dualarm_qp.plants.network",
    "dualarm_qp.teleop.options",
    "dualarm_qp.tools.scenario_file",
    "dualarm_qp.tools.scenario",
    "dualarm_qp.teleop.messages",
    "dualarm_qp.teleop.input_server",
    "dualarm_qp.teleop.arbiter",
    "dualarm_qp.teleop.input_client",
    "dualarm_qp.teleop.loop",
    "dualarm_qp.sessions.format",
    "dualarm_qp.sessions.recorder",
    "dualarm_qp.sessions.reader",
    "dualarm_qp.sessions.replay",
    "dualarm_qp.tools.export",
    "dualarm_qp.tools.replay",
    "dualarm_qp.tools.teleop",
    "dualarm_qp.sessions.export_scenario",
    "dualarm_qp.sessions.export_mcap",
    "dualarm_qp.config_file",
    "dualarm_qp.control.tick_status",
)
# Public names still without a docstring, each with the reason; the test fails once one of them
# has its docstring, so that this list only shrinks.
PENDING: dict[str, str] = {}


def _public_objects(modname: str) -> list[tuple[str, object]]:
    module = importlib.import_module(modname)
    if modname in ALL_MODULES:
        names = list(module.__all__)
    else:
        names = [
            n
            for n, obj in vars(module).items()
            if not n.startswith("_")
            and (inspect.isclass(obj) or inspect.isfunction(obj))
            and getattr(obj, "__module__", None) == modname
        ]
    out = []
    for n in names:
        obj = getattr(module, n)
        if not inspect.ismodule(obj):
            out.append((f"{modname}.{n}", obj))
    return out


def _member_doc(cls: type, name: str) -> str | None:
    """The docstring of a class's public member, its own or the one it overrides."""
    for klass in cls.__mro__:
        attr = vars(klass).get(name)
        if attr is None:
            continue
        if isinstance(attr, property):
            if attr.__doc__:
                return attr.__doc__
            continue  # a property without one may override a documented one
        func = attr.__func__ if isinstance(attr, (classmethod, staticmethod)) else attr
        if getattr(func, "__doc__", None):
            return func.__doc__
    return None


def _members(cls: type) -> list[str]:
    """Public methods and properties the project defines on ``cls`` (or its bases)."""
    out = []
    for name in dir(cls):
        if name.startswith("_"):
            continue
        owner = next((k for k in cls.__mro__ if name in vars(k)), None)
        if owner is None or not owner.__module__.startswith("dualarm_qp"):
            continue
        attr = vars(owner)[name]
        if isinstance(attr, (property, classmethod, staticmethod)) or inspect.isfunction(attr):
            out.append(name)
    return out


@pytest.mark.parametrize("modname", ALL_MODULES + CLASS_MODULES)
def test_public_names_have_docstrings(modname):
    checked, missing = set(), set()
    for qualname, obj in _public_objects(modname):
        docs = {qualname: inspect.getdoc(obj)}
        if inspect.isclass(obj):
            docs.update({f"{qualname}.{n}": _member_doc(obj, n) for n in _members(obj)})
        checked.update(docs)
        missing.update(n for n, doc in docs.items() if not (doc or "").strip())
    unexpected = sorted(missing - set(PENDING))
    assert not unexpected, f"public names without a docstring: {unexpected}"
    done = sorted(n for n in PENDING if n in checked and n not in missing)
    assert not done, f"documented now, remove from PENDING in tests/test_docs.py: {done}"


# -- runnable examples ------------------------------------------------------------------------
def _runnable_blocks():
    out = []
    for page in PAGES:
        for block in md.scan(page.read_text(encoding="utf-8"))[1]:
            if block.before.strip() == RUNNABLE:
                out.append(pytest.param(page, block, id=f"{_rel(page)}:{block.start}"))
    return out


RUNNABLE_BLOCKS = _runnable_blocks()


def test_the_examples_that_matter_are_marked_runnable():
    where = {p.values[0] for p in RUNNABLE_BLOCKS}
    for page in ("README.md", "docs/library.md", "docs/getting-started.md"):
        assert ROOT / page in where, f"{page} has no block marked {RUNNABLE}"


@pytest.mark.timeout(300)
@pytest.mark.parametrize(("page", "block"), RUNNABLE_BLOCKS)
def test_runnable_block(page, block, monkeypatch):
    """Each block on its own, from the repository root, in a fresh namespace."""
    assert block.info == "python", f"{_rel(page)}:{block.start}: {RUNNABLE} on a non-Python block"
    monkeypatch.chdir(ROOT)
    code = compile(block.text, f"{_rel(page)}:{block.start}", "exec")
    exec(code, {"__name__": "__doc_example__"})


# -- links and anchors ------------------------------------------------------------------------
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
HTML_ANCHOR = re.compile(r"<a\s+(?:name|id)=\"([^\"]+)\"")
HTML_IMG = re.compile(r"<img[^>]+src=\"([^\"]+)\"")


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: its text, lower case, without punctuation (letters,
    digits, ``_``, ``-`` and spaces stay), spaces as hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link: its text
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    prose = md.scan(page.read_text(encoding="utf-8"))[0]
    for _, line in prose:
        out.update(HTML_ANCHOR.findall(line))
        m = HEADING.match(line)
        if m:
            slug = github_slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _targets(page: Path):
    text = page.read_text(encoding="utf-8")
    for no, link in md.links(text):
        yield no, link.group(3)
    for no, line in md.scan(text)[0]:
        for src in HTML_IMG.findall(line):
            yield no, src


def test_relative_links_and_anchors_resolve():
    bad = []
    for page in PAGES:
        for no, target in _targets(page):
            if md.EXTERNAL.match(target):
                continue
            where = f"{_rel(page)}:{no}: {target}"
            if target.startswith("/"):
                bad.append(f"{where}: absolute path (GitHub resolves it from the site root)")
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.is_relative_to(ROOT):
                bad.append(f"{where}: outside the repository")
            elif not dest.exists():
                bad.append(f"{where}: no such file")
            elif anchor:
                if dest.suffix != ".md":
                    bad.append(f"{where}: an anchor into a file that is not a page")
                elif anchor not in anchors(dest):
                    bad.append(f"{where}: no heading '#{anchor}' in {_rel(dest)}")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_github_slugs():
    assert github_slug("The paper's Fig. 3, reproduced") == "the-papers-fig-3-reproduced"
    assert github_slug("A ROS 2 bridge (untested here)") == "a-ros-2-bridge-untested-here"
    assert github_slug("`state` (driver -> plant)") == "state-driver---plant"
    assert github_slug("Plants: where the commands go") == "plants-where-the-commands-go"


# -- figures ----------------------------------------------------------------------------------
def test_every_figure_has_its_command():
    figures = _load(DOCS / "figures" / "make_all.py", "docs_make_all").FIGURES
    names = [f.name for f in figures]
    assert len(names) == len(set(names))
    pngs = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.png"))
    assert sorted(names) == pngs, "docs/figures/make_all.py and the PNGs in docs/ differ"
    for fig in figures:
        words = list(fig.command)
        for w in words:
            if w.endswith(".py"):
                assert (ROOT / w).is_file(), f"{fig.name}: no script {w}"
        if "-m" in words:
            module = words[words.index("-m") + 1]
            path = module.replace("dualarm_qp.web.", "web/").replace("dualarm_qp.", "dualarm_qp/")
            path = path.replace(".", "/")
            assert (ROOT / f"{path}.py").is_file() or (ROOT / path / "__main__.py").is_file(), (
                f"{fig.name}: no module {module}"
            )


# -- the README -------------------------------------------------------------------------------
def test_readme_is_short_and_its_test_command_is_ci_s():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = len(readme.splitlines())
    assert lines <= 200, f"README.md has {lines} lines: keep it to about 200, detail goes to docs/"
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    command = ci[ci.index("# The README's test command, verbatim:") + 1]
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert command in quick.splitlines()


def test_getting_started_lists_every_extra():
    """Each optional extra of pyproject.toml has a row in getting-started's extras table."""
    try:
        import tomllib
    except ImportError:  # pragma: no cover - Python 3.10
        import tomli as tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    page = (DOCS / "getting-started.md").read_text(encoding="utf-8")
    missing = [name for name in extras if f"| `{name}` |" not in page]
    assert not missing, f"docs/getting-started.md's extras table lacks {missing}"
