"""Device adapters for the input stream (:mod:`dualarm_qp.teleop.messages`), each its own
process sending through :class:`~dualarm_qp.teleop.input_client.InputClient`:

- :mod:`.spacemouse`: a 3Dconnexion SpaceMouse over HID (the ``spacemouse`` extra, hidapi);
- :mod:`.keyboard`: the terminal's keyboard.

``dualarm-qp device spacemouse`` / ``dualarm-qp device keyboard`` run them (or
``python -m dualarm_qp.teleop.devices.spacemouse``); ``docs/devices.md`` describes both.
"""
