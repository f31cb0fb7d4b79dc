"""The command line and what it runs: not needed to use the library.

- [`cli`][dualarm_qp.tools.cli]: ``dualarm-qp`` and its subcommands;
- [`scenario_file`][dualarm_qp.tools.scenario_file] (the TOML format, read and checked),
  [`scenario`][dualarm_qp.tools.scenario] (a scenario played in closed loop: log, metrics) and
  [`playback`][dualarm_qp.tools.playback] (``dualarm-qp run``: the outputs on disk);
  [`paper`][dualarm_qp.tools.paper]: the paper's figures;
- [`bench`][dualarm_qp.tools.bench] (the tables and the CLI), built on
  [`bench_runners`][dualarm_qp.tools.bench_runners] (what one tick is, and its timing) and shown by
  [`bench_report`][dualarm_qp.tools.bench_report]; [`worst_case`][dualarm_qp.tools.worst_case],
  [`soak`][dualarm_qp.tools.soak], [`verify`][dualarm_qp.tools.verify]: measurement and checks;
  [`machine`][dualarm_qp.tools.machine]: the machine line every report carries;
- [`plots`][dualarm_qp.tools.plots], [`catalog`][dualarm_qp.tools.catalog]: figures, listings.
"""
