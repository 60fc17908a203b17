"""PROTOCOL.md as a brain or vision service written from it alone reads it: the codec and
the session must do what the text says (robot_id check, order of problems, `type` of the
wrong type, unknown keys in commands and reports, what is never answered)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import msgpack
import pytest
from pydantic import create_model

import protocol as p
from protocol._messages import _Report, _Wire

SPEC = Path(p.__file__).with_name("PROTOCOL.md").read_text(encoding="utf-8")


def section(number: int) -> str:
    """The text of section ``number`` (up to the next ``## `` heading)."""
    start = SPEC.index(f"\n## {number}. ")
    return SPEC[start : SPEC.index("\n## ", start + 1)]


def decode(obj: dict[str, Any]) -> p.Message:
    return p.decode_payload(msgpack.packb(obj, use_bin_type=True))


def refused(obj: dict[str, Any]) -> p.ProtocolError:
    with pytest.raises(p.ProtocolError) as caught:
        decode(obj)
    return caught.value


VELOCITY = {"type": "SetVelocity", "seq": 7, "stamp_s": 1.0, "angle_rad": 0.5, "speed_mps": 0.3}
TELEMETRY = p.Telemetry(
    seq=3,
    stamp_s=2.0,
    mode="velocity",
    localised=True,
    pose=p.Pose(x_m=0.1, y_m=0.2, heading_rad=0.3),
    covariance=[1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-3],
    v_mps=0.3,
    w_radps=0.0,
    mass_kg=1.5,
    inertia_kgm2=0.004,
    pwm=[100, -100],
    faults=[],
    vision_pose=p.Pose(x_m=0.1, y_m=0.2, heading_rad=0.3),
    true_pose=p.Pose(x_m=0.11, y_m=0.2, heading_rad=0.3),
)


# --- §6: robot_id ---------------------------------------------------------------------------


def hello(role: str, robot_id: int) -> p.Hello:
    return p.Hello(seq=5, version=1, role=role, robot_id=robot_id)  # type: ignore[arg-type]


@pytest.mark.parametrize("role", ["brain", "control"])
def test_the_robot_refuses_a_brain_or_control_hello_for_another_robot(role: str) -> None:
    robot = p.Session("robot", 3, accept_roles=(role,))
    error = robot.check_hello(hello(role, 4))
    assert error is not None and error.code == "out_of_range" and error.in_reply_to == 5
    assert "robot_id 4" in error.reason and not robot.up
    assert p.Session("robot", 3, accept_roles=(role,)).check_hello(hello(role, 3)) is None


def test_the_robot_does_not_check_robot_id_on_the_vision_link() -> None:
    robot = p.Session("robot", 3, accept_roles=("vision",))
    assert robot.check_hello(hello("vision", 0)) is None and robot.up


def test_a_brain_checks_the_robot_only_when_told_which_one() -> None:
    assert p.Session("brain", 0, accept_roles=("robot",)).check_hello(hello("robot", 9)) is None
    strict = p.Session("brain", 3, accept_roles=("robot",), accept_robot_id=3)
    assert strict.check_hello(hello("robot", 9)).code == "out_of_range"  # type: ignore[union-attr]


# --- §7: one code per message, in the documented order ----------------------------------------


def test_the_specs_own_typo_example_is_unknown_field() -> None:
    typo = {k: v for k, v in VELOCITY.items() if k != "speed_mps"} | {"speed": 0.3}
    error = refused(typo)
    assert type(error) is p.UnknownField and error.field == "speed" and error.seq == 7
    assert "more problem" in error.reason  # the missing speed_mps is counted, not hidden


@pytest.mark.parametrize(
    ("obj", "code", "field"),
    [
        # unknown key beats a wrong type and a missing key (nested keys included)
        (VELOCITY | {"stamp_s": "now", "accel": 1.0}, "unknown_field", "accel"),
        (
            {
                "type": "SetTrajectory",
                "seq": 1,
                "waypoints": [{"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy": 0.0}],
            },
            "unknown_field",
            "waypoints.0.vy",
        ),
        # missing beats a bad value that comes first in wire order
        ({"type": "Kick", "seq": 1, "stamp_s": "now"}, "missing_field", "power"),
        # among bad values, the first in wire order
        (VELOCITY | {"angle_rad": 99.0, "speed_mps": "fast"}, "out_of_range", "angle_rad"),
        # the version of a Hello before anything else in it (a newer Hello may differ)
        (
            {"type": "Hello", "seq": 0, "version": 2, "role": "coach", "robot_id": 1, "caps": 1},
            "unsupported_version",
            "version",
        ),
    ],
)
def test_several_problems_get_the_code_of_the_documented_order(obj, code, field) -> None:
    error = refused(obj)
    assert (error.code, error.field) == (code, field), error


@pytest.mark.parametrize("bad_type", [3, None, True, b"SetVelocity", ["SetVelocity"]])
def test_a_type_that_is_not_a_string_is_wrong_type(bad_type: object) -> None:
    error = refused(VELOCITY | {"type": bad_type})
    assert type(error) is p.WrongType and error.field == "type" and error.seq == 7


def test_a_type_absent_or_unknown_keeps_its_own_code() -> None:
    assert refused({k: v for k, v in VELOCITY.items() if k != "type"}).code == "missing_field"
    unknown = refused(VELOCITY | {"type": "Teleport"})
    assert unknown.code == "unknown_type" and "'Teleport'" in unknown.reason


def test_the_spec_lists_the_order_the_codec_follows() -> None:
    text = section(7)
    order = text[text.index("**One code per message.**") : text.index("So the typo")]
    items = {
        int(number): set(re.findall(r"`(\w+)`", body))
        for number, body in re.findall(r"^(\d)\. (.*?)(?=^\d\. |\Z)", order, re.M | re.S)
    }
    step = {
        code: max(n for n, codes in items.items() if code in codes)
        for code in (
            "not_a_map",
            "unknown_type",
            "unsupported_version",
            "unknown_field",
            "missing_field",
            "non_finite",
        )
    }
    assert list(step) == sorted(step, key=step.__getitem__), step


# --- §3 / §6: unknown keys refused in commands, ignored in reports ----------------------------


REPORT_NAMES = {cls.__name__ for cls in _Report.__subclasses__()}
"""The maps that ignore unknown keys (every other model of the schema refuses them)."""


def test_the_spec_names_exactly_the_maps_that_ignore_unknown_keys() -> None:
    text = section(3)
    rule = text[text.index("in a **report**") : text.index("**ignored**")]
    assert set(re.findall(r"`(\w+)`", rule)) == REPORT_NAMES
    expected = {"VisionFrame", "Status", "Telemetry", "Ack", "Error"}
    expected |= {"Observation", "Pose", "Point", "TrackingError", "LoopStats"}
    assert expected == REPORT_NAMES


@pytest.mark.parametrize(
    "obj",
    [
        VELOCITY | {"accel_mps2": 1.0},
        {"type": "Halt", "seq": 1, "stamp_s": 0.0, "why": "test"},
        {"type": "StatusRequest", "seq": 1, "verbose": True},
        {"type": "Hello", "seq": 0, "version": 1, "role": "brain", "robot_id": 3, "caps": 1},
        {
            "type": "SetTrajectory",
            "seq": 1,
            "stamp_s": 0.0,
            "waypoints": [{"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy_mps": 0.0, "t_s": 1.0}],
        },
    ],
    ids=["SetVelocity", "Halt", "StatusRequest", "Hello", "Waypoint"],
)
def test_commands_requests_and_hello_still_refuse_unknown_keys(obj) -> None:
    assert refused(obj).code == "unknown_field"


def test_an_older_peer_reads_a_newer_telemetry_without_its_new_fields() -> None:
    """A decoder built before ``vision_pose`` and ``true_pose`` existed (same rules: a
    report) reads today's Telemetry: the fields it knows are exactly today's."""
    newer_fields = ("vision_pose", "true_pose", "virtual_points")
    old_fields: dict[str, Any] = {
        name: (info.annotation, info)
        for name, info in p.Telemetry.model_fields.items()
        if name not in newer_fields
    }
    OldTelemetry = create_model("Telemetry", __base__=_Report, **old_fields)
    wire = p.encode_payload(TELEMETRY)
    old = OldTelemetry.model_validate(msgpack.unpackb(wire))
    assert old.model_dump() == TELEMETRY.model_dump(exclude=set(newer_fields))


def test_todays_peer_reads_an_older_telemetry_and_a_newer_one() -> None:
    older = TELEMETRY.model_dump(exclude_none=True, exclude={"vision_pose", "true_pose"})
    read = decode(older)
    assert isinstance(read, p.Telemetry) and read.true_pose is None
    newer = TELEMETRY.model_dump(exclude_none=True)
    newer["battery_v"] = 7.4  # a field of a later draft
    newer["pose"]["quality"] = 0.9  # inside a nested report map too
    read = decode(newer)
    assert read == TELEMETRY
    assert b"battery_v" not in p.encode_payload(read)  # nothing unknown is passed on


@pytest.mark.parametrize(
    "message",
    [
        p.Ack(seq=1, in_reply_to=0),
        p.Error(seq=2, in_reply_to=1, code="exceeds_limit", reason="too fast"),
        p.Status(
            seq=3,
            in_reply_to=2,
            daemon_version="0.1.0",
            uptime_s=1.0,
            mode="idle",
            localised=False,
            links={"brain": "up"},
            faults=[],
            counters={"ticks": 1},
        ),
        p.VisionFrame(
            seq=4,
            frame=1,
            capture_time_s=1.0,
            observations=[p.Observation(robot_id=3, x_m=0.0, y_m=0.0, heading_rad=0.0)],
        ),
    ],
    ids=lambda message: message.type,
)
def test_every_report_ignores_a_key_it_does_not_know(message: _Wire) -> None:
    obj = message.model_dump(exclude_none=True) | {"added_later": [1, 2]}
    if "observations" in obj:
        obj["observations"][0]["ball"] = False
    assert decode(obj) == message


def test_a_status_with_as_many_counters_as_the_spec_allows_decodes() -> None:
    counters = {f"counter_{i}": i for i in range(256)}  # §4: <= 256 entries
    status = p.Status(
        seq=1,
        in_reply_to=0,
        daemon_version="0.1.0",
        uptime_s=1.0,
        mode="idle",
        localised=False,
        links={},
        faults=[],
        counters=counters,
    )
    assert p.decode_payload(p.encode_payload(status)) == status


# --- §5: what is never answered ---------------------------------------------------------------


def test_section_5_says_only_ack_and_error_are_never_answered() -> None:
    text = " ".join(section(5).split())
    sentences = [s for s in re.split(r"(?<=\.)\s", text) if "never answered" in s]
    assert len(sentences) == 1, sentences
    assert set(re.findall(r"`(\w+)`", sentences[0])) == {"Ack", "Error"}
