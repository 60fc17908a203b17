"""Hypothesis properties of the codec: hostile bytes and chunkings never break it."""

from __future__ import annotations

import contextlib
import itertools
import struct

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as p
from protocol.vectors import EXAMPLES

PROPERTY_SETTINGS = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

seqs = st.integers(min_value=0, max_value=2**32 - 1)
stamps = st.floats(min_value=0.0, max_value=1e9, allow_nan=False)
coords = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False)
angles = st.floats(min_value=-6.283185307179586, max_value=6.283185307179586, allow_nan=False)
speeds = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)

waypoints = st.builds(p.Waypoint, x_m=coords, y_m=coords, vx_mps=speeds, vy_mps=speeds)
observations = st.builds(
    p.Observation,
    robot_id=st.integers(0, 255),
    x_m=coords,
    y_m=coords,
    heading_rad=angles,
    confidence=st.none() | st.floats(0.0, 1.0),
)
valid_messages = st.one_of(
    st.sampled_from(EXAMPLES),
    st.builds(
        p.SetVelocity, seq=seqs, stamp_s=stamps, angle_rad=angles, speed_mps=st.floats(0.0, 10.0)
    ),
    st.builds(
        p.SetTrajectory,
        seq=seqs,
        stamp_s=stamps,
        waypoints=st.lists(waypoints, min_size=1, max_size=20),
    ),
    st.builds(
        p.SetPoint, seq=seqs, stamp_s=stamps, x_m=coords, y_m=coords, heading_rad=st.none() | angles
    ),
    st.builds(p.Halt, seq=seqs, stamp_s=stamps),
    st.builds(p.Kick, seq=seqs, stamp_s=stamps, power=st.floats(0.0, 1.0)),
    st.builds(
        p.VisionFrame,
        seq=seqs,
        frame=st.integers(0, 2**40),
        capture_time_s=stamps,
        observations=st.lists(observations, max_size=8),
    ),
    st.builds(p.Ack, seq=seqs, in_reply_to=seqs),
    st.builds(
        p.Error,
        seq=seqs,
        in_reply_to=st.none() | seqs,
        code=st.sampled_from([c.code for c in p.ALL_ERROR_CLASSES]),
        reason=st.text(max_size=50),
    ),
)

# Arbitrary msgpack-able values, to throw at the validator under a real message type.
msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=10)
    | st.binary(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4)
    ),
    max_leaves=12,
)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    """Split ``data`` at the given (sorted, deduplicated) offsets."""
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges) if b > a]


def drain(decoder: p.FrameDecoder, chunks: list[bytes]) -> tuple[list[object], int]:
    """Feed every chunk and collect messages; stop at a fatal error. Returns (msgs, errors)."""
    messages: list[object] = []
    errors = 0
    for chunk in chunks:
        decoder.feed(chunk)
        while True:
            try:
                message = decoder.next_message()
            except p.ProtocolError as exc:
                errors += 1
                if exc.fatal:
                    return messages, errors
                continue
            if message is None:
                break
            messages.append(message)
    return messages, errors


@PROPERTY_SETTINGS
@given(data=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_random_bytes_raise_only_protocol_errors(data, cuts):
    decoder = p.FrameDecoder(p.CodecLimits(max_frame_bytes=1024))
    drain(decoder, chunked(data, cuts))  # anything but ProtocolError fails the test
    with contextlib.suppress(p.TruncatedFrame):
        decoder.end_of_stream()
    with contextlib.suppress(p.ProtocolError):
        p.decode_datagram(data)


@PROPERTY_SETTINGS
@given(
    messages=st.lists(valid_messages, max_size=12),
    cuts=st.lists(st.integers(0, 10_000), max_size=30),
)
@pytest.mark.slow
def test_random_chunking_never_loses_duplicates_or_reorders(messages, cuts):
    stream = b"".join(p.encode_frame(m) for m in messages)
    decoded, errors = drain(p.FrameDecoder(), chunked(stream, cuts))
    assert errors == 0
    assert decoded == messages


@PROPERTY_SETTINGS
@given(
    messages=st.lists(valid_messages, min_size=1, max_size=8),
    garbage=st.lists(st.binary(max_size=40), min_size=1, max_size=8),
    cuts=st.lists(st.integers(0, 10_000), max_size=20),
)
@pytest.mark.slow
def test_well_framed_garbage_costs_one_error_each_and_no_valid_message(messages, garbage, cuts):
    stream = b""
    for index, message in enumerate(messages):
        stream += p.encode_frame(message)
        if index < len(garbage):
            stream += struct.pack(">I", len(garbage[index])) + garbage[index]
    decoded, errors = drain(p.FrameDecoder(), chunked(stream, cuts))
    valid = [m for m in decoded if m in messages]
    assert valid == messages  # garbage may by chance decode, but never costs a real message
    assert errors + (len(decoded) - len(valid)) == min(len(garbage), len(messages))


@PROPERTY_SETTINGS
@given(
    message=valid_messages,
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), min_size=1, max_size=4),
)
def test_mutated_frames_decode_or_raise_a_protocol_error(message, flips):
    frame = bytearray(p.encode_frame(message))
    for position, mask in flips:
        index = 4 + position % (len(frame) - 4)  # keep the prefix: exercise the payload
        frame[index] ^= mask
    try:
        result = p.decode_datagram(bytes(frame))
    except p.ProtocolError:
        return
    assert p.decode_datagram(p.encode_frame(result)) == result


@PROPERTY_SETTINGS
@given(
    type_name=st.sampled_from(sorted(p.MESSAGE_CLASSES)),
    fields=st.dictionaries(
        st.sampled_from(
            [
                "seq",
                "stamp_s",
                "angle_rad",
                "speed_mps",
                "waypoints",
                "x_m",
                "y_m",
                "heading_rad",
                "power",
                "frame",
                "capture_time_s",
                "observations",
                "version",
                "role",
                "robot_id",
                "in_reply_to",
                "code",
                "reason",
                "pose",
                "mode",
                "bogus",
            ]
        ),
        msgpack_values,
        max_size=8,
    ),
)
@pytest.mark.slow
def test_random_maps_under_a_real_type_validate_or_raise_a_validation_error(type_name, fields):
    payload = msgpack.packb({"type": type_name, **fields}, use_bin_type=True)
    try:
        message = p.decode_payload(payload)
    except p.ValidationFailed:
        return
    assert message.type == type_name


@PROPERTY_SETTINGS
@given(message=valid_messages)
def test_encode_decode_encode_is_a_fixed_point(message):
    frame = p.encode_frame(message)
    assert p.encode_frame(p.decode_datagram(frame)) == frame
