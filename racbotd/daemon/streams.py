"""Generic asyncio helpers for the daemon's links (and the fake services, which import them).

:class:`StreamMessages` turns a ``StreamReader`` into messages through the protocol's sans-IO
``FrameDecoder``; :class:`LatestQueue` is the bounded drop-oldest queue in front of a
connection's writer task; :func:`close_writer` closes a stream within a bounded time;
:func:`first_completed` runs a connection's reader and writer until one ends;

Transports: asyncio *streams* for TCP. Each connection gets a reader and a writer task; the
writer's ``drain()`` is the back-pressure that lets a slow peer stall only its own task, and
the bounded :class:`LatestQueue` in front of it decides what to drop (the oldest frame, so the
peer always gets the newest). Rates here are tens to hundreds of small frames per second, far
from where a hand-written ``asyncio.Protocol`` would pay off.
"""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import protocol
from protocol import CodecLimits, FrameDecoder, Message

__all__ = [
    "CLOSE_TIMEOUT_S",
    "READ_CHUNK_BYTES",
    "YIELD_AFTER_S",
    "FrameTimeout",
    "LatestQueue",
    "StreamMessages",
    "close_writer",
    "first_completed",
    "peer_name",
]

READ_CHUNK_BYTES = 64 * 1024
"""One transport read; the decoder holds at most one partial frame plus one read."""
CLOSE_TIMEOUT_S = 1.0
"""Bound on waiting for a closing socket (a peer that never reads must not hang shutdown)."""
YIELD_AFTER_S = 0.0002
"""StreamMessages yields to the event loop once it has decoded buffered frames this long
without a suspension [s]: a flooding peer delays the 1 ms control tick by about this plus
one frame's decode (at most ~1 ms: a 64 KiB frame of invalid waypoints), not by a whole
64 KiB read of small frames (thousands of them, tens of milliseconds)."""


# --- bounded queue where the newest item wins -------------------------------------------------

T = TypeVar("T")


@dataclass
class LatestQueue(Generic[T]):
    """A bounded FIFO for one consumer task; when full, ``put`` drops the *oldest* item.

    Used in front of a connection's writer: a slow peer gets the newest frames, the producer
    never waits, memory stays at ``maxlen`` items. ``dropped`` counts what was lost.
    """

    maxlen: int = 8
    dropped: int = 0
    _items: collections.deque[T] = field(init=False)
    _ready: asyncio.Event = field(init=False, default_factory=asyncio.Event)

    def __post_init__(self) -> None:
        if self.maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self._items = collections.deque(maxlen=self.maxlen)

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: T) -> None:
        """Append ``item`` (never blocks); drops and counts the oldest one when full."""
        if len(self._items) == self.maxlen:
            self.dropped += 1
        self._items.append(item)
        self._ready.set()

    async def get(self) -> T:
        """Wait for and remove the oldest item."""
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    def take_all(self) -> list[T]:
        """Remove and return every queued item, oldest first (a writer sends them at once)."""
        items = list(self._items)
        self._items.clear()
        return items


# --- asyncio helpers --------------------------------------------------------------------------


class FrameTimeout(protocol.TruncatedFrame):
    """A frame begun was not complete within ``frame_timeout_s`` (wire code: the stream
    stopped inside a frame, ``truncated_frame``; fatal)."""


class StreamMessages:
    """Messages out of a ``StreamReader``, through the protocol's sans-IO ``FrameDecoder``.

    ``await next()`` returns the next message, None at a clean end of stream, or raises the
    ``ProtocolError`` of one bad frame (non-fatal: call again; fatal: close the stream).
    With a ``session``, each payload goes through :meth:`protocol.Session.read`, which
    verifies it on an authenticated connection (PROTOCOL.md §9).

    ``frame_timeout_s``: a frame whose first byte has arrived must be complete that long
    after, else ``next()`` raises a fatal ``TruncatedFrame`` (a slow-loris peer that stops
    inside a frame, or trickles it, holds the connection no longer). None: no limit. Silence
    *between* frames is never timed out (an idle brain or racbotctl is normal). Fairness:
    buffered frames decode without waiting for I/O, so after :data:`YIELD_AFTER_S` without
    a suspension ``next()`` yields to the event loop once.
    """

    def __init__(
        self,
        reader: asyncio.StreamReader,
        limits: CodecLimits | None = None,
        session: protocol.Session | None = None,
        frame_timeout_s: float | None = None,
    ) -> None:
        if frame_timeout_s is not None and not frame_timeout_s > 0.0:
            raise ValueError(f"frame_timeout_s must be > 0 or None, got {frame_timeout_s}")
        self._reader = reader
        self._limits = limits or protocol.DEFAULT_LIMITS
        self._decoder = FrameDecoder(self._limits)
        self._session = session
        self._ended = False
        self._frame_timeout_s = frame_timeout_s
        self._frame_started_s: float | None = None  # when the partial frame's first byte came
        self._busy_since_s = time.monotonic()  # last suspension (fairness, see the docstring)

    def _next_message(self) -> Message | None:
        if self._session is None:
            return self._decoder.next_message()
        payload = self._decoder.next_payload()
        return None if payload is None else self._session.read(payload, self._limits)

    async def next(self) -> Message | None:
        """The next message, None at end of stream; raises ProtocolError for a bad frame."""
        if time.monotonic() - self._busy_since_s >= YIELD_AFTER_S:
            await asyncio.sleep(0)  # buffered frames wait; the control tick may not
            self._busy_since_s = time.monotonic()
        while True:
            if self._ended:
                return None
            try:
                message = self._next_message()
            except protocol.ProtocolError:
                self._frame_started_s = None  # that frame was consumed: a new deadline
                raise
            if message is not None:
                self._frame_started_s = None
                return message
            data = await self._read()
            self._busy_since_s = time.monotonic()
            if not data:
                self._ended = True
                self._decoder.end_of_stream()  # raises TruncatedFrame inside a frame
                return None
            self._decoder.feed(data)

    async def _read(self) -> bytes:
        """One transport read; inside a frame, bounded by what is left of its deadline."""
        timeout_s = self._frame_timeout_s
        pending = self._decoder.buffered_bytes
        if timeout_s is None or not pending:
            self._frame_started_s = None
            return await self._reader.read(READ_CHUNK_BYTES)
        now = time.monotonic()
        if self._frame_started_s is None:
            self._frame_started_s = now
        try:
            async with asyncio.timeout(max(self._frame_started_s + timeout_s - now, 0.0)):
                return await self._reader.read(READ_CHUNK_BYTES)
        except TimeoutError:
            self._ended = True
            raise FrameTimeout(
                f"{pending} bytes of a frame, then nothing for {timeout_s:g} s (frame timeout)"
            ) from None


async def close_writer(writer: asyncio.StreamWriter) -> None:
    """Close a stream, waiting a bounded time (a peer that never reads cannot hang us)."""
    writer.close()
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.wait_closed()
    except (TimeoutError, OSError):
        writer.transport.abort()


def peer_name(writer: asyncio.StreamWriter) -> str:
    """``host:port`` of a stream's peer, for logs."""
    peer = writer.get_extra_info("peername")
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)


async def first_completed(*coroutines: Coroutine[Any, Any, None]) -> None:
    """Run the coroutines (a connection's reader and writer) until one ends; cancel the rest.

    Re-raises the first exception of a finished one, except connection errors (a peer that
    goes away is the normal end of a connection).
    """
    tasks = [asyncio.ensure_future(coroutine) for coroutine in coroutines]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    for task in done:
        exc = task.exception()
        if exc is not None and not isinstance(exc, OSError):
            raise exc
