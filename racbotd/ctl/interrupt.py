"""Ctrl-C and SIGTERM during racbotctl's long commands (``set-velocity --for``, ``watch``).

A signal does not kill the process there: it ends the wait, so the command can still send
speed 0 or end its output cleanly, and exit 128 + the signal's number (``watch``: 0).
"""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Awaitable
from typing import TypeVar

__all__ = ["Interrupt", "Interrupted"]

T = TypeVar("T")


class Interrupted(Exception):
    """The operator interrupted a wait (SIGINT or SIGTERM)."""


class Interrupt:
    """SIGINT/SIGTERM during a long command (set-velocity --for, watch) set ``event``
    instead of killing the process, so the command can stop the robot or end cleanly. The
    handler is removed after the first signal: a second Ctrl-C ends the process at once."""

    def __init__(self) -> None:
        self.event = asyncio.Event()
        self.signum: int | None = None
        self._loop = asyncio.get_running_loop()
        self._signals = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self) -> Interrupt:
        for sig in self._signals:
            self._loop.add_signal_handler(sig, self._on_signal, sig)
        return self

    def _on_signal(self, sig: int) -> None:
        self.signum = sig
        self.event.set()
        self._loop.remove_signal_handler(sig)

    def __exit__(self, *_exc: object) -> None:
        for sig in self._signals:
            self._loop.remove_signal_handler(sig)

    @property
    def status(self) -> int:
        """The shell's exit status for the signal received (130 for Ctrl-C)."""
        return 128 + (self.signum or signal.SIGINT)

    async def unless(self, awaitable: Awaitable[T]) -> T:
        """The result of ``awaitable``, or Interrupted if a signal comes first (the
        awaitable is then cancelled: the control client's reads are cancel-safe)."""
        task = asyncio.ensure_future(awaitable)
        waiter = asyncio.ensure_future(self.event.wait())
        try:
            await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        if task.cancelled():
            raise Interrupted
        return task.result()
