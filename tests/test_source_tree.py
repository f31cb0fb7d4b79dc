"""A clone's root behaves like the installed package (dualarm_qp.source_tree)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from dualarm_qp.source_tree import SourceTreeFinder, install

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
