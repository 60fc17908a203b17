"""Sans-IO codec: bytes in, validated messages out, and back. No sockets, no clocks.

Goals, in order: never raise anything but a ``ProtocolError``; never buffer without bound;
never lose, duplicate or reorder a valid message; be fast enough that decoding is not what
limits the robot (>= 100k SetVelocity frames/s on one core).

Plan for a stream: ``FrameDecoder.feed(data)`` appends to one buffer; ``next_message()``
returns the next complete message, None until enough bytes have arrived, or raises the error
of the one bad frame it just consumed (so the caller can answer it and call again). The length
prefix is checked the moment its four bytes are in, so an oversized frame is refused before
any of its payload is stored.

Worst case (DoS): a peer that sends only partial frames holds at most
``4 + max_frame_bytes`` bytes here, plus the chunk being fed; a peer that sends complete
frames costs one msgpack unpack and one pydantic validation each, bounded by the frame size.
msgpack is told the longest list and map a message can hold, so a frame of one-byte items
(65 000 empty maps in 64 KiB took 35 ms to build, 16 M of them in the largest configurable
frame 1.2 GB) is refused at its header, before anything is allocated.
The caller must drain ``next_message()`` after each ``feed()``; then the buffer never holds
more than one partial frame plus one transport read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import msgpack
from pydantic import ValidationError

from protocol._errors import (
    DecoderClosed,
    FrameTooLarge,
    MalformedPayload,
    MissingField,
    NonFiniteNumber,
    NotAMap,
    OutOfRange,
    ProtocolError,
    TooManyItems,
    TruncatedFrame,
    UnknownField,
    UnknownMessageType,
    UnsupportedVersion,
    ValidationFailed,
    WrongType,
)
from protocol._messages import (
    MAX_COUNTERS,
    MAX_LIST_ITEMS,
    MAX_SEQ,
    MAX_WAYPOINTS_HARD,
    MESSAGE_ADAPTER,
    PROTOCOL_VERSION,
    Message,
    _Wire,
)

HEADER_BYTES = 4
"""Length prefix: unsigned 32-bit big-endian count of the payload bytes that follow."""
DEFAULT_MAX_FRAME_BYTES = 64 * 1024
DEFAULT_MAX_WAYPOINTS = 256

_HEADER = struct.Struct(">I")
_COMPACT_THRESHOLD_BYTES = 64 * 1024
"""Consumed bytes are dropped from the buffer's front once this many have accumulated."""
_MAX_ECHO_CHARS = 60
"""How much of an offending value an error message repeats back."""
_IDENTIFY_PREFIX_BYTES = 512
"""How much of a refused payload is searched for its ``type`` and ``seq``."""
MAX_MAP_ITEMS = MAX_COUNTERS
"""Longest msgpack map of any message (Status ``counters``: 256, PROTOCOL.md §4; a message
itself has at most 24 fields, and a newer report's extra keys, ignored, must fit too). msgpack
refuses a longer map header before building anything."""


@dataclass(frozen=True, slots=True)
class CodecLimits:
    """Bounds the decoder enforces; the daemon fills them from its configuration."""

    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    """Largest payload accepted or produced, excluding the 4-byte prefix [bytes]."""
    max_waypoints: int = DEFAULT_MAX_WAYPOINTS
    """Longest SetTrajectory accepted (at most the schema's hard cap of 4096)."""

    @property
    def max_array_items(self) -> int:
        """Longest msgpack array of any message: the waypoint cap, or the 64 of the small
        lists. msgpack refuses a longer array header before building a single item, so a
        frame of a million one-byte items costs nothing (DoS bound, see the module)."""
        return max(self.max_waypoints, MAX_LIST_ITEMS)

    def __post_init__(self) -> None:
        if not 16 <= self.max_frame_bytes <= 2**32 - 1:
            raise ValueError(
                f"max_frame_bytes must be in [16, 2**32 - 1], got {self.max_frame_bytes}"
            )
        if not 1 <= self.max_waypoints <= MAX_WAYPOINTS_HARD:
            raise ValueError(
                f"max_waypoints must be in [1, {MAX_WAYPOINTS_HARD}], got {self.max_waypoints}"
            )


DEFAULT_LIMITS = CodecLimits()


# --- encoding -------------------------------------------------------------------------------


