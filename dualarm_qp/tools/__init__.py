"""The command line and what it runs: not needed to use the library.

- :mod:`~dualarm_qp.tools.cli`: ``dualarm-qp`` and its subcommands;
- :mod:`~dualarm_qp.tools.scenario` and :mod:`~dualarm_qp.tools.playback`: scenario files and
  their playback (``dualarm-qp run``); :mod:`~dualarm_qp.tools.paper`: the paper's figures;
- :mod:`~dualarm_qp.tools.bench`, :mod:`~dualarm_qp.tools.worst_case`,
  :mod:`~dualarm_qp.tools.soak`, :mod:`~dualarm_qp.tools.verify`: measurement and checks;
- :mod:`~dualarm_qp.tools.plots`, :mod:`~dualarm_qp.tools.catalog`: figures, listings.
"""
