"""A clone's root behaves like the installed package (dualarm_qp.source_tree)."""

from __future__ import annotations

import os
import site
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

from dualarm_qp.source_tree import SourceTreeFinder, install

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_python_at_the_root_of_a_clone_imports_the_viewer_and_runs_the_cli():
    """From the root, Python imports the checkout's dualarm_qp (the working directory comes
    first on sys.path), installed or not; dualarm_qp.web must import there all the same."""
    code = "import dualarm_qp, dualarm_qp.web.app as a; print(dualarm_qp.__file__, a.__file__)"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    pkg, app = out.stdout.split()
    assert Path(pkg).resolve().parent == ROOT / "dualarm_qp"  # the checkout's, as Python does
    assert Path(app).resolve().parent in (ROOT / "web", Path(pkg).resolve().parent / "web")
    version = subprocess.run(
        [sys.executable, "-m", "dualarm_qp", "--version"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert version.returncode == 0 and version.stdout.startswith("dualarm-qp "), version.stderr


def test_the_finder_maps_web_only_in_a_checkout(tmp_path, monkeypatch):
    (tmp_path / "dualarm_qp").mkdir()
    (tmp_path / "web").mkdir()
    (tmp_path / "web" / "__init__.py").write_text("")
    finder = SourceTreeFinder(tmp_path)
    spec = finder.find_spec("dualarm_qp.web")
    assert spec is not None and Path(spec.origin) == tmp_path / "web" / "__init__.py"
    assert list(spec.submodule_search_locations) == [str(tmp_path / "web")]
    assert finder.find_spec("dualarm_qp.tests") is None and finder.find_spec("web") is None
    # This process may have one for its own checkout already (install adds one at most).
    others = [f for f in sys.meta_path if not isinstance(f, SourceTreeFinder)]
    monkeypatch.setattr(sys, "meta_path", others)
    assert not install(tmp_path / "dualarm_qp")  # no pyproject.toml: not a checkout
    (tmp_path / "pyproject.toml").write_text("")
    assert install(tmp_path / "dualarm_qp") and not install(tmp_path / "dualarm_qp")  # once
    (tmp_path / "dualarm_qp" / "web").mkdir()  # a wheel: web inside the package
    assert not install(tmp_path / "dualarm_qp")


def _build_requirements_present() -> str | None:
    """None if this environment can build the wheel offline, else what it lacks."""
    try:
        import setuptools
        import wheel  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed"
    if int(setuptools.__version__.split(".")[0]) < 77:
        return f"setuptools {setuptools.__version__} < 77"
    return None


def test_a_fresh_clone_installed_without_editable_runs_from_its_root(tmp_path):
    """The README's install, in a clone of the committed tree: ``git clone``, a venv, ``pip
    install --no-deps .`` (a wheel, not editable), then from the clone's root
    ``python -m dualarm_qp --version`` and ``import dualarm_qp.web``. Python puts the root
    first on the path, so the clone's own source tree is what imports, and dualarm_qp.web must
    come from its web/ (dualarm_qp.source_tree); the wheel must hold every package pyproject
    lists, and pyproject must list every package folder.

    Offline: the build uses this environment's setuptools and wheel (``--no-build-isolation``,
    ``--no-index``; the ``test`` extra installs them), and the venv sees this environment's
    packages through a ``.pth`` file (its dependencies; the project itself comes from the
    clone)."""
    missing = _build_requirements_present()
    assert missing is None, (
        f"the fresh-clone test builds offline with this environment's build backend, and "
        f"{missing}: pip install 'setuptools>=77' wheel (the test extra lists both)"
    )
    t0 = time.monotonic()
    clone, venv = tmp_path / "clone", tmp_path / "venv"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PIP_NO_INDEX"] = "1"  # nothing from the network
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"

    def run(*cmd, cwd=tmp_path, timeout=120):
        out = subprocess.run(
            [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
        )
        assert out.returncode == 0, f"{' '.join(map(str, cmd))}:\n{out.stdout}\n{out.stderr}"
        return out.stdout

    run("git", "clone", "-q", "--no-hardlinks", ROOT, clone)
    run(sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv)
    py = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    purelib = Path(
        run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip()
    )
    # This environment's packages (the dependencies, pip, the build backend) after the venv's
    # own: a .pth line is appended when the venv's site folder is read, before the system's.
    ours = [
        p for p in (*site.getsitepackages(), sysconfig.get_paths()["purelib"]) if Path(p).is_dir()
    ]
    (purelib / "_outer_environment.pth").write_text("\n".join(dict.fromkeys(ours)) + "\n")
    run(
        py,
        "-m",
        "pip",
        "install",
        "-q",
        "--no-deps",
        "--no-build-isolation",
        ".",
        cwd=clone,
        timeout=300,
    )

    # The wheel holds every package pyproject lists (with its data files), and nothing is
    # left out of pyproject.
    meta = tomllib.loads((clone / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed, mapped = set(meta["packages"]), meta["package-dir"]

    def source(pkg: str) -> Path:
        parts = pkg.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in mapped:
                return clone / mapped[".".join(parts[:k])] / Path(*parts[k:])
        return clone / Path(*parts)

    for pkg in sorted(listed):
        src, dst = source(pkg), purelib / Path(*pkg.split("."))
        assert src.is_dir(), f"pyproject lists {pkg}, but {src.relative_to(clone)} is missing"
        for f in sorted(src.glob("*.py")):
            assert (dst / f.name).is_file(), f"{pkg}: {f.name} is not in the wheel"
    for pkg, patterns in meta.get("package-data", {}).items():
        for pattern in patterns:
            files = sorted(source(pkg).glob(pattern))
            assert files, f"package-data {pkg} {pattern!r} matches nothing"
            for f in files:
                assert (purelib / Path(*pkg.split(".")) / f.name).is_file(), f"{f} not shipped"
    for init in sorted((clone / "dualarm_qp").rglob("__init__.py")):
        pkg = ".".join(init.parent.relative_to(clone).parts)
        assert pkg in listed, f"{init.parent.relative_to(clone)} is a package pyproject omits"

    # From the clone's root: the clone's source tree imports, web/ included.
    version = run(py, "-m", "dualarm_qp", "--version", cwd=clone)
    assert version.startswith("dualarm-qp "), version
    code = (
        "import dualarm_qp, dualarm_qp.web, dualarm_qp.web.app, dualarm_qp.tools.cli; "
        "print(dualarm_qp.__file__); print(dualarm_qp.web.__file__)"
    )
    pkg_file, web_file = run(py, "-c", code, cwd=clone).split()
    assert Path(pkg_file).resolve() == (clone / "dualarm_qp" / "__init__.py").resolve()
    assert Path(web_file).resolve() == (clone / "web" / "__init__.py").resolve()
    # ... and away from it, the installed wheel (web inside the package).
    installed = run(py, "-c", code, cwd=tmp_path).split()
    assert Path(installed[0]).resolve() == (purelib / "dualarm_qp" / "__init__.py").resolve()
    assert (
        Path(installed[1]).resolve() == (purelib / "dualarm_qp" / "web" / "__init__.py").resolve()
    )
    print(f"fresh clone, venv, wheel and checks: {time.monotonic() - t0:.1f} s")
