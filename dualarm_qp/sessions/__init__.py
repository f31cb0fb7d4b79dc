"""Sessions: what a teleop run records, and what is made from a recording.

- [`format`][dualarm_qp.sessions.format]: the session format on disk (msgpack chunks with CRC32
  trailers, the checksummed meta, atomic writes, the bounds of a record);
- [`recorder`][dualarm_qp.sessions.recorder]: the session recorder (a taped controller, a writer
  thread);
- [`reader`][dualarm_qp.sessions.reader]: the session reader
  ([`Session`][dualarm_qp.sessions.reader.Session], every byte checked);
- [`replay`][dualarm_qp.sessions.replay]: re-run a session through the controller that drove it;
- [`export_scenario`][dualarm_qp.sessions.export_scenario] and
  [`export_mcap`][dualarm_qp.sessions.export_mcap]: a session as a scenario file or an MCAP file.

The ``replay`` and ``export`` commands are in [`dualarm_qp.tools`][dualarm_qp.tools].
"""
