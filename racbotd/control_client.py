"""Client side of the daemon's control socket (Unix domain, the protocol's framing).

What ``racbotctl`` and the demo use to talk to a running ``racbotd``: connect, exchange
Hello (role ``control``), send commands, read replies and the Telemetry the daemon pushes.
The daemon refuses a Hello whose ``robot_id`` is not its own (PROTOCOL.md §6): a client that
knows which robot it means (racbotctl with a configuration) says so; one that does not (only
a socket path: the socket is the robot) passes ``robot_id=None`` and echoes the daemon's.
With a pre-shared key (``key`` or ``key_file``; the daemon's ``[auth] control``) every frame
is authenticated (PROTOCOL.md §9); a key on one side only is refused, with the reason.

The exchange is a :class:`protocol.Connection` run by :func:`racbotd.connection.connect`.
Every failure to connect is a :class:`ControlSocketError` of its own class, so a caller
tells them apart by type, never by text: :class:`DaemonUnreachable` (and
:class:`DaemonNotRunning`), :class:`DaemonClosedConnection`, :class:`HelloTimeout`,
:class:`DaemonRefused`, :class:`AuthenticationFailed`, :class:`NotADaemon`,
:class:`KeyFileProblem`. The OSError or TimeoutError behind one is its ``__cause__`` (and
``__context__``).
"""

from __future__ import annotations

import asyncio
import contextlib
import os

import protocol
from protocol import Connection, Message, Session
from racbotd.connection import Handshake, connect
from racbotd.daemon.streams import StreamMessages, close_writer

__all__ = [
    "AuthenticationFailed",
    "ControlClient",
    "ControlSocketError",
    "DaemonClosedConnection",
    "DaemonNotRunning",
    "DaemonRefused",
    "DaemonUnreachable",
    "HandshakeFailed",
    "HelloTimeout",
    "KeyFileProblem",
    "NotADaemon",
]

AUTH_HINT = " (racbotd's [auth] control and racbotctl --key-file go together)"


class ControlSocketError(Exception):
    """The control socket could not be reached, or the daemon refused this client."""

    def __init__(self, text: str, cause: BaseException | None = None) -> None:
        super().__init__(text)
        if cause is not None:  # both: callers read either
            self.__cause__ = cause
            self.__context__ = cause


class KeyFileProblem(ControlSocketError):
    """The key file given cannot be used (missing, unreadable, open to others, no key)."""


class DaemonUnreachable(ControlSocketError):
    """The socket could not be connected to (permission denied, timed out, ...)."""


class DaemonNotRunning(DaemonUnreachable):
    """No socket at the path, or nothing accepts connections on it."""


class DaemonClosedConnection(ControlSocketError):
    """The daemon closed (or reset) the connection without a word (e.g. it already serves
    ``links.max_control_clients``), at the Hello or later."""


class HandshakeFailed(ControlSocketError):
    """The Hello exchange did not bring the connection up (the subclasses say how)."""


class HelloTimeout(HandshakeFailed):
    """No Hello from the daemon within the timeout."""


class NotADaemon(HandshakeFailed):
    """What answered is not a racbotd this client takes (its Hello was refused: ``error``)."""

    def __init__(self, text: str, error: protocol.Error) -> None:
        super().__init__(text)
        self.error = error


class DaemonRefused(HandshakeFailed):
    """The daemon refused our Hello with ``error`` (its ``code``: PROTOCOL.md §6, §7)."""

    def __init__(self, text: str, error: protocol.Error) -> None:
        super().__init__(text)
        self.error = error
        self.code = error.code


class AuthenticationFailed(HandshakeFailed):
    """A key is missing or wrong, on either side (PROTOCOL.md §9). ``code``:
    ``auth_required``, ``auth_failed`` or ``malformed_payload`` (a keyed Hello met without a
    key); ``refusal``: the daemon's own Error when it said why."""

    def __init__(self, text: str, code: str, refusal: protocol.Error | None = None) -> None:
        super().__init__(text)
        self.code = code
        self.refusal = refusal


