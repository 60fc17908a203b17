"""Sans-IO session rules of PROTOCOL.md sections 5 and 6: the Hello exchange, seq counters,
and the UDP vision subscription table. Time is an argument; nothing here touches a socket.

Shared by every peer of this project (the daemon's links, the fake brain and vision
services, the CLI), so the handshake rules exist once. Session error codes beside the
codec's (section 6): ``hello_expected`` (the first message was not a ``Hello``, or none came
in time) and ``unexpected_role`` (a ``Hello`` whose ``role`` this link does not take); a
robot id that does not match is ``out_of_range``, a version that does not match
``unsupported_version``. Each ends the connection after the ``Error``.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from dataclasses import dataclass

from protocol._errors import ProtocolError
from protocol._messages import (
    MAX_SEQ,
    MAX_TEXT_CHARS,
    PROTOCOL_VERSION,
    Error,
    Hello,
    Message,
    Role,
)

HELLO_EXPECTED = "hello_expected"
UNEXPECTED_ROLE = "unexpected_role"
SESSION_ERROR_CODES = (HELLO_EXPECTED, UNEXPECTED_ROLE)
"""Codes a session (not the codec) sends; listed in PROTOCOL.md section 6."""
UDP_SUBSCRIPTION_TIMEOUT_S = 3.0
"""A UDP subscriber silent this long is forgotten (PROTOCOL.md section 6)."""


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
        role: Role,
        robot_id: int,
        accept_roles: Iterable[str],
        accept_robot_id: int | None = None,
    ) -> None:
        self.role: Role = role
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
            version=PROTOCOL_VERSION,
            role=self.role,
            robot_id=self.robot_id,
        )

    def error(self, code: str, reason: str, in_reply_to: int | None = None) -> Error:
        """A numbered Error message (reason cut to the protocol's bound)."""
        return Error(
            seq=self.next_seq(),
            in_reply_to=in_reply_to,
            code=code,
            reason=reason[:MAX_TEXT_CHARS],
        )

    def check_hello(self, message: Message) -> Error | None:
        """Judge the peer's first message: None (link up) or the Error to send, then close."""
        if not isinstance(message, Hello):
            return self.error(
                HELLO_EXPECTED,
                f"first message must be a Hello, got {message.type}",
                in_reply_to=message.seq,
            )
        if message.role not in self.accept_roles:
            expected = ", ".join(sorted(self.accept_roles))
            return self.error(
                UNEXPECTED_ROLE,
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

    def __init__(
        self, timeout_s: float = UDP_SUBSCRIPTION_TIMEOUT_S, max_subscribers: int = 16
    ) -> None:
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
