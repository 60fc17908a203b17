"""Fake vision over real loopback sockets: truth feed -> camera -> TCP and UDP clients."""

from __future__ import annotations

import asyncio
import math
import statistics
import time

import pytest

import protocol
from sim.truth import ScriptedTruth, TruthPublisher, TruthSubscriber
from sim.vision_service import VisionService, VisionSettings
from tests.sim_services._helpers import (
    WAIT_S,
    RobotClient,
    UdpClient,
    hello_frame,
    raw_exchange,
    raw_frame,
)

ROBOTS = (1, 2, 3)
TRUE = {r: (0.4 * r, -0.3 + 0.1 * r, 0.2 * r) for r in ROBOTS}


def still_poses(_time_s: float) -> list[protocol.Observation]:
    return [
        protocol.Observation(robot_id=r, x_m=x, y_m=y, heading_rad=h)
        for r, (x, y, h) in TRUE.items()
    ]


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


@pytest.mark.asyncio
@pytest.mark.slow
async def test_truth_feed_to_tcp_client_noise_latency_and_rate_match_settings():
    settings = VisionSettings(
        rate_hz=60.0,
        position_std_m=0.003,
        heading_std_rad=math.radians(1.5),
        latency_s=0.05,
        latency_jitter_s=0.02,
        clock_offset_s=7.5,
        seed=11,
    )
    publisher = TruthPublisher(still_poses, port=0, rate_hz=250.0)
    subscriber = None
    service = None
    client = None
    try:
        address = await publisher.start()
        subscriber = TruthSubscriber(*address)
        await subscriber.start()
        async with asyncio.timeout(WAIT_S):
            await subscriber.connected.wait()
        service = VisionService(subscriber, settings, tcp_port=0, udp_port=None)
        await service.start()
        client = await RobotClient.connect(service.tcp_address, robot_id=2)
        assert client.peer_hello.role == "vision"
        await client.collect_frames(0.3)  # skip frames taken before the feed was steady
        frames = await client.collect_frames(4.5)
    finally:
        if client is not None:
            await client.close()
        if service is not None:
            await service.stop()
        if subscriber is not None:
            await subscriber.stop()
        await publisher.stop()

    assert len(frames) >= 0.85 * 60 * 4.5  # >= 229 frames
    seqs = [f.seq for _, f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # numbered per connection
    numbers = [f.frame for _, f in frames]
    assert len(set(numbers)) == len(numbers)
    # Several robots in every frame, noise std as set (+-30 %), no bias.
    assert all(sorted(o.robot_id for o in f.observations) == list(ROBOTS) for _, f in frames)
    dx = [o.x_m - TRUE[o.robot_id][0] for _, f in frames for o in f.observations]
    dy = [o.y_m - TRUE[o.robot_id][1] for _, f in frames for o in f.observations]
    dh = [wrap(o.heading_rad - TRUE[o.robot_id][2]) for _, f in frames for o in f.observations]
    for errors, std in ((dx, 0.003), (dy, 0.003), (dh, math.radians(1.5))):
        assert 0.7 * std < statistics.pstdev(errors) < 1.3 * std
        assert abs(statistics.fmean(errors)) < std / 3
    # Latency on one clock: arrival (monotonic) vs capture (vision clock - its offset).
    latency = [arrival - (f.capture_time_s - 7.5) for arrival, f in frames]
    assert min(latency) >= 0.05 - 0.002  # never earlier than the fixed part
    mean_setting = 0.05 + 0.02 / 2
    assert abs(statistics.fmean(latency) - mean_setting) < 0.015
    assert statistics.quantiles(latency, n=10)[8] < 0.07 + 0.03  # p90: jitter's top + slack
    # Frame rate from the camera's own numbering and stamps.
    ordered = sorted((f.frame, f.capture_time_s) for _, f in frames)
    span_s = ordered[-1][1] - ordered[0][1]
    rate = (ordered[-1][0] - ordered[0][0]) / span_s
    assert rate == pytest.approx(60.0, rel=0.03)
    print(  # SIMULATOR.md quotes this line (run with -s)
        f"frames {len(frames)}, position std {statistics.pstdev(dx) * 1000:.2f} mm, heading "
        f"std {math.degrees(statistics.pstdev(dh)):.2f} deg, latency mean "
        f"{statistics.fmean(latency) * 1000:.1f} ms min {min(latency) * 1000:.1f} ms, "
        f"rate {rate:.2f} Hz"
    )


@pytest.mark.asyncio
@pytest.mark.slow
async def test_dropouts_blackout_and_outliers_remove_and_move_observations():
    settings = VisionSettings(
        rate_hz=100.0,
        latency_s=0.0,
        drop_probability=0.2,
        outlier_probability=0.1,
        outlier_magnitude_m=0.5,
        blackouts=((1.0, 1.5),),
        seed=5,
    )
    service = VisionService(ScriptedTruth(still_poses), settings, tcp_port=0, udp_port=None)
    client = None
    try:
        await service.start()
        client = await RobotClient.connect(service.tcp_address)
        frames = [f for _, f in await client.collect_frames(3.0)]
        stats = service.stats()
    finally:
        if client is not None:
            await client.close()
        await service.stop()

    def service_time(frame):
        return frame.capture_time_s - service.start_monotonic_s

    times = [service_time(f) for f in frames]
    assert not any(1.0 <= t < 1.5 for t in times)
    assert any(0.6 <= t < 1.0 for t in times) and any(1.5 <= t < 1.9 for t in times)
    numbers = {f.frame for f in frames}
    assert numbers.isdisjoint(range(100, 140))  # due in [1.0, 1.4): always blacked out
    assert 45 <= stats.camera["frames_blacked_out"] <= 52
    observations = [o for f in frames for o in f.observations]
    assert len(frames) >= 150
    assert len(observations) / (3 * len(frames)) == pytest.approx(0.8, abs=0.05)
    jumps = [
        o
        for o in observations
        if math.hypot(o.x_m - TRUE[o.robot_id][0], o.y_m - TRUE[o.robot_id][1]) > 0.1
    ]
    assert len(jumps) / len(observations) == pytest.approx(0.1, abs=0.04)
    for o in jumps:  # a jump of the configured size (noise is 3 mm)
        error = math.hypot(o.x_m - TRUE[o.robot_id][0], o.y_m - TRUE[o.robot_id][1])
        assert error == pytest.approx(0.5, abs=0.02)
    assert len(jumps) <= stats.camera["outliers"]


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (hello_frame(role="brain"), "unexpected_role"),
        (hello_frame(version=2), "unsupported_version"),
        (protocol.encode_frame(protocol.Halt(seq=0, stamp_s=0.0)), "hello_expected"),
        (raw_frame(b"\xc1"), "malformed_payload"),
        (b"\xff\xff\xff\xff", "frame_too_large"),
    ],
)
async def test_bad_hello_gets_an_error_with_the_stable_code_then_close(payload, code):
    service = VisionService(ScriptedTruth(still_poses), tcp_port=0, udp_port=None)
    try:
        await service.start()
        first, second, third = await raw_exchange(service.tcp_address, payload)
    finally:
        await service.stop()
    assert isinstance(first, protocol.Hello) and first.role == "vision"
    assert isinstance(second, protocol.Error) and second.code == code
    assert third is None  # closed, no frame ever sent
    assert service.stats().tcp_refused == 1


