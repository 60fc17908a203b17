"""The daemon's outgoing links to the brain and the vision service, with reconnection.

racbotd connects *out* to both peers (PROTOCOL.md §1). One :class:`ClientLink` per peer runs
forever: connect, Hello exchange (§6), read messages, and on any failure back off
(:class:`Backoff`) and try again, so either side may restart at any time.

- **TCP** (brain, vision): our Hello is sent at once; the peer's first message, within
  ``hello_timeout_s``, is judged by :meth:`protocol.Session.check_hello`. Each message is then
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
  the service is down) are counted and the Hellos simply go on.

Authentication (PROTOCOL.md §9, TCP only): with ``auth_key`` every frame both ways carries
an HMAC-SHA256 tag; the session (:class:`protocol.Session`) tags and verifies, and any
failure (a peer without the key, a wrong key, a bad tag, a replayed seq) is counted in
``auth_failures`` and ends the connection; the back-off then retries as for any failure.

States (``LinkState``): ``down`` (not running, or waiting out a back-off), ``connecting``
(TCP connect in progress; UDP: sending Hellos, nothing heard), ``handshake`` (TCP connected,
waiting for the peer's Hello), ``up``. Every change goes through ``on_state``; every event
is one log line on the logger ``racbotd.links``.

:func:`parse_link_url` reads ``tcp://HOST:PORT`` / ``udp://HOST:PORT`` (loopback IP literals
only: this project never talks to another address).
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import re
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal, cast

from protocol import (
    DEFAULT_LIMITS,
    HELLO_EXPECTED,
    UDP_SUBSCRIPTION_TIMEOUT_S,
    AuthError,
    AuthFailed,
    CodecLimits,
    Error,
    FrameTooLarge,
    Hello,
    LinkState,
    Message,
    ProtocolError,
    Session,
    decode_datagram,
    encode_frame,
    error_for,
)
from racbotd.daemon.streams import (
    CLOSE_TIMEOUT_S,
    FrameTimeout,
    LatestQueue,
    StreamMessages,
    close_writer,
    first_completed,
    require_loopback,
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

CONNECT_TIMEOUT_S = 2.0
"""Bound on one TCP connect (loopback answers at once; this only guards a wedged stack)."""
UDP_HELLO_PERIOD_S = 1.0
"""Renewal period of the UDP vision subscription (PROTOCOL.md §6)."""
UDP_SILENCE_S = UDP_SUBSCRIPTION_TIMEOUT_S
"""Silence after which a UDP link is no longer up: the service has forgotten us by then."""

Scheme = Literal["tcp", "udp"]


# --- URLs -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """Where a link connects: ``scheme://host:port``, host a loopback IP literal."""

    scheme: Scheme
    host: str
    """IP literal, IPv6 without brackets."""
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


_PORT_DIGITS = re.compile(r"[0-9]{1,5}")


