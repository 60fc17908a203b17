"""The daemon's processes frozen (SIGSTOP) or killed (SIGKILL) while the robot drives.

Real processes: the simulated card (``racbot-sim card``, its own clock), ``racbotd --config
TMP.toml`` (which starts its control loop as a second process), and in this test process
the brain (:class:`ScriptedBrain`), the camera (the fake vision photographing the card's
ground-truth feed) and a recorder of that feed. What is checked is what the true robot and
the card did, measured on the card's side (its information page):

- the whole daemon frozen: the card's own watchdog cuts the bridges
  ``fpga.watchdog_timeout_us`` after the last reload (+ 5 ms), the robot coasts; resumed,
  the daemon finds the trip (fault) and the brain's next command drives again;
- the control loop killed: the soft side clears the PWM through its own mapping of the card
  at once (long before the watchdog would) and racbotd exits non-zero;
- the soft side killed: the control loop clears the PWM and exits; the control socket is
  left stale; a restarted daemon takes it over and starts safe;
- the soft side frozen: the control loop ticks on (the watchdog never trips) and stops the
  robot itself after ``safety.soft_timeout_s``; resumed, the daemon says why.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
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
from racbotd.fpga.simcard import SimCardFile
from sim._procs import free_port, stop_process
from sim.card import spawn_card
from sim.truth import TruthSubscriber
from sim.vision_service import VisionService, VisionSettings
from tests.daemon.harness import ScriptedBrain, wait_until
from tests.reliability._helpers import STREAM_SPEED_MPS, Commander, brain_channel

pytestmark = [
    pytest.mark.asyncio,
    pytest.mark.slow,  # live daemons in their own processes: not in the fast lane
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux process signals"),
]

START_TIMEOUT_S = 30.0
"""Start -> brain connected and localised (imports included; a loaded 2-core machine)."""
STOP_TIMEOUT_S = 10.0
WATCHDOG_US = 20000
"""fpga.watchdog_timeout_us: the production default. The control loop runs at SCHED_FIFO
in a process of its own; the harness's 65 ms margin for tests about something else is not
needed here, where the watchdog is the subject."""
CUT_MARGIN_S = 0.005
"""The card cuts within its timeout + this after the last reload it saw (it samples its
registers every 0.5 ms)."""
FROZEN_S = 0.8


class TruthLog:
    """Every frame of the card's ground-truth feed: (capture time, x, y)."""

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
    """The card, the test's brain, camera and truth recorder, and the daemon's config."""

    tmp: Path
    config: Path
    control: Path
    card: SimCardFile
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

    async def loop_pid(self, name: str = "racbotd") -> int:
        """The pid of the daemon's control-loop process (from its start-up log line)."""
        pattern = re.compile(r"control loop process started \(pid (\d+)\)")
        await wait_until(lambda: pattern.search(self.stderr(name)) is not None, START_TIMEOUT_S)
        match = pattern.search(self.stderr(name))
        assert match is not None
        return int(match.group(1))

    def telemetry_since(self, index: int) -> list[protocol.Telemetry]:
        return [m for m in self.brain.received[index:] if isinstance(m, protocol.Telemetry)]

    async def localised(self, since: int = 0) -> None:
        await wait_until(
            lambda: any(t.localised for t in self.telemetry_since(since)), START_TIMEOUT_S
        )

    async def status(self) -> protocol.Status:
        client = await ControlClient.connect(str(self.control))
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, 5.0)
            assert isinstance(status, protocol.Status)
            return status
        finally:
            await client.close()


@contextlib.asynccontextmanager
async def rig() -> AsyncIterator[Rig]:
    """Card, brain, camera and truth recorder on free loopback ports; every process stopped."""
    tmp = Path(tempfile.mkdtemp(prefix="rbr-", dir="/tmp"))  # short: sun_path < 108 bytes
    brain = ScriptedBrain()
    truth_port = free_port()
    subscriber = TruthSubscriber("127.0.0.1", truth_port, reconnect_s=0.1)
    vision = VisionService(
        subscriber, VisionSettings(latency_s=0.03, position_std_m=0.002), udp_port=None
    )
    truth = TruthLog(truth_port)
    processes: list[asyncio.subprocess.Process] = []
    card_process: asyncio.subprocess.Process | None = None
    card: SimCardFile | None = None
    try:
        brain_port = await brain.start()
        await vision.start()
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
                    "sim": {
                        "truth_url": f"tcp://127.0.0.1:{truth_port}",
                        "card_path": str(tmp / "card"),
                    },
                    "safety": {"command_timeout_s": 30.0},
                    "telemetry": {"rate_hz": 50.0},
                    "fpga": {"watchdog_timeout_us": WATCHDOG_US},
                }
            )
        )
        card_process = await spawn_card(
            str(config), str(tmp / "card"), log_path=str(tmp / "card.log")
        )
        card = SimCardFile(str(tmp / "card"))
        await subscriber.start()
        truth.start()
        yield Rig(tmp, config, control, card, brain, truth, processes)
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
        if card is not None:
            card.close()
        if card_process is not None:
            await stop_process(card_process, STOP_TIMEOUT_S)
        shutil.rmtree(tmp, ignore_errors=True)