@pytest.mark.asyncio
@pytest.mark.slow
async def test_udp_hello_subscribes_and_silence_unsubscribes():
    settings = VisionSettings(rate_hz=100.0, latency_s=0.0)
    service = VisionService(
        ScriptedTruth(still_poses),
        settings,
        tcp_port=None,
        udp_port=0,
        udp_timeout_s=1.0,  # the spec's 3 s is checked exactly in the sans-IO test
        max_udp_subscribers=1,
    )
    client = other = None
    try:
        await service.start()
        client = await UdpClient.open(service.udp_address)
        other = await UdpClient.open(service.udp_address)
        client.transport.sendto(b"\x00\x00")  # bad datagram: dropped, counted, not answered
        seq = 0
        client.send_hello(seq)
        async with asyncio.timeout(WAIT_S):
            await client.got.wait()
        other.send_hello(0, robot_id=5)  # table full: refused, nothing sent to it
        for _ in range(5):  # keep subscribed: Hello every 0.3 s (< 1 s timeout)
            await asyncio.sleep(0.3)
            seq += 1
            client.send_hello(seq)
        last_hello = time.monotonic()
        await asyncio.sleep(1.0 + 0.8)  # past the timeout, with slack
        stats = service.stats()
    finally:
        for c in (client, other):
            if c is not None:
                c.close()
        await service.stop()

    hellos = [m for _, m in client.received if isinstance(m, protocol.Hello)]
    assert len(hellos) == 6 and all(h.role == "vision" and h.robot_id == 4 for h in hellos)
    subscribed = client.frames(before_s=last_hello)
    assert len(subscribed) >= 0.7 * 100 * 1.5
    assert client.frames(after_s=last_hello + 0.2, before_s=last_hello + 0.8)  # still on
    assert client.frames(after_s=last_hello + 1.3) == []  # forgotten after the silence
    seqs = [m.seq for _, m in client.received]
    assert seqs == list(range(len(seqs)))  # one counter per subscriber, Hellos included
    assert other.received == []
    assert stats.udp_subscribed == 1 and stats.udp_expired == 1
    assert stats.udp_refused_full == 1 and stats.udp_bad_datagrams == 1
    assert stats.udp_subscribers == 0


