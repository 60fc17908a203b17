"""The daemon frozen (SIGSTOP) or killed (SIGKILL) while the robot drives (issue 10).

``racbotd --config TMP.toml`` runs as a real process on the sim backend; this test is its
brain (:class:`ScriptedBrain`) and its camera (the fake vision photographing the daemon's
ground-truth feed), and records that feed to see what the true robot did.

The simulated card lives inside the daemon's process and advances only when the daemon
syncs it (DAEMON.md, the sim backend). So a frozen daemon freezes the plant too; on SIGCONT
the plant integrates the whole stopped interval at once, with the card's watchdog counting
down in it: the bridges are cut ``fpga.watchdog_timeout_us`` after the last reload and the
robot coasts for the rest of the interval. What is observable afterwards, and checked: the
daemon finds the card's watchdog tripped (mode ``fault`` in Telemetry and Status), the true
speed right after the stop is well below the speed before it (a robot still driven would
have kept it), and the robot stops and recovers on the brain's next commands.

SIGKILL takes the plant with the daemon: no watchdog can be observed here. What is checked
is what the process model allows: the control socket is left stale, the brain and the
truth feed see their connections end, and a restarted daemon takes the socket over and
starts with PWM zero and a robot at rest. RELIABILITY.md says what a test against an
external card would need.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import signal
import socket
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import tomli_w

import protocol
from protocol import Session
from racbotd.control_client import ControlClient
from racbotd.daemon.streams import StreamMessages, close_writer
from sim._procs import free_port
from sim.truth import TruthSubscriber
from sim.vision_service import VisionService, VisionSettings
from tests.daemon.harness import ScriptedBrain, wait_until
from tests.reliability._helpers import STREAM_SPEED_MPS, Commander, brain_channel

pytestmark = [
    pytest.mark.asyncio,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux process signals"),
]

START_TIMEOUT_S = 30.0
"""Start -> brain connected and localised (imports included; a loaded 2-core machine)."""
STOP_TIMEOUT_S = 10.0
WATCHDOG_US = 65000
"""fpga.watchdog_timeout_us here: the harness's bound (a loaded machine stalls a process for
tens of milliseconds now and then; the production default is 20 ms)."""
FROZEN_S = 0.8
"""How long the daemon is stopped (below backend.MAX_SYNC_STEP_S = 1 s, so the plant
integrates all of it)."""


class TruthLog:
    """Every frame of the daemon's ground-truth feed: (capture time, x, y)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.samples: list[tuple[float, float, float]] = []
        self.connections = 0
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        while True:
            with contextlib.suppress(OSError, protocol.ProtocolError, TimeoutError):
                reader, writer = await asyncio.open_connection("127.0.0.1", self.port)
                try:
                    session = Session("vision", 0, accept_roles={"robot"})
                    writer.write(protocol.encode_frame(session.hello()))
                    messages = StreamMessages(reader)
                    self.connections += 1
                    while (message := await messages.next()) is not None:
                        if isinstance(message, protocol.VisionFrame) and message.observations:
                            obs = message.observations[0]
                            self.samples.append((message.capture_time_s, obs.x_m, obs.y_m))
                finally:
                    await close_writer(writer)
            await asyncio.sleep(0.05)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    def speed(self, t0: float, t1: float) -> float:
        """Mean true speed over [t0, t1] from the first and last sample in it [m/s]."""
        window = [s for s in self.samples if t0 <= s[0] <= t1]
        assert len(window) >= 2, f"no truth samples in [{t0:.3f}, {t1:.3f}]"
        (ta, xa, ya), (tb, xb, yb) = window[0], window[-1]
        return ((xb - xa) ** 2 + (yb - ya) ** 2) ** 0.5 / (tb - ta)


@dataclass
class Rig:
    """The test's brain, camera and truth recorder, and the daemon's config file."""

    tmp: Path
    config: Path
    control: Path
    brain: ScriptedBrain
    truth: TruthLog
    processes: list[asyncio.subprocess.Process]

    async def start_daemon(self, name: str = "racbotd") -> asyncio.subprocess.Process:
        with open(self.tmp / f"{name}.stderr", "wb") as err:
            process = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "racbotd.cli",
                "--config",
                str(self.config),
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.DEVNULL,
                stderr=err,
            )
        self.processes.append(process)
        return process

    def stderr(self, name: str = "racbotd") -> str:
        return (self.tmp / f"{name}.stderr").read_text(errors="replace")

    def telemetry_since(self, index: int) -> list[protocol.Telemetry]:
        return [m for m in self.brain.received[index:] if isinstance(m, protocol.Telemetry)]

    async def localised(self, since: int = 0) -> None:
        await wait_until(
            lambda: any(t.localised for t in self.telemetry_since(since)), START_TIMEOUT_S
        )


