"""Pieces shared by the fake services' links: handshake, seq, bounded queues, stream reading.

The asyncio helpers here are thin around the protocol's sans-IO session rules:
:class:`StreamMessages` turns a ``StreamReader`` into messages through the protocol's
``FrameDecoder``; :func:`server_handshake` runs the Hello exchange of a server side.

Transports: asyncio *streams* for TCP. Each connection gets a reader and a writer task; the
writer's ``drain()`` is the back-pressure that lets a slow peer stall only its own task, and
the bounded :class:`LatestQueue` in front of it decides what to drop (the oldest frame, so the
peer always gets the newest). Rates here are tens to hundreds of small frames per second, far
from where a hand-written ``asyncio.Protocol`` would pay off. UDP uses a
``DatagramProtocol`` (asyncio has no datagram streams).

The sans-IO session rules (Hello exchange, seq counters, UDP subscriptions, session error
codes) live in ``protocol`` (``protocol._session``), shared with the daemon.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import logging
import socket
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import protocol
from protocol import (
    CodecLimits,
    Error,
    FrameDecoder,
    Message,
    ProtocolError,
    Session,
    error_for,
)

__all__ = [
    "HELLO_TIMEOUT_S",
    "LatestQueue",
    "StreamMessages",
    "StreamServer",
    "close_writer",
    "drain_input",
    "first_completed",
    "peer_name",
    "require_loopback",
    "server_handshake",
]

log = logging.getLogger(__name__)

HELLO_TIMEOUT_S = 5.0
"""How long a server waits for the peer's Hello before refusing the connection."""
READ_CHUNK_BYTES = 64 * 1024
"""One transport read; the decoder holds at most one partial frame plus one read."""
CLOSE_TIMEOUT_S = 1.0
"""Bound on waiting for a closing socket (a peer that never reads must not hang shutdown)."""


def require_loopback(host: str) -> str:
    """Return ``host`` if it is a loopback IP literal (127.0.0.0/8 or ::1), else raise ValueError.

    This project never binds to nor sends to another address: a fake service on a real
    network could drive a real robot. Names (``localhost``) are refused too, since what they
    resolve to is not ours to check.
    """
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(
            f"host {host!r} is not an IP address; use a loopback address such as 127.0.0.1"
        ) from None
    if not address.is_loopback:
        raise ValueError(f"host {host} is not a loopback address (127.0.0.0/8 or ::1)")
    return host


# --- bounded queue where the newest item wins -------------------------------------------------

T = TypeVar("T")


