"""The daemon's outgoing links to the brain and the vision service, with reconnection.

racbotd connects *out* to both peers (PROTOCOL.md §1). One :class:`ClientLink` per peer runs
forever: connect, Hello exchange (§6), read messages, and on any failure back off
(:class:`Backoff`) and try again, so either side may restart at any time.

- **TCP** (brain, vision): connect and the Hello exchange are :func:`racbotd.connection.connect`
  running a :class:`protocol.Connection`: our Hello at once, the peer's first message,
  within ``hello_timeout_s``, judged by the session (§6). Each message is then
  handed to ``on_message`` *synchronously in the reader task* (a Halt is acted on with no
  queue hop). A bad frame is answered with an ``Error``; a fatal one (broken framing) also
  ends the connection. Outgoing messages go through a bounded drop-oldest queue drained by a
  writer task (``drain()`` back-pressure; a peer that stops reading costs at most the queue).
  A peer that refuses *our* Hello sends its own Hello first, then an ``Error`` answering our
  Hello's seq and closes: the link was up for a moment, the refusal is logged and counted,
  and the back-off keeps growing (it resets only after ``Backoff.reset_after_s`` of being up).
- **UDP** (vision only, §6): a connected datagram socket; a Hello datagram every
  :data:`UDP_HELLO_PERIOD_S` subscribes us, whatever the state. ``up`` once a valid datagram
  from the service arrives (a Hello of role ``vision`` or any other valid message); back to
  ``connecting`` after :data:`UDP_SILENCE_S` of silence (the service forgets a silent
  subscriber after that long, so the link is useless by then). Bad datagrams are counted
  and dropped, never answered (§7); ICMP errors (``error_received``: port unreachable while
  the service is down) are counted and the Hellos simply go on. A multicast group
  (``udp://GROUP:PORT``, §6.4): one socket joined to the group for the frames, one of our
  own for the Hellos and their answers; teammates' Hellos looped back by the group are
  ignored. With ``datagram_decoder`` (SSL-Vision) no Hello is sent at all.

Authentication (PROTOCOL.md §9): with ``auth_key`` every TCP frame both ways carries an
HMAC-SHA256 tag; the session (:class:`protocol.Session`) tags and verifies, and any failure
(a peer without the key, a wrong key, a bad tag, a replayed seq) is counted in
``auth_failures`` and ends the connection; the back-off then retries as for any failure.
On UDP our Hellos carry a nonce, the service's answer bound to it keys its stream, and each
frame must verify under the stream key and pass the replay window
(:class:`protocol._stream_auth.StreamSubscriber`); a failing datagram is dropped and counted.
Datagrams before the stream is keyed (a multicast group's frames) and a repeated answer to a
Hello sent twice are dropped and counted apart: they are no sign of an attack.

States (``LinkState``): ``down`` (not running, or waiting out a back-off), ``connecting``
(TCP connect in progress; UDP: sending Hellos, nothing heard), ``handshake`` (TCP connected,
waiting for the peer's Hello), ``up``. Every change goes through ``on_state``; every event
is one log line on the logger ``racbotd.links``.

Addresses are :class:`protocol.LinkUrl` (``tcp://HOST:PORT``, ``udp://HOST:PORT``; HOST an IP
literal or a name, resolved again at every attempt so a changed address is picked up).
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from protocol import (
    DEFAULT_LIMITS,
    TAG_BYTES,
    UDP_SUBSCRIPTION_TIMEOUT_S,
    AuthError,
    AuthFailed,
    BadFrame,
    Closed,
    CodecLimits,
    Connection,
    Error,
    FrameTooLarge,
    Hello,
    LinkState,
    LinkUrl,
    Message,
    MessageReceived,
    PeerRefused,
    ProtocolError,
    Session,
    WeRefused,
    decode_payload,
    encode_frame,
    encode_payload,
    parse_link_url,
)
from protocol._codec import datagram_payload, frame_of
from protocol._stream_auth import StreamSubscriber
from racbotd.connection import Opened, connect, drain_bounded, read_events
from racbotd.daemon.netopts import join_multicast_group, multicast_sender, tune_tcp_socket
from racbotd.daemon.streams import (
    FrameTimeout,
    LatestQueue,
    StreamMessages,
    close_writer,
    first_completed,
)

__all__ = [
    "CONNECT_TIMEOUT_S",
    "UDP_HELLO_PERIOD_S",
    "UDP_SILENCE_S",
    "Backoff",
    "ClientLink",
    "LinkStats",
    "LinkUrl",
    "parse_link_url",
]

log = logging.getLogger("racbotd.links")

CONNECT_TIMEOUT_S = 3.0
"""Default bound on one TCP connect, name resolution included (``links.connect_timeout_s``)."""
UDP_HELLO_PERIOD_S = 1.0
"""Renewal period of the UDP vision subscription (PROTOCOL.md §6)."""
UDP_SILENCE_S = UDP_SUBSCRIPTION_TIMEOUT_S
"""Silence after which a UDP link is no longer up: the service has forgotten us by then."""

# --- back-off (sans-IO) -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Backoff:
    """Exponential back-off with proportional jitter between reconnection attempts.

    Envelope: ``min(max_s, initial_s * factor**attempt)``. Delay: uniform in
    ``((1 - jitter) * envelope, envelope]``. ``jitter`` is the randomised fraction:
    1.0 is AWS's "full jitter", 0.5 "equal jitter"; the default 0.2 keeps each retry near its
    envelope (a restarted peer is retried promptly, never hammered at ~0 s) while robots that
    lost the same peer spread out. The delay never exceeds the envelope, so ``max_s`` is a
    hard cap. ``attempt`` counts failures since the link was last up for at least
    ``reset_after_s`` (a peer that accepts then drops or refuses us at once keeps growing the
    delay instead of being retried every ``initial_s``).
    """

    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0
    jitter: float = 0.2
    reset_after_s: float = 1.0

    def __post_init__(self) -> None:
        values = (self.initial_s, self.max_s, self.factor, self.jitter, self.reset_after_s)
        if not all(math.isfinite(value) for value in values):
            raise ValueError(f"back-off parameters must be finite, got {self}")
        if not 0.0 < self.initial_s <= self.max_s:
            raise ValueError(
                f"need 0 < initial_s <= max_s, got initial_s={self.initial_s} max_s={self.max_s}"
            )
        if self.factor < 1.0:
            raise ValueError(f"factor must be >= 1, got {self.factor}")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError(f"jitter is a fraction in [0, 1], got {self.jitter}")
        if self.reset_after_s < 0.0:
            raise ValueError(f"reset_after_s must be >= 0, got {self.reset_after_s}")

    def envelope_s(self, attempt: int) -> float:
        """The largest delay of ``attempt`` (0 = first retry): non-decreasing, capped at max_s."""
        if attempt < 0:
            raise ValueError(f"attempt must be >= 0, got {attempt}")
        if self.factor > 1.0:
            # factor**attempt would overflow for large attempts: past this many, it is capped.
            capped_from = math.log(self.max_s / self.initial_s) / math.log(self.factor)
            if attempt >= capped_from:
                return self.max_s
        return min(self.max_s, self.initial_s * self.factor**attempt)

    def delay_s(self, attempt: int, rng: random.Random) -> float:
        """The delay before retry number ``attempt``: in ((1 - jitter) envelope, envelope]."""
        return self.envelope_s(attempt) * (1.0 - self.jitter * rng.random())


# --- the link ---------------------------------------------------------------------------------


@dataclass
class LinkStats:
    """Counters of one link, over its whole life (every connection)."""

    attempts: int = 0
    """Connection attempts (TCP connects tried; UDP sockets opened)."""
    connects: int = 0
    """Transport connections established (TCP connected; UDP socket open)."""
    ups: int = 0
    """Times the link came up."""
    disconnects: int = 0
    """Times the link left ``up``."""
    handshake_failures: int = 0
    """Hello exchanges that failed: no Hello in time, refused by us, or refused by the peer."""
    frames_in: int = 0
    """Valid frames received (Hellos included)."""
    frames_out: int = 0
    """Frames handed to the transport (Hellos and Error replies included)."""
    decode_errors: int = 0
    """Bad frames or datagrams received."""
    frames_too_large: int = 0
    """Of those, frames (or datagrams) whose length prefix exceeded the frame size limit."""
    frame_timeouts: int = 0
    """Of those, frames left incomplete for ``frame_timeout_s`` (slow-loris; TCP)."""
    auth_failures: int = 0
    """Frames (Hellos included) that failed authentication: no key, bad tag, replayed seq."""
    frames_before_keyed: int = 0
    """UDP datagrams that came before the vision's answer keyed its stream (a multicast
    group's frames from the moment we join): dropped unverified, not failures."""
    repeated_answers: int = 0
    """UDP answers to a Hello of ours already answered (sent twice, answered twice): dropped."""
    dropped_out: int = 0
    """Outgoing frames dropped because the send queue was full (the oldest Telemetry first,
    an answer only when nothing else is queued; see ``queue_frame``)."""
    dropped_not_up: int = 0
    """Messages given to ``send`` while the link was not up."""
    transport_errors: int = 0
    """Errors reported by the UDP socket (ICMP port unreachable while the service is down)."""
    last_message_s: float | None = None
    """``clock()`` when the last valid frame arrived."""
    last_error: str = ""
    """Why the link last went down or failed (empty: never)."""

    def counters(self) -> dict[str, int]:
        """The integer counters, e.g. for ``Status.counters``."""
        return {key: value for key, value in asdict(self).items() if type(value) is int}

    def bad_frame(self, exc: ProtocolError) -> None:
        """Count one bad frame or datagram (and whether it was too large or timed out)."""
        self.decode_errors += 1
        if isinstance(exc, FrameTooLarge):
            self.frames_too_large += 1
        elif isinstance(exc, FrameTimeout):
            self.frame_timeouts += 1

    def log_bad_frame(self) -> bool:
        """Whether to log the bad frame just counted: the first 10, then every 1000th (a
        flooding peer must not flood the journal; every one is counted)."""
        return self.decode_errors <= 10 or self.decode_errors % 1000 == 0


