"""The server side of a stream link: the Hello exchange of a listener and connection tracking.

Shared by the brain library (:class:`racbotd.brain.Brain`) and the simulator's fake services
(vision, truth feed, which import it through ``sim._link``); it lives here because racbotd
must not import ``sim``. :func:`accept_hello` runs a server's Hello exchange (PROTOCOL.md §6,
authenticated by the :class:`protocol.Session` when it has a key, §9) and says what happened;
:func:`server_handshake` is its short form (True: the link is up). :class:`StreamServer` is
``asyncio.start_server`` that tracks its handlers so ``stop()`` ends them all.

Two ways to say Hello (PROTOCOL.md §6): a server with an id of its own (a vision service)
sends its Hello at once; a server that serves several robots on one port (a brain) waits for
the robot's Hello, which the robot sends at once, and echoes its ``robot_id``
(``echo_robot_id``). Either way our Hello goes out before our judgement of the peer's, so a
refused peer still reads a Hello it can check (a daemon with the key counts a brain without
it as an authentication failure) and then the ``Error`` that says why.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from protocol import Error, Hello, Message, ProtocolError, Session, error_for
from racbotd.daemon.streams import CLOSE_TIMEOUT_S, StreamMessages, close_writer, peer_name

__all__ = [
    "HELLO_TIMEOUT_S",
    "Handler",
    "Handshake",
    "StreamServer",
    "accept_hello",
    "server_handshake",
]

log = logging.getLogger(__name__)

HELLO_TIMEOUT_S = 5.0
"""How long a server waits for the peer's Hello before refusing the connection."""


@dataclass(frozen=True)
class Handshake:
    """How a server's Hello exchange ended."""

    up: bool
    """The peer's Hello was accepted: the link is up."""
    hello: Hello | None = None
    """The peer's first message when it was a Hello (accepted or not)."""
    refusal: Error | None = None
    """The Error we sent when we refused the peer (None: accepted, or the peer left)."""

    @property
    def reason(self) -> str:
        """Why the link is not up, for logs and events ("" when it is)."""
        if self.up:
            return ""
        if self.refusal is not None:
            return f"{self.refusal.code}: {self.refusal.reason}"
        return "closed by the peer during the handshake"


async def accept_hello(
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    session: Session,
    *,
    timeout_s: float = HELLO_TIMEOUT_S,
    on_error: Callable[[ProtocolError], object] | None = None,
    echo_robot_id: bool = False,
    judge: Callable[[Message], Error | None] | None = None,
) -> Handshake:
    """A server's Hello exchange on one new connection (see the module docstring).

    Without ``echo_robot_id`` our Hello is sent at once; with it, once the peer's first
    frame is in, carrying the ``robot_id`` of the peer's Hello (0 when that frame is not a
    readable Hello: the Error that follows refuses it anyway). ``judge`` decides on the
    peer's first message (default :meth:`protocol.Session.check_hello`; a judge must call
    it for what it accepts, it keys an authenticated session). ``on_error`` sees a bad first
    frame (e.g. to count authentication failures). A refusal's ``Error`` is sent and flushed
    within a bounded wait; the caller then closes the connection.
    """
    if not echo_robot_id:
        writer.write(session.frame(session.hello()))
    message: Message | None = None
    failure: ProtocolError | None = None
    timed_out = False
    try:
        async with asyncio.timeout(timeout_s):
            message = await messages.next()
    except TimeoutError:
        timed_out = True
    except ProtocolError as exc:
        failure = exc
        if on_error is not None:
            on_error(exc)
    if message is None and failure is None and not timed_out:
        return Handshake(False)  # the peer left without a word: nothing to answer
    hello = message if isinstance(message, Hello) else None
    if echo_robot_id:  # ours first (seqs grow in sending order), then the judgement
        if hello is not None:
            session.robot_id = hello.robot_id
        writer.write(session.frame(session.hello()))
    error: Error | None
    if failure is not None:
        error = error_for(session, failure)
    elif message is None:
        error = session.error("hello_expected", f"no Hello within {timeout_s:g} s")
    else:
        error = (judge or session.check_hello)(message)
    if error is None:
        return Handshake(True, hello)
    log.info("refusing %s: %s: %s", peer_name(writer), error.code, error.reason)
    writer.write(session.frame(error))
    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await writer.drain()
    except (TimeoutError, OSError):
        pass
    return Handshake(False, hello, error)


async def server_handshake(
    messages: StreamMessages,
    writer: asyncio.StreamWriter,
    session: Session,
    timeout_s: float = HELLO_TIMEOUT_S,
    on_error: Callable[[ProtocolError], object] | None = None,
) -> bool:
    """Send our Hello, then judge the peer's first message; True when the link is up.

    The short form of :func:`accept_hello` for a server with an id of its own. Frames go
    through ``session.frame`` (tagged when the session has a key, PROTOCOL.md §9; the
    refusal untagged); ``messages`` should read through the same session.
    """
    outcome = await accept_hello(messages, writer, session, timeout_s=timeout_s, on_error=on_error)
    return outcome.up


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
