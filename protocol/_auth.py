"""Pre-shared-key authentication of a stream link (PROTOCOL.md §9), sans-IO.

Goal: on a link where both peers hold the same secret key K, a frame is acted on only if it
was made by a holder of K *for this connection, in this direction, and not before*; nothing
else reaches the message handlers. Confidentiality is not a goal (frames stay readable).

Plan, per connection:

- each side's Hello carries a fresh 16-byte random nonce (``Hello.auth``) and ends with a
  32-byte tag ``HMAC-SHA256(K, HELLO_LABEL || M)`` over its msgpack map M;
- once both Hellos are in, each direction has its own frame key
  ``k_S = HMAC-SHA256(K, FRAME_LABEL || role_S || 0x00 || nonce_S || nonce_peer)``: a frame
  of another connection (other nonces) or of the other direction (other role, nonce order)
  does not verify;
- every later frame is ``M || HMAC-SHA256(k_S, M)``; M holds the message's ``seq``, so the
  tag binds it, and a receiver takes a seq only if it comes strictly after the last one
  (serial-number arithmetic, gaps allowed): a replay or a reordering is refused.

The tag is a trailer inside the frame (the length prefix counts it), not a field of the map:
it covers the exact bytes sent, so no canonical msgpack encoding is needed in any language,
no message's schema changes, and a frame is authenticated before it is parsed.

Worst case (DoS): a peer without the key costs one HMAC and, to explain the refusal, one
decode of its first frame; every failure is fatal to the connection. Tags are compared with
:func:`hmac.compare_digest` (constant time).

:class:`LinkAuth` is one side's state; :class:`protocol.Session` drives it (``frame`` /
``read``), so every peer of the project shares this code. :func:`load_key_file` reads a key
file and refuses one that other users could read.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from protocol._errors import ProtocolError
from protocol._messages import MAX_SEQ, Error

__all__ = [
    "AUTH_ERROR_CLASSES",
    "AUTH_ERROR_CODES",
    "AUTH_FAILED",
    "AUTH_REQUIRED",
    "FRAME_LABEL",
    "HELLO_LABEL",
    "KEY_MIN_BYTES",
    "MAX_SEQ_ADVANCE",
    "NONCE_BYTES",
    "TAG_BYTES",
    "AuthError",
    "AuthFailed",
    "AuthRequired",
    "KeyFileError",
    "LinkAuth",
    "frame_key",
    "frame_tag",
    "hello_tag",
    "load_key_file",
    "new_nonce",
    "parse_key",
    "write_key_file",
]

NONCE_BYTES = 16
"""Size of ``Hello.auth``, the per-connection nonce (128 random bits: never repeats)."""
TAG_BYTES = 32
"""Size of the trailer: a full HMAC-SHA256 (no truncation)."""
KEY_MIN_BYTES = 32
"""Shortest key accepted: 256 bits, the size of SHA-256's output (``openssl rand -hex 32``)."""
MAX_KEY_FILE_BYTES = 4096
"""A key file longer than this is not a key file (bounded read)."""
HELLO_LABEL = b"racbot/1 hello\x00"
"""Domain separation of Hello tags (computed with K itself)."""
FRAME_LABEL = b"racbot/1 frames\x00"
"""Domain separation of the frame-key derivation (also with K)."""
MAX_SEQ_ADVANCE = 2**31
"""A connection's seqs may advance less than this in total from the peer's Hello: beyond, an
old frame's seq would come "after" again (24 days at 1 kHz); the peer must reconnect."""
_SEQ_MODULUS = MAX_SEQ + 1

AUTH_REQUIRED = "auth_required"
AUTH_FAILED = "auth_failed"


# --- errors -----------------------------------------------------------------------------------


class AuthError(ProtocolError):
    """A frame failed authentication. Always fatal: send the Error, then close."""

    code = "auth_error"
    fatal = True


class AuthRequired(AuthError):
    """This side has a key and the peer's Hello carries no authentication (no key there)."""

    code = AUTH_REQUIRED


