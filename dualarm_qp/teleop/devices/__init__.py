"""Device adapters for the input stream
([`dualarm_qp.teleop.messages`][dualarm_qp.teleop.messages]), each its own process sending through
[`InputClient`][dualarm_qp.teleop.input_client.InputClient]:

- [`spacemouse`][dualarm_qp.teleop.devices.spacemouse]: a 3Dconnexion SpaceMouse over HID (the
  ``spacemouse`` extra, hidapi);
- [`keyboard`][dualarm_qp.teleop.devices.keyboard]: the terminal's keyboard.

``dualarm-qp device spacemouse`` / ``dualarm-qp device keyboard`` run them (or
``python -m dualarm_qp.teleop.devices.spacemouse``); ``docs/devices.md`` describes both.
"""
