"""Client side of the daemon's control socket (Unix domain, the protocol's framing).

What ``racbotctl`` and the demo use to talk to a running ``racbotd``: connect, exchange
Hello (role ``control``), send commands, read replies and the Telemetry the daemon pushes.
The daemon refuses a Hello whose ``robot_id`` is not its own (PROTOCOL.md §6): a client that
knows which robot it means (racbotctl with a configuration) says so; one that does not (only
a socket path: the socket is the robot) passes ``robot_id=None`` and echoes the daemon's.
With a pre-shared key (``key`` or ``key_file``; the daemon's ``[auth] control``) every frame
is authenticated (PROTOCOL.md §9); a key on one side only is refused, with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import os

import protocol
from protocol import Message, Session
from racbotd.daemon.streams import StreamMessages, close_writer

__all__ = ["ControlClient", "ControlSocketError"]

_HELLO_SEQ = 0
"""The seq of our Hello: a Session numbers from 0 and the Hello is the first message."""


class ControlSocketError(Exception):
    """The control socket could not be reached, or the daemon refused this client."""


class ControlClient:
    """One connection to ``racbotd``'s control socket (use :meth:`connect`)."""

    def __init__(
        self, writer: asyncio.StreamWriter, session: Session, messages: StreamMessages
    ) -> None:
        self._writer = writer
        self.session = session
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
        """Connect and exchange Hello; raises ControlSocketError with the reason.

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
                raise ControlSocketError(problem)
        try:
            async with asyncio.timeout(timeout_s):
                reader, writer = await asyncio.open_unix_connection(path)
        except (OSError, TimeoutError) as exc:
            raise ControlSocketError(
                f"cannot connect to the control socket {path}: {exc or 'timed out'} "
                "(is racbotd running? is this user in its group?)"
            ) from None
        learn = robot_id is None
        session = Session("control", 0 if learn else robot_id, accept_roles=("robot",), key=key)
        messages = StreamMessages(reader, session=session)
        if not learn:
            writer.write(session.frame(session.hello()))
        try:
            async with asyncio.timeout(timeout_s):
                first = await messages.next()
        except protocol.ProtocolError as exc:
            if learn:  # the daemon judges ours (the key first) and says why it refuses
                writer.write(session.frame(session.hello()))
            refusal = await _refusal(messages, exc, timeout_s)
            await close_writer(writer)
            hint = ""
            if isinstance(exc, protocol.AuthError) or "authenticates" in str(exc):
                hint = " (racbotd's [auth] control and racbotctl --key-file go together)"
            if refusal is not None:
                what = f"refused the connection: {refusal.code}: {refusal.reason}"
            else:
                what = f"could not be authenticated: {exc}"
            raise ControlSocketError(f"racbotd on {path} {what}{hint}") from None
        except (TimeoutError, OSError) as exc:
            await close_writer(writer)
            raise ControlSocketError(f"no Hello from racbotd on {path}: {exc}") from None
        if learn and isinstance(first, protocol.Hello):
            session.robot_id = first.robot_id
            writer.write(session.frame(session.hello()))
        if first is None or session.check_hello(first) is not None:
            await close_writer(writer)
            raise ControlSocketError(f"racbotd on {path} did not accept the connection: {first}")
        return cls(writer, session, messages)

    @property
    def robot_id(self) -> int:
        """The robot this connection is about (the one given, or the daemon's, learnt)."""
        return self.session.robot_id

    def send(self, message: Message) -> int:
        """Number ``message`` with this connection's next seq, send it; returns the seq."""
        seq = self.session.next_seq()
        self._writer.write(self.session.frame(message.model_copy(update={"seq": seq})))
        return seq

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
                    raise ControlSocketError("racbotd closed the control connection")
                in_reply_to = getattr(message, "in_reply_to", None)
                if in_reply_to == seq:
                    return message
                if isinstance(message, protocol.Error) and in_reply_to == _HELLO_SEQ:
                    return message

    async def close(self) -> None:
        """Close the connection (bounded wait)."""
        with contextlib.suppress(OSError):
            await close_writer(self._writer)


async def _refusal(
    messages: StreamMessages, exc: protocol.ProtocolError, timeout_s: float
) -> protocol.Error | None:
    """The daemon's own (untagged) refusal, read after our failure to read its Hello (it
    follows as soon as the daemon has read ours; ``timeout_s`` bounds the wait)."""
    peer_error = getattr(exc, "peer_error", None)
    if peer_error is None and not exc.fatal:
        with contextlib.suppress(TimeoutError, OSError, protocol.ProtocolError):
            async with asyncio.timeout(timeout_s):
                message = await messages.next()
                if isinstance(message, protocol.Error):
                    peer_error = message
    return peer_error