def _resume(*pids: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)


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
    assert all(
        isinstance(commander.channel.answer_to(s, commander.start_index), protocol.Ack)
        for s in commander.sent
    )
    return commander


async def driving(r: Rig) -> asyncio.subprocess.Process:
    """racbotd started, localised, the robot driving along +x at STREAM_SPEED_MPS."""
    process = await r.start_daemon()
    await asyncio.wait_for(r.brain.connected.wait(), START_TIMEOUT_S)
    await r.localised()
    await drive(r, 2.0)
    await asyncio.sleep(0.2)
    now = time.monotonic()
    assert r.truth.speed(now - 0.3, now) == pytest.approx(STREAM_SPEED_MPS, abs=0.05)
    return process


def lockstep_speed_after_freeze(window: tuple[float, float]) -> float:
    """The same robot in lock-step simulation (tests/daemon/test_core.py's Rig, the daemon's
    configuration): driven at STREAM_SPEED_MPS, then no tick (the card's watchdog cuts the
    bridges at its timeout), coasting on; its mean speed over ``window`` after the last
    tick [m/s]."""
    from tests.daemon.test_core import DT, Rig

    rig = Rig(fpga={"watchdog_timeout_us": WATCHDOG_US})
    rig.localise()
    rig.command(rig.velocity(STREAM_SPEED_MPS))
    rig.run(2.0, repeat=rig.velocity(STREAM_SPEED_MPS))
    rig.stall(window[0])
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
        process = await driving(r)
        loop_pid = await r.loop_pid()
        # Counted from here: a stall of the whole VM (steal) longer than the 20 ms watchdog
        # while driving is a fault of its own, cleared by the next streamed command.
        faults = (await r.status()).counters["faults"]
        trips = r.card.info().watchdog_trips
        now = time.monotonic()
        before = r.truth.speed(now - 0.3, now)
        os.kill(process.pid, signal.SIGSTOP)
        os.kill(loop_pid, signal.SIGSTOP)
        stopped_s = time.monotonic()
        try:
            await asyncio.sleep(0.1)  # what was in flight has arrived
            index = len(r.brain.received)
            await asyncio.sleep(FROZEN_S - 0.1)
            assert len(r.brain.received) == index  # frozen: not even Telemetry
            info = r.card.info()
        finally:
            _resume(loop_pid, process.pid)
        # The card's own watchdog cut the bridges, measured on its side.
        assert info.watchdog_trips == trips + 1 and info.bridges_enabled == 0
        cut_after_s = info.last_cut_s - info.last_reload_s
        print(f"\ncard: cut {cut_after_s * 1e3:.2f} ms after the last reload it saw")
        assert WATCHDOG_US * 1e-6 - 0.001 <= cut_after_s <= WATCHDOG_US * 1e-6 + CUT_MARGIN_S
        # The robot coasted from the cut on, as the same robot in lock-step simulation does
        # when its loop stops (a robot still driven would have kept its speed).
        window = (0.4, 0.75)
        after = r.truth.speed(stopped_s + window[0], stopped_s + window[1])
        expected = lockstep_speed_after_freeze(window)
        print(f"true speed {before:.3f} -> {after:.3f} m/s (lock-step: {expected:.3f})")
        assert after < before - 0.04, (before, after)
        assert after == pytest.approx(expected, abs=0.02)
        # The daemon finds the card's watchdog tripped.
        await wait_until(lambda: any(t.mode == "fault" for t in r.telemetry_since(index)), 5.0)
        faulted = next(t for t in r.telemetry_since(index) if t.mode == "fault")
        assert "watchdog" in faulted.faults[0] and faulted.pwm == [0, 0]
        status = await r.status()
        assert status.counters["faults"] == faults + 1, r.stderr()[-4000:]
        assert status.mode == "fault"
        # The brain's next command clears the fault; its Halt stops the robot.
        again = Commander(brain_channel(r.brain), rate_hz=20.0, status_every=10**9).start()
        await asyncio.sleep(0.8)
        await again.finish()
        halted_s = time.monotonic()
        await wait_until(lambda: r.truth.samples[-1][0] > halted_s + 2.5, 6.0)
        assert r.truth.speed(halted_s + 2.0, halted_s + 2.5) < 0.02
        await stop_cleanly(r, process, "racbotd")


