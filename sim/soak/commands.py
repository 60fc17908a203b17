"""The soak's random command streams: valid commands for the brain and the control socket.

:class:`Commands` makes seeded random commands that keep the robot on a small field (set
points and waypoints within +-:data:`FIELD_M`, velocity streams turned home beyond
:data:`HOME_RADIUS_M`, steered by the latest estimated pose); :func:`brain_stream` and
:func:`control_stream` are the two sources' schedules, sending through what they are given.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Awaitable, Callable

import protocol

__all__ = [
    "FIELD_M",
    "HOME_RADIUS_M",
    "VELOCITY_STREAM_HZ",
    "Commands",
    "brain_stream",
    "control_stream",
]

VELOCITY_STREAM_HZ = 20.0
FIELD_M = 0.6
"""setPoints and waypoints within +-FIELD_M of the origin; streams turn home beyond 0.8 m."""
HOME_RADIUS_M = 0.8


class Commands:
    """Random valid commands, steered by the latest estimated pose (``pose()``: x, y [m])."""

    def __init__(self, rng: random.Random, pose: Callable[[], tuple[float, float]]) -> None:
        self.rng = rng
        self.pose = pose

    def _xy(self) -> tuple[float, float]:
        return (
            round(self.rng.uniform(-FIELD_M, FIELD_M), 3),
            round(self.rng.uniform(-FIELD_M, FIELD_M), 3),
        )

    def velocity_heading(self) -> float:
        """A random direction, or towards the origin (+- 0.5 rad) when far out."""
        x, y = self.pose()
        if math.hypot(x, y) > HOME_RADIUS_M:
            angle = math.atan2(-y, -x) + self.rng.uniform(-0.5, 0.5)
        else:
            angle = self.rng.uniform(-math.pi, math.pi)
        return round(math.remainder(angle, math.tau), 4)

    def velocity(self, angle: float, speed: float) -> protocol.SetVelocity:
        """A setVelocity (the sender numbers it)."""
        return protocol.SetVelocity(
            seq=0, stamp_s=time.monotonic(), angle_rad=angle, speed_mps=speed
        )

    def setpoint(self) -> protocol.SetPoint:
        """A setPoint on the field, with a heading half of the time."""
        x, y = self._xy()
        heading = round(self.rng.uniform(-math.pi, math.pi), 4) if self.rng.random() < 0.5 else None
        return protocol.SetPoint(seq=0, stamp_s=time.monotonic(), x_m=x, y_m=y, heading_rad=heading)

    def trajectory(self) -> protocol.SetTrajectory:
        """A setTrajectory of 2-4 waypoints on the field, at rest at the last one."""
        points = []
        count = self.rng.randint(2, 4)
        for k in range(count):
            x, y = self._xy()
            last = k == count - 1
            vx = 0.0 if last else round(self.rng.uniform(-0.2, 0.2), 3)
            vy = 0.0 if last else round(self.rng.uniform(-0.2, 0.2), 3)
            points.append(protocol.Waypoint(x_m=x, y_m=y, vx_mps=vx, vy_mps=vy))
        return protocol.SetTrajectory(seq=0, stamp_s=time.monotonic(), waypoints=points)

    def kick(self) -> protocol.Kick:
        """A Kick at a random power."""
        return protocol.Kick(seq=0, stamp_s=time.monotonic(), power=round(self.rng.random(), 3))

    def halt(self) -> protocol.Halt:
        """A Halt."""
        return protocol.Halt(seq=0, stamp_s=time.monotonic())

    def status(self) -> protocol.StatusRequest:
        """A StatusRequest."""
        return protocol.StatusRequest(seq=0)


BRAIN_MIX: tuple[tuple[float, Callable[[Commands], protocol.Message], float, float], ...] = (
    (0.6, Commands.trajectory, 1.0, 4.0),
    (0.75, Commands.setpoint, 1.0, 4.0),
    (0.85, Commands.halt, 0.3, 1.0),
    (0.93, Commands.kick, 0.1, 0.5),
    (1.0, Commands.status, 0.1, 0.5),
)
"""The brain's single commands: (cumulative probability, the command, pause range [s])."""
BRAIN_STREAM_P = 0.45
"""The probability that the brain's next command is a setVelocity stream."""


async def brain_stream(cmd: Commands, send: Callable[[protocol.Message], Awaitable[None]]) -> None:
    """The brain's commands, forever: setVelocity streams at VELOCITY_STREAM_HZ for 1-4 s
    (BRAIN_STREAM_P of the time), else one command of BRAIN_MIX, with pauses between them."""
    rng = cmd.rng
    while True:
        roll = rng.random()
        if roll < BRAIN_STREAM_P:
            angle, speed = cmd.velocity_heading(), round(rng.uniform(0.05, 0.4), 3)
            for _ in range(round(rng.uniform(1.0, 4.0) * VELOCITY_STREAM_HZ)):
                await send(cmd.velocity(angle, speed))
                await asyncio.sleep(1.0 / VELOCITY_STREAM_HZ)
            pause = rng.uniform(0.0, 1.0)
        else:
            _, make, shortest, longest = next(m for m in BRAIN_MIX if roll < m[0])
            await send(make(cmd))
            pause = rng.uniform(shortest, longest)
        await asyncio.sleep(pause)


async def control_stream(cmd: Commands, send: Callable[[protocol.Message], object]) -> None:
    """The control socket's commands, forever, one every 1.5-5 s: a StatusRequest, setPoint,
    a short setVelocity burst, a Kick, or a Halt released by a setPoint 0.5-2 s later (an
    operator Halt latches: the brain's motion commands are refused until then)."""
    rng = cmd.rng
    while True:
        await asyncio.sleep(rng.uniform(1.5, 5.0))
        roll = rng.random()
        if roll < 0.35:
            send(cmd.status())
        elif roll < 0.6:
            send(cmd.setpoint())
        elif roll < 0.75:
            angle, speed = cmd.velocity_heading(), round(rng.uniform(0.05, 0.3), 3)
            for _ in range(5):
                send(cmd.velocity(angle, speed))
                await asyncio.sleep(1.0 / VELOCITY_STREAM_HZ)
        elif roll < 0.85:
            send(cmd.kick())
        else:
            send(cmd.halt())
            await asyncio.sleep(rng.uniform(0.5, 2.0))
            send(cmd.setpoint())
