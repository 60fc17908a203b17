"""Choosing the event loop: uvloop where it imports, the stock asyncio loop otherwise.

uvloop cuts the daemon's per-message overhead; it is a dependency on every platform it
supports. Where it cannot be imported (an unsupported platform, a broken wheel) the daemon
still runs, on the standard loop, and says so once.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

log = logging.getLogger(__name__)


def loop_factory() -> tuple[Callable[[], asyncio.AbstractEventLoop], str]:
    """Return (factory of new event loops, its name); warns once if uvloop is missing.

    Use with ``asyncio.Runner(loop_factory=...)`` (Python >= 3.11).
    """
    try:
        import uvloop
    except ImportError as exc:
        log.warning("uvloop unavailable (%s); using the standard asyncio event loop", exc)
        return asyncio.new_event_loop, "asyncio"
    return uvloop.new_event_loop, "uvloop"
