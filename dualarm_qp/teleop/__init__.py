"""Teleoperation: operator devices drive the controller's targets in a real-time loop.

- [`options`][dualarm_qp.teleop.options]: the teleop controller (its tasks and the options an
  operator changes while it runs), one definition for the viewer, ``dualarm-qp teleop`` and
  replay;
- the input stream, in three modules: [`messages`][dualarm_qp.teleop.messages] (the wire format of
  an input message), [`input_server`][dualarm_qp.teleop.input_server] (the server that receives and
  checks them) and [`arbiter`][dualarm_qp.teleop.arbiter] (who moves what: clutch, deadman, hold on
  lost input, the goals);
- [`input_client`][dualarm_qp.teleop.input_client] and [`devices`][dualarm_qp.teleop.devices]: the
  sending side, and the device adapters built on it;
- [`loop`][dualarm_qp.teleop.loop]: the loop (inputs -> goals -> tick -> plant).
"""