@contextlib.asynccontextmanager
async def rig() -> AsyncIterator[Rig]:
    """Brain, camera and truth recorder on free loopback ports; every process stopped."""
    tmp = Path(tempfile.mkdtemp(prefix="rbr-", dir="/tmp"))  # short: sun_path < 108 bytes
    brain = ScriptedBrain()
    truth_port = free_port()
    subscriber = TruthSubscriber("127.0.0.1", truth_port, reconnect_s=0.1)
    vision = VisionService(
        subscriber, VisionSettings(latency_s=0.03, position_std_m=0.002), udp_port=None
    )
    truth = TruthLog(truth_port)
    processes: list[asyncio.subprocess.Process] = []
    try:
        brain_port = await brain.start()
        await vision.start()
        await subscriber.start()
        truth.start()
        assert vision.tcp_address is not None
        control = tmp / "control.sock"
        config = tmp / "racbotd.toml"
        config.write_text(
            tomli_w.dumps(
                {
                    "links": {
                        "brain_url": f"tcp://127.0.0.1:{brain_port}",
                        "vision_url": f"tcp://127.0.0.1:{vision.tcp_address[1]}",
                        "control_socket_path": str(control),
                        "reconnect_initial_s": 0.05,
                        "reconnect_max_s": 0.2,
                    },
                    "sim": {"truth_url": f"tcp://127.0.0.1:{truth_port}"},
                    "safety": {"command_timeout_s": 30.0},
                    "telemetry": {"rate_hz": 50.0},
                    "fpga": {"watchdog_timeout_us": WATCHDOG_US},
                    "control": {"loop": {"max_tick_period_s": WATCHDOG_US * 1e-6}},
                }
            )
        )
        yield Rig(tmp, config, control, brain, truth, processes)
    finally:
        for process in processes:
            if process.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(process.pid, signal.SIGCONT)  # a stopped process cannot die
                    process.kill()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(STOP_TIMEOUT_S):
                        await process.wait()
        await truth.stop()
        await subscriber.stop()
        await vision.stop()
        await brain.stop()
        shutil.rmtree(tmp, ignore_errors=True)


async def drive(r: Rig, duration_s: float) -> Commander:
    """The brain streams setVelocity along +x (STREAM_SPEED_MPS) for ``duration_s``, then stops
    streaming (no Halt) once every command was answered."""
    commander = Commander(brain_channel(r.brain), rate_hz=20.0, status_every=10**9)
    commander.start()
    await asyncio.sleep(duration_s)
    await commander.stop()
    await wait_until(
        lambda: (
            len(commander.channel.answers(commander.sent, commander.start_index))
            == len(commander.sent)
        )
    )
    return commander


def lockstep_speed_after_freeze(frozen_s: float, window: tuple[float, float]) -> float:
    """The same robot in lock-step simulation (tests/daemon/test_core.py's Rig, the daemon's
    configuration): driven at STREAM_SPEED_MPS, then no tick for ``frozen_s`` (the card's
    watchdog cuts the bridges at its timeout), then coasting on; its mean speed over
    ``window`` after the freeze [m/s]."""
    from tests.daemon.test_core import DT, Rig

    rig = Rig(
        fpga={"watchdog_timeout_us": WATCHDOG_US},
        control={"loop": {"max_tick_period_s": WATCHDOG_US * 1e-6}},
    )
    rig.localise()
    rig.command(rig.velocity(STREAM_SPEED_MPS))
    rig.run(2.0, repeat=rig.velocity(STREAM_SPEED_MPS))
    rig.stall(frozen_s + window[0])
    x0 = rig.x
    rig.stall(window[1] - window[0])
    assert rig.card.watchdog_tripped
    return (rig.x - x0) / (round((window[1] - window[0]) / DT) * DT)


async def stop_cleanly(r: Rig, process: asyncio.subprocess.Process, name: str) -> None:
    process.send_signal(signal.SIGTERM)
    async with asyncio.timeout(STOP_TIMEOUT_S):
        assert await process.wait() == 0, r.stderr(name)[-3000:]
    assert "PWM cleared, outputs disabled" in r.stderr(name)


