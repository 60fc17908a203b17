"""SSL-Vision input: the wire schema against its definitions, the decoder, the merge of
cameras, the encoder, and hypothesis properties (PROTOCOL.md §10).

Packets are built with the generated classes field by field (as any SSL-Vision sender
would), not only through our encoder, so a shared mistake cannot hide.
"""

from __future__ import annotations

import importlib.util
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as p
from protocol.ssl_vision import SslVisionDecoder, TeamColor, encode_detection, encode_geometry
from protocol.ssl_vision import ssl_vision_pb2 as pb
from protocol.ssl_vision.decode import COUNTER_NAMES

PROTO = Path(p.__file__).parent / "ssl_vision" / "ssl_vision.proto"
PROPERTY_SETTINGS = settings(
    max_examples=75, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
F32_TWO_PI = 6.2831854820251465
"""2 pi rounded to float32 (just above 2 pi)."""
COLORS: list[TeamColor] = ["yellow", "blue"]

# --- the schema -----------------------------------------------------------------------------

REQ, OPT, REP = "required", "optional", "repeated"
SSL_VISION_FIELDS: dict[str, list[tuple[str, str, str, int]]] = {
    # The public SSL-Vision definitions, field by field: (label, type, name, number).
    "SSL_DetectionBall": [
        (REQ, "float", "confidence", 1),
        (OPT, "uint32", "area", 2),
        (REQ, "float", "x", 3),
        (REQ, "float", "y", 4),
        (OPT, "float", "z", 5),
        (REQ, "float", "pixel_x", 6),
        (REQ, "float", "pixel_y", 7),
    ],
    "SSL_DetectionRobot": [
        (REQ, "float", "confidence", 1),
        (OPT, "uint32", "robot_id", 2),
        (REQ, "float", "x", 3),
        (REQ, "float", "y", 4),
        (OPT, "float", "orientation", 5),
        (REQ, "float", "pixel_x", 6),
        (REQ, "float", "pixel_y", 7),
        (OPT, "float", "height", 8),
    ],
    "SSL_DetectionFrame": [
        (REQ, "uint32", "frame_number", 1),
        (REQ, "double", "t_capture", 2),
        (REQ, "double", "t_sent", 3),
        (OPT, "double", "t_capture_camera", 8),
        (REQ, "uint32", "camera_id", 4),
        (REP, "SSL_DetectionBall", "balls", 5),
        (REP, "SSL_DetectionRobot", "robots_yellow", 6),
        (REP, "SSL_DetectionRobot", "robots_blue", 7),
    ],
    # Geometry: only the leading fields are declared (the rest stays unknown on parse).
    "SSL_GeometryFieldSize": [
        (REQ, "int32", "field_length", 1),
        (REQ, "int32", "field_width", 2),
        (REQ, "int32", "goal_width", 3),
        (REQ, "int32", "goal_depth", 4),
        (REQ, "int32", "boundary_width", 5),
    ],
    "SSL_GeometryData": [(REQ, "SSL_GeometryFieldSize", "field", 1)],
    "SSL_WrapperPacket": [
        (OPT, "SSL_DetectionFrame", "detection", 1),
        (OPT, "SSL_GeometryData", "geometry", 2),
        (OPT, "SSL_Source", "source", 3),
    ],
}
SSL_VISION_ENUMS = {
    "SSL_Source": [
        ("SSL_SOURCE_UNKNOWN", 0),
        ("SSL_SOURCE_OTHER", 1),
        ("SSL_SOURCE_SSL_VISION", 2),
        ("SSL_SOURCE_VISION_PROCESSOR", 3),
        ("SSL_SOURCE_GRSIM", 4),
        ("SSL_SOURCE_ERFORCE_SIM", 5),
    ]
}

_LABELS = {1: OPT, 2: REQ, 3: REP}
_SCALARS = {
    descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT: "float",
    descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE: "double",
    descriptor_pb2.FieldDescriptorProto.TYPE_UINT32: "uint32",
    descriptor_pb2.FieldDescriptorProto.TYPE_INT32: "int32",
    descriptor_pb2.FieldDescriptorProto.TYPE_SINT32: "sint32",
    descriptor_pb2.FieldDescriptorProto.TYPE_UINT64: "uint64",
    descriptor_pb2.FieldDescriptorProto.TYPE_STRING: "string",
}


def generated_file() -> descriptor_pb2.FileDescriptorProto:
    """The FileDescriptorProto the checked-in module registers."""
    return descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)


