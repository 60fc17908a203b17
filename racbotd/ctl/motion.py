"""racbotctl's motion commands: ``set-velocity``, ``set-trajectory``, ``set-point``,
``halt`` and ``kick``, each one message answered by an Ack (one line, exit 0) or refused.

``set-velocity --for S`` is the one that streams: it repeats the command within the
daemon's deadman and always ends with speed 0 (a stop, not a Halt), also on Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from dataclasses import dataclass

import protocol
from racbotd._cli_common import CtlError
from racbotd.control_client import ControlClient
from racbotd.ctl.connect import Target, command, run_online
from racbotd.ctl.errors import usage_error
from racbotd.ctl.interrupt import Interrupt, Interrupted
from racbotd.ctl.messages import (
    build_message,
    checked_angle,
    checked_number,
    waypoints_from_args,
    waypoints_from_file,
)

__all__ = [
    "MAX_FOR_S",
    "REPEAT_PERIOD_S",
    "halt_command",
    "kick_command",
    "set_point_command",
    "set_trajectory_command",
    "set_velocity_command",
]

REPEAT_PERIOD_S = 0.1
"""set-velocity --for re-sends the command this often [s]: five times within the daemon's
default deadman (safety.command_timeout_s, 0.5 s), so one late repeat does not stop it."""
MAX_FOR_S = 24 * 3600.0
"""Upper bound of set-velocity --for [s] (a typo guard, not a safety limit)."""


def _deadman_note(target: Target) -> str:
    """Why a single setVelocity stops soon, with the deadman of the configuration in use."""
    if target.command_timeout_s is not None:
        value = f"{target.command_timeout_s:g} s in {target.config_source}"
    else:
        from racbotd.config import SafetyConfig

        default = SafetyConfig.model_fields["command_timeout_s"].default
        value = f"{default:g} s by default"
    return (
        f"its deadman stops it after safety.command_timeout_s ({value}) unless repeated: "
        "use --for SECONDS"
    )


def set_velocity_command(args: argparse.Namespace) -> int:
    """``set-velocity ANGLE SPEED [--deg] [--for S]``: once, or streamed for S seconds."""
    angle = checked_angle("set-velocity", "ANGLE", args.angle, args.deg)
    speed = checked_number(
        "set-velocity", "SPEED [m/s]", args.speed, protocol.SetVelocity, "speed_mps"
    )
    duration = args.for_s
    if duration is not None and not (math.isfinite(duration) and 0.0 < duration <= MAX_FOR_S):
        raise usage_error(f"set-velocity: --for must be in (0, {MAX_FOR_S:g}] s, got {duration!r}")
    message = build_message(
        "set-velocity",
        protocol.SetVelocity,
        seq=0,
        stamp_s=0.0,
        angle_rad=angle,
        speed_mps=speed,
    )
    what = f"setVelocity {speed:.3f} m/s towards {angle:+.4f} rad ({math.degrees(angle):+.1f} deg)"

    async def once(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked {what}; {_deadman_note(target)}")
        return 0

    async def streamed(client: ControlClient, target: Target) -> int:
        assert duration is not None
        sent = await _stream_velocity(client, message, duration, target.timeout_s)
        if isinstance(sent, _Stopped):
            print(
                f"racbotctl: interrupted after {sent.commands} setVelocity command(s); "
                "speed 0 sent and acked",
                file=sys.stderr,
            )
            return sent.status
        print(f"racbotd acked {what} for {duration:g} s ({sent} commands), then speed 0")
        return 0

    return run_online(args, once if duration is None else streamed)


@dataclass(frozen=True)
class _Stopped:
    """set-velocity --for ended by a signal: commands sent before it, exit status."""

    commands: int
    status: int


async def _stream_velocity(
    client: ControlClient, message: protocol.SetVelocity, duration_s: float, timeout_s: float
) -> int | _Stopped:
    """Send ``message`` every REPEAT_PERIOD_S for ``duration_s``, then the same with speed 0
    (a stop, not a Halt: a Halt from the control socket latches the operator halt and locks
    the brain out). Returns the commands sent, or _Stopped after SIGINT/SIGTERM (speed 0
    sent first). The stop is sent on every way out once a command was accepted."""
    loop = asyncio.get_running_loop()
    stop = message.model_copy(update={"speed_mps": 0.0})
    start = loop.time()
    end = start + duration_s
    sent = 0
    with Interrupt() as interrupt:
        try:
            next_at = start
            while True:
                await interrupt.unless(command(client, message, timeout_s))
                sent += 1
                # No catching up in bursts after a stall: the next one a period from now.
                next_at = max(next_at + REPEAT_PERIOD_S, loop.time())
                if next_at >= end - 1e-6:
                    await interrupt.unless(asyncio.sleep(max(end - loop.time(), 0.0)))
                    break
                await interrupt.unless(asyncio.sleep(next_at - loop.time()))
        except Interrupted:
            await command(client, stop, timeout_s)
            return _Stopped(sent, interrupt.status)
        except CtlError:
            if sent:  # a repeat was refused or unanswered: still try to stop the robot
                with contextlib.suppress(CtlError):
                    await command(client, stop, min(timeout_s, 1.0))
            raise
    await command(client, stop, timeout_s)
    return sent


def set_trajectory_command(args: argparse.Namespace) -> int:
    """``set-trajectory X,Y[,VX,VY] ... | --file FILE``: one setTrajectory."""
    if args.file is not None and args.waypoints:
        raise usage_error("set-trajectory: give waypoints as arguments or with --file, not both")
    if args.file is not None:
        waypoints = waypoints_from_file(args.file)
    elif args.waypoints:
        waypoints = waypoints_from_args(args.waypoints)
    else:
        raise usage_error("set-trajectory: no waypoints: give X,Y[,VX,VY] arguments or --file FILE")
    message = build_message(
        "set-trajectory", protocol.SetTrajectory, seq=0, stamp_s=0.0, waypoints=waypoints
    )
    last = waypoints[-1]

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(
            f"racbotd acked setTrajectory: {len(waypoints)} waypoint(s), ending at "
            f"({last.x_m:.3f}, {last.y_m:.3f}) m"
        )
        return 0

    return run_online(args, body)


def set_point_command(args: argparse.Namespace) -> int:
    """``set-point X Y [HEADING] [--deg]``: one setPoint."""
    x = checked_number("set-point", "X [m]", args.x, protocol.SetPoint, "x_m")
    y = checked_number("set-point", "Y [m]", args.y, protocol.SetPoint, "y_m")
    heading = (
        None
        if args.heading is None
        else checked_angle("set-point", "HEADING", args.heading, args.deg)
    )
    message = build_message(
        "set-point", protocol.SetPoint, seq=0, stamp_s=0.0, x_m=x, y_m=y, heading_rad=heading
    )
    final = (
        "any heading"
        if heading is None
        else f"heading {heading:+.4f} rad ({math.degrees(heading):+.1f} deg)"
    )

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked setPoint: to ({x:.3f}, {y:.3f}) m, {final}")
        return 0

    return run_online(args, body)


def halt_command(args: argparse.Namespace) -> int:
    """``halt``: one Halt, which latches the operator halt (the brain is refused after it)."""

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, protocol.Halt(seq=0, stamp_s=0.0), target.timeout_s)
        print(
            "racbotd acked Halt: PWM cleared; operator halt latched: the brain is refused "
            "until a racbotctl motion command releases it"
        )
        return 0

    return run_online(args, body)


def kick_command(args: argparse.Namespace) -> int:
    """``kick [POWER]``: one Kick (0 .. 1, default 1)."""
    power = checked_number("kick", "POWER", args.power, protocol.Kick, "power")
    message = build_message("kick", protocol.Kick, seq=0, stamp_s=0.0, power=power)

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked Kick: power {power:.2f}")
        return 0

    return run_online(args, body)
