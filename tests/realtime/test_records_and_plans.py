"""The records between the control loop and the soft side, and plans as plain data.

Properties (hypothesis): every tick record and message survives the channel's encoding bit
for bit; a plan compiled by the planner, encoded, decoded (as the control loop does) samples
exactly the same references at any time; malformed datagrams and plans are refused with a
clear error instead of being half-read.
"""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose, StepMode, StepOutput
from racbotd.motion import MotionPlanner
from racbotd.motion.plan import PlanError, PlanSampler, decode_plan, encode_plan
from racbotd.realtime.records import (
    TICK,
    RecordError,
    TickInputs,
    TickRecord,
    TickTiming,
    decode,
    encode_message,
    encode_tick,
)

_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
_u32 = st.integers(0, 2**32 - 1)
_word = st.integers(-32768, 32767)


def _outputs(draw: st.DrawFn) -> StepOutput:
    values = []
    for name in StepOutput._fields:
        if name.startswith("pwm_word"):
            values.append(draw(_word))
        elif name == "mode":
            values.append(draw(st.sampled_from(list(StepMode))))
        elif name in ("velocity_limited", "saturated", "adaptation_frozen", "fault"):
            values.append(draw(st.booleans()))
        else:
            values.append(draw(_float))
    return StepOutput(*values)


@st.composite
def tick_records(draw: st.DrawFn) -> TickRecord:
    timing = TickTiming(draw(_float), draw(_u32), draw(_float))
    inputs = TickInputs(
        draw(_float),
        draw(_u32),
        draw(_u32),
        draw(st.booleans()),
        draw(st.booleans()),
        draw(st.integers(0, 2)),
        draw(_u32),
        draw(_u32),
        draw(_u32),
        draw(_u32),
        *(draw(_float) for _ in range(5)),
    )
    return TickRecord(timing, inputs, _outputs(draw))


def _same(a: object, b: object) -> bool:
    """Equal, NaN equal to NaN (bit-exact floats compare by repr)."""
    return repr(a) == repr(b)


@settings(max_examples=200, deadline=None)
@given(tick_records())
def test_a_tick_record_survives_the_channel_bit_for_bit(record: TickRecord) -> None:
    datagram = encode_tick(record.timing, record.inputs, record.output)
    assert len(datagram) == TICK.size
    back = decode(datagram)
    assert isinstance(back, TickRecord)
    assert _same(back, record)
    assert isinstance(back.output.mode, StepMode)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["plan", "correction", "kick", "halt", "event"]),
    st.lists(st.one_of(_float, _u32, st.text(max_size=20), st.none()), max_size=8),
)
def test_a_message_survives_the_channel(name: str, fields: list[object]) -> None:
    back = decode(encode_message(name, *fields))
    assert isinstance(back, list) and _same(back, [name, *fields])


@pytest.mark.parametrize(
    "datagram, what",
    [
        (b"", "unknown record kind"),
        (b"X123", "unknown record kind"),
        (b"T" + b"\0" * 10, "tick record of 11 bytes"),
        (b"M\xc1", "bad msgpack"),
        (b"M" + msgpack.packb({"a": 1}), "non-empty array"),
        (b"M" + msgpack.packb([1, 2]), "non-empty array"),
    ],
)
def test_a_malformed_datagram_is_refused_with_what_is_wrong(datagram: bytes, what: str) -> None:
    with pytest.raises(RecordError, match=what):
        decode(datagram)


def test_a_tick_record_with_an_unknown_step_mode_is_refused() -> None:
    def datagram(mode: StepMode) -> bytes:
        out = [0.0] * len(StepOutput._fields)
        out[0] = out[1] = 0  # the PWM words
        out[StepOutput._fields.index("mode")] = mode
        for flag in ("velocity_limited", "saturated", "adaptation_frozen", "fault"):
            out[StepOutput._fields.index(flag)] = False
        inputs = TickInputs(0.0, 0, 0, False, False, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return encode_tick(TickTiming(0.0, 0, 0.0), inputs, StepOutput(*out))

    a, b = datagram(StepMode.HALT), datagram(StepMode.TRACK)
    [at] = [i for i in range(len(a)) if a[i] != b[i]]  # the mode's byte
    bad = bytearray(a)
    bad[at] = 99
    with pytest.raises(RecordError, match="unknown step mode 99"):
        decode(bytes(bad))


# --- plans -----------------------------------------------------------------------------------

CONFIG = RacbotdConfig()
_coord = st.floats(-3.0, 3.0, allow_nan=False)
_speed = st.floats(0.0, 0.6, allow_nan=False)
_angle = st.floats(-math.pi, math.pi, allow_nan=False)


@st.composite
def commands(draw: st.DrawFn) -> protocol.Message:
    kind = draw(st.sampled_from(["velocity", "point", "trajectory"]))
    if kind == "velocity":
        return protocol.SetVelocity(
            seq=1, stamp_s=0.0, angle_rad=draw(_angle), speed_mps=draw(_speed)
        )
    if kind == "point":
        heading = draw(st.none() | _angle)
        return protocol.SetPoint(
            seq=1, stamp_s=0.0, x_m=draw(_coord), y_m=draw(_coord), heading_rad=heading
        )
    waypoints = [
        protocol.Waypoint(x_m=draw(_coord), y_m=draw(_coord), vx_mps=draw(_speed) * 0.5, vy_mps=0.0)
        for _ in range(draw(st.integers(1, 4)))
    ]
    return protocol.SetTrajectory(seq=1, stamp_s=0.0, waypoints=waypoints)


@settings(max_examples=60, deadline=None)
@given(
    commands(),
    st.floats(0.0, 0.5, allow_nan=False),
    st.lists(st.floats(-1.0, 40.0, allow_nan=False), min_size=1, max_size=30),
)
def test_a_plan_decoded_by_the_control_loop_samples_exactly_what_the_planner_built(
    command, speed, times
) -> None:
    planner = MotionPlanner(CONFIG.motion, CONFIG.control.kinematic, CONFIG.control.geometry)
    result = planner.command(command, Pose(0.1, -0.2, 0.3), 10.0, (speed, 0.0))
    plan = planner.plan
    wire = msgpack.unpackb(msgpack.packb(encode_plan(plan)), strict_map_key=False)
    decoded = decode_plan(wire)
    assert decoded.mode == plan.mode and decoded.issued_s == plan.issued_s
    ours, theirs = PlanSampler(plan), PlanSampler(decoded)
    for t in sorted(times):
        assert _same(ours.sample(10.0 + t), theirs.sample(10.0 + t)), (result, t)


@pytest.mark.parametrize(
    "data, what",
    [
        ([], "a plan is"),
        (["flying", 0.0, None, [], [[0.0, 0, None]]], "unknown plan mode"),
        (["point", 0.0, None, [], []], "list of phases"),
        (["point", 0.0, None, [], [[0.0, 7, None]]], "unknown kind"),
        (["point", 0.0, None, [], [[0.0, 0, [1.0, "x", None]]]], "expected a number"),
        (["velocity", 0.0, None, [], [[0.0, 1, 0.0, 0, 0, 0, 0.1, 0.3, 0.0]]], "acceleration"),
        (
            ["trajectory", 0.0, 1.0, [], [[0.0, 2, *([0.0] * 9), 0.0, 0.0, 0.0, None, None]]],
            "duration must be positive",
        ),
    ],
)
def test_a_malformed_plan_is_refused_with_what_is_wrong(data, what) -> None:
    with pytest.raises(PlanError, match=what):
        decode_plan(data)
