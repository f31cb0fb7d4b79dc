"""Plants: where a velocity command goes and a measured state comes from.

- [`plant`][dualarm_qp.plants.plant]: the [`Plant`][dualarm_qp.plants.plant.Plant] interface;
- [`registry`][dualarm_qp.plants.registry]: the plants by name (``make_plant``), each imported only
  when it is asked for;
- [`kinematic`][dualarm_qp.plants.kinematic]: the perfect robot (the default);
- [`mujoco`][dualarm_qp.plants.mujoco]: a MuJoCo simulation (the ``sim`` extra);
- [`network`][dualarm_qp.plants.network]: a robot driver across the network
  ([`dualarm_qp.transport.protocol`][dualarm_qp.transport.protocol]), and
  [`drivers`][dualarm_qp.plants.drivers] the drivers that serve it;
- [`state_check`][dualarm_qp.plants.state_check]: the plausibility layer for measured states.
"""