@dataclass
class LatestQueue(Generic[T]):
    """A bounded FIFO for one consumer task; when full, ``put`` drops the *oldest* item.

    Used in front of each subscriber's writer: a slow peer gets the newest frames, the
    producer never waits, memory stays at ``maxlen`` items. ``dropped`` counts what was lost.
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


# --- asyncio helpers --------------------------------------------------------------------------


class StreamMessages:
    """Messages out of a ``StreamReader``, through the protocol's sans-IO ``FrameDecoder``.

    ``await next()`` returns the next message, None at a clean end of stream, or raises the
    ``ProtocolError`` of one bad frame (non-fatal: call again; fatal: close the stream).
    """

    def __init__(self, reader: asyncio.StreamReader, limits: CodecLimits | None = None) -> None:
        self._reader = reader
        self._decoder = FrameDecoder(limits or protocol.DEFAULT_LIMITS)
        self._ended = False

    async def next(self) -> Message | None:
        """The next message, None at end of stream; raises ProtocolError for a bad frame."""
        while True:
            if self._ended:
                return None
            message = self._decoder.next_message()
            if message is not None:
                return message
            data = await self._reader.read(READ_CHUNK_BYTES)
            if not data:
                self._ended = True
                self._decoder.end_of_stream()  # raises TruncatedFrame inside a frame
                return None
            self._decoder.feed(data)


async def close_writer(writer: asyncio.StreamWriter) -> None:
    """Close a stream, waiting a bounded time (a peer that never reads cannot hang us)."""
    writer.close()
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.wait_closed()
    except (TimeoutError, OSError):
        writer.transport.abort()


async def server_handshake(
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    session: Session,
    timeout_s: float = HELLO_TIMEOUT_S,
) -> bool:
    """Send our Hello, then judge the peer's first message; True when the link is up.

    On a refusal the ``Error`` (stable code) is sent and flushed (bounded wait); the caller
    then closes the connection.
    """
    writer.write(protocol.encode_frame(session.hello()))
    error: Error | None
    try:
        async with asyncio.timeout(timeout_s):
            message = await messages.next()
    except TimeoutError:
        error = session.error("hello_expected", f"no Hello within {timeout_s:g} s")
    except ProtocolError as exc:
        error = error_for(session, exc)
    else:
        if message is None:
            return False
        error = session.check_hello(message)
    if error is None:
        return True
    log.info("refusing %s: %s: %s", peer_name(writer), error.code, error.reason)
    writer.write(protocol.encode_frame(error))
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.drain()
    except (TimeoutError, OSError):
        pass
    return False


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


Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


class StreamServer:
    """``asyncio.start_server`` that tracks its connections, so ``stop()`` really closes them.

    (Python 3.11's ``Server.wait_closed`` does not wait for handlers, 3.12's waits for all of
    them: either way a server must end its own connections.) At most ``max_connections``
    handlers run; a connection beyond that is closed at once and counted in ``refused``.
    ``send_buffer_bytes`` sets SO_SNDBUF and ``write_buffer_bytes`` the transport's high-water
    mark: small values keep a slow peer's backlog (stale frames) small.
    """

    def __init__(
        self,
        name: str,
        handler: Handler,
        host: str,
        port: int,
        *,
        max_connections: int = 16,
        send_buffer_bytes: int | None = None,
        write_buffer_bytes: int | None = None,
    ) -> None:
        self.name = name
        self.host = require_loopback(host)
        self.port = port
        self.max_connections = max_connections
        self.send_buffer_bytes = send_buffer_bytes
        self.write_buffer_bytes = write_buffer_bytes
        self.refused = 0
        self._handler = handler
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    @property
    def connections(self) -> int:
        """Connections being served now."""
        return len(self._tasks)

    async def start(self) -> tuple[str, int]:
        """Bind and listen; returns the bound (host, port) (port 0 picks a free one)."""
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        bound = self._server.sockets[0].getsockname()
        self.port = bound[1]
        log.info("%s listening on tcp://%s:%d", self.name, self.host, self.port)
        return self.host, self.port

    async def stop(self) -> None:
        """Stop listening, end every connection, wait for their handlers (bounded)."""
        if self._server is not None:
            self._server.close()
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2 * CLOSE_TIMEOUT_S)
        if self._server is not None:
            async with asyncio.timeout(2 * CLOSE_TIMEOUT_S):
                await self._server.wait_closed()
            self._server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if len(self._tasks) >= self.max_connections:
            self.refused += 1
            log.warning("%s: refusing %s: too many connections", self.name, peer_name(writer))
            writer.transport.abort()
            return
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        sock = writer.get_extra_info("socket")
        if self.send_buffer_bytes is not None and sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
        if self.write_buffer_bytes is not None:
            writer.transport.set_write_buffer_limits(high=self.write_buffer_bytes)
        try:
            await self._handler(reader, writer)
        except asyncio.CancelledError:
            pass
        except Exception:
            log.exception("%s: connection %s failed", self.name, peer_name(writer))
        finally:
            self._tasks.discard(task)
            await close_writer(writer)


async def drain_input(
    messages: StreamMessages, writer: asyncio.StreamWriter, session: Session
) -> None:
    """Read what a subscriber sends after its Hello until it closes: nothing is expected.

    Bad frames are answered with ``Error`` (the stream ends on a fatal one); well-formed
    messages are ignored.
    """
    while True:
        try:
            message = await messages.next()
        except ProtocolError as exc:
            writer.write(protocol.encode_frame(error_for(session, exc)))
            if exc.fatal:
                return
            continue
        if message is None:
            return
        log.debug("ignoring %s from %s", message.type, peer_name(writer))
