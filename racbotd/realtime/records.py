"""The records between the control loop (hard side) and the daemon (soft side).

The two processes talk over one ``AF_UNIX`` ``SOCK_SEQPACKET`` socket pair: each record is
one datagram (boundaries kept, order kept, bounded by the socket buffers), sent without
blocking; a side that cannot send drops and counts, it never waits.

- **Tick records** (hard -> soft, one per tick, :data:`TICKS_PER_DATAGRAM` to a datagram)
  are a fixed ``struct`` (:data:`TICK`, kind byte ``T``): the tick's timing, its inputs
  (time, counter reads, watchdog state, the ids of the plan, correction and kick in force,
  the odometry) and the 43 outputs of the control step
  (:class:`~racbotd.control.StepOutput`). The soft side's EKF propagates on the travels,
  Telemetry and the recorder read the outputs.
- **Messages** (both ways, kind byte ``M``) are msgpack arrays whose first element names
  them: soft -> hard :data:`TO_HARD` (``init``, ``halt``, ``plan``, ``correction``,
  ``kick``, ``alive``, ``snapshot``, ``stop``); hard -> soft events :data:`EVENTS`.

Sans-IO: this module builds and parses bytes; :mod:`racbotd.realtime.process` and
:mod:`racbotd.daemon.hard` move them. Import-light (msgpack, struct): the control loop
imports it.
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple

import msgpack

from racbotd.control.interfaces import Pose, StepMode, StepOutput

__all__ = [
    "CORE_EVENTS",
    "EVENTS",
    "MAX_RECORD_BYTES",
    "TICK",
    "TICKS_PER_DATAGRAM",
    "TO_HARD",
    "RecordError",
    "TickInputs",
    "TickRecord",
    "TickTiming",
    "decode",
    "decode_all",
    "encode_message",
    "encode_tick",
    "message",
]

TICKS_PER_DATAGRAM = 4
"""Tick records per datagram (4 ms at 1 kHz): the control loop sends a few at once, so the
channel costs it one system call, and the soft side one wake-up, per few ticks. An event
sends the ticks before it at once."""
MAX_RECORD_BYTES = 256 * 1024
"""Largest datagram either side sends (a 256-waypoint plan is ~60 KiB); the socket buffers
are sized for it."""

TO_HARD = frozenset({"init", "halt", "plan", "correction", "kick", "alive", "snapshot", "stop"})
"""Messages the soft side sends (see :mod:`racbotd.realtime.core` for their fields)."""
CORE_EVENTS = frozenset(
    {
        "fault",
        "fault_cleared",
        "fault_clear_failed",
        "card_dead",
        "halt",
        "deadman",
        "soft_timeout",
        "encoder_glitch",
    }
)
"""Events of :class:`~racbotd.realtime.core.HardCore`'s tick and halt (a replayed core emits
them again)."""
EVENTS = CORE_EVENTS | {
    "started",
    "scheduling",
    "bad_message",
    "snapshot",
    "dropped",
    "stopped",
    "fatal",
}
"""Events the hard side sends: ``[name, time_s, ...]``."""


class RecordError(ValueError):
    """A datagram is not a record of this module (what is wrong in the message)."""


class TickTiming(NamedTuple):
    """When the tick ran: its deadline, deadlines skipped before it, its own duration."""

    deadline_s: float
    missed: int
    tick_us: float  # wake-up to record packed (the send excluded) [us]


class TickInputs(NamedTuple):
    """What the tick read and what was in force (replay feeds these back)."""

    time_s: float  # CLOCK_MONOTONIC at wake-up: the step's time [s]
    counts_left: int  # raw 32-bit counter reads
    counts_right: int
    watchdog_tripped: bool  # the card's watchdog was found tripped
    outputs_held: bool  # a fault holds the PWM at zero after this tick
    status: int  # 0 the step ran, 1 the tick raised (fault), 2 card dead (not touched)
    plan_id: int  # the plan in force
    correction_id: int  # the map <- odom correction in force
    kick_id: int  # the last kick pulse taken
    encoder_glitches: int  # implausible counter reads rejected so far
    odom_x_m: float  # pose in the odom frame after this tick
    odom_y_m: float
    odom_h_rad: float
    d_left_m: float  # this tick's raw wheel travels (the EKF's odometry input)
    d_right_m: float


class TickRecord(NamedTuple):
    """One tick as the soft side receives it."""

    timing: TickTiming
    inputs: TickInputs
    output: StepOutput

    @property
    def odom(self) -> Pose:
        """The odometry pose after the tick."""
        i = self.inputs
        return Pose(i.odom_x_m, i.odom_y_m, i.odom_h_rad)


def _output_format() -> str:
    codes = []
    for name in StepOutput._fields:
        if name.startswith("pwm_word"):
            codes.append("h")
        elif name == "mode":
            codes.append("B")
        elif name in ("velocity_limited", "saturated", "adaptation_frozen", "fault"):
            codes.append("?")
        else:
            codes.append("d")
    return "".join(codes)


_TIMING_FMT = "dId"
_INPUTS_FMT = "dII??BIIIIddddd"
TICK = struct.Struct("<c" + _TIMING_FMT + _INPUTS_FMT + _output_format())
"""A tick record: b"T", :class:`TickTiming`, :class:`TickInputs`, :class:`StepOutput`."""
_N_TIMING = len(TickTiming._fields)
_N_INPUTS = len(TickInputs._fields)
_MODE_AT = _N_TIMING + _N_INPUTS + StepOutput._fields.index("mode")
_pack_tick = TICK.pack
_unpack_tick = TICK.unpack
_packb = msgpack.Packer(use_bin_type=True).pack


def encode_tick(timing: tuple[Any, ...], inputs: tuple[Any, ...], output: tuple[Any, ...]) -> bytes:
    """One tick record as a datagram (``timing``, ``inputs`` in their NamedTuple orders)."""
    return _pack_tick(b"T", *timing, *inputs, *output)


def encode_message(name: str, *fields: Any) -> bytes:
    """A message datagram: ``[name, *fields]`` as msgpack."""
    return b"M" + _packb([name, *fields])


def message(name: str, *fields: Any) -> list[Any]:
    """A message as the receiving side's decoder returns it (tests, lock-step)."""
    return [name, *fields]