@pytest.mark.asyncio
@pytest.mark.slow
async def test_slow_tcp_client_is_bounded_gets_drops_counted_and_never_blocks_others():
    many = [
        protocol.Observation(robot_id=r, x_m=0.01 * r, y_m=0.0, heading_rad=0.0) for r in range(64)
    ]
    settings = VisionSettings(rate_hz=200.0, latency_s=0.0)
    service = VisionService(
        ScriptedTruth(lambda _t: many),
        settings,
        tcp_port=0,
        udp_port=None,
        tcp_queue_frames=8,
        send_buffer_bytes=4096,
        write_buffer_bytes=8192,
    )
    slow = fast = None
    try:
        await service.start()
        frame_bytes = len(
            protocol.encode_frame(
                protocol.VisionFrame(seq=0, frame=0, capture_time_s=1e4, observations=many)
            )
        )
        slow = await RobotClient.connect(service.tcp_address, rcvbuf=4096)
        fast = await RobotClient.connect(service.tcp_address)
        slow_name = f"127.0.0.1:{slow.writer.get_extra_info('sockname')[1]}"
        taken_before = service.camera.counters.frames_taken
        fast_task = asyncio.ensure_future(fast.collect_frames(2.5))
        samples = []
        for _ in range(10):  # the slow client reads nothing for 2.5 s
            await asyncio.sleep(0.25)
            samples += [c for c in service.tcp_clients() if c["name"] == slow_name]
        fast_frames = await fast_task
        taken = service.camera.counters.frames_taken - taken_before
        resumed = await slow.collect_frames(1.0)  # reading again: recent frames arrive
        resumed_end = time.monotonic()
    finally:
        for c in (slow, fast):
            if c is not None:
                await c.close()
        await service.stop()

    assert len(samples) == 10
    assert all(s["queued"] <= 8 for s in samples)
    assert all(s["write_buffer_bytes"] <= 8192 + frame_bytes for s in samples)
    assert samples[-1]["dropped"] >= 0.6 * taken  # most frames of the stall were dropped
    assert len(fast_frames) >= 0.8 * taken  # the other client was not held back
    assert resumed and resumed_end - resumed[-1][1].capture_time_s < 0.3  # fresh, no backlog