class ClientLink:
    """One outgoing link (brain or vision) that reconnects forever; see the module docstring.

    Args:
        name: for logs and ``on_state`` (``"brain"``, ``"vision"``).
        url: where to connect; ``udp`` only for ``accept_role="vision"``.
        robot_id: our Hello's ``robot_id``.
        accept_role: the role the peer's Hello must carry.
        on_message: called synchronously with (message, ``clock()`` at receipt) for every
            message after the peer's Hello, peer ``Error`` messages included.
        on_state: called with (name, new state) on every state change.
        limits: codec bounds for decoding and encoding.
        hello_timeout_s: how long to wait for the peer's Hello (TCP; PROTOCOL.md §6: 5 s).
        backoff: delays between attempts.
        send_queue_frames: bound of the TCP send queue (drop-oldest).
        clock: monotonic seconds, for receipt stamps and the UDP timers.
        rng: for the back-off jitter (seed it for reproducible tests).
        auth_key: pre-shared key: authenticate every frame (PROTOCOL.md §9): both
            directions on TCP, the service's stream on UDP.
        frame_timeout_s: a frame begun must be complete this long after, else the
            connection is closed (``links.frame_timeout_s``; None: no limit).
        connect_timeout_s: bound on one TCP connect, name resolution included.
        peer_timeout_s: TCP: a peer that stops acknowledging (gone off the network) is
            noticed within about this long, by keepalive probes and ``TCP_USER_TIMEOUT``
            (None: the kernel's defaults, many minutes).
        multicast_interface: UDP to a group: the interface (name or IPv4 address) to join
            it on; empty: the one the routing table picks.
        datagram_decoder: UDP only: datagrams of a foreign format (SSL-Vision) turned into
            messages (None: nothing to act on; raises ProtocolError); no Hellos are sent.
    """

    def __init__(
        self,
        name: str,
        url: LinkUrl,
        *,
        robot_id: int,
        accept_role: str,
        on_message: Callable[[Message, float], None],
        on_state: Callable[[str, LinkState], None] | None = None,
        limits: CodecLimits = DEFAULT_LIMITS,
        hello_timeout_s: float = 5.0,
        backoff: Backoff = Backoff(),  # frozen: a shared default is safe
        send_queue_frames: int = 64,
        clock: Callable[[], float] = time.monotonic,
        rng: random.Random | None = None,
        auth_key: bytes | None = None,
        frame_timeout_s: float | None = None,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
        peer_timeout_s: float | None = None,
        multicast_interface: str = "",
        datagram_decoder: Callable[[bytes], Message | None] | None = None,
    ) -> None:
        if accept_role not in ("brain", "vision"):
            raise ValueError(f"accept_role must be 'brain' or 'vision', got {accept_role!r}")
        if url.scheme == "udp" and accept_role != "vision":
            raise ValueError(f"{name}: only the vision link may use udp, got {url}")
        if datagram_decoder is not None and (url.scheme != "udp" or auth_key is not None):
            raise ValueError(f"{name}: a foreign datagram format needs udp without a key")
        if url.is_multicast and accept_role != "vision":
            raise ValueError(f"{name}: only the vision link may join a multicast group")
        if not connect_timeout_s > 0.0:
            raise ValueError(f"connect_timeout_s must be > 0, got {connect_timeout_s}")
        if peer_timeout_s is not None and not peer_timeout_s >= 1.0:
            raise ValueError(f"peer_timeout_s must be >= 1 s, got {peer_timeout_s}")
        if not 0 <= robot_id <= 255:
            raise ValueError(f"robot_id must be in 0 .. 255, got {robot_id}")
        if not hello_timeout_s > 0.0:
            raise ValueError(f"hello_timeout_s must be > 0, got {hello_timeout_s}")
        if send_queue_frames < 1:
            raise ValueError(f"send_queue_frames must be >= 1, got {send_queue_frames}")
        self.name = name
        self.url = url
        self.robot_id = robot_id
        self.accept_role = accept_role
        self.limits = limits
        self.hello_timeout_s = hello_timeout_s
        self.backoff = backoff
        self.send_queue_frames = send_queue_frames
        self.auth_key = auth_key
        self.frame_timeout_s = frame_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.peer_timeout_s = peer_timeout_s
        self.multicast_interface = multicast_interface
        self._datagram_decoder = datagram_decoder
        self.state: LinkState = "down"
        self.stats = LinkStats()
        self._on_message = on_message
        self._on_state = on_state
        self._clock = clock
        self._rng = rng if rng is not None else random.Random()
        self._running = False
        self._session: Session | None = None  # set while up (TCP) / while the socket is open (UDP)
        self._queue: LatestQueue[bytes] | None = None  # TCP, while up
        self._udp: _UdpTransports | None = None  # UDP, while the sockets are open
        self._stream: StreamSubscriber | None = None  # authenticated UDP, while open
        self._udp_last_s = 0.0
        self._udp_up_since_s: float | None = None
        self._udp_error_logged = False

    @property
    def up(self) -> bool:
        """True while the link is up."""
        return self.state == "up"

    @property
    def peer(self) -> Hello | None:
        """The peer's accepted Hello on the current connection (None when none)."""
        return self._session.peer if self._session is not None else None

    # --- sending ------------------------------------------------------------------------------

    def send(self, message: Message) -> bool:
        """Number ``message`` with this connection's next seq, encode it and enqueue it.

        Returns False (the message is dropped and counted in ``dropped_not_up``) when the link
        is not up. When the send queue is full a frame is dropped (counted in ``dropped_out``;
        that leaves a gap in the seqs the peer sees): the oldest Telemetry, and an answer
        (Ack, Error, Status) only when the queue holds nothing but answers
        (:meth:`queue_frame`, PROTOCOL.md §5). The caller's ``seq`` is replaced (seqs belong
        to the connection, PROTOCOL.md §5). Raises FrameTooLarge for a message larger than
        ``limits`` allow (a bug of the caller).
        """
        session = self._session
        if self.state != "up" or session is None:
            self.stats.dropped_not_up += 1
            return False
        if self._udp is not None and self._stream is not None:  # only the service signs
            self.stats.dropped_not_up += 1
            return False
        frame = session.frame(message.model_copy(update={"seq": session.next_seq()}), self.limits)
        if self._udp is not None:
            self._udp.send(frame)
            self.stats.frames_out += 1
            return True
        if self._queue is None:  # pragma: no cover  (up implies one of the two)
            self.stats.dropped_not_up += 1
            return False
        self._enqueue(self._queue, frame, report=message.type == "Telemetry")
        return True

    def _enqueue(self, queue: LatestQueue[bytes], frame: bytes, *, report: bool = False) -> None:
        """Queue one frame (``report``: a Telemetry); a drop is counted and logged (the
        first, then every 1000th)."""
        if self.queue_frame(queue, frame, report=report):
            return
        self.stats.dropped_out += 1
        if self.stats.dropped_out == 1 or self.stats.dropped_out % 1000 == 0:
            log.warning(
                "%s: send queue full (%d frames): dropped the oldest Telemetry, or the "
                "oldest answer if none is queued (%d so far)",
                self.name,
                queue.maxlen,
                self.stats.dropped_out,
            )

    class _ReportFrame(bytes):
        """A queued frame that only reports (Telemetry): the first to go from a full queue."""

        __slots__ = ()

    @staticmethod
    def queue_frame(queue: LatestQueue[bytes], frame: bytes, *, report: bool) -> bool:
        """Put ``frame`` in a connection's send queue without blocking; False if a frame
        had to be dropped (the queue is full: the peer reads too slowly).

        A full queue drops its oldest report (``report``: a Telemetry, which the next one
        supersedes); only when it holds nothing but answers (Ack, Error, Status: each the one
        answer to a request, PROTOCOL.md §5) does a new answer push out the oldest answer,
        and a new report is dropped itself. The order of what stays is kept (the peer sees
        seq gaps, never a reordering); memory stays at ``queue.maxlen`` frames, and the
        O(maxlen) rebuild happens only when the queue is full.
        """
        if report:
            frame = ClientLink._ReportFrame(frame)
        if len(queue) < queue.maxlen:
            queue.put(frame)
            return True
        items = queue.take_all()
        oldest_report = next(
            (i for i, item in enumerate(items) if isinstance(item, ClientLink._ReportFrame)),
            None,
        )
        if oldest_report is not None:
            del items[oldest_report]
            items.append(frame)
        elif not report:
            del items[0]
            items.append(frame)
        for item in items:  # a report arriving at a queue full of answers is what goes
            queue.put(item)
        return False

    # --- the loop -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, exchange Hellos, serve, and reconnect with back-off; ends only when cancelled.

        On cancellation the socket is closed (a TCP peer sees end of stream) and the state
        becomes ``down``.
        """
        if self._running:
            raise RuntimeError(f"link {self.name} is already running")
        self._running = True
        attempt = 0
        try:
            while True:
                try:
                    if self.url.scheme == "tcp":
                        up_for_s = await self._tcp_connection()
                    else:
                        up_for_s = await self._udp_socket()
                except Exception as exc:  # a bug, not the peer: log it, keep the link alive
                    log.exception("%s: link failed unexpectedly", self.name)
                    self._went_down(f"internal error: {exc!r}", was_up=self.state == "up")
                    up_for_s = None
                if up_for_s is not None and up_for_s >= self.backoff.reset_after_s:
                    attempt = 0
                delay_s = self.backoff.delay_s(attempt, self._rng)
                attempt += 1
                log.info("%s: retry in %.2f s (attempt %d)", self.name, delay_s, attempt)
                await asyncio.sleep(delay_s)
        finally:
            self._running = False
            self._session = None
            self._queue = None
            self._udp = None
            self._set_state("down")

    def _set_state(self, state: LinkState) -> None:
        if state == self.state:
            return
        self.state = state
        if self._on_state is not None:
            try:
                self._on_state(self.name, state)
            except Exception:
                log.exception("%s: on_state callback failed", self.name)

    def _went_down(self, reason: str, *, was_up: bool) -> None:
        """Record and log why the link (or an attempt) ended; state -> down."""
        self.stats.last_error = reason
        if was_up:
            self.stats.disconnects += 1
            log.warning("%s: down: %s", self.name, reason)
        else:
            log.info("%s: down: %s", self.name, reason)
        self._session = None
        self._queue = None
        self._set_state("down")

    def _deliver(self, message: Message, now_s: float) -> None:
        self.stats.frames_in += 1
        self.stats.last_message_s = now_s
        try:
            self._on_message(message, now_s)
        except Exception:
            log.exception(
                "%s: on_message failed for %s seq=%d", self.name, message.type, message.seq
            )

    # --- TCP ----------------------------------------------------------------------------------

    async def _tcp_connection(self) -> float | None:
        """One TCP connection from connect to close; returns how long it was up (None: never)."""
        self.stats.attempts += 1
        self._set_state("connecting")
        log.info("%s: connecting to %s", self.name, self.url)
        session = Session(
            "robot", self.robot_id, accept_roles={self.accept_role}, key=self.auth_key
        )
        conn = Connection(session, limits=self.limits)
        try:
            opened = await connect(
                (self.url.host, self.url.port),
                conn,
                connect_timeout_s=self.connect_timeout_s,
                hello_timeout_s=self.hello_timeout_s,
                frame_timeout_s=self.frame_timeout_s,
                on_connected=self._tcp_connected,
            )
        except OSError as exc:  # refused, unreachable, unknown name, or TimeoutError
            self._went_down(f"connect failed: {_describe(exc)}", was_up=False)
            return None
        try:
            reason, up_since_s = await self._tcp_session(conn, opened)
            up_for_s = None if up_since_s is None else self._clock() - up_since_s
            self._went_down(reason, was_up=up_since_s is not None)
            return up_for_s
        finally:
            self._session = None
            self._queue = None
            await close_writer(opened.writer)

    def _tcp_connected(self, writer: asyncio.StreamWriter) -> None:
        """Connected, before the Hello exchange: counted, socket options set."""
        self.stats.connects += 1
        tune_tcp_socket(writer.get_extra_info("socket"), self.peer_timeout_s)
        self._set_state("handshake")

    async def _tcp_session(self, conn: Connection, opened: Opened) -> tuple[str, float | None]:
        """After the Hello exchange: serving; returns (why it ended, when it came up or None)."""
        handshake = opened.handshake
        self.stats.frames_out += handshake.frames_sent
        if not handshake.up:
            self.stats.handshake_failures += 1
            failure = handshake.failure
            if failure is not None and failure.cause is not None:
                self.stats.bad_frame(failure.cause)
                if isinstance(failure, WeRefused):
                    self._count_auth_failure(failure.cause)
            if isinstance(failure, PeerRefused) and not failure.untagged:
                self._deliver(failure.error, self._clock())  # its refusal, never answered
            closed = handshake.closed
            return closed.reason if closed is not None else "not up", None
        peer = conn.peer
        assert peer is not None
        self.stats.frames_in += 1
        self.stats.last_message_s = self._clock()
        queue: LatestQueue[bytes] = LatestQueue(self.send_queue_frames)
        self._session = conn.session
        self._queue = queue
        up_since_s = self._clock()
        self.stats.ups += 1
        self._set_state("up")
        log.info("%s: up (%s, peer %s robot %d)", self.name, self.url, peer.role, peer.robot_id)
        reason = await self._serve(conn, opened.messages, opened.writer, queue)
        return reason, up_since_s

    async def _serve(
        self,
        conn: Connection,
        messages: StreamMessages,
        writer: asyncio.StreamWriter,
        queue: LatestQueue[bytes],
    ) -> str:
        """Run the reader and the writer until one ends; returns why."""
        outcome = ["closed"]

        async def read() -> None:
            while True:
                for event in await read_events(conn, messages):
                    if isinstance(event, MessageReceived):
                        self._received(event.message)
                    elif isinstance(event, BadFrame):
                        await self._answer_bad_frame(event, conn, writer, queue)
                    elif isinstance(event, PeerRefused):
                        # The peer judged our Hello after sending its own and refused it
                        # (untagged on an authenticated link, PROTOCOL.md §9): it closes.
                        self.stats.handshake_failures += 1
                        if event.cause is not None:
                            self.stats.bad_frame(event.cause)
                        else:
                            self._received(event.error)
                    elif isinstance(event, Closed):
                        outcome[0] = event.reason
                        return

        async def write() -> None:
            try:
                while True:
                    frame = await queue.get()
                    writer.write(frame)
                    self.stats.frames_out += 1
                    await writer.drain()
            except OSError as exc:
                outcome[0] = f"connection lost while sending: {_describe(exc)}"

        await first_completed(read(), write())
        return outcome[0]

    def _received(self, message: Message) -> None:
        """A message from the peer, to ``on_message`` (an Error logged first)."""
        if isinstance(message, Error):
            log.warning(
                "%s: error from the peer (in_reply_to=%s): %s: %s",
                self.name,
                message.in_reply_to,
                message.code,
                message.reason,
            )
        self._deliver(message, self._clock())

    async def _answer_bad_frame(
        self,
        event: BadFrame,
        conn: Connection,
        writer: asyncio.StreamWriter,
        queue: LatestQueue[bytes],
    ) -> None:
        """Count and log a bad frame, send the Error the connection answers it with (last,
        at once, for a fatal one; else queued)."""
        exc = event.exc
        self.stats.bad_frame(exc)
        self._count_auth_failure(exc)
        if self.stats.log_bad_frame():
            log.warning(
                "%s: bad frame from the peer (%d so far): %s: %s",
                self.name,
                self.stats.decode_errors,
                exc.code,
                exc,
            )
        answer = conn.data_to_send()
        if not exc.fatal:
            self._enqueue(queue, answer)
            return
        try:  # the last frame: sent at once, a bounded wait for it to leave
            writer.write(answer)
            self.stats.frames_out += 1
        except OSError:
            return
        await drain_bounded(writer)

    def _count_auth_failure(self, exc: ProtocolError) -> None:
        if isinstance(exc, AuthError):
            self.stats.auth_failures += 1
            log.warning("%s: authentication failed: %s", self.name, exc)

    # --- UDP ----------------------------------------------------------------------------------

    async def _udp_socket(self) -> float | None:
        """One UDP socket's life (normally until cancelled); returns how long it was last up."""
        self.stats.attempts += 1
        self._set_state("connecting")
        log.info("%s: subscribing to %s", self.name, self.url)
        loop = asyncio.get_running_loop()
        datagrams = _Datagrams(self, loop.create_future())
        try:
            transports = await _open_udp(loop, datagrams, self.url, self.multicast_interface)
        except OSError as exc:
            self._went_down(f"udp socket failed: {_describe(exc)}", was_up=False)
            return None
        self.stats.connects += 1
        self._session = Session("robot", self.robot_id, accept_roles={"vision"})
        self._udp = transports
        self._stream = StreamSubscriber(self.auth_key) if self.auth_key is not None else None
        self._udp_up_since_s = None
        self._udp_error_logged = False
        try:
            next_hello_s = self._clock()
            while True:
                now_s = self._clock()
                if now_s >= next_hello_s and self._datagram_decoder is None:
                    self._send_udp_hello(transports)
                    next_hello_s += UDP_HELLO_PERIOD_S
                    if next_hello_s <= now_s:  # late by a whole period: no burst to catch up
                        next_hello_s = now_s + UDP_HELLO_PERIOD_S
                elif self._datagram_decoder is not None:  # a foreign publisher: only listen
                    next_hello_s = now_s + UDP_SILENCE_S
                silent_s = now_s - self._udp_last_s
                if self.state == "up" and silent_s >= UDP_SILENCE_S:
                    self.stats.disconnects += 1
                    self.stats.last_error = f"nothing received for {silent_s:.1f} s"
                    self._udp_up_since_s = None
                    log.warning("%s: down: %s", self.name, self.stats.last_error)
                    self._set_state("connecting")
                wake_s = next_hello_s
                if self.state == "up":
                    wake_s = min(wake_s, self._udp_last_s + UDP_SILENCE_S)
                done, _ = await asyncio.wait(
                    {datagrams.lost}, timeout=max(0.0, wake_s - self._clock())
                )
                if done:
                    exc = datagrams.lost.result()
                    was_up = self.state == "up"
                    up_for_s = self._up_for_s()
                    self._went_down(
                        f"udp socket closed: {exc or 'by the transport'}", was_up=was_up
                    )
                    return up_for_s
        finally:
            self._udp = None
            self._session = None
            self._stream = None
            transports.close()

    def _send_udp_hello(self, transports: _UdpTransports) -> None:
        """Our Hello datagram (tagged, with our current nonce, when authenticated)."""
        session = self._session
        assert session is not None
        stream = self._stream
        hello = session.hello()
        if stream is None:
            frame = encode_frame(hello, self.limits)
        else:
            hello = hello.model_copy(update={"auth": stream.nonce})
            frame = frame_of(stream.seal_hello(encode_payload(hello, self.limits)), self.limits)
        try:
            transports.send(frame)
        except OSError as exc:  # no route yet (interface down): the next period tries again
            self._on_udp_error(exc)
            return
        self.stats.frames_out += 1

    def _up_for_s(self) -> float | None:
        since = self._udp_up_since_s
        return None if since is None else self._clock() - since

    def _on_datagram(self, data: bytes) -> None:
        session = self._session
        if session is None or self._udp is None:
            return
        try:
            message = self._read_datagram(data)
        except ProtocolError as exc:  # PROTOCOL.md §7: on UDP nothing is answered
            self.stats.bad_frame(exc)
            if isinstance(exc, AuthError):
                self.stats.auth_failures += 1
                if self.stats.auth_failures <= 10 or self.stats.auth_failures % 1000 == 0:
                    log.warning("%s: datagram failed authentication: %s", self.name, exc)
            else:
                log.debug("%s: bad datagram dropped: %s: %s", self.name, exc.code, exc)
            return
        if message is None:
            return
        now_s = self._clock()
        if isinstance(message, Hello):
            if message.role == "robot" and self.url.is_multicast:
                return  # a teammate's (or our own) subscription, looped back by the group
            refusal = session.check_hello(message)
            if refusal is not None:
                self.stats.handshake_failures += 1
                self.stats.last_error = f"refused the peer: {refusal.code}: {refusal.reason}"
                log.warning("%s: ignoring a datagram: %s", self.name, self.stats.last_error)
                return
            self.stats.frames_in += 1
            self.stats.last_message_s = now_s
            self._heard(now_s)
            return
        self._heard(now_s)
        self._deliver(message, now_s)

    def _read_datagram(self, data: bytes) -> Message | None:
        """One datagram as a message (None: nothing to act on); raises ProtocolError.

        Authenticated (PROTOCOL.md §9, datagrams): a frame of the stream (stream-key tag and
        replay window), or the service's Hello answering ours (it keys the stream).
        """
        if self._datagram_decoder is not None:
            return self._datagram_decoder(data)
        payload = datagram_payload(data, self.limits)
        stream = self._stream
        if stream is None:
            return decode_payload(payload, self.limits)
        try:
            body = stream.open(payload)
        except AuthFailed as not_a_frame:
            return self._read_answer(stream, payload, not_a_frame)
        message = decode_payload(body, self.limits)
        stream.accept_seq(message.seq)
        return message

    def _read_answer(
        self, stream: StreamSubscriber, payload: memoryview, not_a_frame: AuthFailed
    ) -> Message | None:
        """A datagram that is no frame of the stream: the service's answer to our Hello?"""
        try:
            body = stream.open_answer(payload)
        except AuthFailed:
            if self.url.is_multicast and _is_robot_hello(payload, self.limits):
                return None  # a teammate's tagged subscription, looped back by the group
            if not stream.keyed:
                self._count_before_keyed()
                return None
            if self._is_repeated_answer(stream, payload):
                self.stats.repeated_answers += 1
                return None
            raise not_a_frame from None
        answer = decode_payload(body, self.limits)
        if not isinstance(answer, Hello):
            raise AuthFailed(f"the answer is a {answer.type}, not a Hello", seq=answer.seq)
        if stream.adopt(answer.auth):
            log.info("%s: keyed to the vision's stream", self.name)
        return answer

    def _count_before_keyed(self) -> None:
        """A datagram before the vision's answer keyed the stream: dropped unverified.

        A multicast group carries the stream's frames from the moment we join, before our
        first Hello is answered; they are not failures. Should the link never come up, a
        vision with another key is the likely cause (the log says so once).
        """
        self.stats.frames_before_keyed += 1
        if self.stats.frames_before_keyed == 1:
            log.info(
                "%s: frames arrive before the vision answered our Hello; dropped unverified "
                "until it does (if it never does, the vision has another key)",
                self.name,
            )

    def _is_repeated_answer(self, stream: StreamSubscriber, payload: memoryview) -> bool:
        """Whether a datagram is a second answer to the Hello the adopted stream answered
        (a Hello sent twice before its answer arrived), re-stating that same stream."""
        try:
            answer = decode_payload(stream.open_repeated_answer(payload), self.limits)
        except ProtocolError:
            return False
        return isinstance(answer, Hello) and answer.auth == stream.stream_nonce

    def _heard(self, now_s: float) -> None:
        self._udp_last_s = now_s
        self._udp_error_logged = False
        if self.state != "up":
            self._udp_up_since_s = now_s
            self.stats.ups += 1
            self._set_state("up")
            log.info("%s: up (%s, vision answering)", self.name, self.url)

    def _on_udp_error(self, exc: Exception) -> None:
        self.stats.transport_errors += 1
        self.stats.last_error = f"udp: {_describe(exc)}"
        level = logging.DEBUG if self._udp_error_logged else logging.INFO
        self._udp_error_logged = True
        log.log(level, "%s: %s (Hellos go on every %g s)", self.name, exc, UDP_HELLO_PERIOD_S)