class AuthFailed(AuthError):
    """A tag does not verify, a nonce is bad, or a seq is replayed or out of order.

    ``peer_error`` is set when the unverifiable frame reads as an untagged ``Error`` (most
    often the peer's refusal of our Hello): for logs only, never to act on.
    """

    code = AUTH_FAILED

    def __init__(
        self, reason: str, *, seq: int | None = None, peer_error: Error | None = None
    ) -> None:
        super().__init__(reason, seq=seq)
        self.peer_error = peer_error


AUTH_ERROR_CLASSES: tuple[type[AuthError], ...] = (AuthRequired, AuthFailed)
"""The authentication error classes (listed in PROTOCOL.md §9, not among the codec's)."""
AUTH_ERROR_CODES = frozenset(cls.code for cls in AUTH_ERROR_CLASSES)


# --- primitives -------------------------------------------------------------------------------


def new_nonce() -> bytes:
    """A fresh connection nonce from the OS's CSPRNG."""
    return secrets.token_bytes(NONCE_BYTES)


def hello_tag(key: bytes, payload: bytes | bytearray) -> bytes:
    """Tag of a Hello's msgpack map: HMAC-SHA256(K, HELLO_LABEL || M)."""
    return hmac.new(key, HELLO_LABEL + bytes(payload), hashlib.sha256).digest()


def frame_key(key: bytes, sender_role: str, sender_nonce: bytes, receiver_nonce: bytes) -> bytes:
    """The key of one direction: HMAC-SHA256(K, FRAME_LABEL || role || 0 || n_S || n_R)."""
    if len(sender_nonce) != NONCE_BYTES or len(receiver_nonce) != NONCE_BYTES:
        raise ValueError(f"nonces must be {NONCE_BYTES} bytes")
    message = FRAME_LABEL + sender_role.encode("ascii") + b"\x00" + sender_nonce + receiver_nonce
    return hmac.new(key, message, hashlib.sha256).digest()


def frame_tag(direction_key: bytes, payload: bytes | bytearray) -> bytes:
    """Tag of a frame after the Hellos: HMAC-SHA256(k_S, M)."""
    return hmac.new(direction_key, payload, hashlib.sha256).digest()


def _check_key(key: bytes) -> bytes:
    if len(key) < KEY_MIN_BYTES:
        raise ValueError(f"the key is {len(key)} bytes, at least {KEY_MIN_BYTES} are needed")
    return key


# --- one side of one connection ---------------------------------------------------------------