def schema_of(
    file: descriptor_pb2.FileDescriptorProto,
) -> tuple[dict[str, list[tuple[str, str, str, int]]], dict[str, list[tuple[str, int]]]]:
    """Messages and enums of a file descriptor, in the comparable form of the tables above."""
    messages = {
        message.name: [
            (
                _LABELS[field.label],
                _SCALARS.get(field.type) or field.type_name.rsplit(".", 1)[-1],
                field.name,
                field.number,
            )
            for field in message.field
        ]
        for message in file.message_type
    }
    enums = {
        enum.name: [(value.name, value.number) for value in enum.value] for enum in file.enum_type
    }
    return messages, enums


def schema_of_proto_text(
    text: str,
) -> tuple[dict[str, list[tuple[str, str, str, int]]], dict[str, list[tuple[str, int]]]]:
    """The same, read from .proto source (flat messages and enums, as in our file)."""
    text = re.sub(r"//[^\n]*", "", text)
    messages: dict[str, list[tuple[str, str, str, int]]] = {}
    enums: dict[str, list[tuple[str, int]]] = {}
    for kind, name, body in re.findall(r"\b(message|enum)\s+(\w+)\s*\{([^}]*)\}", text):
        if kind == "message":
            fields = re.findall(r"(required|optional|repeated)\s+(\w+)\s+(\w+)\s*=\s*(\d+)", body)
            messages[name] = [(label, kind_, fname, int(n)) for label, kind_, fname, n in fields]
        else:
            enums[name] = [(v, int(n)) for v, n in re.findall(r"(\w+)\s*=\s*(\d+)", body)]
    return messages, enums


def test_generated_module_has_the_ssl_vision_fields() -> None:
    messages, enums = schema_of(generated_file())
    assert messages == SSL_VISION_FIELDS
    assert enums == SSL_VISION_ENUMS
    assert generated_file().syntax in ("", "proto2")  # proto2: required fields, closed enums


def test_proto_file_has_the_ssl_vision_fields() -> None:
    """The .proto and the generated module agree: regenerate after editing the .proto."""
    assert schema_of_proto_text(PROTO.read_text()) == (SSL_VISION_FIELDS, SSL_VISION_ENUMS)
    assert re.search(r'^syntax = "proto2";', PROTO.read_text(), re.MULTILINE)


def test_proto_text_parser_sees_a_change() -> None:
    """The check above can fail: a renumbered field reads differently."""
    edited = PROTO.read_text().replace("optional float orientation = 5;", "optional float o = 9;")
    assert schema_of_proto_text(edited) != (SSL_VISION_FIELDS, SSL_VISION_ENUMS)


@pytest.mark.skipif(
    importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools is not installed"
)
def test_generated_module_matches_protoc(tmp_path: Path) -> None:
    """Compile the .proto now and compare descriptors (all of it, not just the fields)."""
    from grpc_tools import protoc  # a generation tool, never a dependency

    root = PROTO.parents[2]
    out = tmp_path / "set.pb"
    status = protoc.main(
        ["protoc", f"-I{root}", f"--descriptor_set_out={out}", str(PROTO.relative_to(root))]
    )
    assert status == 0
    (fresh,) = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file
    for message in fresh.message_type:  # the Python generator leaves json_name out
        for field in message.field:
            field.ClearField("json_name")
    assert fresh == generated_file()


# --- building packets with the generated classes ----------------------------------------------


def robot(
    robot_id: int | None,
    x: float = 0.0,
    y: float = 0.0,
    orientation: float | None = 0.0,
    confidence: float = 0.9,
) -> pb.SSL_DetectionRobot:
    """One detected robot, in SSL-Vision units (mm, rad)."""
    entry = pb.SSL_DetectionRobot(confidence=confidence, x=x, y=y, pixel_x=320.0, pixel_y=240.0)
    if robot_id is not None:
        entry.robot_id = robot_id
    if orientation is not None:
        entry.orientation = orientation
    return entry


