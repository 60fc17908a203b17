"""The flight recorder: every tick's inputs and outputs in a bounded, rotating msgpack log,
and its offline replay (see :mod:`racbotd.flight.format` for the file format)."""
