"""Fault injection against a live daemon on the sim backend (issue 10): a brain that keeps
dropping the connection, a connect storm on the control socket, a vision clock jump, an
impossible encoder jump, the FPGA register window raising on read or on write. Each test
checks that the well-behaved peer's commands were all answered, in order, and what the
motors did (PWM at the simulated card's outputs, the true robot at rest after a Halt).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time

import pytest

import protocol
from protocol import Session
from racbotd.control_client import ControlClient
from racbotd.daemon.notify import Notifier
from racbotd.daemon.streams import StreamMessages
from racbotd.fpga import hostmot4 as hm
from tests.daemon.harness import WAIT_S, running_stack, wait_until
from tests.reliability._helpers import (
    STREAM_SPEED_MPS,
    Channel,
    Commander,
    RawPeer,
    assert_comes_to_rest,
    assert_no_fault,
    at_rest,
    brain_channel,
    pwm_cut,
    pwm_outputs,
    ready_brain,
)

pytestmark = pytest.mark.asyncio


def estimate_error_m(stack) -> float:
    x, y, _ = stack.plant.pose()
    est = stack.core.estimator.pose
    return math.hypot(est.x_m - x, est.y_m - y)


async def operator(stack) -> tuple[ControlClient, Commander, asyncio.Task[None]]:
    """A control client commanding at 10 Hz (StatusRequests and setVelocity)."""
    client = await ControlClient.connect(stack.control_path)
    received: list[protocol.Message] = []

    async def read() -> None:
        with contextlib.suppress(ConnectionError):
            while (message := await client.next()) is not None:
                received.append(message)

    reader = asyncio.create_task(read())
    commander = Commander(Channel(client.send, received), rate_hz=10.0, status_every=2).start()
    return client, commander, reader


# --- links ------------------------------------------------------------------------------------


async def test_a_brain_reconnect_storm_is_bounded_by_the_back_off(caplog) -> None:
    """For 3 s a brain that accepts and hangs up at once, every other time after a Hello of
    protocol version 2: the daemon refuses those (unsupported_version) and retries under
    its back-off (bounded count); an operator loses nothing; a real brain is back."""
    hangups = {"n": 0}
    refusals: list[str] = []

    async def flapping(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        hangups["n"] += 1
        if hangups["n"] % 2:
            writer.write(protocol.encode_frame(Session("brain", 0, ()).hello()))
            writer.close()
            return
        hello = protocol.Hello(seq=0, version=2, role="brain", robot_id=0)
        writer.write(protocol.encode_frame(hello))
        with contextlib.suppress(ConnectionError, protocol.ProtocolError, TimeoutError):
            async with asyncio.timeout(WAIT_S):
                messages = StreamMessages(reader)
                while (message := await messages.next()) is not None:
                    if isinstance(message, protocol.Error):
                        refusals.append(message.code)
        writer.close()

    server = await asyncio.start_server(flapping, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    config = {"links": {"brain_url": f"tcp://127.0.0.1:{port}"}}
    try:
        async with running_stack(config) as stack:
            await wait_until(lambda: stack.core.localised)
            client, commander, reader = await operator(stack)
            t0 = time.monotonic()
            connects0 = stack.daemon.brain.stats.connects  # type: ignore[union-attr]
            await asyncio.sleep(3.0)
            connects = stack.daemon.brain.stats.connects - connects0  # type: ignore[union-attr]
            elapsed = time.monotonic() - t0
            links = stack.daemon.config.links
            # Each retry waits at least (1 - jitter) * initial_s; the envelope doubles to max_s.
            assert 3 <= connects <= elapsed / ((1 - links.reconnect_jitter) * 0.05) + 2
            assert connects <= elapsed / ((1 - links.reconnect_jitter) * links.reconnect_max_s) + 8
            assert refusals and set(refusals) == {"unsupported_version"}
            assert stack.daemon.brain.stats.handshake_failures >= len(refusals)  # type: ignore[union-attr]
            server.close()
            await server.wait_closed()
            # The real brain comes back on the same port: the link is up within the back-off.
            from sim.brain_service import BrainService
            from sim.scenario import Scenario

            brain = BrainService(Scenario("back", ()), port=port)
            await brain.start()
            try:
                await wait_until(lambda: stack.daemon.brain.state == "up")  # type: ignore[union-attr]
            finally:
                await brain.stop()
            await commander.finish()
            reader.cancel()
            await client.close()
            assert_no_fault(stack, caplog)
            await assert_comes_to_rest(stack)
    finally:
        server.close()
    print(f"\nflapping brain: {connects} connects in {elapsed:.1f} s ({hangups['n']} hang-ups)")


async def test_a_connect_storm_on_the_control_socket_leaks_nothing(caplog) -> None:
    """300 connect / Hello / StatusRequest / hang-up cycles, 10 at a time, while the brain
    commands: each is served or refused (max_control_clients), no task or client is left,
    the brain loses nothing."""
    async with running_stack({"links": {"max_control_clients": 8}}, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        served = {"status": 0, "refused": 0}

        async def cycle() -> None:
            try:
                peer = await RawPeer.control(stack.control_path)
            except (AssertionError, ConnectionError):
                served["refused"] += 1  # aborted at accept: the socket was full
                return
            if served["status"] % 3 == 0:
                seq = peer.send(protocol.StatusRequest(seq=0))
                if isinstance(await peer.reply(seq), protocol.Status):
                    served["status"] += 1
            else:
                served["status"] += 1
            peer.writer.transport.abort()  # hang up without a goodbye

        for _ in range(30):
            await asyncio.gather(*(cycle() for _ in range(10)))
        await wait_until(lambda: not stack.daemon._control_tasks)
        assert not stack.daemon._control_clients
        assert served["status"] + served["refused"] == 300
        counters = stack.daemon.status(0, 0).counters
        assert counters["control_connects"] == served["status"]
        assert counters["control_refused"] == served["refused"]
        await commander.finish()
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)


# --- estimation -------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["fixed", "estimate"])
async def test_a_vision_clock_jump_is_never_fused_as_garbage(mode, caplog) -> None:
    """The camera's clock steps +100 s (then -100 s, then back) while the robot drives: no
    jumped frame moves the estimate. ``fixed``: such frames are dropped (future / too old)
    until the clock is right again. ``estimate``: inconsistent delays are rejected until
    jump_confirm_frames agree, then the offset restarts from them."""
    config = {"estimator": {"clock": {"mode": mode}, "vision_timeout_s": 0.25}}
    async with running_stack(config, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        await wait_until(lambda: stack.core.estimator.status().mode == "fused")
        commander = Commander(brain_channel(brain)).start()
        vision = stack.vision
        settings = vision.settings
        worst = {"error": 0.0}

        async def watch(duration_s: float) -> None:
            end = time.monotonic() + duration_s
            while time.monotonic() < end:
                worst["error"] = max(worst["error"], estimate_error_m(stack))
                await asyncio.sleep(0.01)

        await watch(0.5)
        est = stack.core.estimator
        for jump_s in (100.0, -100.0):
            vision.settings = dataclasses.replace(settings, clock_offset_s=jump_s)
            await watch(0.15)  # frames stamped before the jump have been fused by now
            accepted = est.status().frames_accepted
            await watch(0.85)
            status = est.status()
            if mode == "fixed":
                assert status.frames_accepted == accepted  # nothing of the jumped clock fused
                assert status.mode == "odometry_only" and status.localised
            else:
                assert stack.core.vision_clock.clock_jumps >= 1
                assert status.mode == "fused"  # re-synchronised on the new offset
            vision.settings = settings
            await wait_until(lambda: stack.core.estimator.status().mode == "fused")
            await watch(0.5)
        counters = stack.daemon.status(0, 0).counters
        if mode == "fixed":
            assert counters["vision_frames_dropped"] >= 80  # ~60 Hz for 2 s
        else:
            assert counters["vision_clock_rejected"] >= 4 * 2
        await commander.finish()
        assert worst["error"] < 0.05, worst
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)


async def test_an_impossible_encoder_jump_is_rejected_and_counted(caplog) -> None:
    """A counter jumps by 2^20 counts (26 m of wheel) in one tick while the robot drives:
    the read is rejected (encoder_glitches), the pose does not jump, the robot drives on.
    A single bad read (a jump, and back on the next read) costs two rejections, no more."""
    async with running_stack(scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        await asyncio.sleep(1.0)
        card = stack.daemon.backend.robot.card  # type: ignore[union-attr]
        fpga = stack.daemon.config.fpga
        events = []
        card.glitch_counter(fpga.counter_channel_left, 2**20)  # noise: the counter jumped
        await wait_until(lambda: stack.core.step.encoders.glitches >= 1)
        events.append(estimate_error_m(stack))
        await asyncio.sleep(0.3)
        card.glitch_counter(fpga.counter_channel_right, -(2**20))  # a bad read ...
        await wait_until(lambda: stack.core.step.encoders.glitches >= 2)
        card.glitch_counter(fpga.counter_channel_right, 2**20)  # ... and the next read right
        await wait_until(lambda: stack.core.step.encoders.glitches >= 3)
        await asyncio.sleep(0.5)
        events.append(estimate_error_m(stack))
        speed = abs(stack.daemon.backend.robot.state.v_mps)  # type: ignore[union-attr]
        counters = stack.daemon.status(0, 0).counters
        await commander.finish()
        assert counters["encoder_glitches"] == 3
        assert max(events) < 0.03, events
        assert speed == pytest.approx(STREAM_SPEED_MPS, abs=0.05)
        assert stack.core.mode == "halted"
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)


# --- the FPGA ---------------------------------------------------------------------------------


class RecordingNotifier(Notifier):
    """A notifier that records WATCHDOG=1 instead of sending it (every 50 ms when healthy)."""

    def __init__(self) -> None:
        super().__init__(None)
        self.watchdog_interval_s = 0.05
        self.watchdogs: list[float] = []

    def watchdog(self) -> bool:
        self.watchdogs.append(time.monotonic())
        return True


async def test_the_register_window_raising_on_read_faults_with_pwm_cleared(caplog) -> None:
    """Every read of the card raises, while the robot drives: fault at once, PWM cleared
    (writes still work), commands answered (fault_active), no log flood, no WATCHDOG=1 for
    systemd; once the card answers again a command clears the fault and drives."""
    caplog.set_level(logging.INFO, logger="racbotd")
    notifier = RecordingNotifier()
    async with running_stack(scripted_brain=True, notifier=notifier) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        await asyncio.sleep(1.0)
        assert not pwm_cut(stack) and notifier.watchdogs
        card = stack.daemon.backend.robot.card  # type: ignore[union-attr]
        t_fault = time.monotonic()
        card.inject_fault("read", None, count=0)  # until cleared
        await wait_until(lambda: stack.core.mode == "fault")
        assert pwm_cut(stack), pwm_outputs(stack)  # PWMVALs cleared at once
        await asyncio.sleep(1.0)
        assert pwm_cut(stack)
        assert not [t for t in notifier.watchdogs if t > t_fault + 0.2]  # systemd restarts it
        fault_lines = [r for r in caplog.records if "FAULT" in r.getMessage()]
        assert 1 <= len(fault_lines) <= 4, len(fault_lines)  # not one per tick
        card.clear_faults()
        await commander.finish()  # Halt: Ack; the rest Ack or fault_active, all in order
        answers = [commander.channel.answer_to(s, commander.start_index) for s in commander.sent]
        refused = [a for a in answers if isinstance(a, protocol.Error)]
        assert refused and {a.code for a in refused} == {"fault_active"}
        assert stack.core.mode == "fault"
        # The card answers again: a motion command clears the fault, the robot drives.
        again = Commander(brain_channel(brain)).start()
        await wait_until(lambda: stack.core.mode == "velocity")
        await asyncio.sleep(0.8)
        assert not pwm_cut(stack)
        await again.finish()
        assert stack.core.faults == []
        await assert_comes_to_rest(stack)
        assert notifier.watchdogs[-1] > t_fault + 1.0  # healthy again


async def test_the_register_window_raising_on_write_leaves_the_card_to_its_watchdog() -> None:
    """Every write raises: PWM cannot be cleared, so the daemon stops touching the card and
    the card's own watchdog cuts the bridges within its timeout; every command is still
    answered (Halt Ack, the rest fault_active); the robot coasts to rest."""
    async with running_stack(scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        await asyncio.sleep(1.0)
        card = stack.daemon.backend.robot.card  # type: ignore[union-attr]
        timeout_s = stack.daemon.config.fpga.watchdog_timeout_us * 1e-6
        card.inject_fault("write", None, count=0)
        t0 = time.monotonic()
        await wait_until(lambda: stack.core.card_dead)
        await wait_until(lambda: card.watchdog_tripped, timeout_s + 1.0)
        assert time.monotonic() - t0 < timeout_s + 1.0
        assert all(not enabled for _, enabled in pwm_outputs(stack))  # bridges disabled
        accesses = card.access_count
        await asyncio.sleep(0.3)
        await commander.finish()
        assert card.access_count == accesses  # hands off the card
        answers = [commander.channel.answer_to(s, commander.start_index) for s in commander.sent]
        assert {a.code for a in answers if isinstance(a, protocol.Error)} == {"fault_active"}
        assert "clearing the PWM failed" in stack.core.faults[0]
        assert card.peek("gmode") & hm.GMODE_PWM_ENABLE == 0
        await wait_until(lambda: at_rest(stack), 8.0)  # coasting: no drive, no brake
        assert pwm_cut(stack)


async def test_a_register_fault_while_halting_still_stops_the_robot() -> None:
    """A Halt whose PWM clear hits a failing write: the fault path takes over (watchdog)."""
    async with running_stack(scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        await asyncio.sleep(0.8)
        await commander.stop()
        card = stack.daemon.backend.robot.card  # type: ignore[union-attr]
        card.inject_fault("write", hm.REG_GCONTREG, count=1)  # the Halt's clear-all fails
        seq = brain.session.next_seq()
        brain.send(protocol.Halt(seq=seq, stamp_s=0.0))
        await wait_until(lambda: bool(brain.replies_to(seq)), WAIT_S)
        assert isinstance(brain.replies_to(seq)[0], protocol.Ack)
        await wait_until(lambda: pwm_cut(stack), 1.0)
        assert stack.core.mode == "fault"
        await wait_until(lambda: at_rest(stack), 8.0)
