"""The wire every networked part shares: framing, HMAC tokens and the receive budget.

Both the robot-side protocol ([`dualarm_qp.plants.network`][dualarm_qp.plants.network], its drivers)
and the operator input stream ([`dualarm_qp.teleop.input_server`][dualarm_qp.teleop.input_server])
speak ZeroMQ frames signed by [`protocol`][dualarm_qp.transport.protocol] and received under
[`budget`][dualarm_qp.transport.budget]; it sits below both, so neither imports the other.
"""
