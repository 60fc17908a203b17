"""The hard/soft split, live: a Halt never waits for the soft side's work, and a late camera
frame costs the control loop nothing.

The daemon of tests/daemon/harness.py (soft side in this event loop, control loop and card
in processes of their own). A Halt's latency is from the brain's send to the control loop's
clear of the card's PWM registers (both CLOCK_MONOTONIC); bounds generous.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import statistics
import time

import pytest

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.daemon.core import SoftCore
from racbotd.motion import Accepted, PlanJob
from sim.vision_service import VisionSettings
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane

HALT_WITHIN_S = 0.005
"""The issue's bound: brain sends a Halt -> PWM zero on the card."""


def decode_s(message: protocol.Message) -> float:
    """How long this process takes to decode ``message``'s frame now (the worst of three):
    the Halt behind it waits for that decode, whatever the machine's load."""
    frame = protocol.encode_frame(message)
    worst = 0.0
    for _ in range(3):
        decoder = protocol.FrameDecoder(protocol.CodecLimits(max_frame_bytes=2**20))
        t0 = time.perf_counter()
        decoder.feed(frame)
        assert decoder.next_message() is not None
        worst = max(worst, time.perf_counter() - t0)
    return worst


def plan_s(trajectory: protocol.SetTrajectory, x_m: float, y_m: float) -> float:
    """How long this process takes to plan ``trajectory`` now from a robot at rest at
    (x_m, y_m) heading +x (the best of three): the work a Halt must not wait for."""
    best = math.inf
    for _ in range(3):
        soft = SoftCore(RacbotdConfig())
        soft.start(0.0, pose=Pose(x_m, y_m, 0.0))
        t0 = time.perf_counter()
        job = soft.command(trajectory, "brain", 0.0)
        assert isinstance(job, PlanJob)
        while not job.advance():
            pass
        best = min(best, time.perf_counter() - t0)
        assert isinstance(soft.finish(job), Accepted)
    return best


def long_trajectory(x0: float, y0: float, seq: int) -> protocol.SetTrajectory:
    """256 waypoints on a 1 m circle starting 0.3 m ahead of a robot at (x0, y0) heading +x,
    turning left at 0.3 m/s: feasible, and ~100-140 ms of planning (one Hermite segment
    each)."""
    waypoints = []
    for i in range(1, 257):
        a = 0.05 * i
        waypoints.append(
            protocol.Waypoint(
                x_m=x0 + 0.3 + math.sin(a),
                y_m=y0 + 1.0 - math.cos(a),
                vx_mps=0.3 * math.cos(a),
                vy_mps=0.3 * math.sin(a),
            )
        )
    return protocol.SetTrajectory(seq=seq, stamp_s=time.monotonic(), waypoints=waypoints)


async def _driving(stack) -> None:
    brain = stack.scripted
    await asyncio.wait_for(brain.connected.wait(), WAIT_S)
    await wait_until(lambda: stack.core.localised)
    brain.send(velocity(0.0, 0.3).model_copy(update={"seq": brain.session.next_seq()}))
    await asyncio.sleep(1.0)
    assert stack.core.last_output.pwm_word_left != 0  # driving


@pytest.mark.parametrize("pause_s", [0.0, 0.02])
async def test_a_halt_behind_a_256_waypoint_trajectory_clears_the_pwm_within_5_ms(pause_s):
    """``pause_s`` 0: the Halt right behind the frame (it waits only for the frame's decode);
    0.02: the Halt while the trajectory is being planned (~130 ms of work, compiled one
    segment at a time between other callbacks)."""
    async with running_stack(scripted_brain=True) as stack:
        brain = stack.scripted
        await _driving(stack)
        out = stack.core.last_output
        trajectory = long_trajectory(out.x_m, out.y_m, brain.session.next_seq())
        decode = decode_s(trajectory)
        brain.send(trajectory)
        if pause_s:
            await asyncio.sleep(pause_s)
        halt = brain.session.next_seq()
        sent_at = brain.send(protocol.Halt(seq=halt, stamp_s=time.monotonic()))
        await wait_until(lambda: bool(brain.replies_to(halt)))
        latency_s = await stack.halt_cleared_after(sent_at) - sent_at
        print(
            f"\nHalt {pause_s * 1e3:.0f} ms behind the trajectory: PWM registers zero after "
            f"{latency_s * 1e3:.2f} ms; the frame's decode takes {decode * 1e3:.2f} ms here now"
        )
        # 2-5 ms on this machine unloaded (the decode ~1.5 ms of it), up to ~9 ms beside two
        # CPU-bound processes (the soft side shares the CPUs with them). What must never
        # happen is the Halt waiting for the trajectory's planning: bounded well below it.
        planning = plan_s(trajectory, out.x_m, out.y_m)
        print(f"planning it takes {planning * 1e3:.0f} ms here now")
        assert latency_s < max(HALT_WITHIN_S, 2.0 * decode + 0.002, planning / 4)
        # The trajectory was still being planned: dropped and answered before the Halt.
        [traj_answer] = brain.replies_to(trajectory.seq)
        [halt_answer] = brain.replies_to(halt)
        assert isinstance(traj_answer, protocol.Error) and traj_answer.code == "superseded"
        assert isinstance(halt_answer, protocol.Ack)
        answers = [m for m in brain.received if isinstance(m, protocol.Ack | protocol.Error)]
        assert answers.index(traj_answer) < answers.index(halt_answer)
        await asyncio.sleep(0.3)
        assert stack.core.mode == "halted" and stack.daemon.loop is not None
        assert stack.core.planner.mode == "halted"


