"""Authenticated UDP vision (PROTOCOL.md §9, "Datagrams"), sans-IO.

A UDP vision service sends the same frames to every subscriber, and on a multicast group to
the whole team at once, so there is no connection whose two nonces could key each
direction as on TCP. Instead:

- the vision service draws one 16-byte **stream nonce** ``n_V`` when it starts; every
  VisionFrame it sends is ``M || HMAC-SHA256(k_V, M)`` with the stream key
  ``k_V = HMAC-SHA256(K, STREAM_LABEL || "vision" || 0x00 || n_V)``, and its seqs count
  once for the whole stream;
- a robot learns ``n_V`` from the service's answer to its Hello datagram. The robot's Hello
  carries its own nonce ``n_R`` (tagged as on TCP); the answer is a Hello with
  ``auth = n_V`` tagged ``HMAC-SHA256(K, ANSWER_LABEL || n_R || M)``: bound to the robot's
  current nonce, so a recorded answer cannot bring back an older stream. Whenever the robot
  adopts a new stream nonce it draws a new ``n_R``, so answers to its older Hellos (and to
  any older stream) no longer verify;
- a frame is taken once: a window of :data:`REPLAY_WINDOW` seqs behind the newest accepts
  late (reordered) frames once each and refuses duplicates and anything older (UDP
  reorders and duplicates; TCP's strictly-increasing rule would drop good frames).

Failures raise :class:`AuthFailed`; on UDP nothing is answered, the datagram is dropped and
counted (PROTOCOL.md §7).
"""

from __future__ import annotations

import hashlib
import hmac

from protocol._auth import (
    MAX_SEQ_ADVANCE,
    NONCE_BYTES,
    TAG_BYTES,
    AuthFailed,
    _check_key,
    hello_tag,
    new_nonce,
)
from protocol._messages import MAX_SEQ

__all__ = [
    "ANSWER_LABEL",
    "REPLAY_WINDOW",
    "STREAM_LABEL",
    "ReplayWindow",
    "StreamPublisher",
    "StreamSubscriber",
    "answer_tag",
    "stream_key",
]

STREAM_LABEL = b"racbot/1 datagrams\x00"
"""Domain separation of the stream-key derivation (with K)."""
ANSWER_LABEL = b"racbot/1 answer\x00"
"""Domain separation of the tag of a vision service's answer to a Hello datagram (with K)."""
REPLAY_WINDOW = 64
"""Seqs behind the newest one that may still arrive (once each): at 60 frames/s, about a
second of reordering, far more than a radio link's."""
_SEQ_MODULUS = MAX_SEQ + 1


def stream_key(key: bytes, sender_role: str, stream_nonce: bytes) -> bytes:
    """k_V = HMAC-SHA256(K, STREAM_LABEL || role || 0x00 || n_V)."""
    if len(stream_nonce) != NONCE_BYTES:
        raise ValueError(f"a stream nonce is {NONCE_BYTES} bytes, got {len(stream_nonce)}")
    message = STREAM_LABEL + sender_role.encode("ascii") + b"\x00" + stream_nonce
    return hmac.new(key, message, hashlib.sha256).digest()


def answer_tag(key: bytes, subscriber_nonce: bytes, payload: bytes | bytearray) -> bytes:
    """Tag of the answer to a Hello datagram: HMAC-SHA256(K, ANSWER_LABEL || n_R || M)."""
    return hmac.new(key, ANSWER_LABEL + subscriber_nonce + bytes(payload), hashlib.sha256).digest()


def _split(data: bytes | bytearray | memoryview) -> tuple[bytes, bytes]:
    if len(data) <= TAG_BYTES:
        raise AuthFailed(f"a {len(data)}-byte payload cannot hold a {TAG_BYTES}-byte tag")
    raw = bytes(data)
    return raw[:-TAG_BYTES], raw[-TAG_BYTES:]


class ReplayWindow:
    """Anti-replay window over 32-bit seqs: each seq once, at most ``size`` behind the newest.

    ``d = (seq - newest) mod 2**32`` in 1 .. 2**31 - 1 is newer (taken, the window slides);
    otherwise the seq is ``2**32 - d`` behind: taken once if that is under ``size``. The
    total advance is bounded by 2**31 as on TCP, so an old seq never comes "after" again;
    the stream must then be re-keyed (a new stream nonce).
    """

    def __init__(self, size: int = REPLAY_WINDOW) -> None:
        if not 1 <= size <= 1024:
            raise ValueError(f"the window holds 1 .. 1024 seqs, got {size}")
        self.size = size
        self._newest: int | None = None
        self._seen = 0  # bit i: newest - i was taken
        self._advance = 0

    def accept(self, seq: int) -> None:
        """Take ``seq`` or raise AuthFailed (duplicate, too old, or past the stream's range)."""
        if self._newest is None:
            self._newest, self._seen = seq, 1
            return
        delta = (seq - self._newest) % _SEQ_MODULUS
        if 0 < delta < MAX_SEQ_ADVANCE:
            if self._advance + delta >= MAX_SEQ_ADVANCE:
                raise AuthFailed(f"seq {seq}: the stream has used its 2**31 seqs", seq=seq)
            self._advance += delta
            self._seen = ((self._seen << delta) | 1) & ((1 << self.size) - 1)
            self._newest = seq
            return
        behind = (_SEQ_MODULUS - delta) % _SEQ_MODULUS
        if behind >= self.size:
            raise AuthFailed(
                f"seq {seq} is {behind} behind the newest ({self._newest}): too old or replayed",
                seq=seq,
            )
        if self._seen >> behind & 1:
            raise AuthFailed(f"seq {seq} was already taken: a duplicate or a replay", seq=seq)
        self._seen |= 1 << behind


