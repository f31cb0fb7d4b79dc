"""The browser teleoperation viewer (``dualarm-qp web``), built on viser.

Two processes:

- the *viewer* process runs viser: the scene, the GUI panel and a ~30 Hz publisher;
- the *control* process (`control_process`) runs the 1 kHz loop (`control_loop`)
  on its own interpreter, so the viewer's GIL never delays a tick.

They share two seqlock-protected blocks of shared memory (`shared_state`): the state the
control process writes every tick, and the commands the viewer writes when the GUI changes.
The library (``dualarm_qp``) never imports this package.
"""
