"""Foxglove and MCAP: flight recordings and live telemetry in the robotics tools.

- :mod:`racbotd.foxglove.schemas`: the protobuf types of racbotd's own channels;
- :mod:`racbotd.foxglove.messages`: the channel table and the pure functions that fill it;
- :mod:`racbotd.foxglove.export`: ``racbotctl export``, a recording into an MCAP file;
- :mod:`racbotd.foxglove.live`: the Foxglove WebSocket server of the daemon's soft side
  (and of the team program);
- ``layout.json`` / ``team-layout.json``: Foxglove layouts for these channels.

Needs the ``foxglove`` extra (``pip install racbotd[foxglove]``: mcap,
mcap-protobuf-support, foxglove-schemas-protobuf, foxglove-sdk); importing this package
itself needs none of them.
"""
