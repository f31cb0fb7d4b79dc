"""A source checkout behaves like the installed package: ``dualarm_qp.web`` imports from it.

The wheel maps the repository's top-level ``web/`` into the package (pyproject's ``package-dir``),
and an editable install maps it with a finder of its own. A Python started at the root of a clone
imports the checkout's ``dualarm_qp/`` first, even when the package is installed, and there ``web``
is not inside it: ``python -m dualarm_qp web`` failed with ``No module named 'dualarm_qp.web'``.
[`install`][dualarm_qp.source_tree.install] adds, only in that case, a finder that resolves
``dualarm_qp.web`` (and its modules, through its search path) to ``<root>/web``. It is appended to
``sys.meta_path``, so every regular or editable finder is asked first. (The data folders,
``robots/`` and ``scenarios/``, are found by [`dualarm_qp.resources`][dualarm_qp.resources].)
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from pathlib import Path

MAPPED = {"web"}  # subpackages that live beside the package in a checkout


class SourceTreeFinder(importlib.abc.MetaPathFinder):
    """Finds ``dualarm_qp.<name>`` for each of `MAPPED` in the checkout's root."""

    def __init__(self, root: Path):
        self.root = root

    def find_spec(self, fullname: str, path=None, target=None):
        """The spec of ``dualarm_qp.web`` from ``<root>/web``; None for any other name."""
        package, _, name = fullname.partition(".")
        if package != "dualarm_qp" or name not in MAPPED:
            return None
        folder = self.root / name
        init = folder / "__init__.py"
        if not init.is_file():
            return None
        return importlib.util.spec_from_file_location(
            fullname, init, submodule_search_locations=[str(folder)]
        )


def install(package_dir: Path) -> bool:
    """Add the finder if ``package_dir`` is a checkout's ``dualarm_qp/`` (web/ beside it, not
    in it); True if it was added."""
    root = package_dir.parent
    if (package_dir / "web").is_dir() or not (root / "pyproject.toml").is_file():
        return False  # an installed wheel, or not a checkout
    if not (root / "web" / "__init__.py").is_file():
        return False
    if any(isinstance(f, SourceTreeFinder) for f in sys.meta_path):
        return False
    sys.meta_path.append(SourceTreeFinder(root))
    return True
