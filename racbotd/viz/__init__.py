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

from __future__ import annotations

import importlib.util

__all__ = ["INSTALL_HINT", "matplotlib_missing"]

INSTALL_HINT = (
    "install racbotd[viz] (pip install 'racbotd[viz]'; from a checkout: pip install '.[viz]')"
)
"""What to do when matplotlib is absent: it is the ``viz`` extra, not on the robot by default."""


def matplotlib_missing() -> str | None:
    """None when matplotlib can be imported, else one line saying to install racbotd[viz].

    Looks the package up without importing it (racbotctl's start-up stays matplotlib-free).
    """
    try:
        found = importlib.util.find_spec("matplotlib") is not None
    except (ImportError, ValueError):  # a broken or stand-in entry in sys.modules
        found = False
    if found:
        return None
    return f"matplotlib is not installed (the visualiser needs it); {INSTALL_HINT}"
