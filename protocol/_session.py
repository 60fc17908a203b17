"""Sans-IO session rules of PROTOCOL.md sections 5 and 6: the Hello exchange, seq counters,
and the UDP vision subscription table. Time is an argument; nothing here touches a socket.

Shared by every peer of this project (the daemon's links, the fake brain and vision
services, the CLI), so the handshake rules exist once. Session error codes beside the
codec's (section 6): ``hello_expected`` (the first message was not a ``Hello``, or none came
in time) and ``unexpected_role`` (a ``Hello`` whose ``role`` this link does not take); a
robot id that does not match is ``out_of_range``, a version that does not match
``unsupported_version``. Each ends the connection after the ``Error``.

With a pre-shared key (PROTOCOL.md §9) a Session also authenticates: encode every outgoing
message with :meth:`Session.frame` and hand every incoming payload to :meth:`Session.read`
(``FrameDecoder.next_payload``); the tags, nonces and the replay rule live in
``protocol._auth``. Without a key both are the plain codec, so one code path serves both.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable
from dataclasses import dataclass

from protocol._auth import TAG_BYTES, AuthFailed, AuthRequired, LinkAuth
from protocol._codec import DEFAULT_LIMITS, CodecLimits, decode_payload, encode_payload, frame_of
from protocol._errors import MalformedPayload, ProtocolError
from protocol._messages import (
    MAX_SEQ,
    MAX_TEXT_CHARS,
    PROTOCOL_VERSION,
    Error,
    Hello,
    Message,
    Role,
    _Wire,
)

HELLO_EXPECTED = "hello_expected"
UNEXPECTED_ROLE = "unexpected_role"
SESSION_ERROR_CODES = (HELLO_EXPECTED, UNEXPECTED_ROLE)
"""Codes a session (not the codec) sends; listed in PROTOCOL.md section 6."""
HELLO_TIMEOUT_S = 5.0
"""A connection whose peer sends no Hello this long after it opened gets ``hello_expected``
and is closed (PROTOCOL.md section 6; the daemon's ``links.hello_timeout_s`` default)."""
UDP_SUBSCRIPTION_TIMEOUT_S = 3.0
"""A UDP subscriber silent this long is forgotten (PROTOCOL.md section 6)."""


# --- sans-IO: handshake and sequence numbers --------------------------------------------------


class KeyNeeded(MalformedPayload):
    """The peer's Hello ends with a tag (it holds a key) and this side has none.

    On the wire still ``malformed_payload`` (PROTOCOL.md §9: a receiver without a key meets
    a tagged Hello so); the subclass lets a caller tell a missing key from garbage without
    matching the reason's text.
    """


class Session:
    """One connection's Hello exchange and outgoing seq counter (PROTOCOL.md §5, §6).

    ``hello()`` builds this side's Hello (send it first, without waiting); ``check_hello``
    judges the peer's first message (version, role, and ``robot_id``: see
    :meth:`expected_robot_id`) and returns None when the link is up, else the ``Error`` to
    send before closing. ``next_seq()`` numbers every message this side sends: from 0, +1
    each, wrapping after 2^32 - 1.

    ``key`` (a pre-shared key, PROTOCOL.md §9) makes the connection authenticated: ``hello()``
    carries a fresh nonce, :meth:`frame` tags what this side sends, :meth:`read` verifies
    what the peer sends (raising AuthRequired / AuthFailed, both fatal) and refuses replayed
    seqs. ``nonce`` fixes our nonce (test vectors only). Without a key, :meth:`frame` and
    :meth:`read` are the plain codec.
    """

    def __init__(
        self,
        role: Role,
        robot_id: int,
        accept_roles: Iterable[str],
        accept_robot_id: int | None = None,
        *,
        key: bytes | None = None,
        nonce: bytes | None = None,
    ) -> None:
        self.role: Role = role
        self.robot_id = robot_id
        self.accept_roles = frozenset(accept_roles)
        self.accept_robot_id = accept_robot_id
        self.peer: Hello | None = None
        self._seq = 0
        self._auth = LinkAuth(key, role, nonce) if key is not None else None
        self._verified_hello: Hello | None = None

    @property
    def authenticated(self) -> bool:
        """True when this connection uses a pre-shared key (PROTOCOL.md §9)."""
        return self._auth is not None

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
        """This side's Hello, numbered (with our nonce in ``auth`` when authenticated)."""
        return Hello(
            seq=self.next_seq(),
            version=PROTOCOL_VERSION,
            role=self.role,
            robot_id=self.robot_id,
            auth=self._auth.nonce if self._auth is not None else None,
        )

    def frame(self, message: _Wire, limits: CodecLimits = DEFAULT_LIMITS) -> bytes:
        """``message`` as one frame for this connection (its seq as given).

        Authenticated: a Hello is tagged with the key, any other message before the peer's
        Hello was accepted (only a refusal ``Error`` may be sent then) goes untagged so a
        peer without the key can read why, and every message after it is tagged with our
        direction's key (PROTOCOL.md §9). Raises FrameTooLarge beyond ``limits``.
        """
        payload = encode_payload(message, limits)
        auth = self._auth
        if auth is not None:
            if isinstance(message, Hello):
                payload = auth.seal_hello(payload)
            elif auth.established:
                payload = auth.seal(payload)
        return frame_of(payload, limits)

    def read(self, payload: bytes | bytearray, limits: CodecLimits = DEFAULT_LIMITS) -> Message:
        """Verify (when authenticated) and decode one frame's payload from the peer.

        Raises what ``decode_payload`` raises, and when authenticated AuthRequired (the
        peer's Hello has no authentication) or AuthFailed (a tag that does not verify, a bad
        nonce, a seq that does not come after the last one), both fatal.
        """
        auth = self._auth
        if auth is None:
            try:
                return decode_payload(payload, limits)
            except MalformedPayload as exc:
                if self.peer is None and _looks_tagged_hello(payload, limits):
                    raise KeyNeeded(
                        f"{exc.reason}; the peer authenticates its frames (a 32-byte tag "
                        "follows its Hello, PROTOCOL.md §9) but this side has no key"
                    ) from None
                raise
        if not auth.established:
            if not auth.hello_verifies(payload):
                raise _unverified(payload, limits, expecting_hello=True)
            message = decode_payload(payload[:-TAG_BYTES], limits)
            if isinstance(message, Hello):
                auth.check_peer_nonce(message.auth, message.seq)
                self._verified_hello = message
            return message
        if not auth.verifies(payload):
            raise _unverified(payload, limits, expecting_hello=False)
        message = decode_payload(payload[:-TAG_BYTES], limits)
        auth.accept_seq(message.seq)
        return message

    def error(self, code: str, reason: str, in_reply_to: int | None = None) -> Error:
        """A numbered Error message (reason cut to the protocol's bound)."""
        return Error(
            seq=self.next_seq(),
            in_reply_to=in_reply_to,
            code=code,
            reason=reason[:MAX_TEXT_CHARS],
        )

    def expected_robot_id(self, peer_role: str) -> int | None:
        """The ``robot_id`` a peer of ``peer_role`` must announce (None: not checked).

        ``accept_robot_id`` when given; else a robot (role ``robot``) requires its own id
        from a brain or control peer, so a brain for robot 4 cannot drive robot 3, while a
        vision service (which serves every robot) is not checked (PROTOCOL.md §6).
        """
        if self.accept_robot_id is not None:
            return self.accept_robot_id
        if self.role == "robot" and peer_role in ("brain", "control"):
            return self.robot_id
        return None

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
        expected = self.expected_robot_id(message.role)
        if expected is not None and message.robot_id != expected:
            return self.error(
                "out_of_range",
                f"robot_id {message.robot_id} does not match {expected}: this connection is "
                f"about robot {expected} (PROTOCOL.md §6)",
                in_reply_to=message.seq,
            )
        auth = self._auth
        if auth is not None:
            if message is not self._verified_hello or message.auth is None:
                return self.error(
                    AuthFailed.code,
                    "the Hello was not verified against the key (pass it through read())",
                    in_reply_to=message.seq,
                )
            auth.establish(message.role, message.auth, message.seq)
        self.peer = message
        return None


def error_for(session: Session, exc: ProtocolError) -> Error:
    """The Error answering a decoding failure (stable code, in_reply_to when seq was read)."""
    return session.error(exc.code, str(exc), in_reply_to=exc.seq)


def _looks_tagged_hello(payload: bytes | bytearray, limits: CodecLimits) -> bool:
    """True when ``payload`` is a Hello with a nonce followed by a tag (a keyed peer)."""
    if len(payload) <= TAG_BYTES:
        return False
    try:
        message = decode_payload(payload[:-TAG_BYTES], limits)
    except ProtocolError:
        return False
    return isinstance(message, Hello) and message.auth is not None


def _unverified(
    payload: bytes | bytearray, limits: CodecLimits, *, expecting_hello: bool
) -> ProtocolError:
    """The error for a payload whose tag does not verify, saying what it looks like.

    The payload is decoded as an untagged frame only to explain the refusal in the logs:
    an untagged Hello means the peer has no key (AuthRequired); an untagged Error is most
    likely the peer's refusal of us (kept in ``peer_error``, never acted upon).
    """
    what = "the peer's Hello" if expecting_hello else "a frame from the peer"
    try:
        plain = decode_payload(payload, limits)
    except ProtocolError:
        plain = None
    if isinstance(plain, Hello) and plain.auth is None:
        return AuthRequired(
            "this link requires the pre-shared key and the peer's Hello carries no "
            "authentication (is the key configured on the peer?)",
            seq=plain.seq,
        )
    if isinstance(plain, Error):
        return AuthFailed(
            f"{what} is an untagged Error: {plain.code}: {plain.reason}",
            seq=plain.seq,
            peer_error=plain,
        )
    if plain is not None:
        return AuthFailed(f"{what} ({plain.type} seq {plain.seq}) has no tag", seq=plain.seq)
    return AuthFailed(
        f"the tag of {what} does not verify (a different key, an altered frame, or a frame "
        "of another connection or direction)"
    )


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
