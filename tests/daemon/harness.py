"""Test harness for the daemon: the real Daemon in this event loop, real sockets on 127.0.0.1.

:func:`running_stack` starts the simulated card (``racbot-sim card``, a process of its own
behind a card file in a temporary directory), the fake vision (photographing the card's
true pose from its information page, no truth feed), a brain (the fake brain service, or
the test's own :class:`ScriptedBrain` when a test needs byte-level control) and the
:class:`Daemon` (its soft side in this event loop, its control loop in a process it starts)
on the sim backend, and stops all of them at the end, whatever happened.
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
from pathlib import Path
from typing import Any

import tomli_w

import protocol
from protocol import Observation, Session
from racbotd.config_file import parse_config
from racbotd.daemon.core import SoftCore
from racbotd.daemon.notify import Notifier
from racbotd.daemon.service import Daemon
from racbotd.daemon.streams import StreamMessages
from racbotd.fpga.simcard import CardInfo, SimCardFile
from sim._procs import free_port, stop_process
from sim.brain_service import BrainService
from sim.card import spawn_card
from sim.scenario import Scenario, ScenarioCommand
from sim.vision_service import VisionService, VisionSettings

WAIT_S = 15.0
"""Generous bound on any single wait (a loaded 2-core machine)."""


async def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Poll ``predicate`` every 10 ms until true; TimeoutError after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


class CardTruth:
    """The vision's truth source: the simulated card's information page (the true pose)."""

    def __init__(self) -> None:
        self.card: SimCardFile | None = None
        self.robot_id = 0  # the daemon's robot.id

    def latest(self, _time_s: float) -> list[Observation] | None:
        if self.card is None:
            return None
        info = self.card.info()
        h = math.remainder(info.h_rad, math.tau)
        return [Observation(robot_id=self.robot_id, x_m=info.x_m, y_m=info.y_m, heading_rad=h)]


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


class CardPlant:
    """The simulated plant seen through the card's information page: ``pose()`` and
    ``state`` (x_m, y_m, h_rad, v_mps, w_radps) as the in-process plant offered them."""

    def __init__(self, card: SimCardFile) -> None:
        self._card = card

    def pose(self) -> tuple[float, float, float]:
        info = self._card.info()
        return info.x_m, info.y_m, info.h_rad

    @property
    def state(self) -> CardInfo:
        return self._card.info()


@dataclass
class Stack:
    """What :func:`running_stack` yields."""

    daemon: Daemon
    vision: VisionService
    brain: BrainService | None
    scripted: ScriptedBrain | None
    control_path: str
    card: SimCardFile
    card_process: asyncio.subprocess.Process
    directory: str

    @property
    def core(self) -> SoftCore:
        """The daemon's soft core (in this process)."""
        return self.daemon.core

    def truth(self) -> CardInfo:
        """The simulated card's information page now (true pose, bridges, watchdog)."""
        return self.card.info()

    def true_pose(self) -> tuple[float, float, float]:
        """The simulated robot's true pose (x, y, heading) now."""
        info = self.card.info()
        return info.x_m, info.y_m, info.h_rad

    @property
    def plant(self) -> CardPlant:
        """The simulated robot as the card process reports it (pose(), state)."""
        return CardPlant(self.card)

    async def halt_cleared_after(self, sent_s: float) -> float:
        """When the control loop cleared the PWM for the first Halt after ``sent_s`` (its
        clock, read right before the three register writes; its ``halt`` event)."""
        times = self.core.halt_times
        await wait_until(lambda: any(t > sent_s for t in times.values()))
        return min(t for t in times.values() if t > sent_s)

    @property
    def loop_pid(self) -> int:
        """The pid of the daemon's control-loop process."""
        assert self.daemon.loop is not None and self.daemon.loop.pid is not None
        return self.daemon.loop.pid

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
    brain_url: str | None = None,
) -> AsyncIterator[Stack]:
    """Card + vision + brain + daemon (sim backend) on free loopback ports and a temporary
    directory, all stopped at the end. ``brain_url``: the test's own brain server instead
    of a fake brain (``Stack.brain`` is then None)."""
    truth = CardTruth()
    vision = VisionService(
        truth,
        vision_settings or VisionSettings(latency_s=0.03, position_std_m=0.002),
        tcp_port=0 if vision_transport == "tcp" else None,
        udp_port=0 if vision_transport == "udp" else None,
    )
    own_brain = scripted_brain or brain_url is not None
    brain = None if own_brain else BrainService(Scenario("test", ()), port=0)
    scripted = ScriptedBrain() if scripted_brain else None
    tmp = tempfile.mkdtemp(prefix="racbotd-")
    daemon: Daemon | None = None
    task: asyncio.Task[int] | None = None
    card_process: asyncio.subprocess.Process | None = None
    try:
        await vision.start()
        vision_address = vision.tcp_address if vision_transport == "tcp" else vision.udp_address
        assert vision_address is not None
        if brain is not None:
            _, brain_port = await brain.start()
            brain_url = f"tcp://127.0.0.1:{brain_port}"
        elif scripted is not None:
            brain_url = f"tcp://127.0.0.1:{await scripted.start()}"
        data: dict[str, Any] = {
            "links": {
                "brain_url": brain_url,
                "vision_url": f"{vision_transport}://127.0.0.1:{vision_address[1]}",
                "control_socket_path": f"{tmp}/ctl.sock",
                "reconnect_initial_s": 0.05,
                "reconnect_max_s": 0.2,
            },
            "sim": {"truth_url": "", "card_path": f"{tmp}/card"},
            "recorder": {"directory": f"{tmp}/recordings"},
            # One command per test instead of a brain's steady stream: no deadman unless a
            # test asks for it.
            "safety": {"command_timeout_s": 30.0},
            # A loaded 2-core CI machine (or its host) stalls every process for tens of
            # milliseconds now and then: with the card's default 20 ms watchdog that is a
            # fault (tested on its own), which would stop the robot in tests about
            # something else.
            "fpga": {"watchdog_timeout_us": 65000},
            "control": {"loop": {"max_tick_period_s": 0.065}},
        }
        for section, values in (overrides or {}).items():
            data.setdefault(section, {}).update(values)
        config = parse_config(data, "test")
        truth.robot_id = config.robot.id
        config_path = f"{tmp}/racbotd.toml"
        with open(config_path, "wb") as handle:
            tomli_w.dump(data, handle)
        card_process = await spawn_card(config_path, f"{tmp}/card", log_path=f"{tmp}/card.log")
        card = SimCardFile(f"{tmp}/card")
        truth.card = card
        daemon = Daemon(config, notifier=notifier or Notifier.from_env({}))
        task = asyncio.create_task(daemon.run())
        async with asyncio.timeout(WAIT_S):
            while not daemon.ready.is_set():
                if task.done():
                    task.result()  # raises what stopped the start
                await asyncio.sleep(0.01)
        yield Stack(daemon, vision, brain, scripted, f"{tmp}/ctl.sock", card, card_process, tmp)
    finally:
        if daemon is not None:
            daemon.request_stop()
        if task is not None and not task.done():
            async with asyncio.timeout(WAIT_S):
                await task  # a daemon that failed to stop cleanly fails the test
        if truth.card is not None:
            truth.card.close()
            truth.card = None
        if card_process is not None:
            await stop_process(card_process, 5.0)
        if brain is not None:
            await brain.stop()
        if scripted is not None:
            await scripted.stop()
        await vision.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def write_config(workdir: Path, extra: str = "", name: str = "racbotd.toml") -> tuple[Path, Path]:
    """A config file whose links go to free ports where nothing listens, and whose simulated
    card is ``workdir/card``; (file, socket path)."""
    control = workdir / "control.sock"
    config = workdir / name
    config.write_text(
        "[links]\n"
        f'brain_url = "tcp://127.0.0.1:{free_port()}"\n'
        f'vision_url = "tcp://127.0.0.1:{free_port()}"\n'
        f'control_socket_path = "{control}"\n'
        "[sim]\n"
        'truth_url = ""\n'
        f'card_path = "{workdir / "card"}"\n'
        "[recorder]\n"
        f'directory = "{workdir / "recordings"}"\n' + extra
    )
    return config, control