def decode(datagram: bytes | memoryview) -> TickRecord | list[Any]:
    """A datagram back into a :class:`TickRecord` or a message list; RecordError if it is
    neither (an unknown kind, a truncated tick, bad msgpack, an unnamed message). A
    memoryview of a receive buffer will do: nothing returned refers to it."""
    kind = datagram[:1]
    if kind == b"T":
        if len(datagram) != TICK.size:
            raise RecordError(f"tick record of {len(datagram)} bytes, expected {TICK.size}")
        values = _unpack_tick(datagram)[1:]
        out = list(values[_N_TIMING + _N_INPUTS :])
        mode_at = _MODE_AT - _N_TIMING - _N_INPUTS
        try:
            out[mode_at] = StepMode(out[mode_at])
        except ValueError:
            raise RecordError(f"tick record with an unknown step mode {out[mode_at]}") from None
        return TickRecord(
            TickTiming(*values[:_N_TIMING]),
            TickInputs(*values[_N_TIMING : _N_TIMING + _N_INPUTS]),
            StepOutput(*out),
        )
    if kind == b"M":
        try:
            body = msgpack.unpackb(datagram[1:], raw=False, strict_map_key=False)
        except Exception as exc:  # msgpack raises several types for bad bytes
            raise RecordError(f"bad msgpack in a message: {exc}") from None
        if not isinstance(body, list) or not body or not isinstance(body[0], str):
            raise RecordError("a message must be a non-empty array starting with its name")
        return body
    raise RecordError(f"unknown record kind {kind!r}")


def decode_all(datagram: bytes | memoryview) -> list[TickRecord | list[Any]]:
    """Every record of a datagram: several tick records back to back, or one message;
    RecordError as :func:`decode`."""
    size = TICK.size
    if datagram[:1] == b"T" and len(datagram) > size:
        if len(datagram) % size:
            raise RecordError(f"tick records of {len(datagram)} bytes, not a multiple of {size}")
        return [decode(datagram[i : i + size]) for i in range(0, len(datagram), size)]
    return [decode(datagram)]
