"""Pieces shared by the fake services' links: the server side of the handshake and serving.

The generic asyncio helpers (:class:`StreamMessages`, :class:`LatestQueue`,
:func:`close_writer`, :func:`first_completed`, :func:`peer_name`)
live in :mod:`racbotd.daemon.streams`, shared with the daemon's outgoing links, and are
re-exported here so the services' imports stay short. This module adds the server-side
pieces: :func:`server_handshake` runs the Hello exchange of a server, :class:`StreamServer`
tracks its connections, :func:`drain_input` reads what a subscriber sends after its Hello.
UDP uses a ``DatagramProtocol`` (asyncio has no datagram streams).

The sans-IO session rules (Hello exchange, seq counters, UDP subscriptions, session error
codes) live in ``protocol`` (``protocol._session``), shared with the daemon.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Awaitable, Callable

import protocol
from protocol import Error, ProtocolError, Session, error_for
from racbotd.daemon.streams import (
    CLOSE_TIMEOUT_S,
    LatestQueue,
    StreamMessages,
    close_writer,
    first_completed,
    peer_name,
)
from racbotd.daemon.streams import (
    READ_CHUNK_BYTES as READ_CHUNK_BYTES,  # re-exported for old importers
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
    "server_handshake",
]

log = logging.getLogger(__name__)

HELLO_TIMEOUT_S = 5.0
"""How long a server waits for the peer's Hello before refusing the connection."""


async def server_handshake(
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    session: Session,
    timeout_s: float = HELLO_TIMEOUT_S,
    on_error: Callable[[ProtocolError], object] | None = None,
) -> bool:
    """Send our Hello, then judge the peer's first message; True when the link is up.

    On a refusal the ``Error`` (stable code) is sent and flushed (bounded wait); the caller
    then closes the connection. ``on_error`` sees a bad first frame (e.g. to count
    authentication failures). Frames go through ``session.frame`` (tagged when the session
    has a key, PROTOCOL.md §9; the refusal untagged); ``messages`` should read through the
    same session.
    """
    writer.write(session.frame(session.hello()))
    error: Error | None
    try:
        async with asyncio.timeout(timeout_s):
            message = await messages.next()
    except TimeoutError:
        error = session.error("hello_expected", f"no Hello within {timeout_s:g} s")
    except ProtocolError as exc:
        if on_error is not None:
            on_error(exc)
        error = error_for(session, exc)
    else:
        if message is None:
            return False
        error = session.check_hello(message)
    if error is None:
        return True
    log.info("refusing %s: %s: %s", peer_name(writer), error.code, error.reason)
    writer.write(session.frame(error))
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.drain()
    except (TimeoutError, OSError):
        pass
    return False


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
        self.host = host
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