def packet(
    *,
    yellow: tuple[pb.SSL_DetectionRobot, ...] = (),
    blue: tuple[pb.SSL_DetectionRobot, ...] = (),
    camera_id: int = 0,
    frame_number: int = 1,
    t_capture: float = 100.0,
    geometry: bool = False,
) -> bytes:
    """One serialized wrapper packet with a detection frame (and a ball, which we skip)."""
    wrapper = pb.SSL_WrapperPacket(source=pb.SSL_SOURCE_SSL_VISION)
    detection = wrapper.detection
    detection.frame_number = frame_number
    detection.t_capture = t_capture
    detection.t_sent = t_capture + 0.002
    detection.camera_id = camera_id
    detection.balls.add(confidence=0.8, x=10.0, y=-20.0, pixel_x=1.0, pixel_y=2.0)
    detection.robots_yellow.extend(yellow)
    detection.robots_blue.extend(blue)
    if geometry:
        _fill_geometry(wrapper)
    return wrapper.SerializeToString()


def _fill_geometry(wrapper: pb.SSL_WrapperPacket) -> None:
    size = wrapper.geometry.field
    size.field_length, size.field_width, size.goal_width = 12000, 9000, 1800
    size.goal_depth, size.boundary_width = 180, 300


def geometry_with_unknown_fields() -> bytes:
    """A geometry packet as SSL-Vision sends it: our declared part plus fields we never
    declared (a camera calibration, field 2 of SSL_GeometryData), appended by hand."""
    wrapper = pb.SSL_WrapperPacket()
    _fill_geometry(wrapper)
    calib = bytes([0x08, 0x03, 0x15]) + b"\x00\x00\x80\x3f"  # camera_id=3, focal_length=1.0
    geometry = wrapper.geometry.SerializeToString() + bytes([0x12, len(calib)]) + calib
    return bytes([0x12, len(geometry)]) + geometry  # SSL_WrapperPacket.geometry (field 2)


def ids(frame: p.VisionFrame) -> list[int]:
    return [obs.robot_id for obs in frame.observations]


def rows(frame: p.VisionFrame) -> list[tuple[int, float, float, float, float | None]]:
    return [(o.robot_id, o.x_m, o.y_m, o.heading_rad, o.confidence) for o in frame.observations]


def decode(decoder: SslVisionDecoder, data: bytes) -> p.VisionFrame:
    frame = decoder.decode(data)
    assert frame is not None
    return frame


# --- decoding ---------------------------------------------------------------------------------


def test_yellow_and_blue_select_their_own_list() -> None:
    data = packet(yellow=(robot(1, x=1000.0),), blue=(robot(1, x=-2000.0), robot(2)))
    yellow = decode(SslVisionDecoder("yellow"), data)
    blue = decode(SslVisionDecoder("blue"), data)
    assert [(o.robot_id, o.x_m) for o in yellow.observations] == [(1, 1.0)]
    assert [(o.robot_id, o.x_m) for o in blue.observations] == [(1, -2.0), (2, 0.0)]


def test_units_and_frame_fields() -> None:
    decoder = SslVisionDecoder("blue")
    data = packet(
        blue=(robot(7, x=1234.5, y=-4500.0, orientation=-3.0, confidence=0.75),),
        frame_number=4242,
        t_capture=1700000000.125,
    )
    frame = decode(decoder, data)
    assert (frame.seq, frame.frame, frame.capture_time_s) == (0, 4242, 1700000000.125)
    (obs,) = frame.observations
    assert obs.robot_id == 7
    assert obs.x_m == pytest.approx(1.2345, abs=1e-7)
    assert obs.y_m == -4.5
    assert obs.heading_rad == -3.0
    assert obs.confidence == 0.75
    assert decode(decoder, packet(t_capture=100.5)).seq == 1  # our own counter, per frame


def test_robots_without_id_or_orientation_are_skipped_and_counted() -> None:
    decoder = SslVisionDecoder("yellow")
    data = packet(yellow=(robot(None), robot(3, orientation=None), robot(4)), blue=(robot(5),))
    assert ids(decode(decoder, data)) == [4]
    counters = decoder.counters
    assert (counters["no_robot_id"], counters["no_orientation"], counters["other_color"]) == (
        1,
        1,
        1,
    )
    assert set(counters) == set(COUNTER_NAMES)