def encode_payload(message: _Wire, limits: CodecLimits = DEFAULT_LIMITS) -> bytes:
    """Return the msgpack map of ``message``: keys in declaration order, None fields omitted.

    Floats are always float64, integers take msgpack's shortest form, ``bytes`` are bin.
    Raises FrameTooLarge when the payload would exceed ``limits.max_frame_bytes``.
    """
    payload: bytes = msgpack.packb(message.model_dump(exclude_none=True), use_bin_type=True)
    if len(payload) > limits.max_frame_bytes:
        raise FrameTooLarge(
            f"encoded payload is {len(payload)} bytes, limit is {limits.max_frame_bytes}",
            seq=getattr(message, "seq", None),
            message_type=getattr(message, "type", None),
        )
    return payload


def encode_frame(message: _Wire, limits: CodecLimits = DEFAULT_LIMITS) -> bytes:
    """Return ``message`` as one stream frame (and one UDP datagram): prefix + payload."""
    payload = encode_payload(message, limits)
    return _HEADER.pack(len(payload)) + payload


def frame_of(payload: bytes, limits: CodecLimits = DEFAULT_LIMITS) -> bytes:
    """Prefix ``payload`` (already encoded, a tag included) with its length: one frame.

    Raises FrameTooLarge beyond ``limits.max_frame_bytes`` (which bounds the prefix's value).
    """
    if len(payload) > limits.max_frame_bytes:
        raise FrameTooLarge(
            f"frame payload is {len(payload)} bytes, limit is {limits.max_frame_bytes}"
        )
    return _HEADER.pack(len(payload)) + payload


# --- decoding one payload -------------------------------------------------------------------

# pydantic error type -> our error class. Anything not listed is a type mismatch.
_PYDANTIC_ERROR_CLASSES: dict[str, type[ValidationFailed]] = {
    "missing": MissingField,
    "union_tag_not_found": MissingField,
    "union_tag_invalid": UnknownMessageType,
    "extra_forbidden": UnknownField,
    "finite_number": NonFiniteNumber,
    "greater_than": OutOfRange,
    "greater_than_equal": OutOfRange,
    "less_than": OutOfRange,
    "less_than_equal": OutOfRange,
    "literal_error": OutOfRange,
    "string_too_long": OutOfRange,
    "string_too_short": OutOfRange,
    "bytes_too_long": OutOfRange,
    "too_long": TooManyItems,
    "too_short": TooManyItems,
}


def _echo(value: object) -> str:
    """A short repr of an offending value for an error message."""
    text = repr(value)
    return text if len(text) <= _MAX_ECHO_CHARS else text[: _MAX_ECHO_CHARS - 3] + "..."


def _identify(obj: dict[Any, Any]) -> tuple[str | None, int | None]:
    """Best-effort ``type`` and ``seq`` of a map, for error reports (never raises)."""
    raw_type = obj.get("type")
    message_type = raw_type[:64] if isinstance(raw_type, str) else None
    raw_seq = obj.get("seq")
    seq = raw_seq if type(raw_seq) is int and 0 <= raw_seq <= MAX_SEQ else None
    return message_type, seq


def _identify_prefix(payload: bytes | bytearray) -> tuple[str | None, int | None]:
    """Best-effort ``type`` and ``seq`` from the leading entries of a payload that failed
    to unpack as a whole (the reference sender writes them first); never raises."""
    unpacker = msgpack.Unpacker(
        raw=False, max_array_len=MAX_MAP_ITEMS, max_map_len=MAX_MAP_ITEMS, max_buffer_size=0
    )
    found: dict[Any, Any] = {}
    try:
        unpacker.feed(payload[:_IDENTIFY_PREFIX_BYTES])
        for _ in range(min(unpacker.read_map_header(), MAX_MAP_ITEMS)):
            key = unpacker.unpack()
            value = unpacker.unpack()
            if key in ("type", "seq"):
                found[key] = value
    except Exception:  # whatever follows the entries read so far is not ours to judge here
        pass
    return _identify(found)


def _precedence(kind: str) -> int:
    """Rank of a pydantic problem in PROTOCOL.md §7's order (lower wins): the ``type`` key,
    then an unknown key, then a missing one, then any other (wire order among those)."""
    if kind in ("union_tag_not_found", "union_tag_invalid"):
        return 0
    if kind == "extra_forbidden":
        return 1
    if kind == "missing":
        return 2
    return 3


