"""Pictures of ``pick_handover`` from MuJoCo (needs an OpenGL context: ``MUJOCO_GL=egl``): the
cube, the table and the finger pads (the plant's only drawn geometry: arm bodies have none) at
four moments, side by side, into ``docs/pick_handover.png``::

    MUJOCO_GL=egl python benchmarks/pick_handover_render.py [--seed N] [--out FILE]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco

from dualarm_qp.plants.mujoco import MujocoPlant
from dualarm_qp.tools.scenario import Scenario

MOMENTS = (("A closes on the cube", 2.6), ("A lifts it", 4.0), ("both hold it", 7.8),
           ("B sets it down", 11.4))  # fmt: skip


def _style(model) -> None:
    """A brighter headlight, and each hand's pads in its own colour (A orange, B green)."""
    model.vis.headlight.ambient[:] = 0.45
    model.vis.headlight.diffuse[:] = 0.7
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if "/pad" in name:
            model.geom_rgba[g] = (
                (0.95, 0.55, 0.1, 1) if name.startswith("A/") else (0.2, 0.8, 0.3, 1)
            )


def main() -> None:
    """Play the scenario, render the moments and write the picture."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--out", default="docs/pick_handover.png")
    args = parser.parse_args()
    frames = []
    original = MujocoPlant.advance

    def advance(self, dt):
        original(self, dt)
        for _, t in MOMENTS[len(frames) :][:1]:
            if self.t >= t - 1e-9:
                _style(self.model)
                r = mujoco.Renderer(self.model, 360, 400)
                cam = mujoco.MjvCamera()
                cam.lookat[:] = [0.6, 0.1, 0.72]
                cam.distance, cam.azimuth, cam.elevation = 0.6, 210.0, -20.0
                r.update_scene(self.data, cam)
                frames.append(r.render().copy())
                r.close()

    MujocoPlant.advance = advance
    m = Scenario.load("pick_handover").with_seed(args.seed).run().metrics["runs"]["default"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(frames), figsize=(4 * len(frames), 3.8))
    for ax, img, (title, t) in zip(np.atleast_1d(axes), frames, MOMENTS, strict=False):
        ax.imshow(img)
        ax.set_title(f"t = {t:g} s: {title}", fontsize=10)
        ax.axis("off")
    fig.suptitle(
        f"pick_handover (seed {args.seed}): success {m['object_success']}, final error "
        f"{m['object_final_error_mm']:.1f} mm; blue: the cube; finger pads: A orange, B green",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out} ({len(frames)} frames)")


if __name__ == "__main__":
    main()
