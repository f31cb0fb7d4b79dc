"""The command line and what it runs: not needed to use the library.

- :mod:`~dualarm_qp.tools.cli`: ``dualarm-qp`` and its subcommands;
- :mod:`~dualarm_qp.tools.scenario_file` (the TOML format, read and checked),
  :mod:`~dualarm_qp.tools.scenario` (a scenario played in closed loop: log, metrics) and
  :mod:`~dualarm_qp.tools.playback` (``dualarm-qp run``: the outputs on disk);
  :mod:`~dualarm_qp.tools.paper`: the paper's figures;
- :mod:`~dualarm_qp.tools.bench` (the tables and the CLI), built on
  :mod:`~dualarm_qp.tools.bench_runners` (what one tick is, and its timing) and shown by
  :mod:`~dualarm_qp.tools.bench_report`; :mod:`~dualarm_qp.tools.worst_case`,
  :mod:`~dualarm_qp.tools.soak`, :mod:`~dualarm_qp.tools.verify`: measurement and checks;
  :mod:`~dualarm_qp.tools.machine`: the machine line every report carries;
- :mod:`~dualarm_qp.tools.plots`, :mod:`~dualarm_qp.tools.catalog`: figures, listings.
"""