def _translate(exc: ValidationError, message_type: str | None, seq: int | None) -> ProtocolError:
    """Turn pydantic's report into the one ProtocolError subclass its problems map to.

    Several problems: the first of the highest precedence (PROTOCOL.md §7), so that a typo
    (``speed`` for ``speed_mps``: one unknown key and one missing) is ``unknown_field``.
    """
    problems = exc.errors(include_url=False)
    first = min(problems, key=lambda problem: _precedence(problem["type"]))  # stable: first
    kind = first["type"]
    error_class = _PYDANTIC_ERROR_CLASSES.get(kind, WrongType)
    location = first["loc"]
    if kind in ("union_tag_not_found", "union_tag_invalid"):
        field = "type"
    else:
        # loc starts with the union tag ("SetVelocity", ...) when the tag was valid.
        field = ".".join(str(part) for part in location[1:]) or None
    reason = first["msg"]
    if kind == "union_tag_invalid":
        reason = f"unknown message type {_echo(message_type)}"
    elif kind not in ("missing", "union_tag_not_found"):
        reason = f"{reason}, got {_echo(first['input'])}"
    if len(problems) > 1:
        reason += f" (and {len(problems) - 1} more problem(s))"
    return error_class(reason, seq=seq, message_type=message_type, field=field)


def decode_payload(payload: bytes | bytearray, limits: CodecLimits = DEFAULT_LIMITS) -> Message:
    """Decode and validate one frame's payload (without its prefix) into a message.

    Raises exactly one ProtocolError subclass for any bad input; none of them is fatal, since
    the frame boundary is already known.
    """
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_array_len=limits.max_array_items,
            max_map_len=MAX_MAP_ITEMS,
        )
    except ValueError as exc:
        if "exceeds max_" in str(exc):  # a list or map header over the bound: nothing built
            message_type, seq = _identify_prefix(payload)
            raise TooManyItems(
                f"a list or map announces more items than any message holds: {exc}",
                seq=seq,
                message_type=message_type,
            ) from None
        raise MalformedPayload(f"payload is not one msgpack object: {exc}") from None
    except Exception as exc:  # msgpack raises several unrelated types; all mean "bad bytes"
        raise MalformedPayload(f"payload is not one msgpack object: {exc}") from None
    if not isinstance(obj, dict):
        raise NotAMap(f"top-level msgpack object is a {type(obj).__name__}, not a map")
    message_type, seq = _identify(obj)
    _check_type_and_version(obj, message_type, seq)
    if message_type == "SetTrajectory":
        waypoints = obj.get("waypoints")
        if isinstance(waypoints, list) and len(waypoints) > limits.max_waypoints:
            raise TooManyItems(
                f"{len(waypoints)} waypoints, this robot accepts at most {limits.max_waypoints}",
                seq=seq,
                message_type=message_type,
                field="waypoints",
            )
    try:
        return MESSAGE_ADAPTER.validate_python(obj)
    except ValidationError as exc:
        raise _translate(exc, message_type, seq) from None


def _check_type_and_version(obj: dict[Any, Any], message_type: str | None, seq: int | None) -> None:
    """The checks that come before the schema's (PROTOCOL.md §7, order of problems): a
    ``type`` that is not a string is ``wrong_type`` (not an unknown name); a Hello whose
    ``version`` is an integer other than ours is ``unsupported_version`` whatever else it
    holds (a newer version's Hello may have other fields: its peer must still learn why)."""
    raw_type = obj.get("type")
    if "type" in obj and not isinstance(raw_type, str):  # nil too: ``type`` is required
        raise WrongType(
            f"type must be a string naming the message, got {type(raw_type).__name__} "
            f"{_echo(raw_type)}",
            seq=seq,
            field="type",
        )
    if message_type == "Hello":
        version = obj.get("version")
        if type(version) is int and version != PROTOCOL_VERSION:
            raise UnsupportedVersion(
                f"peer speaks protocol version {_echo(version)}, this side speaks "
                f"{PROTOCOL_VERSION}",
                seq=seq,
                message_type="Hello",
                field="version",
            )


def decode_datagram(datagram: bytes, limits: CodecLimits = DEFAULT_LIMITS) -> Message:
    """Decode one UDP datagram, which must hold exactly one frame, prefix included.

    The prefix lets a receiver tell a datagram the kernel truncated (TruncatedFrame) from a
    whole one. No error here is fatal to the socket: drop the datagram and count it.
    """
    return decode_payload(datagram_payload(datagram, limits), limits)


