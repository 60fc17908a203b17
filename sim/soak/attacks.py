"""Hostile connections on the daemon's control socket: what each attack sends, what came back.

Each attack is one extra connection that says something the daemon must refuse without
harm to the connections it serves: bytes that are no frame, a 4 GiB length prefix, bad
Hellos, an unknown type, a NaN speed, too many waypoints, a truncated frame then silence,
or silence. The soak holds it open :data:`HOSTILE_HOLD_S` (longer than the daemon's Hello
timeout), counting the Errors the daemon sends and whether it closed the connection first.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack

import protocol

__all__ = [
    "HOSTILE_HOLD_S",
    "HOSTILE_KINDS",
    "HostileTally",
    "attack_payload",
    "hostile_connection",
]

HOSTILE_KINDS = (
    "garbage",
    "huge_length",
    "bad_version",
    "wrong_role",
    "garbage_after_hello",
    "unknown_type",
    "nan_speed",
    "too_many_waypoints",
    "truncated_then_silence",
    "silent",
)
HOSTILE_HOLD_S = 2.5
"""A hostile connection is closed by us after this long (the daemon's Hello timeout is 2 s)."""


@dataclass
class HostileTally:
    """Every hostile connection of a run: how many, of which attack, what the daemon did."""

    connections: int = 0
    by_attack: Counter[str] = field(default_factory=Counter)
    errors_received: int = 0
    closed_by_daemon: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The report's ``hostile`` object."""
        return {
            "connections": self.connections,
            "by_attack": dict(self.by_attack),
            "errors_received": self.errors_received,
            "closed_by_daemon": self.closed_by_daemon,
        }


def _frame(payload: dict[str, Any]) -> bytes:
    """A length-prefixed msgpack frame of anything (the protocol's framing, no validation)."""
    body = msgpack.packb(payload, use_bin_type=True)
    return struct.pack(">I", len(body)) + body


def attack_payload(attack: str, rng: random.Random) -> bytes:
    """The bytes ``attack`` (one of HOSTILE_KINDS) writes on connecting; KeyError otherwise.
    Every call draws the same random bytes from ``rng`` whatever the attack, so a seed's
    later attacks do not depend on which came first."""
    version = protocol.PROTOCOL_VERSION
    hello = protocol.encode_frame(
        protocol.Hello(seq=0, version=version, role="control", robot_id=0)
    )
    halt = _frame({"type": "Halt", "seq": 1, "stamp_s": 0.0})
    velocity = {"type": "SetVelocity", "seq": 1, "stamp_s": 0.0, "angle_rad": 0.0}
    waypoint = {"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy_mps": 0.0}
    trajectory = {"type": "SetTrajectory", "seq": 1, "stamp_s": 0.0}
    payloads = {
        "garbage": rng.randbytes(256),
        "huge_length": struct.pack(">I", 0xFFFFFFFF) + rng.randbytes(64),
        "bad_version": _frame(
            {"type": "Hello", "seq": 0, "version": 999, "role": "control", "robot_id": 0}
        ),
        "wrong_role": _frame(
            {"type": "Hello", "seq": 0, "version": version, "role": "vision", "robot_id": 0}
        ),
        "garbage_after_hello": hello + rng.randbytes(256),
        "unknown_type": hello + _frame({"type": "Teleport", "seq": 1, "x_m": 1.0}),
        "nan_speed": hello + _frame({**velocity, "speed_mps": math.nan}),
        "too_many_waypoints": hello + _frame({**trajectory, "waypoints": [waypoint] * 1000}),
        "truncated_then_silence": hello + halt[: len(halt) // 2],
        "silent": b"",
    }
    return payloads[attack]


async def hostile_connection(
    path: str, attack: str, rng: random.Random, tally: HostileTally
) -> dict[str, Any]:
    """One hostile connection to the control socket at ``path``, counted in ``tally``; what
    the daemon did about it (``errors_received``, ``closed_by_daemon``)."""
    tally.connections += 1
    tally.by_attack[attack] += 1
    payload = attack_payload(attack, rng)
    errors, closed = 0, False
    reader, writer = await asyncio.open_unix_connection(path)
    try:
        writer.write(payload)
        with contextlib.suppress(OSError):
            await writer.drain()
        decoder = protocol.FrameDecoder()
        deadline = time.monotonic() + HOSTILE_HOLD_S
        while (left := deadline - time.monotonic()) > 0:
            try:
                async with asyncio.timeout(left):
                    data = await reader.read(65536)
            except (TimeoutError, OSError):
                break
            if not data:
                closed = True
                break
            decoder.feed(data)
            with contextlib.suppress(protocol.ProtocolError):
                while (message := decoder.next_message()) is not None:
                    errors += isinstance(message, protocol.Error)
    finally:
        writer.close()
        with contextlib.suppress(OSError, TimeoutError):
            async with asyncio.timeout(2.0):
                await writer.wait_closed()
    tally.errors_received += errors
    tally.closed_by_daemon += closed
    return {"errors_received": errors, "closed_by_daemon": closed}
