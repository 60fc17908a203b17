"""Bad input against a live daemon: every fault on its own connection while a
well-behaved peer keeps commanding; nothing of that peer is lost, the motors stay safe.

Faults: garbage frames and a garbage stream, a 4 GiB length prefix, a 10^6-waypoint
trajectory (in the default and in the largest configurable frame), NaN and infinite values,
an unknown message type, a wrong protocol version, a first message that is not a Hello, and
slow-loris peers (a frame cut short, then silence; a frame trickled byte by byte). The
expected answer to random bytes is computed by the protocol's own sans-IO decoder, so the
daemon must report exactly the errors the codec finds, in order.
"""

from __future__ import annotations

import asyncio
import random
import struct
import time
from typing import Any

import msgpack
import pytest

import protocol
from protocol import FrameDecoder, ProtocolError
from racbotd.control_client import ControlClient
from tests.daemon.harness import WAIT_S, running_stack, wait_until
from tests.reliability._helpers import (
    Channel,
    Commander,
    RawPeer,
    assert_comes_to_rest,
    assert_no_fault,
    brain_channel,
    frame,
    pwm_cut,
    ready_brain,
)

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane

FRAME_TIMEOUT_S = 0.5
"""links.frame_timeout_s of these tests (the default is 1 s)."""
HELLO_TIMEOUT_S = 1.0
CONFIG: dict[str, Any] = {
    "links": {"frame_timeout_s": FRAME_TIMEOUT_S, "hello_timeout_s": HELLO_TIMEOUT_S}
}
QUICK_S = 1.0
"""A refusal that needs no waiting must come this soon (generous: a loaded machine)."""


def expected_codes(data: bytes, limits: protocol.CodecLimits) -> tuple[list[str], bool]:
    """What the codec makes of ``data``: the error codes in order, and whether the stream
    must close (a fatal error, or a frame left incomplete: the frame timeout)."""
    decoder = FrameDecoder(limits)
    decoder.feed(data)
    codes: list[str] = []
    while True:
        try:
            message = decoder.next_message()
        except ProtocolError as exc:
            codes.append(exc.code)
            if exc.fatal:
                return codes, True
            continue
        if message is None:
            break
        codes.append(f"valid {message.type}")  # random bytes that happen to decode
    if decoder.buffered_bytes:
        return [*codes, "truncated_frame"], True
    return codes, False


def packed(obj: dict[str, Any]) -> bytes:
    """A frame of ``obj`` packed as is (msgpack carries NaN and infinities)."""
    return frame(msgpack.packb(obj, use_bin_type=True))


def compact_trajectory(n: int, seq: int, item: bytes) -> bytes:
    """The payload of a SetTrajectory of ``n`` waypoints, each the msgpack bytes ``item``."""
    head = msgpack.packb({"type": "SetTrajectory", "seq": seq, "stamp_s": 0.0})
    return (
        bytes([head[0] + 1])  # one more entry in the fixmap: waypoints
        + head[1:]
        + msgpack.packb("waypoints")
        + b"\xdd"
        + struct.pack(">I", n)
        + item * n
    )


WAYPOINT = msgpack.packb({"x_m": 0, "y_m": 0, "vx_mps": 0, "vy_mps": 0})
NAN, INF = float("nan"), float("inf")
NON_FINITE = [
    {"type": "SetVelocity", "seq": 1, "stamp_s": 0.0, "angle_rad": 0.0, "speed_mps": NAN},
    {"type": "SetVelocity", "seq": 2, "stamp_s": 0.0, "angle_rad": -INF, "speed_mps": 0.1},
    {"type": "SetVelocity", "seq": 3, "stamp_s": INF, "angle_rad": 0.0, "speed_mps": 0.1},
    {"type": "SetPoint", "seq": 4, "stamp_s": 0.0, "x_m": INF, "y_m": 0.0},
    {"type": "Kick", "seq": 5, "stamp_s": 0.0, "power": NAN},
    {
        "type": "SetTrajectory",
        "seq": 6,
        "stamp_s": 0.0,
        "waypoints": [{"x_m": 0.1, "y_m": NAN, "vx_mps": 0.0, "vy_mps": 0.0}],
    },
]