def datagram_payload(datagram: bytes, limits: CodecLimits = DEFAULT_LIMITS) -> memoryview:
    """The payload of one UDP datagram's frame (tag included), after the prefix checks.

    Raises TruncatedFrame, FrameTooLarge or MalformedPayload (trailing bytes), as
    :func:`decode_datagram`; an authenticated receiver verifies the payload before decoding it.
    """
    if len(datagram) < HEADER_BYTES:
        raise TruncatedFrame(f"datagram of {len(datagram)} bytes has no complete length prefix")
    (length,) = _HEADER.unpack_from(datagram, 0)
    if length > limits.max_frame_bytes:
        raise FrameTooLarge(f"frame announces {length} bytes, limit is {limits.max_frame_bytes}")
    available = len(datagram) - HEADER_BYTES
    if length > available:
        raise TruncatedFrame(f"frame announces {length} bytes, datagram holds {available}")
    if length < available:
        raise MalformedPayload(
            f"datagram holds {available - length} bytes after its {length}-byte frame"
        )
    return memoryview(datagram)[HEADER_BYTES:]


# --- decoding a stream ----------------------------------------------------------------------


class FrameDecoder:
    """Incremental decoder of a stream of length-prefixed frames (TCP, Unix socket).

    Usage::

        decoder.feed(data)
        while True:
            try:
                message = decoder.next_message()
            except ProtocolError as exc:
                if exc.fatal: close the stream; break
                answer with Error(in_reply_to=exc.seq, code=exc.code); continue
            if message is None: break   # wait for more bytes
            handle(message)
    """

    __slots__ = ("_buffer", "_closed_by", "_limits", "_position")

    def __init__(self, limits: CodecLimits = DEFAULT_LIMITS) -> None:
        self._limits = limits
        self._buffer = bytearray()
        self._position = 0  # start of the first unconsumed byte in _buffer
        self._closed_by: ProtocolError | None = None

    @property
    def buffered_bytes(self) -> int:
        """Bytes received but not yet consumed as a frame."""
        return len(self._buffer) - self._position

    @property
    def closed(self) -> bool:
        """True after a fatal error or end of stream; the decoder accepts nothing more."""
        return self._closed_by is not None

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes. Raises DecoderClosed after a fatal error or end of stream."""
        if self._closed_by is not None:
            raise DecoderClosed(f"decoder is closed ({self._closed_by.code})")
        self._buffer += data

    def next_message(self) -> Message | None:
        """Return the next message, None until a whole frame is buffered, or raise its error.

        A non-fatal error consumes its frame: call again for the next one. A fatal error
        (FrameTooLarge) closes the decoder.
        """
        payload = self.next_payload()
        return None if payload is None else decode_payload(payload, self._limits)

    def next_payload(self) -> bytearray | None:
        """Return the next frame's payload bytes undecoded (None until a whole frame is in).

        For a layer that must see the bytes before they are parsed (authentication,
        PROTOCOL.md §9); raises only FrameTooLarge (fatal) or DecoderClosed.
        """
        if self._closed_by is not None:
            raise DecoderClosed(f"decoder is closed ({self._closed_by.code})")
        buffer = self._buffer
        start = self._position
        available = len(buffer) - start
        if available < HEADER_BYTES:
            self._compact()
            return None
        (length,) = _HEADER.unpack_from(buffer, start)
        if length > self._limits.max_frame_bytes:
            error = FrameTooLarge(
                f"frame announces {length} bytes, limit is {self._limits.max_frame_bytes}"
            )
            self._close(error)
            raise error
        end = start + HEADER_BYTES + length
        if end > len(buffer):
            self._compact()
            return None
        self._position = end
        return buffer[start + HEADER_BYTES : end]

    def end_of_stream(self) -> None:
        """Tell the decoder the peer closed; raises TruncatedFrame if a partial frame remains.

        Call it only after draining ``next_message()``.
        """
        if self._closed_by is not None:
            return
        leftover = self.buffered_bytes
        if leftover:
            error = TruncatedFrame(f"stream ended with {leftover} bytes of an incomplete frame")
            self._close(error)
            raise error
        self._close(DecoderClosed("end of stream"))

    def _compact(self) -> None:
        """Drop consumed bytes once enough have piled up (amortised O(1) per byte)."""
        if self._position >= _COMPACT_THRESHOLD_BYTES or self._position == len(self._buffer):
            del self._buffer[: self._position]
            self._position = 0

    def _close(self, error: ProtocolError) -> None:
        self._closed_by = error
        self._buffer = bytearray()
        self._position = 0
