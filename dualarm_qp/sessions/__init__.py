"""Sessions: what a teleop run records, and what is made from a recording.

- :mod:`~dualarm_qp.sessions.recording`: the session recorder and reader (chunked, checksummed);
- :mod:`~dualarm_qp.sessions.replay`: re-run a session through the controller that drove it;
- :mod:`~dualarm_qp.sessions.export`: a session as a scenario file or an MCAP file.
"""
