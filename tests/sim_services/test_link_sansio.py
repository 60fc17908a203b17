"""Sans-IO rules of the service links: handshake verdicts, seq wrap, UDP expiry, camera."""

from __future__ import annotations

import math
import statistics

import pytest

import protocol
from protocol import Session, SubscriptionTable
from sim._link import LatestQueue
from sim.vision_service import Camera, VisionSettings


def hello(role="robot", robot_id=3, seq=0):
    return protocol.Hello(seq=seq, version=1, role=role, robot_id=robot_id)


def test_session_accepts_the_expected_role_and_refuses_others_with_stable_codes():
    session = Session("vision", 0, accept_roles={"robot"})
    assert session.hello().seq == 0 and session.hello().seq == 1
    refusal = session.check_hello(hello(role="brain", seq=7))
    assert refusal is not None and refusal.code == "unexpected_role" and refusal.in_reply_to == 7
    assert not session.up
    kick = protocol.Kick(seq=4, stamp_s=0.0, power=0.1)
    assert session.check_hello(kick).code == "hello_expected"
    strict = Session("brain", 0, accept_roles={"robot"}, accept_robot_id=5)
    assert strict.check_hello(hello(robot_id=6)).code == "out_of_range"
    assert strict.check_hello(hello(robot_id=5)) is None and strict.up


def test_seq_wraps_after_2_pow_32_minus_1():
    session = Session("brain", 0, accept_roles={"robot"})
    session._seq = 2**32 - 1
    assert [session.next_seq() for _ in range(3)] == [2**32 - 1, 0, 1]


def test_udp_subscription_expires_3_s_after_the_last_hello_and_is_bounded():
    table = SubscriptionTable(max_subscribers=2)  # 3 s: the spec's default
    a, b, c = ("127.0.0.1", 1), ("127.0.0.1", 2), ("127.0.0.1", 3)
    assert table.hello(a, 10.0) == "new"
    assert table.hello(a, 11.0) == "renewed"
    assert table.hello(b, 11.5) == "new"
    assert table.hello(c, 11.6) == "refused"  # full
    assert table.expire(13.99) == [] and a in table
    assert table.expire(14.0) == [a]  # 3 s after its last Hello at 11.0
    assert table.hello(c, 14.0) == "new"  # room again
    assert [table.next_seq(c) for _ in range(3)] == [0, 1, 2]
    assert table.expire(100.0) == [b, c] and len(table) == 0


@pytest.mark.asyncio
async def test_latest_queue_keeps_the_newest_and_counts_drops():
    queue: LatestQueue[int] = LatestQueue(3)
    for item in range(10):
        queue.put(item)
    assert len(queue) == 3 and queue.dropped == 7
    assert [await queue.get() for _ in range(3)] == [7, 8, 9]


STILL = [protocol.Observation(robot_id=i, x_m=0.5 * i, y_m=-0.2, heading_rad=0.3) for i in (1, 2)]


def run_camera(settings: VisionSettings, seconds: float, tick_s: float = 0.001):
    camera = Camera(settings)
    frames = []
    steps = round(seconds / tick_s)
    for k in range(steps + 1):
        now = k * tick_s
        for frame in camera.step(now, lambda _t: STILL):
            frames.append((now, frame))
    return camera, frames


def test_camera_schedule_latency_and_noise_in_simulated_time():
    settings = VisionSettings(latency_s=0.05, latency_jitter_s=0.02, position_std_m=0.003)
    camera, frames = run_camera(settings, 10.0)
    assert camera.counters.frames_taken == 601  # frames 0 .. 600 at 60 Hz over [0, 10]
    delivered = [f for _, f in frames]
    assert len(delivered) >= 595  # the last ones are still in flight at t = 10
    latency = [now - f.capture_s for now, f in frames]
    assert min(latency) >= 0.05 - 1e-9 and max(latency) <= 0.07 + 0.001 + 1e-9
    assert statistics.fmean(latency) == pytest.approx(0.06, abs=0.002)
    errors = [o.x_m - STILL[o.robot_id - 1].x_m for f in delivered for o in f.observations]
    assert statistics.pstdev(errors) == pytest.approx(0.003, rel=0.1)
    assert camera.pending <= math.ceil(0.07 * 60) + 1


def test_camera_blackout_drop_outliers_and_late_skips():
    settings = VisionSettings(
        latency_s=0.0,
        drop_probability=0.25,
        outlier_probability=0.1,
        outlier_magnitude_m=0.5,
        blackouts=((2.0, 3.0),),
    )
    camera, frames = run_camera(settings, 10.0)
    c = camera.counters
    assert c.frames_blacked_out == 60
    assert all(not 2.0 <= f.capture_s < 3.0 for _, f in frames)
    seen = sum(len(f.observations) for _, f in frames)
    assert seen / (2 * len(frames)) == pytest.approx(0.75, abs=0.04)
    jumps = [
        o
        for _, f in frames
        for o in f.observations
        if math.hypot(o.x_m - STILL[o.robot_id - 1].x_m, o.y_m + 0.2) > 0.1
    ]
    assert len(jumps) == c.outliers
    assert len(jumps) / seen == pytest.approx(0.1, abs=0.03)
    # A caller that wakes 0.1 s late skips the missed frames instead of bursting.
    late = Camera(VisionSettings(latency_s=0.0))
    assert len(late.step(0.0, lambda _t: STILL)) == 1
    assert len(late.step(0.1, lambda _t: STILL)) == 1
    assert late.counters.frames_skipped_late == 5 and late.next_event_s() == pytest.approx(7 / 60)
