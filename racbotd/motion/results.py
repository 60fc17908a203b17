"""Outcomes of a command and the stable refusal codes of the motion layer.

The daemon turns :class:`Accepted` into a protocol ``Ack`` and :class:`Refused` into an
``Error`` whose ``code`` is :attr:`Refused.code` and whose ``reason`` is :attr:`Refused.reason`.
Codes are part of the daemon's interface: never rename one, only add.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "EXCEEDS_LIMIT",
    "INFEASIBLE_TRAJECTORY",
    "KICKER_RECHARGING",
    "REFUSAL_CODES",
    "TRAJECTORY_TOO_LONG",
    "UNSUPPORTED_COMMAND",
    "Accepted",
    "Refused",
]

EXCEEDS_LIMIT = "exceeds_limit"
INFEASIBLE_TRAJECTORY = "infeasible_trajectory"
TRAJECTORY_TOO_LONG = "trajectory_too_long"
KICKER_RECHARGING = "kicker_recharging"
UNSUPPORTED_COMMAND = "unsupported_command"

REFUSAL_CODES: dict[str, str] = {
    EXCEEDS_LIMIT: "setTrajectory: a waypoint's speed is above the planning speed limit "
    "(limit_fraction * control.kinematic.max_speed_mps); reason names the waypoint index, its "
    "speed and the limit. (setVelocity speeds are clamped instead, PROTOCOL.md.)",
    INFEASIBLE_TRAJECTORY: "setTrajectory: no segment duration keeps a segment inside the "
    "speed, acceleration, angular-speed and wheel-speed limits (e.g. a U-turn tighter than the "
    "wheels allow at the requested speeds, or a waypoint on top of the previous one with a "
    "different velocity), or a stop next to a segment whose reference stays below the tracking "
    "speed for more than motion.max_handover_distance_m; reason names the segment and the "
    "binding limit.",
    TRAJECTORY_TOO_LONG: "setTrajectory: the planned duration exceeds "
    "motion.max_trajectory_duration_s.",
    KICKER_RECHARGING: "Kick: a pulse is running or the kicker has not recharged yet; reason "
    "gives the time until it is ready.",
    UNSUPPORTED_COMMAND: "the motion planner was handed a message it does not execute (Kick "
    "goes to the Kicker; non-commands go nowhere).",
}
"""Every code the motion layer can refuse with, and what it means (also in MOTION.md)."""


class Accepted(NamedTuple):
    """The command was accepted and is executed from now on.

    ``clamped`` tells that a requested speed was reduced to the configured limit (setVelocity),
    ``note`` says how; ``duration_s`` is the planned duration of a trajectory (None when the
    motion has no planned end).
    """

    clamped: bool = False
    note: str = ""
    duration_s: float | None = None


class Refused(NamedTuple):
    """The command was refused; nothing changed. ``code`` is one of :data:`REFUSAL_CODES`."""

    code: str
    reason: str
