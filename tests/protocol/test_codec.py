"""Codec behaviour: round trips, and each class of bad input -> its own ProtocolError."""

from __future__ import annotations

import math
import struct

import msgpack
import pytest

import protocol as p
from protocol.vectors import EXAMPLES


def frame_of(obj: object) -> bytes:
    """Frame an arbitrary msgpack-able object, bypassing the schema (to build bad input)."""
    payload = msgpack.packb(obj, use_bin_type=True)
    return struct.pack(">I", len(payload)) + payload


def decode_one(data: bytes, limits: p.CodecLimits = p.DEFAULT_LIMITS) -> p.Message | None:
    decoder = p.FrameDecoder(limits)
    decoder.feed(data)
    return decoder.next_message()


VALID_VELOCITY = {
    "type": "SetVelocity",
    "seq": 7,
    "stamp_s": 1.0,
    "angle_rad": 0.5,
    "speed_mps": 0.3,
}


def with_fields(**changes: object) -> dict[str, object]:
    return {**VALID_VELOCITY, **changes}


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: m.type)
def test_every_message_round_trips_over_stream_and_datagram(message):
    frame = p.encode_frame(message)
    assert decode_one(frame) == message
    assert p.decode_datagram(frame) == message


def test_int_on_the_wire_is_accepted_for_a_float_field_and_becomes_float():
    message = decode_one(frame_of(with_fields(speed_mps=0, angle_rad=1)))
    assert isinstance(message, p.SetVelocity)
    assert message.speed_mps == 0.0 and isinstance(message.speed_mps, float)
    assert isinstance(message.angle_rad, float)


def test_nil_optional_field_is_the_same_as_absent():
    obj = {
        "type": "SetPoint",
        "seq": 1,
        "stamp_s": 0.0,
        "x_m": 1.0,
        "y_m": 2.0,
        "heading_rad": None,
    }
    message = decode_one(frame_of(obj))
    assert isinstance(message, p.SetPoint) and message.heading_rad is None


