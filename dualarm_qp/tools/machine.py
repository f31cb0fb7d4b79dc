"""The machine a measurement ran on: processor, CPUs, load average and package versions.

Every benchmark report (``dualarm-qp bench``, ``bench --worst``) carries one, so that a figure
is never read without the machine that produced it.
"""

from __future__ import annotations

import os
import platform


def machine() -> dict:
    """Python, platform, processor, CPU count, load average and the solver packages' versions."""
    import importlib.metadata as md

    def ver(name):
        try:
            return md.version(name)
        except md.PackageNotFoundError:
            return None

    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    for pkg in ("numpy", "pin", "proxsuite", "daqp", "osqp", "qpsolvers", "pin-pink"):
        info[pkg] = ver(pkg)
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["processor"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def machine_line(m: dict) -> str:
    """``machine()`` as the tables' heading says it: processor, CPUs, load average."""
    load = ", ".join(f"{x:.1f}" for x in m["loadavg"] or [])
    return f"{m['processor']}, {m['cpus']} CPUs, load average {load}"
