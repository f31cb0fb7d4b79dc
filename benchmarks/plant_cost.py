"""What a plant costs per control tick, next to the controller's own tick.

For each preset: the kinematic plant and the MuJoCo plant (the sim extra) at dt = 1 ms (2
physics substeps at 2 kHz), a tick being ``send(v)``, ``advance(dt)``, ``read()`` under a
small constant command; MuJoCo's bare ``mj_step`` alone; and the same with a box held by both
hands. Medians over interleaved rounds::

    python benchmarks/plant_cost.py [--ticks 2000] [--rounds 5] [--presets a,b]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import dualarm_qp as dq
from dualarm_qp.plants.registry import make_plant

DT = 1e-3


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def rows(presets: list[str], ticks: int, rounds: int) -> list[dict]:
    import mujoco

    out = []
    for name in presets:
        info = next(p for p in dq.preset_info() if p["name"] == name)
        bases = (None,) if info["one_robot"] else ("fixed", "omni", "diff_drive")
        for base in bases:
            system = dq.load_system(name, base=base)
            v = np.full(system.nv, 0.01)
            plants = {
                "kinematic": make_plant("kinematic", system, DT),
                "mujoco": make_plant("mujoco", system, DT),
                "mujoco + box": make_plant("mujoco", system, DT, held_object={"mass": 1.0}),
            }
            for p in plants.values():
                p.send(v)

            def tick(p, v=v):
                p.send(v)
                p.advance(DT)
                p.read()

            samples = {k: [] for k in plants}
            samples["mj_step"] = []
            for _ in range(rounds):
                for k, p in plants.items():
                    samples[k].append(_time(lambda p=p: tick(p), ticks))
                mj = plants["mujoco"]
                samples["mj_step"].append(
                    _time(lambda mj=mj: mujoco.mj_step(mj.model, mj.data), 2 * ticks)
                )
            row = {"preset": name, "base": base or system.robot_a.base.kind, "nv": system.nv}
            row.update({k: float(np.median(s)) * 1e6 for k, s in samples.items()})
            row["mujoco_nv"] = plants["mujoco"].model.nv
            out.append(row)
            for p in plants.values():
                p.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    default = [p["name"] for p in dq.preset_info() if p["available"]]
    parser.add_argument("--presets", default=",".join(default))
    args = parser.parse_args(argv)
    table = rows(args.presets.split(","), args.ticks, args.rounds)
    print(
        "| preset | base | nv | kinematic (us/tick) | MuJoCo (us/tick, 2 steps) | "
        "bare mj_step (us) | MuJoCo + held box (us/tick) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in table:
        print(
            f"| {r['preset']} | {r['base']} | {r['nv']} | {r['kinematic']:.1f} | "
            f"{r['mujoco']:.1f} | {r['mj_step']:.1f} | {r['mujoco + box']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
