"""Client side of the daemon's control socket (Unix domain, the protocol's framing).

What ``racbotctl`` and the demo use to talk to a running ``racbotd``: connect, exchange
Hello (role ``control``), send commands, read replies and the Telemetry the daemon pushes.
"""

from __future__ import annotations

import asyncio
import contextlib

import protocol
from protocol import Message, Session
from racbotd.daemon.streams import StreamMessages, close_writer

__all__ = ["ControlClient", "ControlSocketError"]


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
    async def connect(cls, path: str, timeout_s: float = 5.0, robot_id: int = 0) -> ControlClient:
        """Connect and exchange Hello; raises ControlSocketError with the reason."""
        try:
            async with asyncio.timeout(timeout_s):
                reader, writer = await asyncio.open_unix_connection(path)
        except (OSError, TimeoutError) as exc:
            raise ControlSocketError(
                f"cannot connect to the control socket {path}: {exc or 'timed out'} "
                "(is racbotd running? is this user in its group?)"
            ) from None
        session = Session("control", robot_id, accept_roles=("robot",))
        messages = StreamMessages(reader)
        writer.write(protocol.encode_frame(session.hello()))
        try:
            async with asyncio.timeout(timeout_s):
                first = await messages.next()
        except (TimeoutError, protocol.ProtocolError, OSError) as exc:
            await close_writer(writer)
            raise ControlSocketError(f"no Hello from racbotd on {path}: {exc}") from None
        if first is None or session.check_hello(first) is not None:
            await close_writer(writer)
            raise ControlSocketError(f"racbotd on {path} did not accept the connection: {first}")
        return cls(writer, session, messages)

    def send(self, message: Message) -> int:
        """Number ``message`` with this connection's next seq, send it; returns the seq."""
        seq = self.session.next_seq()
        self._writer.write(protocol.encode_frame(message.model_copy(update={"seq": seq})))
        return seq

    async def next(self, timeout_s: float | None = None) -> Message | None:
        """The next message from the daemon (None: it closed the connection)."""
        if timeout_s is None:
            return await self._messages.next()
        async with asyncio.timeout(timeout_s):
            return await self._messages.next()

    async def reply(self, seq: int, timeout_s: float = 5.0) -> Message:
        """Wait for the Ack/Error/Status answering ``seq`` (Telemetry in between is skipped)."""
        async with asyncio.timeout(timeout_s):
            while True:
                message = await self._messages.next()
                if message is None:
                    raise ControlSocketError("racbotd closed the control connection")
                if getattr(message, "in_reply_to", None) == seq:
                    return message

    async def close(self) -> None:
        """Close the connection (bounded wait)."""
        with contextlib.suppress(OSError):
            await close_writer(self._writer)
