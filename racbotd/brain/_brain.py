"""The asyncio shell of the brain library: the server, one handle per robot, one link per
connection. The rules it applies (reply matching, admission, counters) are the sans-IO
:mod:`racbotd.brain._core`; the Hello exchange and the answers to bad frames are a
:class:`protocol.Connection` (echoing the robot's id, admission by :func:`admit`) run by
:mod:`racbotd.connection`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import protocol
from protocol import (
    Ack,
    BadFrame,
    Closed,
    Connection,
    Error,
    Halt,
    Hello,
    Kick,
    Message,
    MessageReceived,
    ProtocolError,
    Session,
    SetPoint,
    SetTrajectory,
    SetVelocity,
    Status,
    StatusRequest,
    Telemetry,
    Waypoint,
)
from racbotd.brain._core import MAX_PENDING, ReplyBook, RobotStats, admit
from racbotd.brain._errors import BrainError, CommandRefused, NotConnected, ReplyTimeout
from racbotd.connection import HELLO_TIMEOUT_S, StreamServer, exchange_hello, read_events
from racbotd.daemon.streams import StreamMessages, peer_name

__all__ = [
    "DEFAULT_BRAIN_PORT",
    "Brain",
    "BrainStats",
    "ConnectionEvent",
    "EventKind",
    "Request",
    "RobotHandle",
]

log = logging.getLogger("racbotd.brain")

DEFAULT_BRAIN_PORT = 7410
"""The brain's port by PROTOCOL.md §1 (vision 7411)."""
MAX_EVENTS = 256
"""Connection events kept in :attr:`Brain.events` (the newest)."""
FRAME_TIMEOUT_S = 5.0
"""A frame begun by a robot must be complete this long after, else the connection ends
(a peer stuck inside a frame holds no place)."""
MAX_UNSENT_BYTES = 1 << 20
"""A robot that leaves this much of what we sent unread is not reading: its connection is
ended (its requests fail with NotConnected) rather than buffering without bound."""
LOGGED_BAD_FRAMES = 10
"""Bad frames logged one by one per robot; after that every thousandth."""

EventKind = Literal["connected", "disconnected", "refused", "replaced"]
REQUEST_TYPES = (SetVelocity, SetTrajectory, SetPoint, Halt, Kick, StatusRequest)
"""What :meth:`RobotHandle.send` sends: the commands and StatusRequest (PROTOCOL.md §4)."""


@dataclass(frozen=True)
class ConnectionEvent:
    """A robot's connection came, went, was refused or was replaced by a newer one.

    ``time_s``: the brain's clock; ``robot_id``: from the robot's Hello (None when it could
    not be read, e.g. a failed authentication); ``peer``: ``host:port``; ``reason``: why it
    was refused or ended.
    """

    time_s: float
    robot_id: int | None
    kind: EventKind
    peer: str
    reason: str = ""


@dataclass
class BrainStats:
    """Connections over the Brain's life (per-robot counts are in :class:`RobotStats`)."""

    connections: int = 0
    """Hello exchanges accepted."""
    refused: int = 0
    """Connections refused at their Hello (robot id, authentication, version, ...)."""
    replaced: int = 0
    """Connections ended by a newer one of the same robot."""
    auth_failures: int = 0
    """Frames (Hellos included) that failed authentication (PROTOCOL.md §9)."""


class Request:
    """A request sent: ``message`` as numbered and stamped, when (``sent_s``, the brain's
    clock), and ``reply``, the future of its answer. Awaiting the Request awaits the reply:
    an Ack or Status, or CommandRefused / ReplyTimeout / NotConnected."""

    def __init__(self, message: Message, sent_s: float, reply: asyncio.Future[Ack | Status]):
        self.message = message
        self.sent_s = sent_s
        self.reply = reply
        self.answered_s: float | None = None
        """When the answer came (the brain's clock); None while none has."""

    def __await__(self) -> Generator[Any, None, Ack | Status]:
        return self.reply.__await__()

    @property
    def reply_ms(self) -> float | None:
        """Round trip [ms] once answered."""
        return None if self.answered_s is None else (self.answered_s - self.sent_s) * 1000.0


def _ack(robot_id: int, reply: Ack | Status) -> Ack:
    if not isinstance(reply, Ack):
        raise BrainError(robot_id, f"a command was answered with {reply.type}, not Ack")
    return reply