def test_an_id_twice_in_one_frame_keeps_the_more_confident() -> None:
    decoder = SslVisionDecoder("yellow")
    data = packet(yellow=(robot(2, x=100.0, confidence=0.4), robot(2, x=200.0, confidence=0.8)))
    (obs,) = decode(decoder, data).observations
    assert obs.x_m == 0.2
    assert decoder.counters["duplicate_in_frame"] == 1


def test_a_frame_without_our_robots_still_gives_a_frame() -> None:
    """It keeps the vision clock fed (capture time without an observation)."""
    frame = decode(SslVisionDecoder("blue"), packet(yellow=(robot(1),)))
    assert frame.observations == []


def test_geometry_only_is_ignored_and_counted() -> None:
    decoder = SslVisionDecoder("yellow")
    assert decoder.decode(geometry_with_unknown_fields()) is None
    assert decoder.decode(encode_geometry()) is None
    assert decoder.counters["geometry_ignored"] == 2
    assert decoder.counters["frames"] == 0
    both = decode(decoder, packet(yellow=(robot(1),), geometry=True))  # detection + geometry
    assert ids(both) == [1]
    assert decoder.counters["geometry_ignored"] == 3


@pytest.mark.parametrize(
    "data",
    [b"\xff\xff\xff", b"\x0a\x05abc", b"hello world", bytes(range(256))],
    ids=["bad-varint", "truncated", "text", "all-bytes"],
)
def test_garbage_is_malformed(data: bytes) -> None:
    decoder = SslVisionDecoder("yellow")
    with pytest.raises(p.MalformedPayload) as info:
        decoder.decode(data)
    assert not info.value.fatal
    assert decoder.counters["rejected_malformed_payload"] == 1


def test_a_packet_with_neither_detection_nor_geometry_is_malformed() -> None:
    for data in (b"", pb.SSL_WrapperPacket(source=pb.SSL_SOURCE_GRSIM).SerializeToString()):
        with pytest.raises(p.MalformedPayload, match="neither"):
            SslVisionDecoder("blue").decode(data)


def test_missing_required_fields_are_named() -> None:
    wrapper = pb.SSL_WrapperPacket()
    wrapper.detection.frame_number = 1
    wrapper.detection.camera_id = 0
    with pytest.raises(p.MissingField) as info:
        SslVisionDecoder("blue").decode(wrapper.SerializePartialToString())
    assert info.value.field == "detection.t_capture"
    wrapper = pb.SSL_WrapperPacket.FromString(packet())
    wrapper.detection.robots_blue.add(robot_id=1, y=0.0, orientation=0.0)  # no confidence, no x
    with pytest.raises(p.MissingField) as info:
        SslVisionDecoder("blue").decode(wrapper.SerializePartialToString())
    assert info.value.field == "detection.robots_blue.0.confidence"


@pytest.mark.parametrize(
    ("change", "error", "field"),
    [
        ({"x": math.nan}, p.NonFiniteNumber, "x"),
        ({"y": math.inf}, p.NonFiniteNumber, "y"),
        ({"orientation": math.nan}, p.NonFiniteNumber, "orientation"),
        ({"confidence": math.nan}, p.NonFiniteNumber, "confidence"),
        ({"x": 100000.5}, p.OutOfRange, "x"),
        ({"y": -250000.0}, p.OutOfRange, "y"),
        ({"robot_id": 256}, p.OutOfRange, "robot_id"),
        ({"confidence": 1.5}, p.OutOfRange, "confidence"),
        ({"confidence": -0.25}, p.OutOfRange, "confidence"),
        ({"orientation": 7.0}, p.OutOfRange, "orientation"),
    ],
)
def test_bad_values_of_our_robots_are_refused(
    change: dict[str, float], error: type[p.ProtocolError], field: str
) -> None:
    values: dict[str, Any] = {"robot_id": 1, "x": 0.0, "orientation": 0.0, "confidence": 0.9}
    values.update(change)
    decoder = SslVisionDecoder("yellow")
    with pytest.raises(error) as info:
        decoder.decode(packet(yellow=(robot(4), robot(**values))))
    assert info.value.field == f"detection.robots_yellow.1.{field}"
    assert decoder.counters[f"rejected_{error.code}"] == 1
    assert decoder.counters["frames"] == 0
    # The other team's list is not read: the same robot there is no error for us.
    assert ids(decode(SslVisionDecoder("blue"), packet(yellow=(robot(**values),)))) == []


