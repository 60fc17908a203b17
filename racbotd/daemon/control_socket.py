"""The daemon's control socket: racbotctl's Unix-domain server (PROTOCOL.md §1, §6, §9).

:class:`ControlSocket` binds the socket safely (an old one in use refuses the start; bound
owner-only, then opened up to ``links.control_socket_mode``, the directory checked), serves
at most ``links.max_control_clients`` connections (those still in their Hello exchange
included, so idle handshakes cannot pile up) through a
:class:`racbotd.connection.StreamServer`, and runs each one's Hello exchange and reading as
a :class:`protocol.Connection` (bad frames answered by the connection, its refusals sent
untagged, §9). What a client sends goes to the daemon's ``on_message`` with its
:class:`ControlConnection`; what goes back is queued per connection (a slow reader loses
Telemetry first, then the oldest answers: ``ClientLink.queue_frame``, §5).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import stat
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol import (
    AuthError,
    BadFrame,
    Closed,
    Connection,
    Message,
    MessageReceived,
    PeerRefused,
    ProtocolError,
    Session,
)
from racbotd.config import RacbotdConfig
from racbotd.connection import StreamServer, exchange_hello, read_events
from racbotd.daemon.limits import ConnectionLimits
from racbotd.daemon.links import ClientLink, LinkStats
from racbotd.daemon.security import check_control_directory, check_control_socket
from racbotd.daemon.streams import LatestQueue, StreamMessages

__all__ = ["CONTROL_QUEUE_FRAMES", "ControlConnection", "ControlSocket"]

log = logging.getLogger("racbotd")

CONTROL_QUEUE_FRAMES = 64
"""Frames queued towards one racbotctl client (beyond it Telemetry goes first, then the
oldest answers: ClientLink.queue_frame)."""


@dataclass(eq=False)  # hashed by identity: kept in a set
class ControlConnection:
    """One racbotctl connection: its protocol connection and its bounded outgoing queue."""

    conn: Connection
    writer: asyncio.StreamWriter
    queue: LatestQueue[bytes] = field(default_factory=lambda: LatestQueue(CONTROL_QUEUE_FRAMES))
    limits: ConnectionLimits | None = None
    halt_generation: int = 0
    """The daemon's operator-halt generation this client has seen: when it connected, or
    of the Halt it sent. Only a client that has seen the latest Halt may release it."""

    @property
    def session(self) -> Session:
        """The connection's session (seqs, Errors)."""
        return self.conn.session

    def send(self, message: Message) -> None:
        """Queue an answer (its seq as given): a full queue drops Telemetry first (§5)."""
        ClientLink.queue_frame(self.queue, self.conn.frame(message), report=False)

    def report(self, message: Message) -> None:
        """Queue a Telemetry, numbered here: the first to go from a full queue."""
        ClientLink.queue_frame(self.queue, self.conn.send(message), report=True)


OnMessage = Callable[[Message, ControlConnection], None]


