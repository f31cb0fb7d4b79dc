"""The controller: each tick's kinematics become task and limit rows of one QP, solved for v.

- :mod:`~dualarm_qp.control.controller`: :class:`~dualarm_qp.control.controller.Controller`,
  the tick (q -> shared kinematics -> rows -> QP -> v), its safe stops and deadline hold;
- :mod:`~dualarm_qp.control.tasks` and :mod:`~dualarm_qp.control.limits`: one small class per
  task (rows ``A v ~= b``) and per limit (a box over v, inequality rows);
- :mod:`~dualarm_qp.control.qp`: the one function that stacks rows into a QP (weighted, or
  eq. 18's hierarchy); :mod:`~dualarm_qp.control.solvers`: DAQP, ProxSuite, OSQP behind one
  interface;
- :mod:`~dualarm_qp.control.trajectory`, :mod:`~dualarm_qp.control.goal_interpolator`,
  :mod:`~dualarm_qp.control.tick_motion`: where the targets come from between ticks;
- :mod:`~dualarm_qp.control.tick_status`: what a status line may claim about a loop.

It reads the model (:mod:`dualarm_qp.system`, :mod:`dualarm_qp.robot`) and nothing above it.
"""
