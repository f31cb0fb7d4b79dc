"""The machine line of every benchmark report (dualarm_qp.tools.machine)."""

import os

from dualarm_qp.tools.machine import machine, machine_line


def test_machine_names_this_machine():
    m = machine()
    assert m["cpus"] == os.cpu_count() and m["python"].count(".") == 2
    assert m["processor"] and m["numpy"]  # numpy is a dependency: its version is known
    assert machine_line(m).startswith(f"{m['processor']}, {m['cpus']} CPUs, load average")


def test_machine_line_without_a_load_average():
    m = {"processor": "cpu [v2]", "cpus": 2, "loadavg": [0.5, 1.26, 0.1]}
    assert machine_line(m) == "cpu [v2], 2 CPUs, load average 0.5, 1.3, 0.1"
    assert machine_line({**m, "loadavg": None}) == "cpu [v2], 2 CPUs, load average "
