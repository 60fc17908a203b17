"""Limits with counters in Status: per-connection command and StatusRequest rates
(Error ``rate_limited``; Halt never limited), connections on the control socket
(``links.max_control_clients``, handshaking connections included), and the counters.
"""

from __future__ import annotations

import asyncio
import time

import pytest

import protocol
from racbotd.control_client import ControlClient, ControlSocketError
from racbotd.daemon.limits import TokenBucket
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until
from tests.reliability._helpers import RawPeer, ready_brain

RATES = {
    "links": {
        "max_commands_per_s": 20.0,
        "command_burst": 10,
        "max_status_per_s": 4.0,
        "status_burst": 3,
        "max_control_clients": 2,
        "hello_timeout_s": 1.0,
    }
}
RELIABILITY_COUNTERS = (
    "frames_rejected",
    "frames_too_large",
    "frame_timeouts",
    "rate_limited",
    "control_connects",
    "control_refused",
    "encoder_glitches",
    "vision_frames_dropped",
    "vision_clock_rejected",
)


def test_token_bucket_refills_at_its_rate_up_to_its_burst() -> None:
    bucket = TokenBucket(10.0, 3, now_s=0.0)
    assert [bucket.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert not bucket.take(0.05)  # half a token
    assert bucket.take(0.1)
    assert [bucket.take(100.0) for _ in range(4)] == [True, True, True, False]  # capped
    unlimited = TokenBucket(0.0, 1, now_s=0.0)
    assert all(unlimited.take(0.0) for _ in range(10_000))


async def _burst(peer: RawPeer, messages: list[protocol.Message]) -> list[protocol.Message]:
    """Send ``messages`` in one write; their answers, in order."""
    seqs = []
    frames = []
    for message in messages:
        seq = peer.session.next_seq()
        seqs.append(seq)
        frames.append(protocol.encode_frame(message.model_copy(update={"seq": seq})))
    peer.write(b"".join(frames))
    answers = []
    async with asyncio.timeout(WAIT_S):
        while len(answers) < len(seqs):
            message = await peer.next()
            assert message is not None, "closed"
            if getattr(message, "in_reply_to", None) in seqs:
                answers.append(message)
    assert [a.in_reply_to for a in answers] == seqs  # type: ignore[attr-defined]
    return answers


def _codes(answers: list[protocol.Message]) -> list[str]:
    return [a.code if isinstance(a, protocol.Error) else a.type for a in answers]  # type: ignore[misc]


@pytest.mark.asyncio
@pytest.mark.slow
async def test_commands_and_status_requests_beyond_the_rate_get_rate_limited() -> None:
    async with running_stack(RATES, scripted_brain=True) as stack:
        await ready_brain(stack)
        peer = await RawPeer.control(stack.control_path)
        try:
            t0 = time.monotonic()
            answers = await _burst(peer, [velocity(0.0, 0.1)] * 30)
            elapsed = time.monotonic() - t0
            codes = _codes(answers)
            acked = codes.count("Ack")
            # The burst of 10, plus what refilled (20/s) while the 30 were read.
            assert 10 <= acked <= 10 + 20 * elapsed + 1, (codes, elapsed)
            assert codes.count("rate_limited") == 30 - acked
            assert codes[:10] == ["Ack"] * 10
            limited = next(a for a in answers if isinstance(a, protocol.Error))
            assert "20 commands/s" in limited.reason and "Halt" in limited.reason

            # Halt is never limited, even from an empty bucket.
            assert (
                _codes(await _burst(peer, [protocol.Halt(seq=0, stamp_s=0.0)] * 25)) == ["Ack"] * 25
            )
            assert stack.core.mode == "halted"

            statuses = _codes(await _burst(peer, [protocol.StatusRequest(seq=0)] * 10))
            assert statuses[:3] == ["Status"] * 3
            assert statuses.count("rate_limited") >= 5

            # The buckets refill: a second later the peer is served again.
            await asyncio.sleep(1.0)
            assert _codes(await _burst(peer, [velocity(0.0, 0.1), protocol.StatusRequest(seq=0)]))[
                :2
            ] == ["Ack", "Status"]
            counters = stack.daemon.status(0, 0).counters
            assert counters["rate_limited"] == codes.count("rate_limited") + statuses.count(
                "rate_limited"
            )
            assert all(name in counters for name in RELIABILITY_COUNTERS)
            assert len(counters) <= 64 - 8, "Status.counters must leave room (64 at most)"
        finally:
            await peer.close()


@pytest.mark.asyncio
async def test_the_brain_link_is_rate_limited_per_connection() -> None:
    async with running_stack(RATES, scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        seqs = [brain.session.next_seq() for _ in range(25)]
        for seq in seqs:
            brain.send(velocity(0.0, 0.1).model_copy(update={"seq": seq}))
        halt = brain.session.next_seq()
        brain.send(protocol.Halt(seq=halt, stamp_s=0.0))
        await wait_until(lambda: all(brain.replies_to(s) for s in [*seqs, halt]))
        replies = [brain.replies_to(s)[0] for s in seqs]
        limited = [r for r in replies if isinstance(r, protocol.Error)]
        assert limited and all(r.code == "rate_limited" for r in limited)
        assert isinstance(brain.replies_to(halt)[0], protocol.Ack)
        assert stack.daemon.status(0, 0).counters["rate_limited"] == len(limited)


@pytest.mark.asyncio
@pytest.mark.slow
async def test_max_control_clients_is_enforced_and_counted_handshakes_included() -> None:
    async with running_stack(RATES, scripted_brain=True) as stack:
        path = stack.control_path
        first = await ControlClient.connect(path)
        second = await ControlClient.connect(path)
        try:
            with pytest.raises(ControlSocketError):
                await ControlClient.connect(path, timeout_s=2.0)
            assert stack.daemon.control.refused == 1
        finally:
            await first.close()
            await second.close()
        await wait_until(lambda: not stack.daemon.control.tasks)

        # Two connections that never say Hello hold both places until hello_timeout_s ...
        silent = [await RawPeer.control(path, hello=False) for _ in range(2)]
        await wait_until(lambda: len(stack.daemon.control.tasks) == 2)
        with pytest.raises(ControlSocketError):
            await ControlClient.connect(path, timeout_s=2.0)
        # ... then they are dropped and an operator gets in.
        for peer in silent:
            got = await peer.until_closed()
            assert [getattr(m, "code", None) for m in got[1:]] == ["hello_expected"]
        client = await ControlClient.connect(path)
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, WAIT_S)
            assert isinstance(status, protocol.Status)
            assert status.counters["control_refused"] == 2
            assert status.counters["control_connects"] == 5
        finally:
            await client.close()