@pytest.mark.parametrize(
    ("obj", "error_class", "field"),
    [
        (with_fields(speed_mps=math.nan), p.NonFiniteNumber, "speed_mps"),
        (with_fields(angle_rad=math.inf), p.NonFiniteNumber, "angle_rad"),
        (with_fields(speed_mps="fast"), p.WrongType, "speed_mps"),
        (with_fields(seq=True), p.WrongType, "seq"),
        (with_fields(seq=7.0), p.WrongType, "seq"),
        (with_fields(type="Teleport"), p.UnknownMessageType, "type"),
        (with_fields(type=3), p.WrongType, "type"),  # not a string: wrong_type (§7)
        (
            {k: v for k, v in VALID_VELOCITY.items() if k != "speed_mps"},
            p.MissingField,
            "speed_mps",
        ),
        ({k: v for k, v in VALID_VELOCITY.items() if k != "type"}, p.MissingField, "type"),
        (with_fields(speed_mps=10.5), p.OutOfRange, "speed_mps"),
        (with_fields(speed_mps=-0.1), p.OutOfRange, "speed_mps"),
        (with_fields(angle_rad=90.0), p.OutOfRange, "angle_rad"),
        (with_fields(seq=2**32), p.OutOfRange, "seq"),
        (with_fields(speed=0.3), p.UnknownField, "speed"),
        ({"type": "Kick", "seq": 1, "stamp_s": 0.0, "power": 1.5}, p.OutOfRange, "power"),
        (
            {"type": "Hello", "seq": 1, "version": 1, "role": "admin", "robot_id": 1},
            p.OutOfRange,
            "role",
        ),
        (
            {"type": "SetTrajectory", "seq": 1, "stamp_s": 0.0, "waypoints": []},
            p.TooManyItems,
            "waypoints",
        ),
        (
            {
                "type": "SetTrajectory",
                "seq": 1,
                "stamp_s": 0.0,
                "waypoints": [{"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy_mps": math.nan}],
            },
            p.NonFiniteNumber,
            "waypoints.0.vy_mps",
        ),
        (
            {
                "type": "VisionFrame",
                "seq": 1,
                "frame": 1,
                "capture_time_s": 0.0,
                "observations": [
                    {"robot_id": 1, "x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0, "confidence": 2.0}
                ],
            },
            p.OutOfRange,
            "observations.0.confidence",
        ),
    ],
    ids=lambda value: value.__name__ if isinstance(value, type) else None,
)
def test_each_bad_field_raises_its_own_error_naming_type_seq_and_field(obj, error_class, field):
    with pytest.raises(error_class) as caught:
        decode_one(frame_of(obj))
    error = caught.value
    assert type(error) is error_class
    assert not error.fatal
    assert error.field == field
    assert error.code in str(error) and field in str(error)
    if type(obj.get("seq")) is int and 0 <= obj["seq"] < 2**32:
        assert error.seq == obj["seq"]
    else:
        assert error.seq is None


def test_too_many_waypoints_is_refused_before_validating_them():
    limits = p.CodecLimits(max_waypoints=8)
    point = {"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy_mps": 0.0}
    obj = {"type": "SetTrajectory", "seq": 3, "stamp_s": 0.0, "waypoints": [point] * 9}
    with pytest.raises(p.TooManyItems) as caught:
        decode_one(frame_of(obj), limits)
    assert caught.value.seq == 3 and "at most 8" in str(caught.value)
    obj["waypoints"] = [point] * 8
    assert isinstance(decode_one(frame_of(obj), limits), p.SetTrajectory)


def test_newer_protocol_version_is_refused():
    obj = {
        "type": "Hello",
        "seq": 0,
        "version": p.PROTOCOL_VERSION + 1,
        "role": "brain",
        "robot_id": 1,
    }
    with pytest.raises(p.UnsupportedVersion) as caught:
        decode_one(frame_of(obj))
    assert caught.value.field == "version" and "version 2" in str(caught.value)


@pytest.mark.parametrize(
    ("payload", "error_class"),
    [
        (msgpack.packb([1, 2, 3]), p.NotAMap),
        (msgpack.packb("SetVelocity"), p.NotAMap),
        (b"\xc1", p.MalformedPayload),  # 0xc1 is never used in msgpack
        (b"", p.MalformedPayload),
        (msgpack.packb({"type": "Halt"}) + b"\x00", p.MalformedPayload),  # trailing bytes
        (b"\x81\xa4type", p.MalformedPayload),  # map cut short
        (msgpack.packb({1: 2}), p.MalformedPayload),  # integer map key
    ],
)
def test_bad_payload_in_a_good_frame_is_not_fatal(payload, error_class):
    decoder = p.FrameDecoder()
    good = p.encode_frame(p.Halt(seq=1, stamp_s=0.0))
    decoder.feed(struct.pack(">I", len(payload)) + payload + good)
    with pytest.raises(error_class):
        decoder.next_message()
    assert decoder.next_message() == p.Halt(seq=1, stamp_s=0.0)
    assert decoder.next_message() is None


def test_a_4_gib_length_prefix_is_fatal_and_nothing_is_buffered():
    decoder = p.FrameDecoder()
    decoder.feed(b"\xff\xff\xff\xff" + b"x" * 100)
    with pytest.raises(p.FrameTooLarge) as caught:
        decoder.next_message()
    assert caught.value.fatal and caught.value.code == "frame_too_large"
    assert decoder.closed and decoder.buffered_bytes == 0
    with pytest.raises(p.DecoderClosed):
        decoder.next_message()
    with pytest.raises(p.DecoderClosed):
        decoder.feed(b"more")


def test_oversized_frame_is_refused_as_soon_as_its_prefix_arrives():
    limits = p.CodecLimits(max_frame_bytes=1024)
    decoder = p.FrameDecoder(limits)
    decoder.feed(struct.pack(">I", 1025))
    with pytest.raises(p.FrameTooLarge):
        decoder.next_message()
    exact = p.FrameDecoder(limits)
    exact.feed(struct.pack(">I", 1024) + b"\x00" * 100)
    assert exact.next_message() is None  # legal size: waits for the rest


def test_partial_frame_buffer_is_bounded_by_the_frame_limit():
    limits = p.CodecLimits(max_frame_bytes=4096)
    decoder = p.FrameDecoder(limits)
    decoder.feed(struct.pack(">I", 4096))
    for _ in range(4095):
        decoder.feed(b"\x00")
        assert decoder.next_message() is None
    assert decoder.buffered_bytes == 4 + 4095


def test_truncated_frame_then_end_of_stream_is_reported():
    frame = p.encode_frame(p.Kick(seq=9, stamp_s=1.0, power=0.5))
    decoder = p.FrameDecoder()
    decoder.feed(frame[:-3])
    assert decoder.next_message() is None
    with pytest.raises(p.TruncatedFrame) as caught:
        decoder.end_of_stream()
    assert caught.value.fatal
    clean = p.FrameDecoder()
    clean.feed(frame)
    assert clean.next_message() is not None
    clean.end_of_stream()  # nothing left over: no error
    assert clean.closed


def test_valid_messages_around_bad_ones_are_neither_lost_nor_reordered():
    first = p.SetVelocity(seq=1, stamp_s=0.0, angle_rad=0.0, speed_mps=0.3)
    last = p.Halt(seq=3, stamp_s=0.1)
    stream = p.encode_frame(first) + frame_of(with_fields(seq=2, speed_mps=math.nan))
    stream += p.encode_frame(last)
    decoder = p.FrameDecoder()
    decoder.feed(stream)
    assert decoder.next_message() == first
    with pytest.raises(p.NonFiniteNumber) as caught:
        decoder.next_message()
    assert caught.value.seq == 2
    assert decoder.next_message() == last
    assert decoder.next_message() is None


@pytest.mark.parametrize(
    ("datagram", "error_class"),
    [
        (b"\x00\x00", p.TruncatedFrame),
        (p.encode_frame(p.StatusRequest(seq=1))[:-1], p.TruncatedFrame),
        (p.encode_frame(p.StatusRequest(seq=1)) + b"\x00", p.MalformedPayload),
        (b"\x00\x01\x00\x01" + b"\x00" * 65537, p.FrameTooLarge),
    ],
)
def test_bad_datagrams(datagram, error_class):
    with pytest.raises(error_class):
        p.decode_datagram(datagram)


def test_encoder_refuses_a_payload_the_peer_would_refuse():
    points = [p.Waypoint(x_m=1.0, y_m=1.0, vx_mps=0.0, vy_mps=0.0)] * 100
    message = p.SetTrajectory(seq=1, stamp_s=0.0, waypoints=points)
    with pytest.raises(p.FrameTooLarge):
        p.encode_frame(message, p.CodecLimits(max_frame_bytes=1024))
    assert len(p.encode_frame(message)) < p.DEFAULT_MAX_FRAME_BYTES


def test_encoding_is_deterministic_and_in_declaration_order():
    message = p.SetVelocity(seq=1, stamp_s=2.0, angle_rad=0.25, speed_mps=1)
    decoded = msgpack.unpackb(p.encode_payload(message))
    assert list(decoded) == ["type", "seq", "stamp_s", "angle_rad", "speed_mps"]
    assert isinstance(decoded["speed_mps"], float)
    assert p.encode_frame(message) == p.encode_frame(message.model_copy())


@pytest.mark.parametrize(
    "kwargs", [{"max_frame_bytes": 8}, {"max_waypoints": 0}, {"max_waypoints": 5000}]
)
def test_codec_limits_are_validated(kwargs):
    with pytest.raises(ValueError):
        p.CodecLimits(**kwargs)


def test_every_error_class_has_a_distinct_stable_code():
    codes = [cls.code for cls in p.ALL_ERROR_CLASSES]
    assert len(codes) == len(set(codes))
    assert all(issubclass(cls, p.ProtocolError) for cls in p.ALL_ERROR_CLASSES)
    assert {cls.code for cls in p.ALL_ERROR_CLASSES if cls.fatal} == {
        "frame_too_large",
        "truncated_frame",
        "decoder_closed",
    }