class _Datagrams(asyncio.DatagramProtocol):
    """Thin UDP transport glue: datagrams and errors go to the link; ``lost`` when closed."""

    def __init__(self, link: ClientLink, lost: asyncio.Future[Exception | None]) -> None:
        self._link = link
        self.lost = lost

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._link._on_datagram(data)

    def error_received(self, exc: Exception) -> None:
        self._link._on_udp_error(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


@dataclass
class _UdpTransports:
    """The vision link's sockets: one connected socket (unicast), or for a multicast group
    a socket bound to the group (frames) and an unbound one (our Hellos and their answers:
    unicast replies must reach this robot, not every socket on the group's port)."""

    receive: asyncio.DatagramTransport
    hello: asyncio.DatagramTransport | None = None
    group: tuple[str, int] | None = None

    def send(self, frame: bytes) -> None:
        if self.hello is None:
            self.receive.sendto(frame)
        else:
            self.hello.sendto(frame, self.group)

    def close(self) -> None:
        self.receive.close()
        if self.hello is not None:
            self.hello.close()


async def _open_udp(
    loop: asyncio.AbstractEventLoop, datagrams: _Datagrams, url: LinkUrl, interface: str
) -> _UdpTransports:
    """Open the vision link's sockets for ``url`` (a name is resolved here, every attempt)."""
    if not url.is_multicast:
        transport, _ = await loop.create_datagram_endpoint(
            lambda: datagrams, remote_addr=(url.host, url.port)
        )
        return _UdpTransports(transport)
    receive_socket = join_multicast_group(url.host, url.port, interface)
    receive, _ = await loop.create_datagram_endpoint(lambda: datagrams, sock=receive_socket)
    try:
        hello_socket = multicast_sender(url.host, interface)
        hello, _ = await loop.create_datagram_endpoint(lambda: datagrams, sock=hello_socket)
    except BaseException:
        receive.close()
        raise
    return _UdpTransports(receive, hello, (url.host, url.port))


def _is_robot_hello(payload: memoryview | bytes, limits: CodecLimits) -> bool:
    """Whether a payload that failed verification is a tagged Hello of role robot."""
    if len(payload) <= TAG_BYTES:
        return False
    try:
        message = decode_payload(payload[:-TAG_BYTES], limits)
    except ProtocolError:
        return False
    return isinstance(message, Hello) and message.role == "robot"


def _describe(exc: BaseException) -> str:
    """A short text for a transport error (``str`` of some is empty)."""
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