class RobotHandle:
    """One robot, as the team program sees it: commands, its newest Telemetry, its counts.

    There is one handle per robot id for the Brain's life (:meth:`Brain.robot`), before the
    robot connects and across its reconnections. A command sent while the robot is not
    connected raises NotConnected at once. Every command method returns the robot's
    ``Ack``, or raises CommandRefused (the robot's ``Error``), ReplyTimeout or NotConnected;
    arguments outside the protocol's ranges raise pydantic's ValidationError (a
    ValueError) before anything is sent.
    """

    def __init__(self, brain: Brain, robot_id: int) -> None:
        self.robot_id = robot_id
        self.stats = RobotStats()
        self.telemetry: Telemetry | None = None
        """The newest Telemetry (None before the first)."""
        self._brain = brain
        self._link: _Link | None = None
        self._telemetry_s: float | None = None
        self._telemetry_waiters: list[asyncio.Future[Telemetry]] = []

    def __repr__(self) -> str:
        state = f"connected from {self.peer}" if self._link is not None else "not connected"
        return f"<RobotHandle {self.robot_id} {state}>"

    @property
    def connected(self) -> bool:
        """The robot is connected now."""
        return self._link is not None

    @property
    def peer(self) -> str | None:
        """``host:port`` of the robot's connection (None when not connected)."""
        return self._link.peer if self._link is not None else None

    @property
    def pending(self) -> int:
        """Requests awaiting their answer on the current connection."""
        return len(self._link.book) if self._link is not None else 0

    # --- commands ---

    def send_nowait(self, message: Message) -> Request:
        """Send a command or StatusRequest now (``seq`` and ``stamp_s`` are filled in, so
        build it with ``seq=0``); returns its :class:`Request` to await (or to drop: then
        retrieve ``reply``'s outcome, asyncio logs an exception nobody retrieved).
        Raises NotConnected when the robot is not connected, TypeError for another
        message, protocol.FrameTooLarge beyond the frame size."""
        return self.send_all_nowait([message])[0]

    def send_all_nowait(self, messages: Sequence[Message]) -> list[Request]:
        """Several requests at once, in one write to the robot (a burst, a stream's batch);
        their Requests in order. Raises as :meth:`send_nowait`, before anything is sent."""
        for message in messages:
            if not isinstance(message, REQUEST_TYPES):
                raise TypeError(f"{message.type} is not a command or StatusRequest")
        link = self._link
        if link is None:
            kinds = ", ".join(dict.fromkeys(m.type for m in messages))
            raise NotConnected(self.robot_id, f"{kinds} not sent: not connected")
        return link.requests(messages)

    async def drain(self) -> None:
        """Wait until what was sent has left for the robot (back-pressure for a program
        that streams commands); NotConnected when the connection is gone."""
        link = self._link
        if link is None:
            raise NotConnected(self.robot_id, "not connected")
        try:
            await link.writer.drain()
        except OSError as exc:
            raise NotConnected(self.robot_id, f"connection lost: {exc}") from None

    async def send(self, message: Message) -> Ack | Status:
        """Send a command (answered by Ack) or StatusRequest (Status) and await the answer."""
        return await self.send_nowait(message)

    async def set_velocity(self, angle_rad: float, speed_mps: float) -> Ack:
        """Drive in direction ``angle_rad`` (world frame) at ``speed_mps`` (clamped by the
        robot to its top speed)."""
        message = SetVelocity(seq=0, stamp_s=0.0, angle_rad=angle_rad, speed_mps=speed_mps)
        return _ack(self.robot_id, await self.send(message))

    async def set_trajectory(
        self, waypoints: Sequence[Waypoint | tuple[float, float, float, float]]
    ) -> Ack:
        """Follow waypoints, each a Waypoint or ``(x_m, y_m, vx_mps, vy_mps)``."""
        points = [
            w if isinstance(w, Waypoint) else Waypoint(x_m=w[0], y_m=w[1], vx_mps=w[2], vy_mps=w[3])
            for w in waypoints
        ]
        message = SetTrajectory(seq=0, stamp_s=0.0, waypoints=points)
        return _ack(self.robot_id, await self.send(message))

    async def set_point(self, x_m: float, y_m: float, heading_rad: float | None = None) -> Ack:
        """Drive to a point and stop there (with a final heading, or any)."""
        message = SetPoint(seq=0, stamp_s=0.0, x_m=x_m, y_m=y_m, heading_rad=heading_rad)
        return _ack(self.robot_id, await self.send(message))

    async def halt(self) -> Ack:
        """Stop now, abort everything queued."""
        return _ack(self.robot_id, await self.send(Halt(seq=0, stamp_s=0.0)))

    async def kick(self, power: float) -> Ack:
        """Kick at ``power`` (0..1) of full strength."""
        return _ack(self.robot_id, await self.send(Kick(seq=0, stamp_s=0.0, power=power)))

    async def status(self) -> Status:
        """The robot's Status (mode, localisation, links, faults, counters)."""
        reply = await self.send(StatusRequest(seq=0))
        if not isinstance(reply, Status):
            raise BrainError(self.robot_id, f"a StatusRequest was answered with {reply.type}")
        return reply

    # --- telemetry ---

    def telemetry_age_s(self) -> float | None:
        """Seconds since the newest Telemetry arrived, by the brain's clock (None: none yet)."""
        if self._telemetry_s is None:
            return None
        return self._brain._clock() - self._telemetry_s

    async def next_telemetry(self, timeout_s: float) -> Telemetry:
        """The next Telemetry to arrive (after this call); TimeoutError after ``timeout_s``.
        Waits across a reconnection."""
        waiter: asyncio.Future[Telemetry] = asyncio.get_running_loop().create_future()
        self._telemetry_waiters.append(waiter)
        try:
            async with asyncio.timeout(timeout_s):
                return await waiter
        except TimeoutError:
            raise TimeoutError(
                f"robot {self.robot_id}: no Telemetry within {timeout_s:g} s"
            ) from None
        finally:
            if waiter in self._telemetry_waiters:
                self._telemetry_waiters.remove(waiter)

    def _on_telemetry(self, telemetry: Telemetry, now_s: float) -> None:
        self.telemetry = telemetry
        self._telemetry_s = now_s
        self.stats.telemetry += 1
        waiters, self._telemetry_waiters = self._telemetry_waiters, []
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(telemetry)


