"""One stream connection's Hello exchange as a sans-IO state machine (PROTOCOL.md §6, §9).

Every peer of the project (the daemon's links and control socket, racbotctl, the brain
library, the fake services) runs the same exchange, so it exists once, here, in the style of
h11: a :class:`Connection` is fed what the transport produced (a decoded message, the
``ProtocolError`` of a bad frame, end of stream, a Hello timeout, a lost transport) and
answers with typed events; the frames it decided to send (our Hello, a refusal, the answer
to a bad frame) wait in :meth:`Connection.data_to_send`. It does no I/O and reads no clock:
the shell (``racbotd.connection``) owns sockets and timers.

States (:class:`ConnectionState`)::

    AWAITING_HELLO --valid Hello--> UP --end, lost, fatal frame, peer's refusal--> CLOSED
          \\--------- anything else (refusals, end, timeout) -------------------------/

The rules are symmetric (§6: both sides send Hello first and judge the other's), so one
machine serves the client and the server role; two options cover the exceptions:
``echo_robot_id`` (a peer without an id of its own, a brain serving many robots or
racbotctl given only a socket, sends its Hello once the peer's first frame is in, echoing
its ``robot_id``) and ``admit`` (a server's own admission of a Hello whose role it takes,
e.g. the brain's robot list, judged before the session's robot-id check).

Events, each a frozen dataclass:

- :class:`HelloAccepted` (the peer's Hello, the link is up);
- :class:`PeerRefused` (the peer answered our Hello with an ``Error``: before its own Hello,
  after it, or untagged on an authenticated link, §9; never answered, §5);
- :class:`WeRefused` (we refused the peer's first frame: the ``Error`` to send is queued;
  ``hello_expected`` after a timeout);
- :class:`BadFrame` (a bad frame once up: its ``Error`` is queued; fatal ones close);
- :class:`MessageReceived` (a message once up);
- :class:`Closed` (the last event of every path to CLOSED, with why).

Authentication failures are typed: ``WeRefused.auth`` / ``PeerRefused.auth`` say whether a
key is missing or wrong (the cause is an :class:`~protocol.AuthError` or
:class:`~protocol.KeyNeeded`, or the code one of §9's), never a text to match.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

from protocol._auth import AUTH_ERROR_CODES, AuthError, AuthFailed
from protocol._codec import DEFAULT_LIMITS, CodecLimits
from protocol._errors import ProtocolError
from protocol._messages import Error, Hello, Message
from protocol._session import HELLO_EXPECTED, KeyNeeded, Session, error_for

__all__ = [
    "Admit",
    "BadFrame",
    "Closed",
    "Connection",
    "ConnectionState",
    "HandshakeFailed",
    "HelloAccepted",
    "MessageReceived",
    "PeerRefused",
    "StreamEvent",
    "WeRefused",
]


class ConnectionState(enum.Enum):
    """Where a connection's Hello exchange stands."""

    AWAITING_HELLO = "awaiting_hello"
    """The peer's Hello is not in yet (ours may be out)."""
    UP = "up"
    """The peer's Hello was accepted: messages flow."""
    CLOSED = "closed"
    """Over: the shell closes the transport once it has sent :meth:`data_to_send`."""


@dataclass(frozen=True, slots=True)
class HelloAccepted:
    """The peer's Hello passed every check (§6, §9): the link is up."""

    hello: Hello


@dataclass(frozen=True, slots=True)
class MessageReceived:
    """A message from the peer once the link is up."""

    message: Message


@dataclass(frozen=True, slots=True)
class HandshakeFailed:
    """Base of the two ways a Hello exchange fails: the peer refused us, or we it."""

    error: Error
    """The refusal: the peer's Error (PeerRefused) or ours, queued to send (WeRefused)."""
    cause: ProtocolError | None = None
    """The bad frame behind it, when there was one (an AuthError for a key problem)."""

    @property
    def code(self) -> str:
        """The refusal's code (§7, §9)."""
        return self.error.code

    @property
    def reason(self) -> str:
        """The refusal's readable reason."""
        return self.error.reason

    @property
    def auth(self) -> bool:
        """True when a key is missing or wrong on either side (PROTOCOL.md §9)."""
        return isinstance(self.cause, AuthError | KeyNeeded) or self.error.code in AUTH_ERROR_CODES


@dataclass(frozen=True, slots=True)
class PeerRefused(HandshakeFailed):
    """The peer answered our Hello with an Error (``error``): it closes, so do we."""

    untagged: bool = False
    """It came untagged on an authenticated link (only read to explain, §9)."""


