"""Every figure in docs/, with the command that makes it. Run from the repository root:

    python docs/figures/make_all.py --list          # each figure and its command
    python docs/figures/make_all.py                 # remake them all (minutes; see NEEDS)
    python docs/figures/make_all.py fig3.png pr2.png   # only these

A figure made by a command that writes a folder (``dualarm-qp paper``, ``dualarm-qp run``) is
made in a temporary folder and the one file copied into docs/. Remaking a figure re-runs its
measurement, so its numbers in the pages (the tables next to it) have to be re-read from the
command's output too: the pages never change a number by themselves.

``tests/test_docs.py`` checks that every PNG in docs/ has an entry here and that every script
an entry names exists.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
PY = sys.executable


@dataclass(frozen=True)
class Figure:
    name: str  # the file in docs/
    command: tuple[str, ...]  # {out}: the figure's path, {tmp}: a temporary folder
    copy: str | None = None  # the file under {tmp} to copy to docs/<name>
    needs: str = ""  # what the command needs beyond the default install
    note: str = ""  # where the recipe comes from, when it was not recorded with the figure


SCREENSHOT = (PY, "-m", "dualarm_qp.web.screenshot", "{out}")
RECONSTRUCTED = (
    "the command was not recorded with the picture; this one makes the same view "
    "(the scenario and the pause time read from the picture)"
)

FIGURES = [
    Figure(
        "screenshot.png",
        SCREENSHOT,  # the viewer at start-up, as a new user first sees it
        needs="/usr/bin/chromium and Playwright (the test extra)",
    ),
    Figure(
        "web_collision.png",
        (*SCREENSHOT, "--collision"),
        needs="/usr/bin/chromium and Playwright (the test extra)",
        note="the command was not recorded with the picture; this one makes the same view "
        "(the collision geometry shown, no scenario played)",
    ),
    Figure(
        "panda_ur5_omni.png",
        (
            *SCREENSHOT,
            "--system",
            "panda_ur5_omni",
            "--scenario",
            "handover_panda_ur5",
            "--at",
            "4",
        ),
        needs="/usr/bin/chromium, Playwright, the robots extra",
        note=RECONSTRUCTED,
    ),
    Figure(
        "pr2.png",
        (*SCREENSHOT, "--system", "pr2", "--scenario", "handover_pr2", "--at", "4"),
        needs="/usr/bin/chromium, Playwright, the robots extra",
        note=RECONSTRUCTED,
    ),
    Figure(
        "fig3.png",
        (PY, "-m", "dualarm_qp", "paper", "--mobile", "--quiet", "--out", "{tmp}"),
        copy="fig3.png",
    ),
    Figure(
        "paper_mobile.png",
        (PY, "-m", "dualarm_qp", "paper", "--mobile", "--quiet", "--out", "{tmp}"),
        copy="mobile.png",
    ),
    Figure(
        "paper_mobile_topview.png",
        (PY, "-m", "dualarm_qp", "paper", "--mobile", "--quiet", "--out", "{tmp}"),
        copy="mobile-topview.png",
    ),
    Figure(
        "diffdrive_turn_topview.png",
        (PY, "-m", "dualarm_qp", "run", "diffdrive_turn", "--quiet", "--out", "{tmp}"),
        copy="topview.png",
    ),
    Figure(
        "collision.png",
        (PY, "docs/collision_figure.py", "--out", "{out}"),
    ),
    Figure(
        "internal_wrench.png",
        (PY, "benchmarks/held_object.py", "--out", "{out}"),
        needs="the sim extra (MuJoCo)",
    ),
    Figure(
        "replayed_session.png",
        (PY, "docs/figures/replayed_session.py", "--png", "{out}"),
        needs="the sim extra (MuJoCo)",
    ),
    Figure(
        "pick_handover.png",
        (PY, "benchmarks/pick_handover_render.py", "--out", "{out}"),
        needs="the sim extra (MuJoCo) and an EGL OpenGL context (MUJOCO_GL=egl, the default)",
    ),
]


def shown(fig: Figure) -> str:
    """The figure's command as one would type it."""
    out = f"docs/{fig.name}"
    words = ["python" if w == PY else w.format(out=out, tmp="DIR") for w in fig.command]
    text = " ".join(words)
    if fig.copy:
        text += f"  # then copy DIR/{fig.copy} to {out}"
    return text


def make(figures: list[Figure]) -> None:
    """Run each distinct command once (``paper --mobile`` draws three figures) and copy."""
    by_command: dict[tuple[str, ...], list[Figure]] = {}
    for fig in figures:
        by_command.setdefault(fig.command, []).append(fig)
    for command, group in by_command.items():
        with tempfile.TemporaryDirectory() as tmp:
            out = DOCS / group[0].name
            argv = [w.format(out=out, tmp=tmp) for w in command]
            print(f"{', '.join(f.name for f in group)}: {' '.join(argv)}", flush=True)
            subprocess.run(argv, cwd=ROOT, check=True)
            for fig in group:
                if fig.copy:
                    shutil.copyfile(Path(tmp) / fig.copy, DOCS / fig.name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="figures to make (default: all)")
    parser.add_argument("--list", action="store_true", help="print each figure's command")
    args = parser.parse_args(argv)
    known = {f.name: f for f in FIGURES}
    unknown = [n for n in args.names if n not in known]
    if unknown:
        parser.error(f"unknown figures {unknown}; known: {sorted(known)}")
    chosen = [known[n] for n in args.names] if args.names else FIGURES
    if args.list:
        for fig in chosen:
            extra = "; ".join(x for x in (fig.needs and f"needs {fig.needs}", fig.note) if x)
            print(f"docs/{fig.name}\n    {shown(fig)}" + (f"\n    ({extra})" if extra else ""))
        return 0
    make(chosen)
    return 0


if __name__ == "__main__":
    sys.exit(main())