class _Link:
    """One accepted connection of a robot: its connection, writer and requests awaiting
    answers."""

    def __init__(
        self,
        brain: Brain,
        handle: RobotHandle,
        conn: Connection,
        writer: asyncio.StreamWriter,
        peer: str,
    ) -> None:
        self.brain = brain
        self.handle = handle
        self.conn = conn
        self.session: Session = conn.session
        self.writer = writer
        self.peer = peer
        self.book: ReplyBook[Request] = ReplyBook(
            handle.stats, reply_timeout_s=brain.reply_timeout_s, max_pending=brain.max_pending
        )
        self.closed = False
        self._timer: asyncio.TimerHandle | None = None
        self._timer_s: float | None = None

    def write(self, frame: bytes) -> None:
        """Hand a frame to the transport; NotConnected when the link is closed or stuck."""
        transport = self.writer.transport
        if self.closed or transport.is_closing():
            raise NotConnected(self.handle.robot_id, "the connection is closing")
        unsent = transport.get_write_buffer_size()
        if unsent > MAX_UNSENT_BYTES:
            reason = f"the robot is not reading ({unsent} bytes unsent)"
            self.brain._detach(self, "disconnected", reason, abort=True)
            raise NotConnected(self.handle.robot_id, reason)
        self.writer.write(frame)

    def requests(self, messages: Sequence[Message]) -> list[Request]:
        """Number, stamp and send ``messages`` in one write; their Requests, in order."""
        now_s = self.brain._clock()
        numbered = [self._numbered(message, now_s) for message in messages]
        self.write(b"".join(self.conn.frame(m) for m in numbered))  # a lost seq is a gap (§5)
        loop = asyncio.get_running_loop()
        out = []
        for message in numbered:
            request = Request(message, now_s, loop.create_future())
            for old in self.book.sent(message.seq, message.type, now_s, request):
                _fail(
                    old.token,
                    ReplyTimeout(
                        self.handle.robot_id,
                        f"{old.kind} seq {old.seq} given up: more than {self.book.max_pending} "
                        "requests awaiting an answer",
                        old.token.message,
                    ),
                )
            log.debug("robot %d: sent %s seq=%d", self.handle.robot_id, message.type, message.seq)
            out.append(request)
        self._schedule()
        return out

    def _numbered(self, message: Message, now_s: float) -> Message:
        numbered = self.conn.numbered(message)
        if "stamp_s" in type(message).model_fields:
            numbered = numbered.model_copy(update={"stamp_s": now_s})
        return numbered

    def receive(self, message: Message, now_s: float) -> None:
        """Account for one message from the robot."""
        robot_id = self.handle.robot_id
        if isinstance(message, Telemetry):
            self.handle._on_telemetry(message, now_s)
            self.brain._telemetry_arrived(self.handle, message)
            return
        if isinstance(message, Ack | Error | Status):
            answer = self.book.answer(message, now_s)
            self._schedule()
            if answer is None:
                if isinstance(message, Error) and message.in_reply_to is None:
                    log.warning(
                        "robot %d: error from the robot seq=%d: %s: %s",
                        robot_id,
                        message.seq,
                        message.code,
                        message.reason,
                    )
                else:
                    log.info(
                        "robot %d: unmatched %s seq=%d in_reply_to=%s (no request awaiting "
                        "it: late or unknown)",
                        robot_id,
                        message.type,
                        message.seq,
                        message.in_reply_to,
                    )
                return
            request = answer.pending.token
            request.answered_s = now_s
            if request.reply.done():  # its awaiter was cancelled
                return
            if isinstance(message, Error):
                error = CommandRefused(robot_id, message.code, message.reason, request.message)
                request.reply.set_exception(error)
            else:
                request.reply.set_result(message)
            return
        # Hello, a command, StatusRequest or VisionFrame: not taken here (PROTOCOL.md §5).
        self.handle.stats.unexpected += 1
        error = self.session.error(
            "unexpected_message",
            f"{message.type} is not taken on the brain link",
            in_reply_to=message.seq,
        )
        with contextlib.suppress(NotConnected):
            self.write(self.conn.frame(error))

    def close(self, reason: str, *, abort: bool = False) -> None:
        """End the link: every request awaiting an answer fails with NotConnected."""
        if self.closed:
            return
        self.closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        robot_id = self.handle.robot_id
        for pending in self.book.close():
            text = f"{pending.kind} seq {pending.seq}: the connection ended first ({reason})"
            _fail(pending.token, NotConnected(robot_id, text))
        if abort:
            self.writer.transport.abort()

    def _schedule(self) -> None:
        """Arm the timer for the oldest request's deadline (reply timeout)."""
        deadline = self.book.next_deadline_s()
        if deadline == self._timer_s or self.closed:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._timer_s = deadline
        if deadline is not None:
            delay = max(deadline - self.brain._clock(), 0.0)
            self._timer = asyncio.get_running_loop().call_later(delay, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_s = None
        timeout_s = self.book.reply_timeout_s
        for pending in self.book.expire(self.brain._clock()):
            log.info(
                "robot %d: %s seq=%d unanswered within %g s",
                self.handle.robot_id,
                pending.kind,
                pending.seq,
                timeout_s,
            )
            _fail(
                pending.token,
                ReplyTimeout(
                    self.handle.robot_id,
                    f"{pending.kind} seq {pending.seq}: no answer within {timeout_s:g} s",
                    pending.token.message,
                ),
            )
        self._schedule()


def _fail(request: Request, error: BrainError) -> None:
    if not request.reply.done():
        request.reply.set_exception(error)


class Brain:
    """The team's brain: a TCP server the robots' daemons connect to (PROTOCOL.md §1).

    Args:
        host, port: where to listen (port 0: a free one; :meth:`start` returns it, and a
            restart binds the same one).
        auth_key: the team's pre-shared key: every connection authenticated (§9).
        robot_ids: the robots accepted (None: any); another is refused ``out_of_range``.
        reply_timeout_s: a command unanswered this long fails with ReplyTimeout.
        max_robots: robots connected at once; one more is refused ``out_of_range``.
        on_event: called (on the loop) with every :class:`ConnectionEvent`.
        on_telemetry: called (on the loop) with (handle, Telemetry) for every Telemetry.
        clock: the brain's clock [s]: ``stamp_s``, round trips, ages, event times (the
            reply timeout runs on the event loop, so it must advance like time.monotonic).
        max_pending: requests awaiting an answer per robot (the oldest is given up beyond).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_BRAIN_PORT,
        *,
        auth_key: bytes | None = None,
        robot_ids: Iterable[int] | None = None,
        reply_timeout_s: float = 2.0,
        max_robots: int = 16,
        on_event: Callable[[ConnectionEvent], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_telemetry: Callable[[RobotHandle, Telemetry], object] | None = None,
        max_pending: int = MAX_PENDING,
    ) -> None:
        if not reply_timeout_s > 0.0:
            raise ValueError(f"reply_timeout_s must be > 0, got {reply_timeout_s}")
        if max_robots < 1 or max_pending < 1:
            raise ValueError("max_robots and max_pending must be >= 1")
        self.host = host
        self.port = port
        self.auth_key = auth_key
        self.robot_ids = None if robot_ids is None else frozenset(robot_ids)
        for robot_id in self.robot_ids or ():
            _check_robot_id(robot_id)
        self.reply_timeout_s = reply_timeout_s
        self.max_robots = max_robots
        self.max_pending = max_pending
        self.stats = BrainStats()
        self.address: tuple[str, int] | None = None
        """The bound (host, port) while serving."""
        self._on_event = on_event
        self._on_telemetry = on_telemetry
        self._clock = clock
        self._handles: dict[int, RobotHandle] = {}
        self._events: collections.deque[ConnectionEvent] = collections.deque(maxlen=MAX_EVENTS)
        self._server: StreamServer | None = None
        self._stopping = False
        self._changed = asyncio.Event()

    # --- life ---

    async def start(self) -> tuple[str, int]:
        """Listen; returns the bound (host, port)."""
        if self._server is not None:
            raise RuntimeError("the brain is already serving")
        self._stopping = False
        server = StreamServer(
            "brain", self._serve, self.host, self.port, max_connections=2 * self.max_robots
        )  # room for handshakes and a rebooted robot's half-open old connection
        self.address = await server.start()
        self._server = server
        self.port = self.address[1]
        return self.address

    async def stop(self) -> None:
        """Close every connection (requests awaiting an answer fail with NotConnected) and
        the listening socket. Idempotent; :meth:`start` may serve again."""
        server = self._server
        if server is None:
            return
        self._server = None
        self._stopping = True
        for handle in list(self._handles.values()):
            if handle._link is not None:
                self._detach(handle._link, "disconnected", "the brain stopped")
        await server.stop()
        self.address = None

    async def __aenter__(self) -> Brain:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.stop()

    # --- robots ---

    def robot(self, robot_id: int) -> RobotHandle:
        """The handle of robot ``robot_id`` (the same one for the Brain's life)."""
        _check_robot_id(robot_id)
        if self.robot_ids is not None and robot_id not in self.robot_ids:
            raise ValueError(f"robot {robot_id} is not among this brain's robot_ids")
        return self._handle(robot_id)

    @property
    def robots(self) -> dict[int, RobotHandle]:
        """Every handle made so far (connected or not), by robot id."""
        return dict(self._handles)

    @property
    def connected(self) -> dict[int, RobotHandle]:
        """The robots connected now, by id."""
        return {i: h for i, h in self._handles.items() if h._link is not None}

    @property
    def events(self) -> list[ConnectionEvent]:
        """The newest connection events, oldest first (at most MAX_EVENTS)."""
        return list(self._events)

    async def wait_for_robots(
        self, robot_ids: Iterable[int], timeout_s: float
    ) -> dict[int, RobotHandle]:
        """Wait until every robot of ``robot_ids`` is connected; their handles by id.
        TimeoutError naming the missing ones after ``timeout_s``."""
        handles = {i: self.robot(i) for i in robot_ids}
        try:
            async with asyncio.timeout(timeout_s):
                while not all(h.connected for h in handles.values()):
                    self._changed.clear()
                    await self._changed.wait()
        except TimeoutError:
            missing = sorted(i for i, h in handles.items() if not h.connected)
            raise TimeoutError(f"robots {missing} not connected within {timeout_s:g} s") from None
        return handles

    async def halt_all(self) -> dict[int, Ack | BrainError]:
        """A Halt to every connected robot at once (all written before any answer is
        awaited); each robot's Ack or BrainError, by id."""
        out: dict[int, Ack | BrainError] = {}
        requests: dict[int, Request] = {}
        for robot_id, handle in self.connected.items():
            try:
                requests[robot_id] = handle.send_nowait(Halt(seq=0, stamp_s=0.0))
            except BrainError as exc:
                out[robot_id] = exc
        for robot_id, request in requests.items():
            try:
                out[robot_id] = _ack(robot_id, await request)
            except BrainError as exc:
                out[robot_id] = exc
        return out

    # --- connections ---

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = peer_name(writer)
        session = Session("brain", 0, accept_roles={"robot"}, key=self.auth_key)
        conn = Connection(session, echo_robot_id=True, admit=self._admit)
        messages = StreamMessages(reader, session=session, frame_timeout_s=FRAME_TIMEOUT_S)
        handshake = await exchange_hello(conn, messages, writer, timeout_s=HELLO_TIMEOUT_S)
        if handshake.bad_frame is not None:
            self._count_auth_failure(handshake.bad_frame)
        if not handshake.up:
            if handshake.failure is not None:
                self.stats.refused += 1
                hello = handshake.hello
                self._event("refused", hello.robot_id if hello else None, peer, handshake.reason)
            return
        assert session.peer is not None
        link = _Link(self, self._handle(session.peer.robot_id), conn, writer, peer)
        self._attach(link)  # no await since the judgement: admission still holds
        reason = "closed by the robot"
        try:
            reason = await self._read(link, messages)
        except asyncio.CancelledError:
            reason = "the brain stopped" if self._stopping else "cancelled"
            raise
        finally:
            self._detach(link, "disconnected", reason)

    def _admit(self, hello: Hello) -> tuple[str, str] | None:
        """Admission of a robot's Hello (its role accepted): a robot this brain takes, with
        room for it; else ``out_of_range`` (the session's own checks follow)."""
        connected = [i for i, h in self._handles.items() if h._link is not None]
        reason = admit(
            hello.robot_id,
            accepted=self.robot_ids,
            connected=connected,
            max_robots=self.max_robots,
        )
        return None if reason is None else ("out_of_range", reason)

    def _handle(self, robot_id: int) -> RobotHandle:
        handle = self._handles.get(robot_id)
        if handle is None:
            handle = self._handles[robot_id] = RobotHandle(self, robot_id)
        return handle

    def _attach(self, link: _Link) -> None:
        handle = link.handle
        old = handle._link
        handle._link = link
        self.stats.connections += 1
        handle.stats.connections += 1
        if old is not None:
            why = f"replaced by a new connection from {link.peer}"
            self.stats.replaced += 1
            old.close(why, abort=True)
            self._event("replaced", handle.robot_id, old.peer, why)
        self._event("connected", handle.robot_id, link.peer)
        self._changed.set()

    def _detach(self, link: _Link, kind: EventKind, reason: str, *, abort: bool = False) -> None:
        if link.closed:
            return
        link.close(reason, abort=abort)
        if link.handle._link is link:
            link.handle._link = None
        self._event(kind, link.handle.robot_id, link.peer, reason)
        self._changed.set()

    async def _read(self, link: _Link, messages: StreamMessages) -> str:
        """Read the robot's messages until its connection ends; returns why it ended."""
        stats = link.handle.stats
        while True:
            for event in await read_events(link.conn, messages):
                if isinstance(event, MessageReceived):
                    if link.closed:  # replaced or given up meanwhile
                        return "closed"
                    link.receive(event.message, self._clock())
                elif isinstance(event, BadFrame):
                    exc = event.exc
                    stats.bad_frames += 1
                    self._count_auth_failure(exc)
                    if stats.bad_frames <= LOGGED_BAD_FRAMES or stats.bad_frames % 1000 == 0:
                        log.warning(
                            "robot %d: bad frame (%d so far): %s: %s",
                            link.handle.robot_id,
                            stats.bad_frames,
                            exc.code,
                            exc,
                        )
                    try:
                        link.write(link.conn.data_to_send())  # the Error answering it
                    except NotConnected as gone:
                        return str(gone)
                elif isinstance(event, Closed):
                    return event.reason

    def _count_auth_failure(self, exc: ProtocolError) -> None:
        if isinstance(exc, protocol.AuthError):
            self.stats.auth_failures += 1
            log.warning("a robot failed authentication: %s", exc)

    def _event(self, kind: EventKind, robot_id: int | None, peer: str, reason: str = "") -> None:
        event = ConnectionEvent(self._clock(), robot_id, kind, peer, reason)
        self._events.append(event)
        who = f"robot {robot_id}" if robot_id is not None else "a robot"
        level = logging.WARNING if kind == "refused" else logging.INFO
        log.log(level, "%s %s (%s)%s", who, kind, peer, f": {reason}" if reason else "")
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:
                log.exception("on_event failed for %s", event)

    def _telemetry_arrived(self, handle: RobotHandle, telemetry: Telemetry) -> None:
        if self._on_telemetry is not None:
            try:
                self._on_telemetry(handle, telemetry)
            except Exception:
                log.exception("on_telemetry failed for robot %d", handle.robot_id)


def _check_robot_id(robot_id: int) -> None:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) or not 0 <= robot_id <= 255:
        raise ValueError(f"a robot id is an integer 0 .. 255, got {robot_id!r}")