class StreamPublisher:
    """The vision service's side: one stream nonce, answers to Hellos, tagged frames."""

    def __init__(self, key: bytes, role: str = "vision", nonce: bytes | None = None) -> None:
        self._key = _check_key(bytes(key))
        self.role = role
        self.nonce = nonce if nonce is not None else new_nonce()
        if len(self.nonce) != NONCE_BYTES:
            raise ValueError(f"nonce must be {NONCE_BYTES} bytes, got {len(self.nonce)}")
        self._stream_key = stream_key(self._key, role, self.nonce)

    def open_hello(self, payload: bytes | bytearray | memoryview) -> bytes:
        """A subscriber's Hello map, its Hello tag checked (AuthFailed if it does not verify)."""
        body, tag = _split(payload)
        if not hmac.compare_digest(hello_tag(self._key, body), tag):
            raise AuthFailed("the Hello datagram's tag does not verify (another key?)")
        return body

    def seal_answer(self, payload: bytes, subscriber_nonce: bytes) -> bytes:
        """Our Hello (``auth`` = the stream nonce) answering a subscriber's nonce."""
        if len(subscriber_nonce) != NONCE_BYTES:
            raise AuthFailed(
                f"the subscriber's Hello.auth must be a {NONCE_BYTES}-byte nonce, "
                f"got {len(subscriber_nonce)} bytes"
            )
        return payload + answer_tag(self._key, subscriber_nonce, payload)

    def seal(self, payload: bytes) -> bytes:
        """A frame of the stream: the map followed by its stream-key tag."""
        return payload + hmac.new(self._stream_key, payload, hashlib.sha256).digest()


class StreamSubscriber:
    """The robot's side: its Hello nonce, the stream it adopted, the replay window."""

    def __init__(
        self,
        key: bytes,
        peer_role: str = "vision",
        window: int = REPLAY_WINDOW,
        nonce: bytes | None = None,
    ) -> None:
        self._key = _check_key(bytes(key))
        self.peer_role = peer_role
        self.window_size = window
        self.nonce = nonce if nonce is not None else new_nonce()
        if len(self.nonce) != NONCE_BYTES:
            raise ValueError(f"nonce must be {NONCE_BYTES} bytes, got {len(self.nonce)}")
        """Our current Hello nonce (changes every time a new stream is adopted)."""
        self.stream_nonce: bytes | None = None
        self._previous_nonce: bytes | None = None  # the nonce the adopted stream answered
        self._stream_key: bytes | None = None
        self._window = ReplayWindow(window)

    @property
    def keyed(self) -> bool:
        """True once a stream nonce was adopted: frames can be verified."""
        return self._stream_key is not None

    def seal_hello(self, payload: bytes) -> bytes:
        """Our Hello map (``auth`` must be :attr:`nonce`) followed by its Hello tag."""
        return payload + hello_tag(self._key, payload)

    def open_answer(self, payload: bytes | bytearray | memoryview) -> bytes:
        """The service's answer map, if bound to our current nonce; else AuthFailed."""
        body, tag = _split(payload)
        if not hmac.compare_digest(answer_tag(self._key, self.nonce, body), tag):
            raise AuthFailed(
                "the vision's answer does not verify: another key, or an answer to an older "
                "Hello of ours"
            )
        return body

    def adopt(self, stream_nonce: bytes | None) -> bool:
        """Key the stream from a verified answer's ``auth``; True if it is a new stream.

        A new stream resets the replay window and draws a new Hello nonce, so answers made
        for our earlier nonce (a recorded one, or the old stream's) are refused from now on.
        """
        if stream_nonce is None or len(stream_nonce) != NONCE_BYTES:
            size = "none" if stream_nonce is None else f"{len(stream_nonce)} bytes"
            raise AuthFailed(f"the answer's Hello.auth must be a {NONCE_BYTES}-byte nonce: {size}")
        if self.stream_nonce is not None and hmac.compare_digest(stream_nonce, self.stream_nonce):
            return False
        self.stream_nonce = stream_nonce
        self._stream_key = stream_key(self._key, self.peer_role, stream_nonce)
        self._window = ReplayWindow(self.window_size)
        self._previous_nonce, self.nonce = self.nonce, new_nonce()
        return True

    def open_repeated_answer(self, payload: bytes | bytearray | memoryview) -> bytes:
        """An answer bound to the nonce the adopted stream answered; else AuthFailed.

        A Hello sent twice before its answer came back is answered twice; the second answer
        arrives after :meth:`adopt` drew a new nonce. The caller drops it if its ``auth`` is
        the adopted stream (nothing new), and refuses it otherwise: an answer to an older
        nonce must never bring in another stream.
        """
        body, tag = _split(payload)
        previous = self._previous_nonce
        if previous is None or not hmac.compare_digest(answer_tag(self._key, previous, body), tag):
            raise AuthFailed("not an answer to the Hello the adopted stream answered")
        return body

    def open(self, payload: bytes | bytearray | memoryview) -> bytes:
        """A frame's map if its tag verifies under the stream key; else AuthFailed.

        Call :meth:`accept_seq` with the decoded seq before acting on the message.
        """
        if self._stream_key is None:
            raise AuthFailed("a frame before the vision's answer: no stream key yet")
        body, tag = _split(payload)
        if not hmac.compare_digest(hmac.new(self._stream_key, body, hashlib.sha256).digest(), tag):
            raise AuthFailed("the frame's tag does not verify under the stream key")
        return body

    def accept_seq(self, seq: int) -> None:
        """The replay window's verdict on a verified frame's seq (AuthFailed if replayed)."""
        self._window.accept(seq)