class LinkAuth:
    """One side's authentication state on one connection (driven by ``protocol.Session``).

    ``seal_hello`` / ``open_hello`` handle the Hellos (tag with K); :meth:`establish` derives
    both directions' keys from the two nonces once the peer's Hello was accepted; ``seal`` /
    ``open`` handle every later frame and :meth:`accept_seq` the replay rule. Methods that
    refuse raise :class:`AuthFailed` and leave the state unchanged.
    """

    def __init__(self, key: bytes, role: str, nonce: bytes | None = None) -> None:
        self._key = _check_key(bytes(key))
        self.role = role
        self.nonce = nonce if nonce is not None else new_nonce()
        if len(self.nonce) != NONCE_BYTES:
            raise ValueError(f"nonce must be {NONCE_BYTES} bytes, got {len(self.nonce)}")
        self._send_key: bytes | None = None
        self._receive_key: bytes | None = None
        self._last_seq = 0
        self._advance = 0

    @property
    def established(self) -> bool:
        """True once both directions' keys exist (the peer's Hello was accepted)."""
        return self._send_key is not None

    def seal_hello(self, payload: bytes) -> bytes:
        """Our Hello's map followed by its tag."""
        return payload + hello_tag(self._key, payload)

    def hello_verifies(self, data: bytes | bytearray) -> bool:
        """True when ``data`` is a map followed by a valid Hello tag."""
        if len(data) <= TAG_BYTES:
            return False
        body, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
        return hmac.compare_digest(hello_tag(self._key, body), bytes(tag))

    def check_peer_nonce(self, nonce: bytes | None, seq: int) -> None:
        """Refuse a missing, ill-sized or reflected (equal to ours) peer nonce."""
        if nonce is None or len(nonce) != NONCE_BYTES:
            size = "none" if nonce is None else f"{len(nonce)} bytes"
            raise AuthFailed(
                f"the peer's Hello.auth must be a {NONCE_BYTES}-byte nonce, got {size}",
                seq=seq,
            )
        if hmac.compare_digest(nonce, self.nonce):
            raise AuthFailed("the peer's Hello carries our own nonce (a reflected Hello)", seq=seq)

    def establish(self, peer_role: str, peer_nonce: bytes, peer_hello_seq: int) -> None:
        """Derive both frame keys; the peer's Hello seq is the first ``last`` seq."""
        self._send_key = frame_key(self._key, self.role, self.nonce, peer_nonce)
        self._receive_key = frame_key(self._key, peer_role, peer_nonce, self.nonce)
        self._last_seq = peer_hello_seq
        self._advance = 0

    def seal(self, payload: bytes) -> bytes:
        """A later frame's map followed by its tag (our direction's key)."""
        if self._send_key is None:
            raise RuntimeError("seal() before the peer's Hello was accepted")
        return payload + frame_tag(self._send_key, payload)

    def verifies(self, data: bytes | bytearray) -> bool:
        """True when ``data`` is a map followed by a valid tag of the peer's direction."""
        if self._receive_key is None:
            raise RuntimeError("open() before the peer's Hello was accepted")
        if len(data) <= TAG_BYTES:
            return False
        body, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
        return hmac.compare_digest(frame_tag(self._receive_key, body), bytes(tag))

    def accept_seq(self, seq: int) -> None:
        """Take ``seq`` if it comes strictly after the last one taken; else AuthFailed.

        ``d = (seq - last) mod 2**32`` must be in [1, 2**31) (gaps allowed: a sender may drop
        queued frames), and the connection's total advance must stay below MAX_SEQ_ADVANCE.
        """
        delta = (seq - self._last_seq) % _SEQ_MODULUS
        if delta == 0 or delta >= MAX_SEQ_ADVANCE:
            raise AuthFailed(
                f"seq {seq} does not come after {self._last_seq}: replayed or out of order",
                seq=seq,
            )
        if self._advance + delta >= MAX_SEQ_ADVANCE:
            raise AuthFailed(
                f"seq {seq}: this connection has used its 2**31 seqs; reconnect (new nonces)",
                seq=seq,
            )
        self._last_seq = seq
        self._advance += delta


# --- key files --------------------------------------------------------------------------------


class KeyFileError(OSError):
    """The key file cannot be used: missing, unreadable, open to other users, or not a key."""


def parse_key(text: str) -> bytes:
    """The key written in a key file: hexadecimal digits, whitespace ignored."""
    digits = "".join(text.split())
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise ValueError(
            "the key must be written as hexadecimal digits (e.g. `openssl rand -hex 32`)"
        ) from None
    return _check_key(key)


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a pre-shared key; raise KeyFileError saying what is wrong and how to fix it.

    The file must be a regular file that other users can neither read nor write (mode 0600,
    or 0640 with a group for the operators), holding at least KEY_MIN_BYTES as hex.
    """
    name = os.fspath(path)
    try:
        # O_NONBLOCK: a FIFO put in the key file's place must not hang the start.
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            os.close(fd)
            raise KeyFileError(f"key file {name} is not a regular file")
        with open(fd, "rb") as handle:
            mode = stat.S_IMODE(info.st_mode)
            if mode & (stat.S_IROTH | stat.S_IWOTH):
                raise KeyFileError(
                    f"key file {name} has mode {mode:04o}: other users can read or change the "
                    f"key; run `chmod 600 {name}` (or 640 with a group for racbotctl users)"
                )
            data = handle.read(MAX_KEY_FILE_BYTES + 1)
    except KeyFileError:
        raise
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {name}: {exc.strerror or exc}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"key file {name} is longer than {MAX_KEY_FILE_BYTES} bytes")
    try:
        return parse_key(data.decode("ascii"))
    except (UnicodeDecodeError, ValueError) as exc:
        reason = "it is not ASCII text" if isinstance(exc, UnicodeDecodeError) else str(exc)
        raise KeyFileError(f"key file {name}: {reason}") from None


def write_key_file(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Create a key file (mode 0600) holding ``key`` or a fresh random one; returns the key."""
    key = _check_key(key) if key is not None else secrets.token_bytes(KEY_MIN_BYTES)
    target = Path(path)
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return key
