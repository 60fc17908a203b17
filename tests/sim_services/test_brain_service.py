"""Fake brain over real loopback sockets, with a fake daemon on the other end; its
scenario player (sans-IO) on its own."""

from __future__ import annotations

import asyncio
import logging
import math
import time

import pytest

import protocol
from sim.brain_service import RESEND_PERIOD_S, BrainService, ScenarioPlayer
from sim.scenario import parse_operator_line, parse_scenario
from tests.sim_services._helpers import WAIT_S, RobotClient, hello_frame, raw_exchange, raw_frame

PLAN = """\
[[command]]
at_s = 0.0
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.3

[[command]]
at_s = 0.3
type = "SetTrajectory"
waypoints = [{x_m = 1.0, y_m = 0.0, vx_mps = 0.0, vy_mps = 0.3}]

[[command]]
at_s = 0.6
type = "Kick"
power = 0.5

[[command]]
at_s = 0.9
type = "Halt"

[[command]]
at_s = 1.2
type = "StatusRequest"

[[command]]
at_s = 1.5
type = "SetPoint"
x_m = 0.0
y_m = 0.0
"""

TELEMETRY = dict(
    stamp_s=1.0,
    mode="velocity",
    localised=True,
    pose=protocol.Pose(x_m=0.1, y_m=0.2, heading_rad=0.3),
    covariance=[1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-3],
    v_mps=0.3,
    w_radps=0.0,
    mass_kg=1.5,
    inertia_kgm2=0.004,
    pwm=[100, 100],
    faults=[],
)


async def wait_until(predicate, timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.02)


def reply_to(daemon: RobotClient, command) -> None:
    """The fake daemon's policy: Kick refused, Halt never answered, Status for requests."""
    seq = daemon.session.next_seq()
    if isinstance(command, protocol.Kick):
        daemon.send(
            protocol.Error(seq=seq, in_reply_to=command.seq, code="kicker_recharging", reason="x")
        )
    elif isinstance(command, protocol.StatusRequest):
        daemon.send(
            protocol.Status(
                seq=seq,
                in_reply_to=command.seq,
                daemon_version="0.1.0",
                uptime_s=1.0,
                mode="idle",
                localised=True,
                links={"brain": "up"},
                faults=[],
                counters={},
            )
        )
    elif not isinstance(command, protocol.Halt):
        daemon.send(protocol.Ack(seq=seq, in_reply_to=command.seq))


@pytest.mark.asyncio
async def test_daemon_gets_the_scenario_in_order_on_time_and_the_summary_counts_replies(caplog):
    caplog.set_level(logging.INFO, logger="sim.brain")
    caplog.set_level(logging.INFO, logger="racbotd.brain")  # unmatched answers
    brain = BrainService(parse_scenario(PLAN, "plan.toml"), port=0, robot_id=3, reply_timeout_s=0.5)
    daemon = None
    try:
        address = await brain.start()
        daemon = await RobotClient.connect(address, robot_id=3)
        t0 = time.monotonic()  # the brain's time 0 is when it accepted our Hello: just before
        assert daemon.peer_hello.role == "brain"
        received = []
        while len(received) < 6:
            message = await daemon.next()
            received.append((time.monotonic() - t0, message))
            reply_to(daemon, message)
        for _ in range(2):
            daemon.send(protocol.Telemetry(seq=daemon.session.next_seq(), **TELEMETRY))
        daemon.send(protocol.Ack(seq=daemon.session.next_seq(), in_reply_to=999))
        await wait_until(lambda: brain.summary().unanswered == 1 and brain.summary().telemetry == 2)
        summary = brain.summary()
    finally:
        if daemon is not None:
            await daemon.close()
        await brain.stop()

    types = [type(m).__name__ for _, m in received]
    assert types == ["SetVelocity", "SetTrajectory", "Kick", "Halt", "StatusRequest", "SetPoint"]
    assert [m.seq for _, m in received] == [1, 2, 3, 4, 5, 6]  # Hello was 0
    for (arrival, _), at_s in zip(received, (0.0, 0.3, 0.6, 0.9, 1.2, 1.5), strict=True):
        assert at_s - 0.05 <= arrival <= at_s + 0.3
    stamps = [m.stamp_s for _, m in received if hasattr(m, "stamp_s")]
    assert stamps == sorted(stamps)
    assert summary.connections == 1 and summary.commands_sent == 6
    assert summary.acked == 3 and summary.errors == {"kicker_recharging": 1}
    assert summary.status_replies == 1 and summary.unanswered == 1  # the Halt
    assert summary.telemetry == 2 and summary.unmatched_replies == 1
    assert summary.scenarios_completed == 1
    log = caplog.text
    for needle in (
        "ack SetVelocity seq=1",
        "error Kick seq=3: kicker_recharging",
        "telemetry",
        "status in_reply_to=5",
        "unanswered seq=4 Halt",
        "unmatched Ack",
    ):
        assert needle in log, needle