@pytest.mark.parametrize(
    ("t_capture", "error"),
    [(math.nan, p.NonFiniteNumber), (math.inf, p.NonFiniteNumber), (-1.0, p.OutOfRange)],
)
def test_bad_capture_times_are_refused(t_capture: float, error: type[p.ProtocolError]) -> None:
    with pytest.raises(error) as info:
        SslVisionDecoder("yellow").decode(packet(t_capture=t_capture))
    assert info.value.field == "detection.t_capture"


def test_limits_are_inclusive() -> None:
    edge = (robot(255, x=100000.0, y=-100000.0, orientation=F32_TWO_PI, confidence=1.0),)
    (obs,) = decode(SslVisionDecoder("yellow"), packet(yellow=edge)).observations
    assert (obs.robot_id, obs.x_m, obs.y_m, obs.confidence) == (255, 100.0, -100.0, 1.0)
    assert obs.heading_rad == 2.0 * math.pi  # float32's 2 pi, clamped to the schema's


def test_too_many_robot_ids_in_one_frame() -> None:
    many = tuple(robot(i) for i in range(65))
    with pytest.raises(p.TooManyItems):
        SslVisionDecoder("blue").decode(packet(blue=many))
    assert len(decode(SslVisionDecoder("blue"), packet(blue=many[:64])).observations) == 64


def test_a_refused_packet_changes_no_state() -> None:
    decoder = SslVisionDecoder("yellow")
    decode(decoder, packet(yellow=(robot(1),), camera_id=0, t_capture=10.0))
    before = decoder.counters
    bad = packet(yellow=(robot(2), robot(1, x=math.nan)), camera_id=1, t_capture=10.5)
    with pytest.raises(p.NonFiniteNumber):
        decoder.decode(bad)
    assert decoder.owners == {1: 0}
    after = decoder.counters
    assert after["packets"] == before["packets"] + 1
    assert after["rejected_non_finite"] == 1
    assert {k: v for k, v in after.items() if k not in ("packets", "rejected_non_finite")} == {
        k: v for k, v in before.items() if k not in ("packets", "rejected_non_finite")
    }
    assert decode(decoder, packet(t_capture=10.6)).seq == 1  # no seq was used up


def test_the_decoder_is_a_datagram_callable() -> None:
    decoder = SslVisionDecoder("blue")
    frame = decoder(bytearray(packet(blue=(robot(3),))))
    assert frame is not None and ids(frame) == [3]
    assert decoder(memoryview(encode_geometry())) is None


def test_constructor_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match="team_color"):
        SslVisionDecoder("green")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="owner_timeout_s"):
        SslVisionDecoder("blue", owner_timeout_s=0.0)
    with pytest.raises(ValueError, match="same_instant_s"):
        SslVisionDecoder("blue", owner_timeout_s=0.01, same_instant_s=0.02)
    with pytest.raises(ValueError, match="switch_margin"):
        SslVisionDecoder("blue", switch_margin=math.nan)


# --- several cameras ------------------------------------------------------------------------


def test_two_cameras_overlapping_feed_each_robot_once() -> None:
    """Robot 5 sits in the overlap; robot 6 only camera 1 sees."""
    decoder = SslVisionDecoder("yellow")
    a = decode(decoder, packet(yellow=(robot(5, x=1000.0),), camera_id=0, t_capture=10.000))
    b = decode(
        decoder,
        packet(yellow=(robot(5, x=1003.0), robot(6)), camera_id=1, t_capture=10.002),
    )
    assert (ids(a), ids(b)) == ([5], [6])
    assert decoder.owners == {5: 0, 6: 1}
    # Next frames, 1/60 s later: the same again, never robot 5 from camera 1.
    c = decode(decoder, packet(yellow=(robot(5, x=1010.0),), camera_id=0, t_capture=10.0167))
    d = decode(decoder, packet(yellow=(robot(5), robot(6)), camera_id=1, t_capture=10.0187))
    assert (ids(c), ids(d)) == ([5], [6])
    assert decoder.counters["overlap_dropped"] == 2
    assert decoder.counters["handovers"] == 0


