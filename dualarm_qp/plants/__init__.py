"""Plants: where a velocity command goes and a measured state comes from.

- :mod:`~dualarm_qp.plants.plant`: the :class:`~dualarm_qp.plants.plant.Plant` interface;
- :mod:`~dualarm_qp.plants.registry`: the plants by name (``make_plant``), each imported only
  when it is asked for;
- :mod:`~dualarm_qp.plants.kinematic`: the perfect robot (the default);
- :mod:`~dualarm_qp.plants.mujoco`: a MuJoCo simulation (the ``sim`` extra);
- :mod:`~dualarm_qp.plants.network`: a robot driver across the network
  (:mod:`dualarm_qp.transport.protocol`), and :mod:`~dualarm_qp.plants.drivers` the drivers
  that serve it;
- :mod:`~dualarm_qp.plants.state_check`: the plausibility layer for measured states.
"""