@pytest.mark.asyncio
async def test_operator_injection_goes_out_at_once_and_bad_frames_get_an_error():
    brain = BrainService(parse_scenario("", "empty.toml"), port=0, robot_id=3)  # the robot's
    daemon = None
    try:
        address = await brain.start()
        daemon = await RobotClient.connect(address)
        await wait_until(lambda: brain.connections == 1)
        assert brain.inject(parse_operator_line('type = "Kick", power = 1.0')) == 1
        kick = await daemon.next()
        assert isinstance(kick, protocol.Kick) and kick.power == 1.0 and kick.seq == 1
        daemon.send(protocol.Ack(seq=daemon.session.next_seq(), in_reply_to=kick.seq))
        daemon.writer.write(raw_frame(b"\xc1"))  # not msgpack: answered, link stays up
        error = await daemon.next()
        assert isinstance(error, protocol.Error) and error.code == "malformed_payload"
        assert brain.inject(parse_operator_line('type = "Halt"')) == 1
        halt = await daemon.next()
        assert isinstance(halt, protocol.Halt) and halt.seq == 3
        await wait_until(lambda: brain.summary().acked == 1)
        summary = brain.summary()
    finally:
        if daemon is not None:
            await daemon.close()
        await brain.stop()
    assert summary.injected == 2 and summary.protocol_errors == 1 and summary.pending == 1
    final = brain.summary()
    assert final.unanswered == 1 and final.pending == 0  # the Halt, when the link closed


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (hello_frame(role="vision"), "unexpected_role"),
        (hello_frame(robot_id=9), "out_of_range"),
        (hello_frame(version=7), "unsupported_version"),
    ],
)
async def test_brain_refuses_a_bad_hello_with_its_code_then_closes(payload, code):
    """Its Hello (sent once ours is read, echoing our id) comes first, then the refusal."""
    brain = BrainService(parse_scenario(PLAN, "plan.toml"), port=0, accept_robot_id=3)
    try:
        address = await brain.start()
        first, second, third = await raw_exchange(address, payload)
        summary = brain.summary()
    finally:
        await brain.stop()
    assert first.role == "brain" and second.code == code and third is None
    assert summary.connections == 0 and summary.commands_sent == 0


RECOVERY_PLAN = """\
[[command]]
at_s = 0.0
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.3

[[command]]
at_s = 1.0
type = "SetTrajectory"
waypoints = [{x_m = 0.5, y_m = 0.0, vx_mps = 0.3, vy_mps = 0.0},
             {x_m = 1.0, y_m = 0.5, vx_mps = 0.0, vy_mps = 0.3}]

[[command]]
at_s = 3.0
type = "Halt"
"""


def test_after_a_fault_the_brain_re_sends_its_command_and_a_trajectory_as_a_set_point() -> None:
    """The daemon holds a fault until a motion command clears it; a trajectory re-sent
    from wherever the robot stopped would usually be infeasible, so the brain re-sends it
    as a setPoint to its last waypoint (heading along the velocity there), at most once a
    RESEND_PERIOD_S while the fault lasts, and nothing once a Halt came after it."""
    player = ScenarioPlayer(parse_scenario(RECOVERY_PLAN))
    fault = protocol.Telemetry(seq=1, **{**TELEMETRY, "mode": "fault", "faults": ["trip"]})
    period = RESEND_PERIOD_S
    assert player.next_due_s() is None and player.due(0.0) == []  # not started
    player.start(0.0)

    def play(now_s: float) -> list[str]:
        commands = player.due(now_s)
        for command in commands:
            player.sent(command)
        return [c.type for c in commands]

    def recover(now_s: float) -> protocol.Message | None:
        command = player.on_telemetry(fault, now_s)
        if command is None:
            return None
        player.sent(command)
        return command.message

    assert play(0.0) == ["SetVelocity"]
    assert player.on_telemetry(TELEMETRY_OK, 0.05) is None  # no fault: nothing
    assert isinstance(recover(0.1), protocol.SetVelocity)
    assert recover(0.1 + period / 2) is None  # too soon: not yet again
    assert player.next_due_s() == 1.0 and play(0.99) == []
    assert play(1.0) == ["SetTrajectory"]
    point = recover(1.1)
    assert isinstance(point, protocol.SetPoint)
    assert (point.x_m, point.y_m) == (1.0, 0.5)
    assert point.heading_rad == pytest.approx(math.pi / 2)
    assert isinstance(recover(1.1 + period), protocol.SetPoint)  # now the command in force
    assert play(3.0) == ["Halt"] and player.done and player.next_due_s() is None
    assert recover(3.0 + period) is None  # halted: nothing in force


TELEMETRY_OK = protocol.Telemetry(seq=0, **TELEMETRY)

FAULT_PLAN = """\
[[command]]
at_s = 0.0
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.3
"""


@pytest.mark.asyncio
async def test_a_fault_in_telemetry_gets_the_command_in_force_again_once_a_period():
    brain = BrainService(parse_scenario(FAULT_PLAN, "fault.toml"), port=0)
    daemon = None
    try:
        daemon = await RobotClient.connect(await brain.start())
        first = await daemon.next()
        assert isinstance(first, protocol.SetVelocity) and first.seq == 1
        daemon.send(protocol.Ack(seq=daemon.session.next_seq(), in_reply_to=first.seq))
        fault = {**TELEMETRY, "mode": "fault", "faults": ["watchdog"]}
        daemon.send(protocol.Telemetry(seq=daemon.session.next_seq(), **fault))
        again = await daemon.next()
        assert isinstance(again, protocol.SetVelocity) and again.seq == 2
        assert again.speed_mps == first.speed_mps and again.stamp_s >= first.stamp_s
        daemon.send(protocol.Ack(seq=daemon.session.next_seq(), in_reply_to=again.seq))
        daemon.send(protocol.Telemetry(seq=daemon.session.next_seq(), **fault))  # too soon
        await wait_until(lambda: brain.summary().faults_seen == 2 and brain.summary().acked == 2)
        summary = brain.summary()
    finally:
        if daemon is not None:
            await daemon.close()
        await brain.stop()
    assert summary.resent == 1 and summary.commands_sent == 2 and summary.scenarios_completed == 1
    assert summary.telemetry == 2 and summary.reply_ms()["count"] == 2