class ControlSocket:
    """The control socket's server, its connections and their counters (module docstring).

    ``on_message`` gets every message of a connection that is up, with the connection (to
    answer through ``send``); ``halt_generation`` gives the daemon's current operator-halt
    generation for each new connection.
    """

    def __init__(
        self,
        config: RacbotdConfig,
        path: str,
        on_message: OnMessage,
        halt_generation: Callable[[], int],
        clock: Callable[[], float],
    ) -> None:
        self.config = config
        self.path = path
        self.clients: set[ControlConnection] = set()
        """Connections past their Hello exchange."""
        self.stats = LinkStats()
        """Counters over all connections (bad frames, connects)."""
        self.auth_failures = 0
        """Connections or frames that failed authentication (PROTOCOL.md §9)."""
        self._on_message = on_message
        self._halt_generation = halt_generation
        self._clock = clock
        self._key: bytes | None = None
        self._server = StreamServer(
            "control socket",
            self._serve,
            path=path,
            max_connections=config.links.max_control_clients,
        )
        self._started = False

    @property
    def refused(self) -> int:
        """Connections refused: links.max_control_clients already connected."""
        return self._server.refused

    @property
    def tasks(self) -> frozenset[asyncio.Task[None]]:
        """Every connection being served, handshakes included."""
        return self._server.tasks

    async def start(self, key: bytes | None) -> None:
        """Check and bind the socket; ``key``: authenticate every connection (§9).

        Raises OSError when another daemon serves the path, InsecureControlSocket when the
        directory or the socket's mode lets others in.
        """
        path = self.path
        self._key = key
        with contextlib.suppress(FileNotFoundError):
            if stat.S_ISSOCK(os.lstat(path).st_mode):
                if _socket_in_use(path):
                    raise OSError(f"control socket {path} is in use: is racbotd already running?")
                os.unlink(path)
        directory = os.path.dirname(path) or "."
        os.makedirs(directory, exist_ok=True)
        for warning in check_control_directory(directory):  # InsecureControlSocket: refused
            log.warning("%s", warning)
        # Bound owner-only, then opened up to the configured mode: no moment when the
        # umask's mode lets others connect.
        umask = os.umask(0o177)
        try:
            await self._server.start()
        finally:
            os.umask(umask)
        self._started = True
        os.chmod(path, self.config.links.control_socket_mode)
        check_control_socket(path, self.config.links.control_socket_mode)

    async def stop(self) -> None:
        """Close every connection and the socket, remove its file."""
        if not self._started:
            return
        self._started = False
        await self._server.stop()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def broadcast(self, telemetry: Message) -> None:
        """One Telemetry to every connected client."""
        for client in self.clients:
            client.report(telemetry)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.connects += 1
        links = self.config.links
        limits = self.config.protocol.codec_limits()
        session = Session("robot", self.config.robot.id, accept_roles=("control",), key=self._key)
        conn = Connection(session)  # frames encoded within the protocol's own bounds
        messages = StreamMessages(reader, limits, session, frame_timeout_s=links.frame_timeout_s)
        client = ControlConnection(
            conn,
            writer,
            limits=ConnectionLimits(links, self._clock()),
            halt_generation=self._halt_generation(),
        )
        handshake = await exchange_hello(conn, messages, writer, timeout_s=links.hello_timeout_s)
        if handshake.bad_frame is not None:
            self._bad_frame(handshake.bad_frame)
        if not handshake.up:
            if handshake.failure is not None:
                log.info("control socket: refusing a client: %s", handshake.reason)
            return
        self.clients.add(client)
        log.info("control client connected (%d)", len(self.clients))
        writer_task = asyncio.create_task(_write_queue(client))
        try:
            await self._read(client, messages)
        finally:
            await _flush_then_cancel(writer_task, client)
            self.clients.discard(client)
            log.info("control client disconnected (%d)", len(self.clients))

    async def _read(self, client: ControlConnection, messages: StreamMessages) -> None:
        """Until the connection ends: messages to the daemon, bad frames answered."""
        conn = client.conn
        while True:
            for event in await read_events(conn, messages):
                if isinstance(event, MessageReceived):
                    self.stats.frames_in += 1
                    self._on_message(event.message, client)
                elif isinstance(event, BadFrame):
                    self._bad_frame(event.exc)
                    ClientLink.queue_frame(client.queue, conn.data_to_send(), report=False)
                elif isinstance(event, PeerRefused):
                    log.info("control socket: a client refused us: %s", event.code)
                elif isinstance(event, Closed):
                    return

    def _bad_frame(self, exc: ProtocolError) -> None:
        if isinstance(exc, AuthError):
            self.auth_failures += 1
            log.warning("control socket: authentication failed: %s", exc)
        self.stats.bad_frame(exc)


async def _write_queue(client: ControlConnection) -> None:
    writer = client.writer
    while True:
        frame = await client.queue.get()
        # Everything queued in one write: a burst of replies (a peer's burst of bad
        # frames, each answered) costs one system call, not one each.
        writer.write(b"".join((frame, *client.queue.take_all())))
        await writer.drain()


async def _flush_then_cancel(task: asyncio.Task[None], client: ControlConnection) -> None:
    """Give the writer a moment to send what is queued (the last Ack), then stop it."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(0.5):
            while len(client.queue) and not task.done():
                await asyncio.sleep(0.005)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


def _socket_in_use(path: str) -> bool:
    """True when something accepts connections on the Unix socket ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except OSError:
        return False
    finally:
        probe.close()
    return True