def test_the_owner_losing_the_robot_hands_it_over_at_once() -> None:
    decoder = SslVisionDecoder("blue")
    decode(decoder, packet(blue=(robot(5),), camera_id=0, t_capture=20.000))
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=1, t_capture=20.002))) == []
    # Camera 0's next frame no longer has robot 5 (it left that camera's view) ...
    assert ids(decode(decoder, packet(camera_id=0, t_capture=20.0167))) == []
    assert decoder.counters["released"] == 1
    # ... so camera 1's next frame is fed, without waiting for the owner timeout.
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=1, t_capture=20.0187))) == [5]
    assert decoder.owners == {5: 1}
    assert decoder.counters["handovers"] == 1
    # Camera 0 seeing it again (less confident by no margin) does not take it back.
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=0, t_capture=20.0334))) == []


def test_a_silent_owner_times_out() -> None:
    decoder = SslVisionDecoder("blue", owner_timeout_s=0.05)
    decode(decoder, packet(blue=(robot(5),), camera_id=0, t_capture=30.0))
    # Camera 0 stops sending altogether (unplugged): camera 1 waits out the timeout.
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=1, t_capture=30.04))) == []
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=1, t_capture=30.06))) == [5]
    assert decoder.owners == {5: 1}


def test_a_clearly_more_confident_camera_takes_over() -> None:
    decoder = SslVisionDecoder("yellow", switch_margin=0.1)
    decode(decoder, packet(yellow=(robot(5, confidence=0.5),), camera_id=0, t_capture=40.0))
    slightly = packet(yellow=(robot(5, confidence=0.55),), camera_id=1, t_capture=40.005)
    assert ids(decode(decoder, slightly)) == []  # within the margin: no flapping
    clearly = packet(yellow=(robot(5, confidence=0.9),), camera_id=1, t_capture=40.010)
    assert ids(decode(decoder, clearly)) == [5]
    assert decoder.owners == {5: 1}


def test_a_takeover_at_the_same_instant_is_not_fed() -> None:
    """Hardware-triggered cameras: equal capture times; the robot was fed for that instant."""
    decoder = SslVisionDecoder("yellow")
    decode(decoder, packet(yellow=(robot(5, confidence=0.5),), camera_id=0, t_capture=50.0))
    same = packet(yellow=(robot(5, confidence=0.95),), camera_id=1, t_capture=50.0)
    assert ids(decode(decoder, same)) == []
    assert decoder.owners == {5: 1}
    assert decoder.counters["handovers"] == 1
    nxt = packet(yellow=(robot(5, confidence=0.95),), camera_id=1, t_capture=50.0167)
    assert ids(decode(decoder, nxt)) == [5]


def test_a_repeated_or_late_datagram_is_not_fed_again() -> None:
    decoder = SslVisionDecoder("blue")
    first = packet(blue=(robot(5),), camera_id=0, t_capture=60.0167, frame_number=2)
    late = packet(blue=(robot(5),), camera_id=0, t_capture=60.0, frame_number=1)
    assert ids(decode(decoder, first)) == [5]
    assert ids(decode(decoder, first)) == []
    assert ids(decode(decoder, late)) == []
    assert decoder.counters["stale_dropped"] == 2


def test_a_clock_restart_starts_over() -> None:
    decoder = SslVisionDecoder("blue")
    decode(decoder, packet(blue=(robot(5),), camera_id=0, t_capture=500.0))
    assert ids(decode(decoder, packet(blue=(robot(5),), camera_id=1, t_capture=0.5))) == [5]
    assert decoder.counters["clock_jumps"] == 1
    assert decoder.owners == {5: 1}
    decoder.reset()
    assert decoder.owners == {}


# --- the encoder ----------------------------------------------------------------------------


