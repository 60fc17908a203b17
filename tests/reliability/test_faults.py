"""Fault injection against a live daemon on the sim backend: a brain that keeps
dropping the connection, a connect storm on the control socket, a vision clock jump, an
impossible encoder jump, the FPGA register window raising on read or on write. Each test
checks that the well-behaved peer's commands were all answered, in order, and what the
motors did (PWM at the simulated card's outputs, the true robot at rest after a Halt).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time

import pytest

import protocol
from protocol import Session
from racbotd.control_client import ControlClient
from racbotd.daemon.streams import StreamMessages
from racbotd.fpga.simcard import CardOp
from tests.daemon.harness import WAIT_S, running_stack, wait_until
from tests.reliability._helpers import (
    STREAM_SPEED_MPS,
    Channel,
    Commander,
    RawPeer,
    assert_comes_to_rest,
    assert_no_fault,
    brain_channel,
    ready_brain,
)

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane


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
        await wait_until(lambda: not stack.daemon.control.tasks)
        assert not stack.daemon.control.clients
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
        fpga = stack.daemon.config.fpga
        events = []

        def glitch(channel: int, counts: int) -> None:  # noise on the card's encoder lines
            stack.card.post_request(CardOp.GLITCH_COUNTER, channel, counts)

        glitch(fpga.counter_channel_left, 2**20)  # the counter jumped
        await wait_until(lambda: stack.core.encoder_glitches >= 1)
        events.append(estimate_error_m(stack))
        await asyncio.sleep(0.3)
        glitch(fpga.counter_channel_right, -(2**20))  # a bad read ...
        await wait_until(lambda: stack.core.encoder_glitches >= 2)
        glitch(fpga.counter_channel_right, 2**20)  # ... and the next read right
        await wait_until(lambda: stack.core.encoder_glitches >= 3)
        await asyncio.sleep(0.5)
        events.append(estimate_error_m(stack))
        speed = abs(stack.truth().v_mps)
        counters = stack.daemon.status(0, 0).counters
        await commander.finish()
        assert counters["encoder_glitches"] == 3
        assert max(events) < 0.03, events
        assert speed == pytest.approx(STREAM_SPEED_MPS, abs=0.05)
        assert stack.core.mode == "halted"
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)
