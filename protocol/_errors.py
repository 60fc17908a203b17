"""The protocol's error taxonomy: one class per kind of bad input, each with a stable code.

Every failure the codec can meet is one of these classes and nothing else, so a transport can
answer it mechanically:

- ``fatal`` errors break the framing (the receiver no longer knows where the next frame starts):
  the stream must be closed. On UDP, where each datagram stands alone, no error is fatal to the
  socket; the datagram is dropped.
- non-fatal errors concern one well-framed message: the receiver answers with an ``Error``
  message carrying ``code`` (and ``in_reply_to`` = ``seq`` when it could be read), and the
  stream goes on.

The ``code`` strings are part of the wire spec (``PROTOCOL.md``); never rename one.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class of every error the codec raises.

    Attributes:
        code: stable machine-readable code, sent in ``Error.code``.
        fatal: True when the stream's framing is lost and the connection must be closed.
        seq: the offending message's sequence number when it could be read, else None.
        message_type: the offending message's ``type`` when it could be read, else None.
        field: dotted path of the offending field (``"waypoints.3.x_m"``), or None.
    """

    code = "protocol_error"
    fatal = False

    def __init__(
        self,
        reason: str,
        *,
        seq: int | None = None,
        message_type: str | None = None,
        field: str | None = None,
    ) -> None:
        super().__init__(reason)
        self.reason = reason
        self.seq = seq
        self.message_type = message_type
        self.field = field

    def __str__(self) -> str:
        where = []
        if self.message_type is not None:
            where.append(self.message_type)
        if self.seq is not None:
            where.append(f"seq {self.seq}")
        if self.field is not None:
            where.append(f"field {self.field!r}")
        prefix = f"{self.code} ({', '.join(where)})" if where else self.code
        return f"{prefix}: {self.reason}"


# --- framing: the stream cannot go on -------------------------------------------------------


class FramingError(ProtocolError):
    """The byte stream's framing is broken; close the connection."""

    code = "framing_error"
    fatal = True


class FrameTooLarge(FramingError):
    """A length prefix announces more bytes than the configured maximum frame size."""

    code = "frame_too_large"


class TruncatedFrame(FramingError):
    """The stream ended (or a datagram stopped) inside a frame."""

    code = "truncated_frame"


class DecoderClosed(FramingError):
    """The decoder was used after a fatal error or after end of stream."""

    code = "decoder_closed"


# --- one well-framed message is bad: answer with Error, go on -------------------------------


class PayloadError(ProtocolError):
    """The frame's payload is not a single msgpack map of known shape."""

    code = "payload_error"


class MalformedPayload(PayloadError):
    """The payload is not valid msgpack, or holds more than one object, or trailing bytes."""

    code = "malformed_payload"


class NotAMap(PayloadError):
    """The payload is valid msgpack but its top-level object is not a map."""

    code = "not_a_map"


class ValidationFailed(ProtocolError):
    """A well-formed map failed the message schema. Subclasses say how."""

    code = "invalid_message"


class UnknownMessageType(ValidationFailed):
    """The ``type`` field names no message of this protocol version."""

    code = "unknown_type"


class MissingField(ValidationFailed):
    """A required field (``type`` included) is absent."""

    code = "missing_field"


class UnknownField(ValidationFailed):
    """The map holds a key the message does not define (typos are caught, never ignored)."""

    code = "unknown_field"


class WrongType(ValidationFailed):
    """A field holds a value of the wrong msgpack type (a string for a float, say)."""

    code = "wrong_type"


class NonFiniteNumber(ValidationFailed):
    """A float field holds NaN or an infinity."""

    code = "non_finite"


class OutOfRange(ValidationFailed):
    """A number lies outside its documented range, or a string is not one of its values."""

    code = "out_of_range"


class TooManyItems(ValidationFailed):
    """A list (waypoints, observations) is longer than its bound, or shorter than its minimum."""

    code = "too_many_items"


class UnsupportedVersion(ValidationFailed):
    """A ``Hello`` announces a protocol version this implementation does not speak."""

    code = "unsupported_version"


ALL_ERROR_CLASSES: tuple[type[ProtocolError], ...] = (
    FrameTooLarge,
    TruncatedFrame,
    DecoderClosed,
    MalformedPayload,
    NotAMap,
    UnknownMessageType,
    MissingField,
    UnknownField,
    WrongType,
    NonFiniteNumber,
    OutOfRange,
    TooManyItems,
    UnsupportedVersion,
)
"""Every concrete error class; the codes of these are the complete list in PROTOCOL.md."""