class ControlClient:
    """One connection to ``racbotd``'s control socket (use :meth:`connect`)."""

    def __init__(
        self, writer: asyncio.StreamWriter, connection: Connection, messages: StreamMessages
    ) -> None:
        self._writer = writer
        self.connection = connection
        self.session: Session = connection.session
        self._messages = messages

    @classmethod
    async def connect(
        cls,
        path: str,
        timeout_s: float = 5.0,
        robot_id: int | None = None,
        *,
        key: bytes | None = None,
        key_file: str | os.PathLike[str] | None = None,
    ) -> ControlClient:
        """Connect and exchange Hello; raises a ControlSocketError subclass saying why.

        ``robot_id``: the robot this client means; the daemon refuses the connection when it
        is another (``out_of_range``; :meth:`reply` then returns that refusal). None: learn
        it, i.e. read the daemon's Hello (which it sends at once) and echo its ``robot_id``
        in ours, as PROTOCOL.md §6 allows a peer without an id of its own.
        ``key`` (or ``key_file``, read with :func:`protocol.load_key_file`) authenticates
        the connection, for a daemon with ``[auth] control = true``.
        """
        if key is None and key_file is not None:
            problem = None
            try:
                key = protocol.load_key_file(key_file)
            except protocol.KeyFileError as exc:
                problem = str(exc)
            if problem is not None:  # raised outside: no OSError behind it (not a socket's)
                raise KeyFileProblem(problem)
        learn = robot_id is None
        session = Session("control", 0 if learn else robot_id, accept_roles=("robot",), key=key)
        conn = Connection(session, echo_robot_id=learn)
        try:
            opened = await connect(
                path,
                conn,
                connect_timeout_s=timeout_s,
                hello_timeout_s=timeout_s,
                verdict_timeout_s=timeout_s,  # the daemon says why it refuses us
            )
        except OSError as exc:
            kind = (
                DaemonNotRunning
                if isinstance(exc, FileNotFoundError | ConnectionRefusedError)
                else DaemonUnreachable
            )
            raise kind(
                f"cannot connect to the control socket {path}: {exc or 'timed out'} "
                "(is racbotd running? is this user in its group?)",
                exc,
            ) from exc
        if not opened.handshake.up:
            await close_writer(opened.writer)
            raise _failure(path, opened.handshake, timeout_s)
        return cls(opened.writer, conn, opened.messages)

    @property
    def robot_id(self) -> int:
        """The robot this connection is about (the one given, or the daemon's, learnt)."""
        return self.session.robot_id

    def send(self, message: Message) -> int:
        """Number ``message`` with this connection's next seq, send it; returns the seq."""
        numbered = self.connection.numbered(message)
        self._writer.write(self.connection.frame(numbered))
        return numbered.seq

    async def next(self, timeout_s: float | None = None) -> Message | None:
        """The next message from the daemon (None: it closed the connection)."""
        if timeout_s is None:
            return await self._messages.next()
        async with asyncio.timeout(timeout_s):
            return await self._messages.next()

    async def reply(self, seq: int, timeout_s: float = 5.0) -> Message:
        """Wait for the Ack/Error/Status answering ``seq`` (Telemetry in between is skipped).

        The daemon's refusal of this connection (an Error answering our Hello, e.g. another
        robot's ``robot_id``) is returned too: it is the only answer that will come.
        """
        async with asyncio.timeout(timeout_s):
            while True:
                message = await self._messages.next()
                if message is None:
                    raise DaemonClosedConnection("racbotd closed the control connection")
                if self.connection.up and any(
                    isinstance(event, protocol.PeerRefused)
                    for event in self.connection.receive(message)
                ):
                    return message
                if getattr(message, "in_reply_to", None) == seq:
                    return message

    async def close(self) -> None:
        """Close the connection (bounded wait)."""
        with contextlib.suppress(OSError):
            await close_writer(self._writer)


def _failure(path: str, handshake: Handshake, timeout_s: float) -> ControlSocketError:
    """The typed error of a Hello exchange that did not come up."""
    where = f"racbotd on {path}"
    peer = handshake.peer_refusal
    failure = handshake.failure
    if peer is not None:
        what = f"refused the connection: {peer.code}: {peer.reason}"
        if peer.auth or (failure is not None and failure.auth):
            return AuthenticationFailed(f"{where} {what}{AUTH_HINT}", peer.code, peer.error)
        return DaemonRefused(f"{where} {what}", peer.error)
    if isinstance(failure, protocol.WeRefused):
        if failure.auth:
            cause = failure.cause if failure.cause is not None else failure.reason
            text = f"{where} could not be authenticated: {cause}{AUTH_HINT}"
            return AuthenticationFailed(text, failure.code)
        if failure.timed_out:
            return HelloTimeout(
                f"no Hello from {where} within {timeout_s:g} s",
                TimeoutError(f"no Hello within {timeout_s:g} s"),
            )
        return NotADaemon(
            f"the peer on {path} is not a racbotd this client takes: "
            f"{failure.code}: {failure.reason}",
            failure.error,
        )
    closed = handshake.closed
    reason = closed.reason if closed is not None else "closed"
    error = closed.error if closed is not None else None
    return DaemonClosedConnection(f"{where} did not accept the connection: {reason}", error)