@dataclass(frozen=True, slots=True)
class WeRefused(HandshakeFailed):
    """We refused the peer's first frame; ``error`` is queued in :meth:`data_to_send`."""

    hello: Hello | None = None
    """The peer's first message when it was a Hello (refused all the same)."""
    timed_out: bool = False
    """No frame came within the Hello timeout (``hello_expected``)."""


@dataclass(frozen=True, slots=True)
class BadFrame:
    """A bad frame once up; ``error`` (its answer) is queued. A fatal one closes."""

    exc: ProtocolError
    error: Error


@dataclass(frozen=True, slots=True)
class Closed:
    """The connection is over (always the last event); ``reason`` for logs."""

    reason: str
    error: BaseException | None = None
    """The transport error behind it (a reset, a broken pipe), when there was one."""


StreamEvent = HelloAccepted | MessageReceived | PeerRefused | WeRefused | BadFrame | Closed
Admit = Callable[[Hello], tuple[str, str] | None]
"""A server's admission of a Hello of an accepted role: None, or (code, reason) to refuse."""


class Connection:
    """The Hello exchange and what follows it on one stream connection (module docstring).

    ``session`` holds the roles, ids, key and seq counter: the shell's ``StreamMessages``
    must read through the same session (it verifies tags). Call :meth:`initiate` once when
    the transport opens and send what it returns; then feed every read's outcome to
    :meth:`receive` / :meth:`receive_error` / :meth:`receive_end` (or whole payloads to
    :meth:`receive_payload`), :meth:`hello_timeout` when the Hello is late, and
    :meth:`connection_lost` on a transport error; after each, send :meth:`data_to_send`.
    """

    def __init__(
        self,
        session: Session,
        *,
        echo_robot_id: bool = False,
        admit: Admit | None = None,
        limits: CodecLimits = DEFAULT_LIMITS,
    ) -> None:
        if echo_robot_id and session.role == "robot":
            raise ValueError("a robot has an id of its own: it does not echo the peer's")
        self.session = session
        self.echo_robot_id = echo_robot_id
        self.limits = limits
        self.state = ConnectionState.AWAITING_HELLO
        self.hello_seq: int | None = None
        """The seq of our Hello once sent (the peer's refusal answers it)."""
        self._admit = admit
        self._initiated = False
        self._outgoing: list[bytes] = []
        self.frames_queued = 0
        """Frames the machine queued in :meth:`data_to_send` so far (Hellos, refusals,
        answers to bad frames)."""

    # --- what the shell asks -------------------------------------------------------------------

    @property
    def up(self) -> bool:
        """True while the link is up."""
        return self.state is ConnectionState.UP

    @property
    def peer(self) -> Hello | None:
        """The peer's accepted Hello (None before)."""
        return self.session.peer

    def initiate(self) -> bytes:
        """The frames to send when the transport opens: our Hello, unless we echo the peer's
        ``robot_id`` (then our Hello goes out with the peer's first frame)."""
        if self._initiated:
            raise RuntimeError("initiate() was already called")
        self._initiated = True
        if not self.echo_robot_id:
            self._send_hello()
        return self.data_to_send()

    def data_to_send(self) -> bytes:
        """The frames the machine decided to send since the last call, in order."""
        data = b"".join(self._outgoing)
        self._outgoing.clear()
        return data

    def numbered(self, message: Message) -> Message:
        """``message`` with this connection's next seq (PROTOCOL.md §5)."""
        return message.model_copy(update={"seq": self.session.next_seq()})

    def frame(self, message: Message) -> bytes:
        """``message`` (its seq as given) as one frame: tagged when authenticated (§9)."""
        return self.session.frame(message, self.limits)

    def send(self, message: Message) -> bytes:
        """``message`` numbered with the next seq, as one frame (not queued: yours to send)."""
        return self.frame(self.numbered(message))

    # --- what the transport produced -----------------------------------------------------------

    def receive_payload(self, payload: bytes | bytearray) -> list[StreamEvent]:
        """One frame's payload: verified and decoded by the session, then :meth:`receive`."""
        try:
            message = self.session.read(payload, self.limits)
        except ProtocolError as exc:
            return self.receive_error(exc)
        return self.receive(message)

    def receive(self, message: Message) -> list[StreamEvent]:
        """A message the session decoded (a first one is judged as the peer's Hello)."""
        if self.state is ConnectionState.UP:
            if isinstance(message, Error) and message.in_reply_to == self.hello_seq:
                return self._peer_refused(message)  # judged after its Hello (§6)
            return [MessageReceived(message)]
        if self.state is ConnectionState.CLOSED:
            return [PeerRefused(message)] if isinstance(message, Error) else []
        self._echo(message if isinstance(message, Hello) else None)
        if isinstance(message, Error):  # its refusal instead of a Hello: never answered (§5)
            return self._peer_refused(message)
        hello = message if isinstance(message, Hello) else None
        error = self._admission(hello) or self.session.check_hello(message)
        if error is not None:
            return self._we_refuse(WeRefused(error, hello=hello))
        assert hello is not None
        self.state = ConnectionState.UP
        return [HelloAccepted(hello)]

    def receive_error(self, exc: ProtocolError) -> list[StreamEvent]:
        """A frame that could not be read (``ProtocolError``; a fatal one broke framing)."""
        untagged = exc.peer_error if isinstance(exc, AuthFailed) else None
        if self.state is ConnectionState.CLOSED:
            return [PeerRefused(untagged, exc, untagged=True)] if untagged is not None else []
        if self.state is ConnectionState.UP:
            if untagged is not None and untagged.in_reply_to == self.hello_seq:
                return self._peer_refused(untagged, exc)  # its untagged refusal of us (§9)
            error = error_for(self.session, exc)
            self._queue(self.frame(error))
            events: list[StreamEvent] = [BadFrame(exc, error)]
            if exc.fatal:
                events += self._close(f"fatal protocol error from the peer: {exc.code}: {exc}")
            return events
        self._echo(None)
        if untagged is not None:
            return self._peer_refused(untagged, exc)
        return self._we_refuse(WeRefused(error_for(self.session, exc), exc))

    def receive_end(self) -> list[StreamEvent]:
        """The peer closed its side (end of stream)."""
        if self.state is ConnectionState.CLOSED:
            return []
        during = " during the handshake" if self.state is ConnectionState.AWAITING_HELLO else ""
        return self._close(f"closed by the peer{during}")

    def hello_timeout(self, timeout_s: float) -> list[StreamEvent]:
        """No first frame within ``timeout_s``: refused ``hello_expected`` (§6)."""
        if self.state is not ConnectionState.AWAITING_HELLO:
            return []
        self._echo(None)
        error = self.session.error(HELLO_EXPECTED, f"no Hello within {timeout_s:g} s")
        return self._we_refuse(WeRefused(error, timed_out=True))

    def connection_lost(self, error: BaseException) -> list[StreamEvent]:
        """The transport failed (a reset, a broken pipe): over, nothing more to send."""
        if self.state is ConnectionState.CLOSED:
            return []
        self._outgoing.clear()
        during = " during the handshake" if self.state is ConnectionState.AWAITING_HELLO else ""
        text = str(error)
        what = f"{type(error).__name__}: {text}" if text else type(error).__name__
        return self._close(f"connection lost{during}: {what}", error)

    # --- transitions ---------------------------------------------------------------------------

    def _queue(self, frame: bytes) -> None:
        self._outgoing.append(frame)
        self.frames_queued += 1

    def _send_hello(self) -> None:
        hello = self.session.hello()
        self.hello_seq = hello.seq
        self._queue(self.frame(hello))

    def _echo(self, hello: Hello | None) -> None:
        """Echo mode: our Hello now, before the judgement (a refused peer still reads a Hello
        it can check, then the Error), with the peer's ``robot_id`` when it sent a Hello."""
        if not self.echo_robot_id or self.hello_seq is not None:
            return
        if hello is not None:
            self.session.robot_id = hello.robot_id
        self._send_hello()

    def _admission(self, hello: Hello | None) -> Error | None:
        if self._admit is None or hello is None or hello.role not in self.session.accept_roles:
            return None
        verdict = self._admit(hello)
        if verdict is None:
            return None
        return self.session.error(verdict[0], verdict[1], in_reply_to=hello.seq)

    def _peer_refused(self, error: Error, cause: ProtocolError | None = None) -> list[StreamEvent]:
        untagged = cause is not None
        event = PeerRefused(error, cause, untagged=untagged)
        how = " (untagged)" if untagged else ""
        return [event, *self._close(f"refused by the peer{how}: {error.code}: {error.reason}")]

    def _we_refuse(self, event: WeRefused) -> list[StreamEvent]:
        self._queue(self.frame(event.error))  # untagged: not established (§9)
        return [event, *self._close(f"refused the peer: {event.code}: {event.reason}")]

    def _close(self, reason: str, error: BaseException | None = None) -> list[StreamEvent]:
        self.state = ConnectionState.CLOSED
        return [Closed(reason, error)]