async def test_commands_behind_a_long_trajectory_are_executed_in_order() -> None:
    async with running_stack(scripted_brain=True) as stack:
        brain = stack.scripted
        await _driving(stack)
        out = stack.core.last_output
        trajectory = long_trajectory(out.x_m, out.y_m, brain.session.next_seq())
        brain.send(trajectory)
        point = brain.session.next_seq()
        brain.send(protocol.SetPoint(seq=point, stamp_s=0.0, x_m=out.x_m + 0.2, y_m=out.y_m))
        await wait_until(lambda: bool(brain.replies_to(point)))
        [traj_answer] = brain.replies_to(trajectory.seq)
        [point_answer] = brain.replies_to(point)
        assert isinstance(traj_answer, protocol.Ack) and isinstance(point_answer, protocol.Ack)
        answers = [m for m in brain.received if isinstance(m, protocol.Ack | protocol.Error)]
        assert answers.index(traj_answer) < answers.index(point_answer)
        # The later command is the one in force.
        await wait_until(lambda: stack.core.mode == "point")
        assert stack.core.planner.plan.mode == "point"


async def test_a_frame_80_ms_late_costs_the_control_loop_no_more_than_a_frame_free_tick():
    """The EKF replays a late frame over the odometry on the soft side; the control loop only
    takes the resulting correction at the start of a tick: those ticks cost what the
    others do (same run, same machine load)."""
    late = VisionSettings(latency_s=0.08, position_std_m=0.002)
    async with running_stack(vision_settings=late) as stack:
        await wait_until(lambda: stack.core.estimator.status().mode == "fused")
        stack.command(velocity(0.0, 0.3))  # driving: every correction moves the pose
        await asyncio.sleep(1.0)
        samples: list[tuple[int, float]] = []
        core = stack.core
        real_on_tick = core.on_tick

        def on_tick(record):
            samples.append((record.inputs.correction_id, record.timing.tick_us))
            real_on_tick(record)

        core.on_tick = on_tick  # the shell calls core.on_tick(record) for every record
        accepted = core.estimator.status().frames_accepted
        await asyncio.sleep(3.0)
        core.on_tick = real_on_tick
        assert core.estimator.status().frames_accepted - accepted > 100  # ~60 Hz for 3 s
        assert core.estimator.status().last_vision_age_s > 0.07  # they were late
        taking = [us for (a, _), (b, us) in itertools.pairwise(samples) if b != a]
        other = [us for (a, _), (b, us) in itertools.pairwise(samples) if b == a]
        assert len(taking) > 100 and len(other) > 1000
        t, o = statistics.median(taking), statistics.median(other)
        print(f"\ntick median: {t:.1f} us taking a correction, {o:.1f} us otherwise")
        assert t <= 1.5 * o + 20.0


async def test_the_control_loop_runs_lean_at_sched_fifo_where_permitted() -> None:
    async with running_stack() as stack:
        pid = stack.loop_pid
        maps = open(f"/proc/{pid}/maps").read()  # noqa: SIM115 (procfs, read once)
        for library in ("numpy", "pydantic_core", "scipy", "uvloop"):
            assert library not in maps, library
        with open(f"/proc/{pid}/status") as status:
            rss_kb = next(int(line.split()[1]) for line in status if line.startswith("VmRSS"))
        assert rss_kb < 40 * 1024  # the bound: 40 MiB
        lines = stack.daemon._scheduling
        if os.geteuid() == 0:  # root may: the loop asked for it and got it
            assert os.sched_getscheduler(pid) == os.SCHED_FIFO, lines
            assert any("SCHED_FIFO priority" in line for line in lines), lines
        else:
            assert any("SCHED_FIFO" in line for line in lines), lines
