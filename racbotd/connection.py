"""The asyncio shell of the Hello exchange: connect or accept, then run a ``protocol.Connection``.

The rules (who says Hello when, what is refused, what is answered) are the sans-IO
:class:`protocol.Connection`; this module only moves its frames and bounds its waits, so
every stream peer of the project shares one handshake: the daemon's links (TCP) and control
socket (Unix), racbotctl's client, the brain library and the fake services.

- :func:`exchange_hello`: send what the connection says at the start, read the peer's first
  frame within the Hello timeout, feed it, send the answer (a refusal is flushed within a
  bounded wait); returns a :class:`Handshake`, the events and what they mean.
- :func:`read_events`: one read fed to the connection, for the loop once it is up (bad
  frames answered by the machine, the peer's late refusal of our Hello told apart).
- :func:`connect`: a TCP (``(host, port)``) or Unix (path) connection, then
  :func:`exchange_hello`; raises OSError only when the transport cannot be opened.
- :class:`StreamServer`: ``asyncio.start_server`` / ``start_unix_server`` that bounds and
  tracks its handlers, so ``stop()`` ends them all; each handler runs its own exchange.
- :func:`server_handshake`: the short form for a server with an id of its own (True: up).

racbotd must not import ``sim``: the fake services import this, never the reverse.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TypeVar

from protocol import (
    HELLO_TIMEOUT_S,
    Closed,
    Connection,
    Error,
    HandshakeFailed,
    Hello,
    HelloAccepted,
    PeerRefused,
    ProtocolError,
    Session,
    StreamEvent,
    WeRefused,
)
from racbotd.daemon.streams import CLOSE_TIMEOUT_S, StreamMessages, close_writer, peer_name

__all__ = [
    "HELLO_TIMEOUT_S",
    "Handler",
    "Handshake",
    "Opened",
    "StreamServer",
    "connect",
    "drain_bounded",
    "exchange_hello",
    "read_events",
    "server_handshake",
]

log = logging.getLogger(__name__)

E = TypeVar("E", HelloAccepted, WeRefused, PeerRefused, Closed)


@dataclass(frozen=True)
class Handshake:
    """How a Hello exchange ended: its events (see ``protocol.Connection``) and their sense."""

    events: tuple[StreamEvent, ...]
    frames_sent: int = 0
    """Frames the exchange wrote: our Hello, our refusal."""

    def _first(self, kind: type[E]) -> E | None:
        return next((event for event in self.events if isinstance(event, kind)), None)

    @property
    def up(self) -> bool:
        """The peer's Hello was accepted (and no refusal, ours or the peer's, came with it)."""
        return self._first(HelloAccepted) is not None and self.failure is None

    @property
    def hello(self) -> Hello | None:
        """The peer's Hello, accepted or refused (None: its first frame was none)."""
        accepted = self._first(HelloAccepted)
        if accepted is not None:
            return accepted.hello
        refused = self._first(WeRefused)
        return refused.hello if refused is not None else None

    @property
    def failure(self) -> HandshakeFailed | None:
        """Our refusal of the peer, else the peer's refusal of us (None: neither)."""
        return self._first(WeRefused) or self._first(PeerRefused)

    @property
    def refusal(self) -> Error | None:
        """The Error we sent when we refused the peer."""
        we = self._first(WeRefused)
        return we.error if we is not None else None

    @property
    def peer_refusal(self) -> PeerRefused | None:
        """The peer's refusal of our Hello (read during the exchange, or just after ours)."""
        return self._first(PeerRefused)

    @property
    def bad_frame(self) -> ProtocolError | None:
        """The peer's first frame when it could not be read."""
        failure = self.failure
        return failure.cause if failure is not None else None

    @property
    def closed(self) -> Closed | None:
        """Why the connection is over (None: it is up)."""
        return self._first(Closed)

    @property
    def reason(self) -> str:
        """Why the link is not up, for logs and events ("" when it is)."""
        if self.up:
            return ""
        failure = self.failure
        if failure is not None:
            return f"{failure.code}: {failure.reason}"
        closed = self.closed
        return closed.reason if closed is not None else "not up"


async def exchange_hello(
    conn: Connection,
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    *,
    timeout_s: float = HELLO_TIMEOUT_S,
    verdict_timeout_s: float | None = None,
) -> Handshake:
    """Run ``conn``'s Hello exchange on one new stream (see the module docstring).

    ``messages`` must read through ``conn.session``. ``verdict_timeout_s``: when we refused
    a first frame we could not read without breaking the framing (a keyed Hello and no key
    here), wait that long for the peer's own refusal of our Hello, which says why (a client
    telling its user; servers do not wait). The caller closes the stream unless it is up.
    """
    queued = conn.frames_queued
    _write(writer, conn.initiate())
    try:
        async with asyncio.timeout(timeout_s):
            events = await read_events(conn, messages)
    except TimeoutError:
        events = conn.hello_timeout(timeout_s)
    _write(writer, conn.data_to_send())
    sent = conn.frames_queued - queued
    failure = next((e for e in events if isinstance(e, HandshakeFailed)), None)
    if isinstance(failure, WeRefused):
        await drain_bounded(writer)
        cause = failure.cause
        if verdict_timeout_s is not None and cause is not None and not cause.fatal:
            try:
                async with asyncio.timeout(verdict_timeout_s):
                    events += await read_events(conn, messages)
            except TimeoutError:
                pass
    return Handshake(tuple(events), sent)


