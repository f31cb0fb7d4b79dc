"""Plants: where a velocity command goes and a measured state comes from.

- :mod:`~dualarm_qp.plants.plant`: the :class:`~dualarm_qp.plants.plant.Plant` interface, the
  kinematic plant, the state checks every plant's reading passes, and the registry
  (``make_plant``) that imports the others only when one is asked for;
- :mod:`~dualarm_qp.plants.mujoco`: a MuJoCo simulation (the ``sim`` extra);
- :mod:`~dualarm_qp.plants.network`: a robot driver across the network
  (:mod:`dualarm_qp.transport.protocol`), and :mod:`~dualarm_qp.plants.drivers` the drivers
  that serve it.
"""