def test_encoder_round_trip() -> None:
    ours = [
        p.Observation(robot_id=3, x_m=1.25, y_m=-0.5, heading_rad=0.75, confidence=0.5),
        (4, -3.0, 2.0, -1.5, None),
        (5, 0.0, 0.0, None, 0.9),  # no heading: sent without orientation, skipped
    ]
    data = encode_detection(
        ours,
        team_color="yellow",
        camera_id=2,
        frame_number=77,
        t_capture=12.5,
        t_sent=12.51,
        other_team=[(3, 9.0, 9.0, 0.0, 1.0)],
    )
    wrapper = pb.SSL_WrapperPacket.FromString(data)
    assert wrapper.IsInitialized()
    detection = wrapper.detection
    assert (detection.camera_id, detection.frame_number, detection.t_sent) == (2, 77, 12.51)
    assert detection.robots_yellow[0].x == 1250.0 and detection.robots_blue[0].x == 9000.0
    frame = decode(SslVisionDecoder("yellow"), data)
    assert (frame.frame, frame.capture_time_s) == (77, 12.5)
    assert rows(frame) == [(3, 1.25, -0.5, 0.75, 0.5), (4, -3.0, 2.0, -1.5, 1.0)]
    assert ids(decode(SslVisionDecoder("blue"), data)) == [3]


def test_encoder_refuses_what_it_cannot_send() -> None:
    good: dict[str, Any] = {
        "team_color": "blue",
        "camera_id": 0,
        "frame_number": 0,
        "t_capture": 0.0,
    }
    for bad in (
        {"team_color": "red"},
        {"camera_id": -1},
        {"frame_number": 2**32},
        {"t_capture": math.nan},
        {"t_sent": math.inf},
    ):
        with pytest.raises(ValueError):
            encode_detection([], **{**good, **bad})
    with pytest.raises(ValueError, match="x"):
        encode_detection([(1, math.nan, 0.0, 0.0, 1.0)], **good)
    with pytest.raises(ValueError, match="robot_id"):
        encode_detection([(True, 0.0, 0.0, 0.0, 1.0)], **good)


