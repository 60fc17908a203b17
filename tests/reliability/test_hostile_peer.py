"""Hostile peers in their own processes against a live daemon: a control client
flooding bad frames, a vision service flooding 10 000 frames a second. Meanwhile the
well-behaved brain loses nothing and the 1 kHz loop keeps its timing, judged against a quiet
phase of the same daemon (generous bounds: a loaded 2-core machine).
"""

from __future__ import annotations

import math

import pytest

from sim._procs import free_port
from tests.daemon.harness import running_stack, wait_until
from tests.reliability._helpers import (
    Commander,
    Flood,
    assert_comes_to_rest,
    assert_loop_kept,
    assert_no_fault,
    brain_channel,
    loop_phase,
    ready_brain,
)

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane

PHASE_S = 1.5
"""Length of each measured phase [s]."""


async def test_a_control_peer_flooding_bad_frames_disturbs_neither_loop_nor_brain(caplog) -> None:
    async with running_stack(scripted_brain=True) as stack:
        brain = await ready_brain(stack)
        commander = Commander(brain_channel(brain)).start()
        quiet = await loop_phase(stack, PHASE_S)
        before = stack.daemon.status(0, 0).counters
        flood = await Flood.start(
            "control",
            "--path",
            stack.control_path,
            "--rate-hz",
            "2000",
            "--burst",
            "5000",
            "--flood-s",
            "3",
        )
        try:
            await flood.until("flooding")
            loaded = await loop_phase(stack, PHASE_S)
            summary = await flood.until("sent")
        finally:
            await flood.stop()
        answers = await commander.finish()
        after = stack.daemon.status(0, 0).counters
        print(f"\nquiet {quiet}\nflood {loaded}\nflood sent {summary}")
        assert_loop_kept(quiet, loaded)
        assert summary["sent"] >= 3000  # the flood really ran (bounded: 6000 frames)
        # Well-framed garbage costs one Error each; StatusRequests beyond the limit are refused.
        assert after["frames_rejected"] - before["frames_rejected"] >= 0.5 * summary["sent"]
        assert after["rate_limited"] - before["rate_limited"] > 100
        assert after["frames_too_large"] - before["frames_too_large"] >= 6  # side connections
        assert len(answers) > 100
        assert_no_fault(stack, caplog)
        await assert_comes_to_rest(stack)


async def test_a_vision_flood_at_10_khz_keeps_the_loop_and_the_estimate(caplog) -> None:
    truth_port = free_port()
    flood = await Flood.start(
        "vision",
        "--truth",
        f"tcp://127.0.0.1:{truth_port}",
        "--rate-hz",
        "10000",
        "--burst",
        "10000",
    )
    try:
        port = (await flood.until("port"))["port"]
        config = {
            "links": {"vision_url": f"tcp://127.0.0.1:{port}"},
            "sim": {"truth_url": f"tcp://127.0.0.1:{truth_port}"},
        }
        async with running_stack(config, scripted_brain=True) as stack:
            brain = await ready_brain(stack)
            commander = Commander(brain_channel(brain)).start()
            quiet = await loop_phase(stack, PHASE_S)
            frames = stack.core.counters.vision_frames
            flood.tell("flood")
            await flood.until("flooding")
            loaded = await loop_phase(stack, PHASE_S)
            sent = (await flood.until("flood_sent"))["flood_sent"]
            await wait_until(lambda: stack.core.estimator.status().mode == "fused")
            answers = await commander.finish()
            received = stack.core.counters.vision_frames - frames
            print(f"\nquiet {quiet}\nflood {loaded}\nsent {sent}, daemon took {received}")
            assert_loop_kept(quiet, loaded)
            assert sent >= 10_000  # 2 s at 10 kHz: the flood really ran
            assert received >= 0.9 * sent  # and the daemon read it, not TCP back-pressure
            x, y, _ = stack.plant.pose()
            est = stack.core.estimator.pose
            assert math.hypot(est.x_m - x, est.y_m - y) < 0.03
            assert len(answers) > 100
            assert_no_fault(stack, caplog)
            await assert_comes_to_rest(stack)
    finally:
        await flood.stop()
