"""The wire every networked part shares: framing, HMAC tokens and the receive budget.

Both the robot-side protocol (:mod:`dualarm_qp.plants.network`, its drivers) and the operator
input stream (:mod:`dualarm_qp.teleop.input_server`) speak ZeroMQ frames signed by
:mod:`~dualarm_qp.transport.protocol` and received under :mod:`~dualarm_qp.transport.budget`;
it sits below both, so neither imports the other.
"""