def test_importing_protocol_does_not_load_protobuf() -> None:
    code = (
        "import sys, protocol, protocol.ssl_vision\n"
        "assert not any(m.startswith('google.protobuf') for m in sys.modules), 'eager'\n"
        "protocol.ssl_vision.SslVisionDecoder\n"
        "assert 'google.protobuf' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PROTO.parents[2], timeout=60)


# --- properties -----------------------------------------------------------------------------


def f32(low: float, high: float) -> st.SearchStrategy[float]:
    return st.floats(low, high, width=32)


ssl_robot = st.tuples(
    st.integers(0, 255),
    f32(-100000.0, 100000.0),
    f32(-100000.0, 100000.0),
    f32(-F32_TWO_PI, F32_TWO_PI),
    f32(0.0, 1.0),
)


@PROPERTY_SETTINGS
@given(
    ours=st.lists(ssl_robot, max_size=16, unique_by=lambda entry: entry[0]),
    theirs=st.lists(ssl_robot, max_size=4),
    color=st.sampled_from(COLORS),
    camera_id=st.integers(0, 2**32 - 1),
    frame_number=st.integers(0, 2**32 - 1),
    t_capture=st.floats(0.0, 2e9),
)
def test_valid_frames_decode_to_their_robots(
    ours: list[tuple[int, float, float, float, float]],
    theirs: list[tuple[int, float, float, float, float]],
    color: TeamColor,
    camera_id: int,
    frame_number: int,
    t_capture: float,
) -> None:
    ours_pb = tuple(robot(i, x, y, h, c) for i, x, y, h, c in ours)
    theirs_pb = tuple(robot(i, x, y, h, c) for i, x, y, h, c in theirs)
    yellow, blue = (ours_pb, theirs_pb) if color == "yellow" else (theirs_pb, ours_pb)
    data = packet(
        yellow=yellow,
        blue=blue,
        camera_id=camera_id,
        frame_number=frame_number,
        t_capture=t_capture,
    )
    frame = decode(SslVisionDecoder(color), data)
    assert (frame.frame, frame.capture_time_s) == (frame_number, t_capture)
    assert len(frame.observations) == len(ours)
    for obs, (robot_id, x, y, heading, confidence) in zip(frame.observations, ours, strict=True):
        assert obs.robot_id == robot_id
        assert obs.x_m == pytest.approx(x / 1000.0, rel=1e-12, abs=1e-12)
        assert obs.y_m == pytest.approx(y / 1000.0, rel=1e-12, abs=1e-12)
        assert obs.heading_rad == pytest.approx(heading, abs=1e-6)
        assert obs.confidence == pytest.approx(confidence, abs=1e-7)


@PROPERTY_SETTINGS
@given(
    ours=st.lists(
        st.tuples(
            st.integers(0, 255),
            st.floats(-100.0, 100.0),
            st.floats(-100.0, 100.0),
            st.floats(-2.0 * math.pi, 2.0 * math.pi),
            st.floats(0.0, 1.0) | st.none(),
        ),
        max_size=16,
        unique_by=lambda entry: entry[0],
    ),
    color=st.sampled_from(COLORS),
)
def test_encoder_decoder_round_trip(
    ours: list[tuple[int, float, float, float, float | None]], color: TeamColor
) -> None:
    data = encode_detection(ours, team_color=color, camera_id=1, frame_number=9, t_capture=3.0)
    frame = decode(SslVisionDecoder(color), data)
    assert ids(frame) == [entry[0] for entry in ours]
    for obs, (_, x_m, y_m, heading, confidence) in zip(frame.observations, ours, strict=True):
        assert obs.x_m == pytest.approx(x_m, abs=1e-5)  # float32 millimetres
        assert obs.y_m == pytest.approx(y_m, abs=1e-5)
        assert obs.heading_rad == pytest.approx(heading, abs=1e-6)
        assert obs.confidence == pytest.approx(1.0 if confidence is None else confidence, abs=1e-7)


def _mutations() -> st.SearchStrategy[bytes]:
    """Valid packets with bytes flipped, cut or appended: nearer misses than random bytes."""
    base = packet(yellow=(robot(1, x=10.0), robot(2, orientation=None)), blue=(robot(1),))

    @st.composite
    def mutated(draw: st.DrawFn) -> bytes:
        data = bytearray(base)
        for _ in range(draw(st.integers(1, 4))):
            index = draw(st.integers(0, len(data) - 1))
            data[index] = draw(st.integers(0, 255))
        cut = draw(st.integers(0, len(data)))
        return bytes(data[:cut]) + draw(st.binary(max_size=8))

    return mutated()


@PROPERTY_SETTINGS
@given(data=st.binary(max_size=300) | _mutations(), color=st.sampled_from(COLORS))
def test_hostile_bytes_raise_only_protocol_errors(data: bytes, color: TeamColor) -> None:
    decoder = SslVisionDecoder(color)
    try:
        frame = decoder.decode(data)
    except p.ProtocolError as exc:
        assert not exc.fatal
        assert decoder.counters[f"rejected_{exc.code}"] == 1
        return
    assert frame is None or isinstance(frame, p.VisionFrame)


@PROPERTY_SETTINGS
@given(
    steps=st.lists(
        st.tuples(
            st.integers(0, 2),  # camera
            st.floats(0.0, 0.03),  # time since the previous packet [s]
            st.sets(st.integers(0, 3)),  # robots this camera sees
            st.floats(0.0, 1.0, width=32),  # their confidence
        ),
        min_size=1,
        max_size=40,
    )
)
def test_merge_never_doubles_and_never_starves(
    steps: list[tuple[int, float, set[int], float]],
) -> None:
    """Per robot, fed capture times are at least same_instant_s apart, and a sighting is
    dropped only when that robot was fed within owner_timeout_s + same_instant_s."""
    decoder = SslVisionDecoder("yellow")
    bound = decoder.owner_timeout_s + decoder.same_instant_s
    fed: dict[int, float] = {}
    t = 1000.0
    for number, (camera, dt, seen, confidence) in enumerate(steps):
        t += dt
        data = packet(
            yellow=tuple(robot(i, confidence=confidence) for i in sorted(seen)),
            camera_id=camera,
            frame_number=number,
            t_capture=t,
        )
        got = set(ids(decode(decoder, data)))
        for robot_id in seen:
            if robot_id in got:
                if robot_id in fed:
                    assert t - fed[robot_id] >= decoder.same_instant_s
                fed[robot_id] = t
            else:
                assert robot_id in fed and t - fed[robot_id] <= bound + 1e-9