async def test_a_killed_control_loop_clears_the_pwm_and_racbotd_exits_non_zero() -> None:
    async with rig() as r:
        process = await driving(r)
        loop_pid = await r.loop_pid()
        killed_s = time.monotonic()
        os.kill(loop_pid, signal.SIGKILL)
        async with asyncio.timeout(STOP_TIMEOUT_S):
            code = await process.wait()
        assert code == 1, r.stderr()[-3000:]
        assert "the control loop died" in r.stderr()
        info = r.card.info()
        # Cleared from the soft side, long before the card's watchdog would have.
        assert killed_s < info.last_pwm_zero_s < killed_s + WATCHDOG_US * 1e-6, (
            info.last_pwm_zero_s - killed_s
        )
        assert info.bridges_enabled == 0 and (info.duty_left, info.duty_right) == (0.0, 0.0)


async def test_a_killed_daemon_leaves_a_stale_socket_and_a_restart_starts_safe() -> None:
    async with rig() as r:
        process = await driving(r)
        loop_pid = await r.loop_pid()
        first_writer = r.brain.writer
        killed_s = time.monotonic()
        process.kill()  # SIGKILL of the soft side: no cleanup at all there
        async with asyncio.timeout(STOP_TIMEOUT_S):
            assert await process.wait() == -signal.SIGKILL
        # The control loop saw its channel end: PWM cleared, outputs disabled, it exits.
        await wait_until(lambda: not os.path.exists(f"/proc/{loop_pid}"), STOP_TIMEOUT_S)
        info = r.card.info()
        assert killed_s < info.last_pwm_zero_s < killed_s + WATCHDOG_US * 1e-6, (
            info.last_pwm_zero_s - killed_s
        )
        assert info.bridges_enabled == 0
        # The control socket file is left behind with nobody listening.
        assert r.control.exists()
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with contextlib.closing(probe), pytest.raises(ConnectionRefusedError):
            probe.connect(str(r.control))

        # A restarted daemon takes the socket over and starts safe: idle, counters zero; a
        # robot it finds still coasting (the card outlived the daemon) it brakes to rest
        # (idle is the Halt's reference: none) and then drives nothing: what is left on the
        # PWM is the braking's disturbance estimate, under 2 % duty (far below what moves
        # the robot; 16 runs left up to 1.2 %, so a 1 % bound failed one run in eight).
        index = len(r.brain.received)
        restarted = await r.start_daemon("restarted")
        await wait_until(lambda: r.brain.writer is not first_writer, START_TIMEOUT_S)
        await wait_until(lambda: bool(r.telemetry_since(index)), START_TIMEOUT_S)
        first = r.telemetry_since(index)[0]
        assert first.mode == "idle", first
        status = await r.status()
        assert status.counters["faults"] == 0 and status.counters["commands"] == 0
        full_scale = 32767

        def at_rest_and_released() -> bool:
            now = time.monotonic()
            last = r.telemetry_since(index)[-1]
            still = r.truth.speed(now - 0.5, now) < 0.005
            return still and max(abs(w) for w in last.pwm) < 0.02 * full_scale

        await wait_until(at_rest_and_released, 5.0)
        await asyncio.sleep(0.5)
        assert at_rest_and_released()
        assert all(t.mode == "idle" for t in r.telemetry_since(index))
        # And it drives for the brain again.
        await r.localised(index)
        commander = Commander(brain_channel(r.brain), rate_hz=20.0, status_every=10**9).start()
        await asyncio.sleep(0.5)
        await commander.finish()
        await stop_cleanly(r, restarted, "restarted")


async def test_a_stalled_soft_side_leaves_the_loop_ticking_and_it_stops_the_robot() -> None:
    async with rig() as r:
        process = await driving(r)
        # A long setVelocity deadman (30 s): only the soft-side timeout can stop it now.
        before = r.card.info()
        os.kill(process.pid, signal.SIGSTOP)
        try:
            stopped_s = time.monotonic()
            await asyncio.sleep(1.5)
            during = r.card.info()
            speed = r.truth.speed(stopped_s + 1.0, time.monotonic())
        finally:
            _resume(process.pid)
        # The control loop kept reloading the card's watchdog: no trip.
        assert during.watchdog_trips == before.watchdog_trips
        assert during.last_reload_s > stopped_s + 1.4
        # And it stopped the robot itself, under control.
        assert speed < 0.02, speed
        await wait_until(lambda: r.telemetry_since(0)[-1].mode == "halted", 5.0)
        status = await r.status()
        assert status.counters["soft_timeouts"] == 1
        # No fault of its own; a card watchdog trip is the machine stalling the control loop
        # itself (a loaded CI host), counted by the card, and not what this test is about.
        trips = r.card.info().watchdog_trips
        assert status.counters["faults"] == trips, (status.counters["faults"], trips, r.stderr())
        assert "heard nothing from this side" in r.stderr()
        await stop_cleanly(r, process, "racbotd")
