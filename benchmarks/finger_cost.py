"""What the MuJoCo plant's simulated fingers cost per control tick: ``dual_ur5_omni`` (fixed and
omni bases) at dt = 1 ms, fingers off (the default without objects) and on, interleaved rounds
of 1000 ticks (``send``, ``advance``, ``read`` under a small constant command); medians::

    python benchmarks/finger_cost.py [--rounds 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import dualarm_qp as dq
from dualarm_qp.plants.mujoco import MujocoPlant


def main() -> None:
    """Print one row per base: the median tick (us) with the fingers off and on."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    print("| base | nv off / on | fingers off (us/tick) | fingers on (us/tick) | ratio |")
    print("|---|---|---|---|---|")
    for base in ("fixed", "omni"):
        system = dq.load_system(base=base)
        plants = {
            "off": MujocoPlant(system, dt=1e-3),
            "on": MujocoPlant(system, dt=1e-3, fingers=True),
        }
        v = np.full(system.nv, 0.01)
        times: dict[str, list[float]] = {k: [] for k in plants}
        for _ in range(args.rounds):
            for k, plant in plants.items():
                t0 = time.perf_counter()
                for _ in range(1000):
                    plant.send(v)
                    plant.advance(1e-3)
                    plant.read()
                times[k].append((time.perf_counter() - t0) * 1e3)  # us per tick
        off, on = (float(np.median(times[k])) for k in ("off", "on"))
        nv = f"{plants['off'].model.nv} / {plants['on'].model.nv}"
        print(f"| {base} | {nv} | {off:.1f} | {on:.1f} | {on / off:.2f} |")


if __name__ == "__main__":
    main()
