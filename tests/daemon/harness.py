"""Test harness for the daemon: the real Daemon in this event loop, real sockets on 127.0.0.1.

:func:`running_stack` starts the fake vision (photographing the daemon's simulated plant
directly, no truth feed), a brain (the fake brain service, or the test's own
:class:`ScriptedBrain` when a test needs byte-level control) and the :class:`Daemon` on the
sim backend, and stops all of them at the end, whatever happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import shutil
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import protocol
from protocol import Observation, Session
from racbotd.config_file import parse_config
from racbotd.daemon.notify import Notifier
from racbotd.daemon.service import Daemon
from racbotd.daemon.streams import StreamMessages
from sim.brain_service import BrainService
from sim.scenario import Scenario, ScenarioCommand
from sim.vision_service import VisionService, VisionSettings

WAIT_S = 15.0
"""Generous bound on any single wait (a loaded 2-core machine)."""


async def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Poll ``predicate`` every 10 ms until true; TimeoutError after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


class PlantTruth:
    """The vision's truth source: the daemon's simulated plant, read in-process."""

    def __init__(self) -> None:
        self.daemon: Daemon | None = None

    def latest(self, _time_s: float) -> list[Observation] | None:
        daemon = self.daemon
        if daemon is None or daemon.backend is None or daemon.backend.robot is None:
            return None
        x, y, h = daemon.backend.robot.plant.pose()
        h = math.remainder(h, math.tau)
        return [Observation(robot_id=0, x_m=x, y_m=y, heading_rad=h)]


class ScriptedBrain:
    """A minimal brain server under the test's control: one connection, raw frames."""

    def __init__(self) -> None:
        self.server: asyncio.Server | None = None
        self.port = 0
        self.connected = asyncio.Event()
        self.writer: asyncio.StreamWriter | None = None
        self.messages: StreamMessages | None = None
        self.session = Session("brain", 0, accept_roles=("robot",))
        self.received: list[protocol.Message] = []
        self._reader_task: asyncio.Task[None] | None = None

    async def start(self, port: int = 0) -> int:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", port)
        self.port = self.server.sockets[0].getsockname()[1]
        return self.port

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.session = Session("brain", 0, accept_roles=("robot",))
        writer.write(protocol.encode_frame(self.session.hello()))
        self.messages = StreamMessages(reader)
        hello = await self.messages.next()
        assert hello is not None and self.session.check_hello(hello) is None
        self.writer = writer
        self.connected.set()
        try:
            while (message := await self.messages.next()) is not None:
                self.received.append(message)
        except (ConnectionError, asyncio.CancelledError):
            pass

    def send(self, message: protocol.Message) -> float:
        """Write one frame now; returns time.monotonic() just before the write."""
        assert self.writer is not None
        frame = protocol.encode_frame(message)
        t = time.monotonic()
        self.writer.write(frame)
        return t

    def replies_to(self, seq: int) -> list[protocol.Message]:
        return [
            m
            for m in self.received
            if isinstance(m, protocol.Ack | protocol.Error) and m.in_reply_to == seq
        ]

    async def stop(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.server is not None:
            self.server.close()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await self.server.wait_closed()


@dataclass
class Stack:
    """What :func:`running_stack` yields."""

    daemon: Daemon
    vision: VisionService
    brain: BrainService | None
    scripted: ScriptedBrain | None
    control_path: str

    @property
    def plant(self) -> Any:
        assert self.daemon.backend is not None and self.daemon.backend.robot is not None
        return self.daemon.backend.robot.plant

    @property
    def core(self) -> Any:
        assert self.daemon.core is not None
        return self.daemon.core

    def command(self, message: protocol.Message) -> None:
        """Send ``message`` from the fake brain now (at_s is ignored when injected)."""
        assert self.brain is not None
        assert self.brain.inject(ScenarioCommand(0.0, message, 0)) == 1


def velocity(angle_rad: float, speed_mps: float) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=0, stamp_s=0.0, angle_rad=angle_rad, speed_mps=speed_mps)


@contextlib.asynccontextmanager
async def running_stack(
    overrides: dict[str, Any] | None = None,
    *,
    scripted_brain: bool = False,
    vision_settings: VisionSettings | None = None,
    notifier: Notifier | None = None,
    vision_transport: str = "tcp",
) -> AsyncIterator[Stack]:
    """Vision + brain + daemon (sim backend) on free loopback ports, all stopped at the end."""
    truth = PlantTruth()
    vision = VisionService(
        truth,
        vision_settings or VisionSettings(latency_s=0.03, position_std_m=0.002),
        tcp_port=0 if vision_transport == "tcp" else None,
        udp_port=0 if vision_transport == "udp" else None,
    )
    brain = None if scripted_brain else BrainService(Scenario("test", ()), port=0)
    scripted = ScriptedBrain() if scripted_brain else None
    tmp = tempfile.mkdtemp(prefix="racbotd-")
    daemon: Daemon | None = None
    task: asyncio.Task[int] | None = None
    try:
        await vision.start()
        vision_address = vision.tcp_address if vision_transport == "tcp" else vision.udp_address
        assert vision_address is not None
        if brain is not None:
            _, brain_port = await brain.start()
        else:
            assert scripted is not None
            brain_port = await scripted.start()
        data: dict[str, Any] = {
            "links": {
                "brain_url": f"tcp://127.0.0.1:{brain_port}",
                "vision_url": f"{vision_transport}://127.0.0.1:{vision_address[1]}",
                "control_socket_path": f"{tmp}/ctl.sock",
                "reconnect_initial_s": 0.05,
                "reconnect_max_s": 0.2,
            },
            "sim": {"truth_url": ""},
            "recorder": {"directory": f"{tmp}/recordings"},
            # One command per test instead of a brain's steady stream: no deadman unless a
            # test asks for it.
            "safety": {"command_timeout_s": 30.0},
            # A loaded 2-core CI machine stalls a process for tens of milliseconds now and
            # then: with the card's default 20 ms watchdog that is a fault (tested in
            # test_core.py), which would stop the robot in tests about something else.
            "fpga": {"watchdog_timeout_us": 65000},
            "control": {"loop": {"max_tick_period_s": 0.065}},
        }
        for section, values in (overrides or {}).items():
            data.setdefault(section, {}).update(values)
        config = parse_config(data, "test")
        daemon = Daemon(config, notifier=notifier or Notifier.from_env({}))
        truth.daemon = daemon
        task = asyncio.create_task(daemon.run())
        async with asyncio.timeout(WAIT_S):
            while not daemon.ready.is_set():
                if task.done():
                    task.result()  # raises what stopped the start
                await asyncio.sleep(0.01)
        yield Stack(daemon, vision, brain, scripted, f"{tmp}/ctl.sock")
    finally:
        if daemon is not None:
            daemon.request_stop()
        if task is not None:
            async with asyncio.timeout(WAIT_S):
                await task  # a daemon that failed to stop cleanly fails the test
        if brain is not None:
            await brain.stop()
        if scripted is not None:
            await scripted.stop()
        await vision.stop()
        shutil.rmtree(tmp, ignore_errors=True)