async def test_bad_input_on_the_control_socket_while_the_brain_commands(subtests, caplog) -> None:
    async with running_stack(CONFIG, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        path = stack.control_path
        limits = stack.daemon.config.protocol.codec_limits()
        rng = random.Random(10)

        with subtests.test("garbage frames: one Error each, the connection stays"):
            peer = await RawPeer.control(path)
            payloads = [rng.randbytes(rng.randint(0, 60)) for _ in range(40)]
            data = b"".join(frame(p) for p in payloads)
            codes, closes = expected_codes(data, limits)
            assert not closes
            peer.write(data)
            got = [await peer.next() for _ in codes]
            assert [m.code if isinstance(m, protocol.Error) else m for m in got] == codes
            seq = peer.send(protocol.StatusRequest(seq=0))
            assert isinstance(await peer.reply(seq), protocol.Status)
            await peer.close()

        with subtests.test("a garbage stream: the codec's errors, then the daemon closes"):
            peer = await RawPeer.control(path)
            data = rng.randbytes(4096)
            codes, closes = expected_codes(data, limits)
            assert closes
            peer.write(data)
            got = await peer.until_closed()
            assert [m.code for m in got if isinstance(m, protocol.Error)] == codes

        with subtests.test("a 4 GiB length prefix: frame_too_large at once, closed"):
            peer = await RawPeer.control(path)
            t0 = time.monotonic()
            peer.write(b"\xff\xff\xff\xff" + b"\x00" * 1000)
            got = await peer.until_closed()
            assert [m.code for m in got] == ["frame_too_large"]  # type: ignore[union-attr]
            assert time.monotonic() - t0 < QUICK_S

        with subtests.test("10^6 waypoints: refused by the frame's length prefix, closed"):
            peer = await RawPeer.control(path)
            payload_len = len(compact_trajectory(0, 1, b"")) + len(WAYPOINT) * 10**6
            t0 = time.monotonic()
            peer.write(struct.pack(">I", payload_len) + compact_trajectory(2000, 1, WAYPOINT))
            got = await peer.until_closed()
            assert [m.code for m in got] == ["frame_too_large"]  # type: ignore[union-attr]
            assert time.monotonic() - t0 < QUICK_S

        with subtests.test("NaN and infinities: non_finite, answering each seq"):
            peer = await RawPeer.control(path)
            for obj in NON_FINITE:
                peer.write(packed(obj))
                reply = await peer.reply(obj["seq"])
                assert isinstance(reply, protocol.Error) and reply.code == "non_finite", reply
            assert stack.core.mode != "fault"
            await peer.close()

        with subtests.test("an unknown message type: unknown_type, the connection stays"):
            peer = await RawPeer.control(path)
            peer.write(packed({"type": "Teleport", "seq": 77, "x_m": 5.0}))
            reply = await peer.reply(77)
            assert isinstance(reply, protocol.Error) and reply.code == "unknown_type"
            seq = peer.send(protocol.StatusRequest(seq=0))
            assert isinstance(await peer.reply(seq), protocol.Status)
            await peer.close()

        with subtests.test("a wrong protocol version: unsupported_version, closed"):
            peer = await RawPeer.control(path, hello=False)
            hello = {"type": "Hello", "seq": 0, "version": 2, "role": "control", "robot_id": 0}
            peer.write(packed(hello))
            got = await peer.until_closed()
            assert isinstance(got[0], protocol.Hello)  # the daemon's, sent first
            assert [m.code for m in got[1:]] == ["unsupported_version"]  # type: ignore[union-attr]

        with subtests.test("a command before the Hello: hello_expected, not executed"):
            halts = stack.core.counters.halts
            peer = await RawPeer.control(path, hello=False)
            peer.write(protocol.encode_frame(protocol.Halt(seq=0, stamp_s=0.0)))
            got = await peer.until_closed()
            assert [m.code for m in got[1:]] == ["hello_expected"]  # type: ignore[union-attr]
            assert stack.core.counters.halts == halts

        with subtests.test("slow-loris: a frame cut short, then silence: closed in time"):
            peer = await RawPeer.control(path)
            t0 = time.monotonic()
            peer.write(protocol.encode_frame(protocol.StatusRequest(seq=1))[:7])
            got = await peer.until_closed()
            elapsed = time.monotonic() - t0
            assert [m.code for m in got] == ["truncated_frame"]  # type: ignore[union-attr]
            assert FRAME_TIMEOUT_S * 0.9 <= elapsed < FRAME_TIMEOUT_S + QUICK_S

        with subtests.test("slow-loris: a frame trickled byte by byte: closed in time"):
            peer = await RawPeer.control(path)
            data = protocol.encode_frame(protocol.StatusRequest(seq=1))
            t0 = time.monotonic()

            async def trickle() -> None:
                for byte in data:
                    peer.write(bytes([byte]))
                    await asyncio.sleep(FRAME_TIMEOUT_S / 5)

            trickler = asyncio.create_task(trickle())
            try:
                got = await peer.until_closed()
            finally:
                trickler.cancel()
            assert [m.code for m in got] == ["truncated_frame"]  # type: ignore[union-attr]
            assert time.monotonic() - t0 < FRAME_TIMEOUT_S + QUICK_S

        with subtests.test("slow-loris in the handshake: closed in time"):
            peer = await RawPeer.control(path, hello=False)
            t0 = time.monotonic()
            peer.write(protocol.encode_frame(peer.session.hello())[:3])
            got = await peer.until_closed()
            assert [m.code for m in got[1:]] in (  # type: ignore[union-attr]
                ["truncated_frame"],
                ["hello_expected"],
            )
            assert time.monotonic() - t0 < HELLO_TIMEOUT_S + QUICK_S

        # The well-behaved brain lost nothing; the robot stops on its Halt.
        answers = await commander.finish()
        assert len(answers) > 50
        assert all(isinstance(a, protocol.Ack | protocol.Status) for a in answers), [
            a for a in answers if isinstance(a, protocol.Error)
        ]
        assert pwm_cut(stack) or stack.core.mode == "halted"
        await assert_comes_to_rest(stack)
        counters = stack.daemon.status(0, 0).counters
        assert counters["frames_too_large"] >= 2
        assert counters["frame_timeouts"] >= 2
        assert counters["frames_rejected"] >= 40 + len(NON_FINITE)
        assert_no_fault(stack, caplog)


async def test_a_million_waypoints_in_the_largest_configurable_frame_cost_nothing(caplog) -> None:
    """With protocol.max_frame_bytes at its maximum (16 MiB) a 10^6-waypoint trajectory of
    one-byte items fits in one frame: msgpack must refuse the list at its header (before:
    10^6 dicts built in the loop's thread, ~0.4 s, and the card's watchdog tripped)."""
    config = {**CONFIG, "protocol": {"max_frame_bytes": 2**24}}
    async with running_stack(config, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        client = await ControlClient.connect(stack.control_path)
        try:
            await asyncio.sleep(0.3)
            overruns = stack.daemon.stats.overruns
            seq = client.session.next_seq()
            t0 = time.monotonic()
            client._writer.write(frame(compact_trajectory(10**6, seq, b"\x80")))
            reply = await client.reply(seq, WAIT_S)
            assert time.monotonic() - t0 < QUICK_S
            assert isinstance(reply, protocol.Error) and reply.code == "too_many_items", reply
            status_seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(status_seq, WAIT_S)
            assert isinstance(status, protocol.Status)
            assert status.counters["loop_overruns"] - overruns < 60  # before the fix: 130
        finally:
            await client.close()
        await commander.finish()
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)


async def test_bad_input_from_the_brain_while_a_control_client_commands(subtests, caplog) -> None:
    """The brain link (the daemon connects out) meets the same faults; a fatal one ends that
    connection and the link comes back; an operator on the control socket loses nothing."""
    async with running_stack(CONFIG, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        client = await ControlClient.connect(stack.control_path)
        received: list[Any] = []

        async def read() -> None:
            while (message := await client.next()) is not None:
                received.append(message)

        reader = asyncio.create_task(read())
        operator = Commander(Channel(client.send, received), rate_hz=10.0, status_every=2).start()
        brain_link = stack.daemon.brain
        assert brain_link is not None

        async def reconnected(connects: int) -> None:
            await wait_until(lambda: brain_link.stats.ups > connects and brain_link.up)
            await wait_until(lambda: brain.writer is not None and not brain.writer.is_closing())

        try:
            with subtests.test("NaN speed from the brain: non_finite, link stays up"):
                seq = brain.session.next_seq()
                obj = {**NON_FINITE[0], "seq": seq}
                brain.writer.write(packed(obj))  # type: ignore[union-attr]
                await wait_until(lambda: bool(brain.replies_to(seq)))
                assert brain.replies_to(seq)[0].code == "non_finite"  # type: ignore[union-attr]

            with subtests.test("a 4 GiB prefix from the brain: refused, link reconnects"):
                ups = brain_link.stats.ups
                seq = brain.session.next_seq()
                brain.send(protocol.SetVelocity(seq=seq, stamp_s=0.0, angle_rad=0.0, speed_mps=0.1))
                brain.writer.write(b"\xff\xff\xff\xff")  # type: ignore[union-attr]
                await reconnected(ups)
                assert isinstance(brain.replies_to(seq)[0], protocol.Ack)  # before the fault
                assert any(
                    isinstance(m, protocol.Error) and m.code == "frame_too_large"
                    for m in brain.received
                )

            with subtests.test("slow-loris brain: the link times out and reconnects"):
                ups = brain_link.stats.ups
                timeouts = brain_link.stats.frame_timeouts
                t0 = time.monotonic()
                brain.writer.write(protocol.encode_frame(protocol.Halt(seq=9, stamp_s=0.0))[:5])  # type: ignore[union-attr]
                await reconnected(ups)
                assert brain_link.stats.frame_timeouts == timeouts + 1
                assert time.monotonic() - t0 >= FRAME_TIMEOUT_S * 0.9

            with subtests.test("the brain's commands are answered again"):
                commander = Commander(brain_channel(brain)).start()
                await asyncio.sleep(0.5)
                await commander.finish()
        finally:
            await operator.finish()
            reader.cancel()
            await client.close()
        await assert_comes_to_rest(stack)
        assert_no_fault(stack, caplog)
