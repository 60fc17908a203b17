"""The Brain's shell against fake robots on loopback (tests/sim_services' RobotClient): what
a real daemon does not do on demand, i.e. a second connection of one robot, silence, bad
frames, strangers. Real daemons: test_live_daemons.py."""

from __future__ import annotations

import asyncio

import pytest

import protocol
from racbotd.brain import Brain, CommandRefused, NotConnected, ReplyTimeout
from tests.sim_services._helpers import WAIT_S, RobotClient, raw_frame


async def wait_until(predicate, timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


def answer(client: RobotClient, command: protocol.Message, code: str | None = None) -> None:
    seq = client.session.next_seq()
    if code is None:
        client.send(protocol.Ack(seq=seq, in_reply_to=command.seq))
    else:
        client.send(protocol.Error(seq=seq, in_reply_to=command.seq, code=code, reason="no"))


@pytest.mark.asyncio
async def test_a_second_connection_of_a_robot_replaces_the_first():
    """A rebooted robot's new link while the old one is half-open: the old one is closed,
    its pending command fails with NotConnected, the handle carries on on the new one."""
    async with Brain(port=0, reply_timeout_s=WAIT_S) as brain:
        old = await RobotClient.connect(brain.address, robot_id=3)
        new = None
        try:
            robot = (await brain.wait_for_robots([3], WAIT_S))[3]
            old_peer = robot.peer
            request = robot.send_nowait(protocol.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await old.next(), protocol.Halt)  # unanswered
            new = await RobotClient.connect(brain.address, robot_id=3)
            with pytest.raises(NotConnected, match="replaced by a new connection"):
                await asyncio.wait_for(request, WAIT_S)
            assert await old.next() is None  # the old one was closed
            assert brain.robot(3) is robot and robot.connected and robot.peer != old_peer
            task = asyncio.ensure_future(robot.set_point(0.5, 0.0))
            command = await new.next()
            assert isinstance(command, protocol.SetPoint) and command.seq == 1  # its own seqs
            answer(new, command)
            assert isinstance(await asyncio.wait_for(task, WAIT_S), protocol.Ack)
        finally:
            await old.close()
            if new is not None:
                await new.close()
    kinds = [(e.kind, e.robot_id) for e in brain.events]
    assert kinds[:3] == [("connected", 3), ("replaced", 3), ("connected", 3)]
    assert brain.events[1].peer == old_peer
    assert brain.stats.connections == 2 and brain.stats.replaced == 1
    assert robot.stats.unanswered == 1 and robot.stats.acked == 1


@pytest.mark.asyncio
async def test_silence_bad_frames_and_strangers_are_counted_never_fatal():
    async with Brain(port=0, reply_timeout_s=0.3) as brain:
        client = await RobotClient.connect(brain.address, robot_id=2)
        try:
            robot = (await brain.wait_for_robots([2], WAIT_S))[2]
            with pytest.raises(ReplyTimeout, match=r"no answer within 0\.3 s") as timed_out:
                await robot.kick(0.5)  # the fake robot stays silent
            kick = await client.next()
            assert timed_out.value.command == kick
            answer(client, kick)  # late: unmatched
            client.writer.write(raw_frame(b"\xc1"))  # not msgpack
            bad = await client.next()
            assert isinstance(bad, protocol.Error) and bad.code == "malformed_payload"
            client.send(protocol.SetVelocity(seq=41, stamp_s=0.0, angle_rad=0.0, speed_mps=0.1))
            stranger = await client.next()
            assert stranger.code == "unexpected_message" and stranger.in_reply_to == 41
            client.send(protocol.Error(seq=42, code="malformed_payload", reason="yours"))
            task = asyncio.ensure_future(robot.set_velocity(0.5, 0.2))
            command = await client.next()
            answer(client, command, "not_localised")
            with pytest.raises(CommandRefused) as refused:
                await asyncio.wait_for(task, WAIT_S)
            assert refused.value.code == "not_localised" and refused.value.command == command
            await wait_until(lambda: robot.stats.peer_errors == 1)
        finally:
            await client.close()
    s = robot.stats
    assert (s.commands_sent, s.unanswered, s.unmatched_replies, s.errors) == (
        2,
        1,
        1,
        {"not_localised": 1},
    )
    assert (s.bad_frames, s.unexpected, s.peer_errors) == (1, 1, 1)


@pytest.mark.asyncio
async def test_robots_outside_robot_ids_or_max_robots_are_refused_out_of_range():
    async with Brain(port=0, robot_ids=[0, 1], max_robots=1) as brain:
        stranger = await RobotClient.connect(brain.address, robot_id=3)
        refusal = await stranger.next()
        assert refusal.code == "out_of_range" and "(0, 1)" in refusal.reason
        assert await stranger.next() is None
        first = await RobotClient.connect(brain.address, robot_id=0)
        second = await RobotClient.connect(brain.address, robot_id=1)
        refusal = await second.next()
        assert refusal.code == "out_of_range" and "at most 1 robots" in refusal.reason
        await first.close()
        await second.close()
        await stranger.close()
        with pytest.raises(ValueError):
            brain.robot(3)
    refused = [e for e in brain.events if e.kind == "refused"]
    assert [e.robot_id for e in refused] == [3, 1] and brain.stats.refused == 2
    assert brain.stats.connections == 1


@pytest.mark.asyncio
async def test_handles_before_connection_waits_and_stop():
    brain = Brain(port=0, reply_timeout_s=WAIT_S)
    robot = brain.robot(5)
    assert brain.robot(5) is robot and not robot.connected and robot.peer is None
    assert robot.telemetry is None and robot.telemetry_age_s() is None
    with pytest.raises(NotConnected):
        await robot.halt()
    with pytest.raises(TypeError):
        robot.send_nowait(protocol.Ack(seq=0, in_reply_to=0))
    with pytest.raises(ValueError):
        brain.robot(256)
    await brain.start()
    try:
        with pytest.raises(TimeoutError, match=r"robots \[4, 5\] not connected"):
            await brain.wait_for_robots([5, 4], 0.05)
        one = await RobotClient.connect(brain.address, robot_id=5)
        two = await RobotClient.connect(brain.address, robot_id=4)
        robots = await brain.wait_for_robots([5, 4], WAIT_S)
        assert robots[5] is robot and set(brain.connected) == {4, 5}
        waiting = asyncio.ensure_future(robot.next_telemetry(WAIT_S))
        telemetry = telemetry_message(one)
        one.send(telemetry)
        assert (await asyncio.wait_for(waiting, WAIT_S)).seq == telemetry.seq
        assert robot.telemetry == telemetry and 0.0 <= robot.telemetry_age_s() < WAIT_S
        with pytest.raises(TimeoutError, match="no Telemetry within"):
            await robots[4].next_telemetry(0.05)
        halts = asyncio.ensure_future(brain.halt_all())
        answer(one, await one.next())
        answer(two, await two.next(), "fault_active")
        answers = await asyncio.wait_for(halts, WAIT_S)
        assert isinstance(answers[5], protocol.Ack)
        assert isinstance(answers[4], CommandRefused) and answers[4].code == "fault_active"
        pending = robot.send_nowait(protocol.StatusRequest(seq=0))
    finally:
        await brain.stop()
    with pytest.raises(NotConnected, match="the brain stopped"):
        await pending
    assert not robot.connected and brain.connected == {}
    assert [e.kind for e in brain.events][-2:] == ["disconnected", "disconnected"]
    await brain.stop()  # idempotent
    await one.close()
    await two.close()


def telemetry_message(client: RobotClient) -> protocol.Telemetry:
    return protocol.Telemetry(
        seq=client.session.next_seq(),
        stamp_s=1.0,
        mode="idle",
        localised=True,
        pose=protocol.Pose(x_m=0.1, y_m=0.2, heading_rad=0.3),
        covariance=[1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-3],
        v_mps=0.0,
        w_radps=0.0,
        mass_kg=1.5,
        inertia_kgm2=0.004,
        pwm=[0, 0],
        faults=[],
    )


@pytest.mark.asyncio
async def test_a_batch_goes_in_one_write_in_order_and_each_gets_its_own_answer():
    async with Brain(port=0, reply_timeout_s=WAIT_S) as brain:
        robot = brain.robot(3)
        with pytest.raises(NotConnected, match="SetVelocity not sent"):
            robot.send_all_nowait(
                [protocol.SetVelocity(seq=0, stamp_s=0.0, angle_rad=0.0, speed_mps=0.1)]
            )
        client = await RobotClient.connect(brain.address, robot_id=3)
        try:
            await brain.wait_for_robots([3], WAIT_S)
            batch = [
                protocol.SetVelocity(seq=0, stamp_s=0.0, angle_rad=0.1 * i, speed_mps=0.1)
                for i in range(5)
            ]
            requests = robot.send_all_nowait(batch)
            await asyncio.wait_for(robot.drain(), WAIT_S)
            got = [await client.next() for _ in batch]
            assert [m.seq for m in got] == [1, 2, 3, 4, 5]  # after the brain's Hello (seq 0)
            assert [m.angle_rad for m in got] == [b.angle_rad for b in batch]
            assert all(r.message.stamp_s == requests[0].sent_s for r in requests)
            for command in reversed(got):  # answered out of order: matched by in_reply_to
                answer(client, command)
            acks = [await asyncio.wait_for(r, WAIT_S) for r in requests]
            assert [a.in_reply_to for a in acks] == [1, 2, 3, 4, 5]
            with pytest.raises(TypeError, match="not a command"):
                robot.send_all_nowait([protocol.Ack(seq=0, in_reply_to=0)])
        finally:
            await client.close()
    assert robot.stats.acked == 5 and robot.stats.commands_sent == 5


@pytest.mark.asyncio
async def test_the_robots_refusal_of_our_hello_after_its_own_ends_the_link():
    async with Brain(port=0, reply_timeout_s=WAIT_S) as brain:
        client = await RobotClient.connect(brain.address, robot_id=3)
        try:
            robot = (await brain.wait_for_robots([3], WAIT_S))[3]
            hello_seq = client.peer_hello.seq
            refusal = protocol.Error(
                seq=client.session.next_seq(),
                in_reply_to=hello_seq,
                code="out_of_range",
                reason="no",
            )
            client.send(refusal)
            await wait_until(lambda: not robot.connected)
        finally:
            await client.close()
    [*_, gone] = [e for e in brain.events if e.kind == "disconnected"]
    assert gone.reason == "refused by the peer: out_of_range: no"
