"""Ground-truth feed: exact poses, Hello roles, and a slow subscriber that blocks no one."""

from __future__ import annotations

import asyncio

import pytest

import protocol
from sim.truth import TruthPublisher, TruthSubscriber, parse_truth_url, scripted_poses
from tests.sim_services._helpers import WAIT_S, RobotClient, hello_frame, raw_exchange

CIRCLE = scripted_poses("circle", (4, 7))


@pytest.mark.asyncio
async def test_subscriber_receives_exact_poses_stamped_with_the_simulator_clock():
    publisher = TruthPublisher(CIRCLE, port=0, rate_hz=100.0)
    client = None
    try:
        address = await publisher.start()
        client = await RobotClient.connect(address, role="vision", robot_id=0)
        assert client.peer_hello.role == "robot"
        frames = [f for _, f in await client.collect_frames(1.0)]
    finally:
        if client is not None:
            await client.close()
        await publisher.stop()
    assert len(frames) >= 70  # 100 Hz for 1 s, with slack
    for frame in frames:
        assert frame.observations == CIRCLE(frame.capture_time_s)  # no noise at all
    assert [f.seq for f in frames] == list(range(1, len(frames) + 1))


@pytest.mark.asyncio
async def test_publisher_refuses_a_subscriber_that_is_not_vision():
    publisher = TruthPublisher(CIRCLE, port=0)
    try:
        address = await publisher.start()
        first, second, third = await raw_exchange(address, hello_frame(role="robot"))
    finally:
        await publisher.stop()
    assert first.role == "robot" and second.code == "unexpected_role" and third is None


@pytest.mark.asyncio
@pytest.mark.slow
async def test_slow_subscriber_loses_old_frames_and_does_not_slow_the_publisher():
    many = scripted_poses("static", tuple(range(64)))
    publisher = TruthPublisher(
        many, port=0, rate_hz=250.0, send_buffer_bytes=4096, write_buffer_bytes=8192
    )
    slow = subscriber = None
    try:
        address = await publisher.start()
        slow = await RobotClient.connect(address, role="vision", rcvbuf=4096)  # never reads
        subscriber = TruthSubscriber(*address)
        await subscriber.start()
        async with asyncio.timeout(WAIT_S):
            await subscriber.connected.wait()
        published_before = publisher.frames_published
        received_before = subscriber.frames_received
        await asyncio.sleep(2.0)
        published = publisher.frames_published - published_before
        received = subscriber.frames_received - received_before
        dropped = publisher.frames_dropped
        latest = subscriber.latest()
    finally:
        if subscriber is not None:
            await subscriber.stop()
        if slow is not None:
            await slow.close()
        await publisher.stop()
    assert published >= 0.7 * 250 * 2.0  # the publisher kept its rate
    assert received >= 0.8 * published  # the reading subscriber kept up
    assert dropped >= 0.5 * published  # the stalled one lost frames (counted), bounded queue
    assert latest is not None and len(latest) == 64


def test_truth_urls_are_tcp_read_by_the_one_parser():
    assert parse_truth_url("tcp://127.0.0.1:7412") == ("127.0.0.1", 7412)
    assert parse_truth_url("tcp://[::1]:9") == ("::1", 9)
    assert parse_truth_url("tcp://Plant.lan:7412") == ("plant.lan", 7412)
    for bad in ("udp://127.0.0.1:1", "tcp://127.0.0.1", "127.0.0.1:5", "tcp://127.0.0.1:0"):
        with pytest.raises(ValueError):
            parse_truth_url(bad)


def test_scripted_truths_stay_on_the_field_and_move():
    for kind in ("circle", "line"):
        poses = scripted_poses(kind, (0, 1, 2))
        a, b = poses(0.0), poses(0.5)
        assert [o.robot_id for o in a] == [0, 1, 2]
        assert all(abs(o.x_m) < 3 and abs(o.y_m) < 3 for o in a + b)
        assert all((p.x_m, p.y_m) != (q.x_m, q.y_m) for p, q in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="unknown scripted truth"):
        scripted_poses("spiral", (0,))
    assert isinstance(scripted_poses("static", (3,))(9.0)[0], protocol.Observation)
