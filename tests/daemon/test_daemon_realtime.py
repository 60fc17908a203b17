"""The daemon in real time on the sim backend, with real sockets on 127.0.0.1.

Each test runs the fake vision, a brain and the real :class:`Daemon` in this event loop
(tests/daemon/harness.py) and checks what the *true* simulated robot does. Bounds are
generous (a loaded 2-core machine); the benchmarks measure the real figures.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

import protocol
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane


def _true_speed(plant, duration_s: float):
    """Average true velocity vector over ``duration_s`` of wall time (an awaitable)."""

    async def measure() -> tuple[float, float]:
        x0, y0, _ = plant.pose()
        t0 = time.monotonic()
        await asyncio.sleep(duration_s)
        x1, y1, _ = plant.pose()
        dt = time.monotonic() - t0
        return (x1 - x0) / dt, (y1 - y0) / dt

    return measure()


async def test_set_velocity_moves_the_true_robot_along_x_at_the_commanded_speed() -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await wait_until(lambda: stack.core.mode == "velocity")
        await asyncio.sleep(1.5)  # ramp and settle
        vx, vy = await _true_speed(stack.plant, 1.0)
        assert vx == pytest.approx(0.3, abs=0.05)
        assert abs(vy) < 0.05
        assert stack.brain is not None and stack.brain.summary().acked >= 1


async def test_a_sequence_of_set_velocity_commands_is_followed() -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await asyncio.sleep(1.5)
        vx, vy = await _true_speed(stack.plant, 0.5)
        assert vx > 0.2 and abs(vy) < 0.08
        stack.command(velocity(math.pi / 2, 0.3))  # now along +y
        await asyncio.sleep(2.0)
        vx, vy = await _true_speed(stack.plant, 0.5)
        assert vy > 0.2 and abs(vx) < 0.08
        summary = stack.brain.summary()
        assert summary.acked == 2 and not summary.errors


async def test_set_point_ends_within_2_cm() -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(protocol.SetPoint(seq=0, stamp_s=0.0, x_m=0.4, y_m=0.25, heading_rad=0.0))
        try:
            await wait_until(lambda: stack.core.last_output.mode.name == "ARRIVED", timeout_s=20.0)
        except TimeoutError:
            pytest.fail(f"not arrived: {stack.core.last_output}, faults {stack.core.faults}")
        await asyncio.sleep(0.3)
        x, y, _ = stack.plant.pose()
        assert math.hypot(x - 0.4, y - 0.25) < 0.02


async def test_halt_clears_pwm_within_5_ms_of_the_brain_sending_it() -> None:
    async with running_stack(scripted_brain=True) as stack:
        brain = stack.scripted
        await asyncio.wait_for(brain.connected.wait(), WAIT_S)
        await wait_until(lambda: stack.core.localised)
        brain.send(velocity(0.0, 0.3).model_copy(update={"seq": brain.session.next_seq()}))
        await asyncio.sleep(1.0)
        assert stack.core.last_output.pwm_word_left != 0  # driving
        seq = brain.session.next_seq()
        sent_at = brain.send(protocol.Halt(seq=seq, stamp_s=time.monotonic()))
        await wait_until(lambda: bool(brain.replies_to(seq)))
        assert isinstance(brain.replies_to(seq)[0], protocol.Ack)
        # The control loop's clear of the card's PWM registers, on the same clock as the send.
        cleared = await stack.halt_cleared_after(sent_at)
        assert cleared - sent_at < 0.005
        # The card samples its registers every 0.5 ms; the zero lasts until the next tick's
        # braking words, so it sees it unless one of its steps came late.
        zero = stack.truth().last_pwm_zero_s
        assert not zero > sent_at or zero - cleared < 0.002
        assert stack.core.mode == "halted"
        await asyncio.sleep(1.0)  # then the robot comes to rest under control
        vx, vy = await _true_speed(stack.plant, 0.3)
        assert math.hypot(vx, vy) < 0.02


async def test_brain_disconnect_stops_the_robot_then_the_link_reconnects() -> None:
    async with running_stack({"safety": {"command_timeout_s": 0.3}}) as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await asyncio.sleep(1.0)
        assert stack.daemon.brain.state == "up"
        port = stack.brain.address[1]
        await stack.brain.stop()
        await wait_until(lambda: stack.core.counters.deadman_stops == 1)
        assert stack.core.mode == "halted"
        await asyncio.sleep(1.0)
        vx, vy = await _true_speed(stack.plant, 0.3)
        assert math.hypot(vx, vy) < 0.02
        from sim.brain_service import BrainService
        from sim.scenario import Scenario

        again = BrainService(Scenario("again", ()), port=port)
        await again.start()
        try:
            await wait_until(lambda: again.connections == 1)
            await wait_until(lambda: stack.daemon.brain.state == "up")
            assert stack.daemon.brain.stats.connects >= 2
        finally:
            await again.stop()


async def test_vision_disconnect_falls_back_to_odometry_then_recovers() -> None:
    async with running_stack({"estimator": {"vision_timeout_s": 0.3}}) as stack:
        await wait_until(lambda: stack.core.estimator.status().mode == "fused")
        port = stack.vision.tcp_address[1]
        truth = stack.vision._truth
        await stack.vision.stop()
        await wait_until(lambda: stack.core.estimator.status().mode == "odometry_only")
        assert stack.core.localised  # still drives on odometry
        from sim.vision_service import VisionService, VisionSettings

        again = VisionService(truth, VisionSettings(latency_s=0.03), tcp_port=port, udp_port=None)
        await again.start()
        try:
            await wait_until(lambda: stack.core.estimator.status().mode == "fused")
            assert stack.daemon.vision.state == "up"
        finally:
            await again.stop()


async def test_status_request_and_telemetry_report_the_loop_and_links() -> None:
    async with running_stack({"telemetry": {"rate_hz": 20.0}}, scripted_brain=True) as stack:
        brain = stack.scripted
        await asyncio.wait_for(brain.connected.wait(), WAIT_S)
        await wait_until(lambda: stack.core.localised)
        await wait_until(lambda: stack.core.counters.ticks > 500)
        seq = brain.session.next_seq()
        brain.send(protocol.StatusRequest(seq=seq))
        await wait_until(lambda: any(isinstance(m, protocol.Status) for m in brain.received))
        status = next(m for m in brain.received if isinstance(m, protocol.Status))
        assert status.in_reply_to == seq
        assert status.links["brain"] == "up" and status.links["vision"] == "up"
        assert status.loop is not None and status.loop.ticks > 100
        assert 500.0 < status.loop.rate_hz < 1100.0  # 1 kHz, minus overruns on a loaded box
        assert status.loop.jitter_p50_us <= status.loop.jitter_p99_us
        assert status.counters["ticks"] > 100 and "vision_frames" in status.counters
        assert status.localised and status.pose is not None
        await wait_until(
            lambda: sum(isinstance(m, protocol.Telemetry) for m in brain.received) >= 5
        )
        telemetry = [m for m in brain.received if isinstance(m, protocol.Telemetry)][-1]
        assert telemetry.loop is not None and telemetry.mass_kg > 0.0
        x, y, _ = stack.plant.pose()
        assert math.hypot(telemetry.pose.x_m - x, telemetry.pose.y_m - y) < 0.05


async def test_motion_commands_are_refused_until_localised() -> None:
    from sim.vision_service import VisionSettings

    blind = VisionSettings(blackouts=((0.0, 1000.0),))
    async with running_stack(scripted_brain=True, vision_settings=blind) as stack:
        brain = stack.scripted
        await asyncio.wait_for(brain.connected.wait(), WAIT_S)
        seq = brain.session.next_seq()
        brain.send(velocity(0.0, 0.3).model_copy(update={"seq": seq}))
        await wait_until(lambda: bool(brain.replies_to(seq)))
        reply = brain.replies_to(seq)[0]
        assert isinstance(reply, protocol.Error) and reply.code == "not_localised"
        kick = brain.session.next_seq()
        brain.send(protocol.Kick(seq=kick, stamp_s=0.0, power=0.5))
        await wait_until(lambda: bool(brain.replies_to(kick)))
        assert isinstance(brain.replies_to(kick)[0], protocol.Ack)  # Kick is always taken


async def test_vision_over_udp_localises_and_drives() -> None:
    async with running_stack(vision_transport="udp") as stack:
        await wait_until(lambda: stack.core.estimator.status().mode == "fused")
        assert stack.daemon.vision.state == "up" and stack.daemon.vision.url.scheme == "udp"
        stack.command(velocity(0.0, 0.3))
        await asyncio.sleep(1.5)
        vx, _ = await _true_speed(stack.plant, 0.5)
        assert vx == pytest.approx(0.3, abs=0.05)
        x, y, _ = stack.plant.pose()
        est = stack.core.estimator.pose
        assert math.hypot(est.x_m - x, est.y_m - y) < 0.03
