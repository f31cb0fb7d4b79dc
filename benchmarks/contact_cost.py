"""What the MuJoCo plant costs per tick with contacts: ``pick_handover`` played at dt = 1 ms
(2 physics substeps), each ``advance`` and each ``object_states`` (the scenario's per-tick
record of the cube) timed; medians and p99 over the run's ticks::

    python benchmarks/contact_cost.py [--dt 0.001]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from dualarm_qp.plants.mujoco import MujocoPlant
from dualarm_qp.tools.scenario import Scenario


def main() -> None:
    """Play the scenario once with the two plant calls timed, and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dt", type=float, default=0.001)
    args = parser.parse_args()
    times: dict[str, list[float]] = {"advance": [], "object_states": []}

    def timed(name, fn):
        def wrapper(self, *a):
            t0 = time.perf_counter()
            out = fn(self, *a)
            times[name].append(time.perf_counter() - t0)
            return out

        return wrapper

    MujocoPlant.advance = timed("advance", MujocoPlant.advance)
    MujocoPlant.object_states = timed("object_states", MujocoPlant.object_states)
    sc = dataclasses.replace(Scenario.load("pick_handover"), dt=args.dt)
    m = sc.run().metrics["runs"]["default"]
    for name, t in times.items():
        us = np.array(t) * 1e6
        print(f"{name}: median {np.median(us):.0f} us, p99 {np.percentile(us, 99):.0f} us")
    print(f"dt = {args.dt} s, {len(times['advance'])} ticks, object_success {m['object_success']}")


if __name__ == "__main__":
    main()