def parse_link_url(text: str) -> LinkUrl:
    """Parse ``tcp://HOST:PORT`` or ``udp://HOST:PORT``; raise ValueError saying what and why.

    HOST must be a loopback IP literal (``127.0.0.1``, any of 127.0.0.0/8, or ``[::1]`` in
    brackets); names such as ``localhost`` are refused, since what they resolve to is not ours
    to check. PORT is 1 .. 65535. Nothing else (path, query, user) is allowed.
    """
    url = text.strip()
    form = "tcp://HOST:PORT or udp://HOST:PORT, e.g. tcp://127.0.0.1:7410"
    scheme, separator, rest = url.partition("://")
    if not separator:
        raise ValueError(f"link URL {text!r} has no scheme: expected {form}")
    scheme = scheme.lower()
    if scheme not in ("tcp", "udp"):
        raise ValueError(f"link URL {text!r}: scheme {scheme!r} is not supported: expected {form}")
    if any(char in rest for char in "/?#@"):
        raise ValueError(
            f"link URL {text!r}: only {scheme}://HOST:PORT is allowed (no path, query or user)"
        )
    if rest.startswith("["):
        end = rest.find("]")
        if end < 0:
            raise ValueError(f"link URL {text!r}: '[' without ']' around an IPv6 address")
        host, after = rest[1:end], rest[end + 1 :]
        if ":" not in host:
            raise ValueError(f"link URL {text!r}: brackets are for IPv6 addresses only")
    else:
        colons = rest.count(":")
        if colons > 1:
            raise ValueError(
                f"link URL {text!r}: an IPv6 address must be in brackets, e.g. {scheme}://[::1]:7410"
            )
        host, colon, port_text = rest.partition(":")
        after = colon + port_text
    if not host:
        raise ValueError(f"link URL {text!r} has no host: expected {form}")
    if not after.startswith(":") or after == ":":
        raise ValueError(f"link URL {text!r} has no port: expected {scheme}://HOST:PORT")
    port_text = after[1:]
    if not _PORT_DIGITS.fullmatch(port_text):
        raise ValueError(f"link URL {text!r}: port {port_text!r} is not a number in 1 .. 65535")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(f"link URL {text!r}: port {port} is not in 1 .. 65535")
    try:
        require_loopback(host)
    except ValueError as exc:
        raise ValueError(
            f"link URL {text!r}: {exc}; racbotd only talks to peers on this machine"
        ) from None
    return LinkUrl(cast(Scheme, scheme), host, port)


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
    dropped_out: int = 0
    """Outgoing frames dropped because the send queue was full (the oldest goes)."""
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
        hello_timeout_s: how long to wait for the peer's Hello (TCP).
        backoff: delays between attempts.
        send_queue_frames: bound of the TCP send queue (drop-oldest).
        clock: monotonic seconds, for receipt stamps and the UDP timers.
        rng: for the back-off jitter (seed it for reproducible tests).
        auth_key: pre-shared key: authenticate every frame (PROTOCOL.md §9; TCP only).
        frame_timeout_s: a frame begun must be complete this long after, else the
            connection is closed (``links.frame_timeout_s``; None: no limit).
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
        hello_timeout_s: float = 2.0,
        backoff: Backoff = Backoff(),  # frozen: a shared default is safe
        send_queue_frames: int = 64,
        clock: Callable[[], float] = time.monotonic,
        rng: random.Random | None = None,
        auth_key: bytes | None = None,
        frame_timeout_s: float | None = None,
    ) -> None:
        if accept_role not in ("brain", "vision"):
            raise ValueError(f"accept_role must be 'brain' or 'vision', got {accept_role!r}")
        if url.scheme == "udp" and accept_role != "vision":
            raise ValueError(f"{name}: only the vision link may use udp, got {url}")
        if auth_key is not None and url.scheme != "tcp":
            raise ValueError(f"{name}: authentication needs a tcp link, got {url}")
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
        self.state: LinkState = "down"
        self.stats = LinkStats()
        self._on_message = on_message
        self._on_state = on_state
        self._clock = clock
        self._rng = rng if rng is not None else random.Random()
        self._running = False
        self._session: Session | None = None  # set while up (TCP) / while the socket is open (UDP)
        self._queue: LatestQueue[bytes] | None = None  # TCP, while up
        self._udp: asyncio.DatagramTransport | None = None  # UDP, while the socket is open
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
        is not up. When the send queue is full the *oldest* queued frame is dropped (counted
        in ``dropped_out``; that leaves a gap in the seqs the peer sees). The caller's ``seq``
        is replaced (seqs belong to the connection, PROTOCOL.md §5). Raises FrameTooLarge for
        a message larger than ``limits`` allow (a bug of the caller).
        """
        session = self._session
        if self.state != "up" or session is None:
            self.stats.dropped_not_up += 1
            return False
        frame = session.frame(message.model_copy(update={"seq": session.next_seq()}), self.limits)
        if self._udp is not None:
            self._udp.sendto(frame)
            self.stats.frames_out += 1
            return True
        if self._queue is None:  # pragma: no cover  (up implies one of the two)
            self.stats.dropped_not_up += 1
            return False
        self._enqueue(self._queue, frame)
        return True

    def _enqueue(self, queue: LatestQueue[bytes], frame: bytes) -> None:
        if len(queue) >= queue.maxlen:
            self.stats.dropped_out += 1
            if self.stats.dropped_out == 1 or self.stats.dropped_out % 1000 == 0:
                log.warning(
                    "%s: send queue full (%d frames): dropped the oldest (%d so far)",
                    self.name,
                    queue.maxlen,
                    self.stats.dropped_out,
                )
        queue.put(frame)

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
        try:
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                reader, writer = await asyncio.open_connection(self.url.host, self.url.port)
        except OSError as exc:  # refused, unreachable, or TimeoutError (an OSError too)
            self._went_down(f"connect failed: {_describe(exc)}", was_up=False)
            return None
        self.stats.connects += 1
        _set_nodelay(writer)
        up_since_s: float | None = None
        try:
            reason, up_since_s = await self._tcp_session(reader, writer)
            up_for_s = None if up_since_s is None else self._clock() - up_since_s
            self._went_down(reason, was_up=up_since_s is not None)
            return up_for_s
        finally:
            self._session = None
            self._queue = None
            await close_writer(writer)

    async def _tcp_session(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> tuple[str, float | None]:
        """Hello exchange then serving; returns (why it ended, when it came up or None)."""
        self._set_state("handshake")
        session = Session(
            "robot", self.robot_id, accept_roles={self.accept_role}, key=self.auth_key
        )
        messages = StreamMessages(
            reader, self.limits, session, frame_timeout_s=self.frame_timeout_s
        )
        hello = session.hello()
        writer.write(session.frame(hello, self.limits))
        self.stats.frames_out += 1
        error: Error | None = None
        try:
            async with asyncio.timeout(self.hello_timeout_s):
                first = await messages.next()
        except TimeoutError:
            error = session.error(HELLO_EXPECTED, f"no Hello within {self.hello_timeout_s:g} s")
            first = None
        except ProtocolError as exc:
            self.stats.bad_frame(exc)
            refusal = _peer_refusal(exc)
            if refusal is not None:  # the peer's untagged refusal: close, nothing to answer
                self.stats.handshake_failures += 1
                return f"refused by the peer (untagged): {refusal.code}: {refusal.reason}", None
            self._count_auth_failure(exc)
            error = error_for(session, exc)
            first = None
        except OSError as exc:
            self.stats.handshake_failures += 1
            return f"connection lost during the handshake: {_describe(exc)}", None
        if error is None:
            if first is None:
                self.stats.handshake_failures += 1
                return "closed by the peer during the handshake", None
            if isinstance(first, Error):  # the peer refused us before saying Hello
                self.stats.handshake_failures += 1
                self._deliver(first, self._clock())
                return f"refused by the peer: {first.code}: {first.reason}", None
            error = session.check_hello(first)
        if error is not None:
            self.stats.handshake_failures += 1
            await self._send_final(writer, session, error)
            return f"refused the peer: {error.code}: {error.reason}", None
        assert first is not None and session.peer is not None
        self.stats.frames_in += 1
        self.stats.last_message_s = self._clock()
        queue: LatestQueue[bytes] = LatestQueue(self.send_queue_frames)
        self._session = session
        self._queue = queue
        up_since_s = self._clock()
        self.stats.ups += 1
        self._set_state("up")
        log.info(
            "%s: up (%s, peer %s robot %d)",
            self.name,
            self.url,
            session.peer.role,
            session.peer.robot_id,
        )
        reason = await self._serve(messages, writer, session, queue, hello.seq)
        return reason, up_since_s

    async def _serve(
        self,
        messages: StreamMessages,
        writer: asyncio.StreamWriter,
        session: Session,
        queue: LatestQueue[bytes],
        hello_seq: int,
    ) -> str:
        """Run the reader and the writer until one ends; returns why."""
        outcome = ["closed"]
        refusal: list[str] = []

        async def read() -> None:
            try:
                while True:
                    try:
                        message = await messages.next()
                    except ProtocolError as exc:
                        self.stats.bad_frame(exc)
                        untagged = _peer_refusal(exc)
                        if untagged is not None and untagged.in_reply_to == hello_seq:
                            # The peer judged our Hello after sending its own and refused
                            # it, untagged (PROTOCOL.md §9): it closes; so do we.
                            self.stats.handshake_failures += 1
                            outcome[0] = (
                                f"refused by the peer (untagged): {untagged.code}: "
                                f"{untagged.reason}"
                            )
                            return
                        self._count_auth_failure(exc)
                        if self.stats.log_bad_frame():
                            log.warning(
                                "%s: bad frame from the peer (%d so far): %s: %s",
                                self.name,
                                self.stats.decode_errors,
                                exc.code,
                                exc,
                            )
                        error = error_for(session, exc)
                        if exc.fatal:
                            await self._send_final(writer, session, error)
                            outcome[0] = f"fatal protocol error from the peer: {exc.code}: {exc}"
                            return
                        self._enqueue(queue, session.frame(error, self.limits))
                        continue
                    if message is None:
                        outcome[0] = refusal[0] if refusal else "closed by the peer"
                        return
                    if isinstance(message, Error):
                        if message.in_reply_to == hello_seq:  # our Hello was refused
                            self.stats.handshake_failures += 1
                            refusal.append(f"refused by the peer: {message.code}: {message.reason}")
                        log.warning(
                            "%s: error from the peer (in_reply_to=%s): %s: %s",
                            self.name,
                            message.in_reply_to,
                            message.code,
                            message.reason,
                        )
                    self._deliver(message, self._clock())
            except OSError as exc:
                outcome[0] = f"connection lost: {_describe(exc)}"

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

    def _count_auth_failure(self, exc: ProtocolError) -> None:
        if isinstance(exc, AuthError):
            self.stats.auth_failures += 1
            log.warning("%s: authentication failed: %s", self.name, exc)

    async def _send_final(
        self, writer: asyncio.StreamWriter, session: Session, error: Error
    ) -> None:
        """Send a last Error before closing, waiting a bounded time for it to leave."""
        try:
            writer.write(session.frame(error, self.limits))
            self.stats.frames_out += 1
            async with asyncio.timeout(CLOSE_TIMEOUT_S):
                await writer.drain()
        except OSError:  # the peer is gone (or never reads: TimeoutError): closing anyway
            pass

    # --- UDP ----------------------------------------------------------------------------------

    async def _udp_socket(self) -> float | None:
        """One UDP socket's life (normally until cancelled); returns how long it was last up."""
        self.stats.attempts += 1
        self._set_state("connecting")
        log.info("%s: subscribing to %s", self.name, self.url)
        loop = asyncio.get_running_loop()
        datagrams = _Datagrams(self, loop.create_future())
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: datagrams, remote_addr=(self.url.host, self.url.port)
            )
        except OSError as exc:
            self._went_down(f"udp socket failed: {_describe(exc)}", was_up=False)
            return None
        self.stats.connects += 1
        session = Session("robot", self.robot_id, accept_roles={"vision"})
        self._session = session
        self._udp = transport
        self._udp_up_since_s = None
        self._udp_error_logged = False
        try:
            next_hello_s = self._clock()
            while True:
                now_s = self._clock()
                if now_s >= next_hello_s:
                    transport.sendto(encode_frame(session.hello(), self.limits))
                    self.stats.frames_out += 1
                    next_hello_s += UDP_HELLO_PERIOD_S
                    if next_hello_s <= now_s:  # late by a whole period: no burst to catch up
                        next_hello_s = now_s + UDP_HELLO_PERIOD_S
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
            transport.close()

    def _up_for_s(self) -> float | None:
        since = self._udp_up_since_s
        return None if since is None else self._clock() - since

    def _on_datagram(self, data: bytes) -> None:
        session = self._session
        if session is None or self._udp is None:
            return
        try:
            message = decode_datagram(data, self.limits)
        except ProtocolError as exc:  # PROTOCOL.md §7: on UDP nothing is answered
            self.stats.bad_frame(exc)
            log.debug("%s: bad datagram dropped: %s: %s", self.name, exc.code, exc)
            return
        now_s = self._clock()
        if isinstance(message, Hello):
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


def _peer_refusal(exc: ProtocolError) -> Error | None:
    """The peer's untagged Error behind an AuthFailed (its refusal of us), else None."""
    return exc.peer_error if isinstance(exc, AuthFailed) else None


def _set_nodelay(writer: asyncio.StreamWriter) -> None:
    """TCP_NODELAY: a Halt or an Ack must not wait for Nagle's algorithm."""
    sock = writer.get_extra_info("socket")
    if sock is None:
        return
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except OSError as exc:
        log.debug("TCP_NODELAY not set: %s", exc)


def _describe(exc: BaseException) -> str:
    """A short text for a transport error (``str`` of some is empty)."""
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