async def read_events(conn: Connection, messages: StreamMessages) -> list[StreamEvent]:
    """Read once (a message, a bad frame, the end, a lost transport) and feed it to ``conn``;
    its events. The loop of a connection that is up: act on each, send ``data_to_send()``,
    stop at ``Closed``."""
    try:
        message = await messages.next()
    except ProtocolError as exc:
        return conn.receive_error(exc)
    except OSError as exc:
        return conn.connection_lost(exc)
    return conn.receive_end() if message is None else conn.receive(message)


def _write(writer: asyncio.StreamWriter, data: bytes) -> None:
    """Hand ``data`` to the transport (unless it is closing: the peer is gone)."""
    if data and not writer.transport.is_closing():
        writer.write(data)


async def drain_bounded(writer: asyncio.StreamWriter) -> None:
    """Wait a bounded time for what was written to leave (a peer that never reads)."""
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.drain()
    except (TimeoutError, OSError):
        pass


@dataclass
class Opened:
    """A connected stream and its Hello exchange (close ``writer`` unless kept)."""

    messages: StreamMessages
    writer: asyncio.StreamWriter
    handshake: Handshake


async def connect(
    address: tuple[str, int] | str | os.PathLike[str],
    conn: Connection,
    *,
    connect_timeout_s: float,
    hello_timeout_s: float = HELLO_TIMEOUT_S,
    frame_timeout_s: float | None = None,
    verdict_timeout_s: float | None = None,
    on_connected: Callable[[asyncio.StreamWriter], object] | None = None,
) -> Opened:
    """Connect (TCP ``(host, port)``, a name resolved now, or a Unix socket path) within
    ``connect_timeout_s``, then :func:`exchange_hello`.

    Raises OSError (TimeoutError included) when the transport cannot be opened; a failed
    exchange is in the returned :class:`Handshake`. ``on_connected`` sees the stream before
    the exchange (socket options, counters, a state change).
    """
    async with asyncio.timeout(connect_timeout_s):
        if isinstance(address, tuple):
            reader, writer = await asyncio.open_connection(address[0], address[1])
        else:
            reader, writer = await asyncio.open_unix_connection(os.fspath(address))
    try:
        if on_connected is not None:
            on_connected(writer)
        messages = StreamMessages(
            reader, conn.limits, conn.session, frame_timeout_s=frame_timeout_s
        )
        handshake = await exchange_hello(
            conn,
            messages,
            writer,
            timeout_s=hello_timeout_s,
            verdict_timeout_s=verdict_timeout_s,
        )
    except BaseException:
        await close_writer(writer)
        raise
    return Opened(messages, writer, handshake)


async def server_handshake(
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    session: Session,
    timeout_s: float = HELLO_TIMEOUT_S,
    on_error: Callable[[ProtocolError], object] | None = None,
) -> bool:
    """A server with an id of its own: our Hello at once, then the peer's judged; True when
    the link is up. ``on_error`` sees a first frame that could not be read (e.g. to count
    authentication failures); ``messages`` should read through ``session``."""
    handshake = await exchange_hello(Connection(session), messages, writer, timeout_s=timeout_s)
    bad = handshake.bad_frame
    if bad is not None and on_error is not None:
        on_error(bad)
    if not handshake.up and handshake.failure is not None:
        log.info("refusing %s: %s", peer_name(writer), handshake.reason)
    return handshake.up


Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


class StreamServer:
    """``asyncio.start_server`` (or ``start_unix_server`` with ``path``) that tracks its
    connections, so ``stop()`` really closes them.

    (Python 3.11's ``Server.wait_closed`` does not wait for handlers, 3.12's waits for all of
    them: either way a server must end its own connections.) At most ``max_connections``
    handlers run, those still in their handshake included; a connection beyond that is
    closed at once and counted in ``refused`` (logged the first time, then every 1000th).
    ``send_buffer_bytes`` sets SO_SNDBUF and ``write_buffer_bytes`` the transport's high-water
    mark: small values keep a slow peer's backlog (stale frames) small.
    """

    def __init__(
        self,
        name: str,
        handler: Handler,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        path: str | None = None,
        max_connections: int = 16,
        send_buffer_bytes: int | None = None,
        write_buffer_bytes: int | None = None,
    ) -> None:
        self.name = name
        self.host = host
        self.port = port
        self.path = path
        self.max_connections = max_connections
        self.send_buffer_bytes = send_buffer_bytes
        self.write_buffer_bytes = write_buffer_bytes
        self.refused = 0
        self._handler = handler
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    @property
    def connections(self) -> int:
        """Connections being served now (handshakes included)."""
        return len(self._tasks)

    @property
    def tasks(self) -> frozenset[asyncio.Task[None]]:
        """The handlers running now."""
        return frozenset(self._tasks)

    async def start(self) -> tuple[str, int]:
        """Bind and listen; returns the bound (host, port) (port 0 picks a free one; a Unix
        server returns (path, 0))."""
        if self.path is not None:
            self._server = await asyncio.start_unix_server(self._serve, self.path)
            log.info("%s listening on %s", self.name, self.path)
            return self.path, 0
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
            try:
                async with asyncio.timeout(2 * CLOSE_TIMEOUT_S):
                    await self._server.wait_closed()
            except TimeoutError:
                log.warning("%s: a connection outlived the stop", self.name)
            self._server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if len(self._tasks) >= self.max_connections:
            self.refused += 1
            if self.refused == 1 or self.refused % 1000 == 0:
                log.warning(
                    "%s: refusing %s: %d connections already (%d refused)",
                    self.name,
                    peer_name(writer),
                    len(self._tasks),
                    self.refused,
                )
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
        except (asyncio.CancelledError, ConnectionError):
            pass
        except Exception:
            log.exception("%s: connection %s failed", self.name, peer_name(writer))
        finally:
            self._tasks.discard(task)
            await close_writer(writer)
