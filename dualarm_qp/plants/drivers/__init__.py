"""Robot drivers that speak the network protocol (``docs/network_protocol.md``).

A driver is the process that moves the robot: it binds the state and command sockets, publishes the
robot's state at its own rate, applies the newest valid velocity command and holds the robot still
when commands stop. [`NetworkPlant`][dualarm_qp.plants.network.NetworkPlant] is its client. One
ships: [`dualarm_qp.plants.drivers.fake`][dualarm_qp.plants.drivers.fake], a simulated robot behind
the protocol (``python -m dualarm_qp.plants.drivers.fake``), for tests, benchmarks and trying a
set-up without hardware. A driver for a real robot (or a ROS 2 bridge, sketched in the protocol
document) follows the same schema.
"""
