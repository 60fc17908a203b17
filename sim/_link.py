"""Pieces shared by the fake services' links: handshake, seq, bounded queues, stream reading.

Sans-IO first: :class:`Session` (Hello exchange and the per-connection seq counter) and
:class:`SubscriptionTable` (UDP vision subscribers with expiry) take time as an argument and
touch no socket, so their rules are tested exactly. The asyncio helpers below them are thin:
:class:`StreamMessages` turns a ``StreamReader`` into messages through the protocol's
``FrameDecoder``; :func:`server_handshake` runs the Hello exchange of a server side.

Transports: asyncio *streams* for TCP. Each connection gets a reader and a writer task; the
writer's ``drain()`` is the back-pressure that lets a slow peer stall only its own task, and
the bounded :class:`LatestQueue` in front of it decides what to drop (the oldest frame, so the
peer always gets the newest). Rates here are tens to hundreds of small frames per second, far
from where a hand-written ``asyncio.Protocol`` would pay off. UDP uses a
``DatagramProtocol`` (asyncio has no datagram streams).

Service error codes (PROTOCOL.md §7 lets a peer define its own beside the stable ones):
``hello_expected`` (the first message was not a ``Hello``, or none came in time) and
``unexpected_role`` (a ``Hello`` whose ``role`` this link does not take). A wrong version is
the stable ``unsupported_version``. All three end the connection.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import logging
import socket
from collections.abc import Awaitable, Callable, Coroutine, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import protocol
from protocol import CodecLimits, Error, FrameDecoder, Hello, Message, ProtocolError

__all__ = [
    "HELLO_TIMEOUT_S",
    "LatestQueue",
    "Session",
    "StreamMessages",
    "StreamServer",
    "SubscriptionTable",
    "close_writer",
    "drain_input",
    "error_for",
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
MAX_SEQ = 2**32 - 1
MAX_REASON_CHARS = 1024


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


# --- sans-IO: handshake and sequence numbers --------------------------------------------------


class Session:
    """One connection's Hello exchange and outgoing seq counter (PROTOCOL.md §5, §6).

    ``hello()`` builds this side's Hello (send it first, without waiting); ``check_hello``
    judges the peer's first message and returns None when the link is up, else the ``Error``
    to send before closing. ``next_seq()`` numbers every message this side sends: from 0, +1
    each, wrapping after 2^32 - 1.
    """

    def __init__(
        self,
        role: protocol.Role,
        robot_id: int,
        accept_roles: Iterable[str],
        accept_robot_id: int | None = None,
    ) -> None:
        self.role: protocol.Role = role
        self.robot_id = robot_id
        self.accept_roles = frozenset(accept_roles)
        self.accept_robot_id = accept_robot_id
        self.peer: Hello | None = None
        self._seq = 0

    @property
    def up(self) -> bool:
        """True once the peer's Hello was accepted."""
        return self.peer is not None

    def next_seq(self) -> int:
        """The seq of the next message this side sends."""
        seq = self._seq
        self._seq = 0 if seq == MAX_SEQ else seq + 1
        return seq

    def hello(self) -> Hello:
        """This side's Hello, numbered."""
        return Hello(
            seq=self.next_seq(),
            version=protocol.PROTOCOL_VERSION,
            role=self.role,
            robot_id=self.robot_id,
        )

    def error(self, code: str, reason: str, in_reply_to: int | None = None) -> Error:
        """A numbered Error message (reason cut to the protocol's bound)."""
        return Error(
            seq=self.next_seq(),
            in_reply_to=in_reply_to,
            code=code,
            reason=reason[:MAX_REASON_CHARS],
        )

    def check_hello(self, message: Message) -> Error | None:
        """Judge the peer's first message: None (link up) or the Error to send, then close."""
        if not isinstance(message, Hello):
            return self.error(
                "hello_expected",
                f"first message must be a Hello, got {message.type}",
                in_reply_to=message.seq,
            )
        if message.role not in self.accept_roles:
            expected = ", ".join(sorted(self.accept_roles))
            return self.error(
                "unexpected_role",
                f"role {message.role!r} is not accepted on this link (expected {expected})",
                in_reply_to=message.seq,
            )
        if self.accept_robot_id is not None and message.robot_id != self.accept_robot_id:
            return self.error(
                "out_of_range",
                f"robot_id {message.robot_id} does not match {self.accept_robot_id}",
                in_reply_to=message.seq,
            )
        self.peer = message
        return None


def error_for(session: Session, exc: ProtocolError) -> Error:
    """The Error answering a decoding failure (stable code, in_reply_to when seq was read)."""
    return session.error(exc.code, str(exc), in_reply_to=exc.seq)


# --- sans-IO: UDP subscriptions ---------------------------------------------------------------

Address = Hashable


@dataclass
class _Subscriber:
    last_hello_s: float
    seq: int = 0


class SubscriptionTable:
    """UDP vision subscribers (PROTOCOL.md §6): an address is subscribed by its Hello datagrams.

    A subscriber is forgotten once ``timeout_s`` (3 s by the spec) have passed since its last
    Hello, i.e. at ``now - last_hello >= timeout_s``. At most ``max_subscribers`` at once:
    a Hello from a new address while the table is full is refused (the caller drops it and
    counts), so a flood of spoofed source ports cannot grow the table. Each subscriber has its
    own seq counter (the seq of a datagram "connection").
    """

    def __init__(self, timeout_s: float = 3.0, max_subscribers: int = 16) -> None:
        if timeout_s <= 0.0 or max_subscribers < 1:
            raise ValueError("timeout_s must be > 0 and max_subscribers >= 1")
        self.timeout_s = timeout_s
        self.max_subscribers = max_subscribers
        self._subscribers: dict[Address, _Subscriber] = {}

    def __len__(self) -> int:
        return len(self._subscribers)

    def __contains__(self, address: Address) -> bool:
        return address in self._subscribers

    def hello(self, address: Address, now_s: float) -> str:
        """Record a Hello from ``address``: ``"new"``, ``"renewed"`` or ``"refused"`` (full)."""
        self.expire(now_s)
        subscriber = self._subscribers.get(address)
        if subscriber is not None:
            subscriber.last_hello_s = now_s
            return "renewed"
        if len(self._subscribers) >= self.max_subscribers:
            return "refused"
        self._subscribers[address] = _Subscriber(now_s)
        return "new"

    def expire(self, now_s: float) -> list[Address]:
        """Forget the subscribers silent for ``timeout_s``; returns their addresses."""
        gone = [
            address
            for address, subscriber in self._subscribers.items()
            if now_s - subscriber.last_hello_s >= self.timeout_s
        ]
        for address in gone:
            del self._subscribers[address]
        return gone

    def active(self) -> list[Address]:
        """Current subscribers (call :meth:`expire` first to apply the timeout)."""
        return list(self._subscribers)

    def next_seq(self, address: Address) -> int:
        """The seq of the next datagram to ``address`` (which must be subscribed)."""
        subscriber = self._subscribers[address]
        seq = subscriber.seq
        subscriber.seq = 0 if seq == MAX_SEQ else seq + 1
        return seq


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
