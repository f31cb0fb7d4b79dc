"""The controller: each tick's kinematics become task and limit rows of one QP, solved for v.

- [`controller`][dualarm_qp.control.controller]:
  [`Controller`][dualarm_qp.control.controller.Controller], the tick (q -> shared kinematics -> rows
  -> QP -> v), its safe stops and deadline hold;
- [`tasks`][dualarm_qp.control.tasks] and [`limits`][dualarm_qp.control.limits]: one small class per
  task (rows ``A v ~= b``) and per limit (a box over v, inequality rows);
- [`qp`][dualarm_qp.control.qp]: the one function that stacks rows into a QP (weighted, or
  eq. 18's hierarchy); [`solvers`][dualarm_qp.control.solvers]: DAQP, ProxSuite, OSQP behind one
  interface;
- [`trajectory`][dualarm_qp.control.trajectory],
  [`goal_interpolator`][dualarm_qp.control.goal_interpolator],
  [`tick_motion`][dualarm_qp.control.tick_motion]: where the targets come from between ticks;
- [`tick_status`][dualarm_qp.control.tick_status]: what a status line may claim about a loop.

It reads the model ([`dualarm_qp.system`][dualarm_qp.system],
[`dualarm_qp.robot`][dualarm_qp.robot]) and nothing above it.
"""
