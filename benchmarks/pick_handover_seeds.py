"""``pick_handover`` over seeds: the cube's start moved up to +-2 cm and +-15 deg by each seed
(``dualarm-qp run pick_handover --seed N``), one run per seed, a Markdown table of the result::

    python benchmarks/pick_handover_seeds.py [--seeds 10]
"""

from __future__ import annotations

import argparse
import math

from dualarm_qp.tools.scenario import Scenario


def main() -> None:
    """Print one row per seed and the success count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args()
    base = Scenario.load("pick_handover")
    print(
        "| seed | cube moved (mm) | turned (deg) | success | final error (mm) | max slip (mm) "
        "| dropped | both hold (s) | internal force RMS / max (N) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    wins = 0
    for seed in range(args.seeds):
        sc = base.with_seed(seed)
        ((d, yaw),) = sc.box_displacements()
        m = sc.run().metrics["runs"]["default"]
        wins += bool(m["object_success"])
        both = m["objects"]["cube"]["held_by_both_s"]
        print(
            f"| {seed} | ({d[0] * 1e3:+.1f}, {d[1] * 1e3:+.1f}) | {math.degrees(yaw):+.1f} "
            f"| {m['object_success']} | {m['object_final_error_mm']:.1f} "
            f"| {m['object_max_slip_mm']:.1f} | {m['object_dropped']} | {both:.2f} "
            f"| {m['internal_force_rms_n']:.1f} / {m['internal_force_max_n']:.1f} |",
            flush=True,
        )
    print(f"\n{wins} of {args.seeds} seeds succeed")


if __name__ == "__main__":
    main()
