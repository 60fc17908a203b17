"""The vision link authenticated (PROTOCOL.md §9): over TCP like the brain, over UDP by stream.

Real loopback sockets: the daemon's ClientLink against the fake vision service with and
without the key. What a user cares about: with the key, frames arrive and the robot sees the
camera; without it (or with another one), no forged frame reaches the estimator and every
refusal is counted.
"""

from __future__ import annotations

import asyncio
import socket

import pytest

import protocol
from protocol._codec import encode_payload, frame_of
from protocol._stream_auth import StreamPublisher
from racbotd.daemon.links import ClientLink
from sim.truth import ScriptedTruth
from sim.vision_service import VisionService, VisionSettings
from tests.daemon.test_links import Recorder, make_link, running, still_poses, wait_until

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(50, 82))
FAST_CAMERA = VisionSettings(rate_hz=100.0, latency_s=0.0)


def _frames(recorder: Recorder) -> list[protocol.VisionFrame]:
    return recorder.of_type(protocol.VisionFrame)


@pytest.mark.asyncio
@pytest.mark.parametrize("scheme", ["tcp", "udp"])
async def test_with_the_key_frames_arrive_and_the_link_is_up(scheme):
    recorder = Recorder()
    ports = (
        {"tcp_port": 0, "udp_port": None} if scheme == "tcp" else {"tcp_port": None, "udp_port": 0}
    )
    async with VisionService(ScriptedTruth(still_poses), FAST_CAMERA, key=KEY, **ports) as vision:
        address = vision.tcp_address if scheme == "tcp" else vision.udp_address
        link = make_link(
            f"{scheme}://127.0.0.1:{address[1]}", recorder, accept_role="vision", auth_key=KEY
        )
        async with running(link):
            await wait_until(lambda: len(_frames(recorder)) >= 20)
            assert link.up
    assert link.stats.auth_failures == 0 and link.stats.decode_errors == 0
    seqs = [frame.seq for frame in _frames(recorder)]
    assert len(seqs) == len(set(seqs))  # each frame once


@pytest.mark.asyncio
@pytest.mark.parametrize(("service_key", "link_key"), [(None, KEY), (OTHER_KEY, KEY)])
@pytest.mark.slow
async def test_a_vision_without_our_key_is_never_subscribed(service_key, link_key):
    recorder = Recorder()
    async with VisionService(
        ScriptedTruth(still_poses), FAST_CAMERA, key=service_key, tcp_port=None, udp_port=0
    ) as vision:
        link = make_link(
            f"udp://127.0.0.1:{vision.udp_address[1]}",
            recorder,
            accept_role="vision",
            auth_key=link_key,
        )
        async with running(link):
            # The service cannot verify our Hello (no key, or another): it never answers
            # nor streams to us, and counts our subscriptions as bad datagrams.
            await wait_until(lambda: vision.stats().udp_bad_datagrams >= 2)
            assert not link.up and vision.stats().udp_subscribers == 0
    assert _frames(recorder) == []


async def _tapped_link(
    tap_protocol: type[asyncio.DatagramProtocol], recorder: Recorder
) -> tuple[asyncio.DatagramTransport, ClientLink]:
    """A loopback UDP tap (``tap_protocol`` relays between service and robot) and an
    authenticated vision link subscribed through it."""
    tap_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tap_socket.bind(("127.0.0.1", 0))
    tap_socket.setblocking(False)
    loop = asyncio.get_running_loop()
    tap, _ = await loop.create_datagram_endpoint(tap_protocol, sock=tap_socket)
    link = make_link(
        f"udp://127.0.0.1:{tap_socket.getsockname()[1]}",
        recorder,
        accept_role="vision",
        auth_key=KEY,
    )
    return tap, link


@pytest.mark.asyncio
async def test_a_replayed_or_forged_datagram_is_dropped_and_counted():
    """An attacker on the network replays the service's datagrams and sends forged ones."""
    recorder = Recorder()
    captured: list[bytes] = []
    async with VisionService(
        ScriptedTruth(still_poses), FAST_CAMERA, key=KEY, tcp_port=None, udp_port=0
    ) as vision:
        # A tap between the service and the link: forward everything, keep a copy.
        robot_address: list[tuple[str, int]] = []

        class Tap(asyncio.DatagramProtocol):
            def connection_made(self, transport):
                self.transport = transport

            def datagram_received(self, data, addr):
                if addr == vision.udp_address:
                    captured.append(data)
                    if robot_address:
                        self.transport.sendto(data, robot_address[0])
                else:
                    robot_address[:] = [addr]
                    self.transport.sendto(data, vision.udp_address)

        tap, link = await _tapped_link(Tap, recorder)
        try:
            async with running(link):
                await wait_until(lambda: len(_frames(recorder)) >= 10)
                delivered = len(_frames(recorder))
                before = link.stats.auth_failures
                for data in captured[-5:]:  # replays of frames already taken
                    tap.sendto(data, robot_address[0])
                forged = protocol.VisionFrame(
                    seq=2**31,
                    frame=1,
                    capture_time_s=1.0,
                    observations=[
                        protocol.Observation(robot_id=3, x_m=1.5, y_m=-0.8, heading_rad=1.0)
                    ],
                )
                impostor = StreamPublisher(OTHER_KEY)
                tap.sendto(frame_of(impostor.seal(encode_payload(forged))), robot_address[0])
                tap.sendto(protocol.encode_frame(forged), robot_address[0])
                await wait_until(lambda: link.stats.auth_failures >= before + 6)
        finally:
            tap.close()
    assert all(obs.x_m != 1.5 for frame in _frames(recorder) for obs in frame.observations), (
        "a forged frame reached the robot"
    )
    seqs = [frame.seq for frame in _frames(recorder)]
    assert len(seqs) == len(set(seqs)) and len(seqs) >= delivered


@pytest.mark.asyncio
async def test_frames_before_the_answer_and_a_repeated_answer_are_no_failures():
    """A multicast group carries frames before our Hello is answered, and a Hello sent twice
    is answered twice: both are dropped quietly (counted apart), never as auth failures.

    A tap between service and link holds the service's first answer back, passes the next
    three frames first, then the answer twice.
    """
    recorder = Recorder()
    async with VisionService(
        ScriptedTruth(still_poses), FAST_CAMERA, key=KEY, tcp_port=None, udp_port=0
    ) as vision:
        robot_address: list[tuple[str, int]] = []
        held: list[bytes] = []
        early_frames = 3

        class Tap(asyncio.DatagramProtocol):
            def connection_made(self, transport):
                self.transport = transport
                self.passed = 0

            def datagram_received(self, data, addr):
                if addr != vision.udp_address:
                    robot_address[:] = [addr]
                    self.transport.sendto(data, vision.udp_address)
                elif not held:
                    held.append(data)  # the answer to our first Hello
                else:
                    self.transport.sendto(data, robot_address[0])
                    self.passed += 1
                    if self.passed == early_frames:
                        for _ in range(2):
                            self.transport.sendto(held[0], robot_address[0])

        tap, link = await _tapped_link(Tap, recorder)
        try:
            async with running(link):
                await wait_until(lambda: len(_frames(recorder)) >= 10)
                assert link.up
        finally:
            tap.close()
    assert link.stats.auth_failures == 0 and link.stats.decode_errors == 0
    assert link.stats.frames_before_keyed == early_frames
    assert link.stats.repeated_answers == 1
