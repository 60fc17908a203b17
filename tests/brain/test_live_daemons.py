"""The brain library against real daemons on loopback (tests/daemon/harness.py: simulated
card, fake vision and the Daemon; the brain is the test's own)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import pytest

import protocol
from racbotd.brain import Brain, CommandRefused, NotConnected, RobotHandle, SyncBrain
from tests.daemon.harness import WAIT_S, running_stack, wait_until

pytestmark = pytest.mark.slow  # live processes or long runs: not in the fast lane

OTHER_KEY = bytes(range(1, 33))


async def telemetry_until(
    robot: RobotHandle, predicate: Callable[[protocol.Telemetry], bool], what: str
) -> protocol.Telemetry:
    """The robot's first Telemetry (the newest, or one to come) for which ``predicate``
    holds, within WAIT_S."""
    try:
        async with asyncio.timeout(WAIT_S):
            telemetry = robot.telemetry
            while telemetry is None or not predicate(telemetry):
                telemetry = await robot.next_telemetry(WAIT_S)
    except TimeoutError:
        raise AssertionError(f"robot {robot.robot_id}: no Telemetry {what}") from None
    return telemetry


@pytest.mark.asyncio
async def test_one_daemon_authentication_commands_refusals_and_the_brain_restarting(tmp_path):
    key_path = Path(tmp_path) / "team.key"
    key = protocol.write_key_file(key_path)
    wrong = Brain(port=0, auth_key=OTHER_KEY)
    _, port = await wrong.start()
    overrides = {"auth": {"key_file": str(key_path), "brain": True}}
    async with running_stack(overrides, brain_url=f"tcp://127.0.0.1:{port}") as stack:
        # 1. A brain with another key refuses the daemon (and is refused by it).
        try:
            await wait_until(lambda: any(e.kind == "refused" for e in wrong.events))
        finally:
            await wrong.stop()
        refused = next(e for e in wrong.events if e.kind == "refused")
        assert refused.reason.startswith("auth_failed") and refused.robot_id is None
        assert wrong.stats.auth_failures >= 1 and wrong.stats.connections == 0
        assert not wrong.robots  # nobody got a handle

        # 2. The team's key on the same port: commands answered, refusals raised.
        brain = Brain(port=port, auth_key=key, reply_timeout_s=5.0)
        async with brain:
            robot = (await brain.wait_for_robots([0], WAIT_S))[0]
            assert robot is brain.robot(0) and robot.connected
            status = await robot.status()
            assert status.links["brain"] == "up" and status.daemon_version
            await telemetry_until(robot, lambda t: t.localised, "localised")
            assert isinstance(await robot.set_velocity(0.0, 0.2), protocol.Ack)
            # (a watchdog trip on a loaded machine would show as mode fault)
            await telemetry_until(robot, lambda t: t.mode in ("velocity", "fault"), "moving")
            assert 0.0 <= robot.telemetry_age_s() < WAIT_S
            assert isinstance(await robot.kick(0.5), protocol.Ack)
            with pytest.raises(CommandRefused) as recharging:
                await robot.kick(0.5)
            assert recharging.value.code == "kicker_recharging"
            assert isinstance(recharging.value.command, protocol.Kick)
            with pytest.raises(CommandRefused) as too_fast:
                await robot.set_trajectory([(0.5, 0.0, 2.0, 0.0)])  # above the 0.8 m/s limit
            assert too_fast.value.code == "exceeds_limit"
            assert isinstance(await robot.set_point(0.0, 0.0, 0.0), protocol.Ack)
            assert isinstance(await robot.halt(), protocol.Ack)
            s = robot.stats
            assert (s.commands_sent, s.acked, s.status_replies, s.unanswered) == (7, 4, 1, 0)
            assert s.errors == {"kicker_recharging": 1, "exceeds_limit": 1}
            assert s.reply_ms()["count"] == 6 and s.telemetry >= 2 and s.bad_frames == 0

            # 3. The brain restarts: the daemon reconnects to the same handle.
            request = robot.send_nowait(protocol.Halt(seq=0, stamp_s=0.0))
            await brain.stop()
            with pytest.raises(NotConnected, match="the brain stopped"):
                await request
            assert not robot.connected
            await brain.start()
            assert (await brain.wait_for_robots([0], WAIT_S))[0] is robot
            assert isinstance(await robot.halt(), protocol.Ack)
            assert [e.kind for e in brain.events] == ["connected", "disconnected", "connected"]
            assert robot.stats.connections == 2 and robot.stats.unanswered == 1

        # 4. A script's synchronous brain, in a plain thread, on the same port.
        def script() -> tuple[protocol.Ack, str, protocol.Telemetry]:
            with SyncBrain(port=port, auth_key=key, reply_timeout_s=5.0) as sync:
                robot = sync.wait_for_robots([0], WAIT_S)[0]
                ack = robot.set_point(0.1, 0.0)
                with pytest.raises(CommandRefused) as refused:
                    robot.set_trajectory([(0.5, 0.0, 2.0, 0.0)])
                telemetry = robot.next_telemetry(WAIT_S)
                robot.halt()
                assert robot.stats.acked == 2 and sync.connected == {0: robot}
                return ack, refused.value.code, telemetry

        ack, code, telemetry = await asyncio.wait_for(asyncio.to_thread(script), 3 * WAIT_S)
        assert isinstance(ack, protocol.Ack) and code == "exceeds_limit"
        assert telemetry.localised
        daemon_link = stack.daemon.brain
        assert daemon_link is not None and daemon_link.stats.ups == 3


@pytest.mark.asyncio
async def test_a_team_halt_over_two_daemons_clears_every_pwm():
    """Both robots driving, one halt_all: both Acks, both control loops cleared the card's
    PWM registers after it was sent (the daemon's record of the clear; the following ticks
    brake to rest under control, so Telemetry's PWM words are braking words, not zeros),
    both Telemetry streams in mode halted."""
    async with Brain(port=0, robot_ids=[0, 1], reply_timeout_s=5.0) as brain:
        url = f"tcp://127.0.0.1:{brain.address[1]}"
        async with (
            running_stack({"robot": {"id": 0}}, brain_url=url) as zero,
            running_stack({"robot": {"id": 1}}, brain_url=url) as one,
        ):
            robots = await brain.wait_for_robots([0, 1], WAIT_S)

            async def drive(robot: RobotHandle) -> None:
                await telemetry_until(robot, lambda t: t.localised, "localised")
                # A watchdog trip on a loaded machine holds the outputs off until a new
                # motion command: sent again, as a brain does.
                for _ in range(3):
                    assert isinstance(await robot.set_velocity(0.0, 0.3), protocol.Ack)
                    driving = await telemetry_until(
                        robot, lambda t: t.pwm != [0, 0] or t.mode == "fault", "driving"
                    )
                    if driving.mode != "fault":
                        return
                raise AssertionError(f"robot {robot.robot_id} faults again and again")

            await asyncio.gather(*(drive(r) for r in robots.values()))
            sent_s = time.monotonic()
            answers = await brain.halt_all()
            assert set(answers) == {0, 1}
            assert all(isinstance(a, protocol.Ack) for a in answers.values()), answers
            for stack in (zero, one):
                assert await stack.halt_cleared_after(sent_s) > sent_s
            for robot in robots.values():
                await telemetry_until(robot, lambda t: t.mode == "halted", "in mode halted")
