"""Teleoperation: operator devices drive the controller's targets in a real-time loop.

- :mod:`~dualarm_qp.teleop.options`: the teleop controller (its tasks and the options an
  operator changes while it runs), one definition for the viewer, ``dualarm-qp teleop`` and
  replay;
- :mod:`~dualarm_qp.teleop.input_stream`: the input messages, the server that receives them
  and the arbiter that turns them into goals (clutch, deadman, hold on lost input);
- :mod:`~dualarm_qp.teleop.input_client` and :mod:`~dualarm_qp.teleop.devices`: the sending
  side, and the device adapters built on it;
- :mod:`~dualarm_qp.teleop.loop`: the loop (inputs -> goals -> tick -> plant).
"""
