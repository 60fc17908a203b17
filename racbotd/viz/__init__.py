"""The visualizer (the paper's Fig. 6 tool): live from telemetry, or a recording as PNG.

Modules, matplotlib-free ones first (importing them, or this package, never loads it):

- :mod:`racbotd.viz.cli`: ``racbotctl viz`` (live window, ``--png`` snapshot, recording);
- :mod:`racbotd.viz.series`: :class:`~racbotd.viz.series.RunSeries`, the plain arrays the
  overview figure draws, from a flight recording or a scenario's named series;
- :mod:`racbotd.viz.history`: the live view's bounded trails of the Telemetry stream;
- :mod:`racbotd.viz.feed`: Telemetry from the control socket (a coroutine for snapshots, a
  background thread with its own asyncio loop for the window);
- :mod:`racbotd.viz.field`, :mod:`racbotd.viz.figures`, :mod:`racbotd.viz.live`,
  :mod:`racbotd.viz.team`: drawing (the field and robot glyphs, the overview figure, the
  live view of one robot, the team view of several).
"""