async def test_a_frozen_daemon_is_stopped_by_the_cards_watchdog_then_recovers() -> None:
    async with rig() as r:
        process = await r.start_daemon()
        await asyncio.wait_for(r.brain.connected.wait(), START_TIMEOUT_S)
        await r.localised()
        commander = await drive(r, 2.0)
        assert all(
            isinstance(commander.channel.answer_to(s, commander.start_index), protocol.Ack)
            for s in commander.sent
        )
        await asyncio.sleep(0.2)
        now = time.monotonic()
        before = r.truth.speed(now - 0.3, now)
        assert before == pytest.approx(STREAM_SPEED_MPS, abs=0.05)

        process.send_signal(signal.SIGSTOP)
        stopped_s = time.monotonic()
        await asyncio.sleep(0.1)  # what was in flight has arrived
        index = len(r.brain.received)
        await asyncio.sleep(FROZEN_S - 0.1)
        assert len(r.brain.received) == index  # frozen: not even Telemetry
        process.send_signal(signal.SIGCONT)
        resumed_s = time.monotonic()

        # The daemon finds the card's watchdog tripped over the frozen interval.
        await wait_until(lambda: any(t.mode == "fault" for t in r.telemetry_since(index)), 5.0)
        faulted = next(t for t in r.telemetry_since(index) if t.mode == "fault")
        assert "watchdog" in faulted.faults[0] and faulted.pwm == [0, 0]
        # The plant coasted from the trip on: a robot still driven would keep its speed.
        await wait_until(lambda: r.truth.samples[-1][0] > resumed_s + 0.3, 5.0)
        after = r.truth.speed(resumed_s + 0.05, resumed_s + 0.3)
        expected = lockstep_speed_after_freeze(resumed_s - stopped_s, (0.05, 0.3))
        print(
            f"\nfrozen {resumed_s - stopped_s:.2f} s: true speed {before:.3f} -> {after:.3f} "
            f"m/s (lock-step with the watchdog cut at its timeout: {expected:.3f})"
        )
        assert after < before - 0.04, (before, after)
        assert after == pytest.approx(expected, abs=0.02)  # cut at the timeout, then coasting
        client = await ControlClient.connect(str(r.control))
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, 5.0)
            assert isinstance(status, protocol.Status)
            assert status.counters["faults"] == 1 and status.mode == "fault"
        finally:
            await client.close()

        # The brain's next command clears the fault; its Halt stops the robot.
        again = Commander(brain_channel(r.brain), rate_hz=20.0, status_every=10**9).start()
        await asyncio.sleep(0.8)
        await again.finish()
        halted_s = time.monotonic()
        await wait_until(lambda: r.truth.samples[-1][0] > halted_s + 2.5, 6.0)
        assert r.truth.speed(halted_s + 2.0, halted_s + 2.5) < 0.02
        await stop_cleanly(r, process, "racbotd")


async def test_a_killed_daemon_leaves_a_stale_socket_and_a_restart_starts_safe() -> None:
    async with rig() as r:
        process = await r.start_daemon()
        await asyncio.wait_for(r.brain.connected.wait(), START_TIMEOUT_S)
        await r.localised()
        commander = await drive(r, 1.5)
        assert all(
            isinstance(commander.channel.answer_to(s, commander.start_index), protocol.Ack)
            for s in commander.sent
        )
        first_writer = r.brain.writer
        feeds = r.truth.connections

        process.kill()  # SIGKILL: no cleanup at all
        async with asyncio.timeout(STOP_TIMEOUT_S):
            assert await process.wait() == -signal.SIGKILL
        # The control socket file is left behind with nobody listening.
        assert r.control.exists()
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with contextlib.closing(probe), pytest.raises(ConnectionRefusedError):
            probe.connect(str(r.control))

        # A restarted daemon takes the socket over and starts safe: PWM zero, at rest, idle.
        index = len(r.brain.received)
        restarted = await r.start_daemon("restarted")
        await wait_until(lambda: r.brain.writer is not first_writer, START_TIMEOUT_S)
        await wait_until(lambda: bool(r.telemetry_since(index)), START_TIMEOUT_S)
        first = r.telemetry_since(index)[0]
        assert first.mode == "idle" and first.pwm == [0, 0], first
        assert abs(first.v_mps) < 0.01
        await wait_until(lambda: r.truth.connections > feeds, START_TIMEOUT_S)
        client = await ControlClient.connect(str(r.control))
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, 5.0)
            assert isinstance(status, protocol.Status)
            assert status.counters["faults"] == 0 and status.counters["commands"] == 0
        finally:
            await client.close()
        # And it drives for the brain again.
        await r.localised(index)
        commander = Commander(brain_channel(r.brain), rate_hz=20.0, status_every=10**9).start()
        await asyncio.sleep(0.5)
        await commander.finish()
        await stop_cleanly(r, restarted, "restarted")
