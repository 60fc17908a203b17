"""The control socket (Unix domain, mode 0660) that racbotctl uses: same protocol, Halt wins."""

from __future__ import annotations

import asyncio
import os
import stat
import struct

import pytest

import protocol
from protocol import Session
from racbotd.control_client import ControlClient, ControlSocketError
from racbotd.daemon.streams import StreamMessages
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until

pytestmark = [pytest.mark.asyncio, pytest.mark.slow]  # live daemons: not in the fast lane


async def test_socket_has_mode_0660_and_answers_status() -> None:
    async with running_stack() as stack:
        assert stat.S_IMODE(os.stat(stack.control_path).st_mode) == 0o660
        client = await ControlClient.connect(stack.control_path)
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, WAIT_S)
            assert isinstance(status, protocol.Status) and status.links["control"] == "up"
        finally:
            await client.close()
    assert not os.path.exists(stack.control_path)  # removed at shutdown


async def test_operator_halt_wins_over_the_brain_until_the_operator_releases_it() -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await wait_until(lambda: stack.core.mode == "velocity")
        client = await ControlClient.connect(stack.control_path)
        try:
            halt = client.send(protocol.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await client.reply(halt, WAIT_S), protocol.Ack)
            assert stack.core.mode == "halted"
            # The brain's next command is refused while the operator halt is latched.
            stack.command(velocity(1.0, 0.3))
            await wait_until(lambda: "operator_halt" in stack.brain.summary().errors)
            assert stack.core.mode == "halted"
            # A command from the control socket releases it; the brain is obeyed again.
            go = client.send(velocity(0.0, 0.1))
            assert isinstance(await client.reply(go, WAIT_S), protocol.Ack)
            acked = stack.brain.summary().acked
            stack.command(velocity(0.5, 0.2))
            await wait_until(lambda: stack.brain.summary().acked == acked + 1)
        finally:
            await client.close()


async def test_an_operator_halt_is_released_only_by_its_sender_or_a_newer_connection() -> None:
    """Two operators: one streams set-velocity, the other halts. The streaming one's next
    repeat must not drive the robot on; the halting one (or a fresh racbotctl) may."""
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        streamer = await ControlClient.connect(stack.control_path)
        halter = await ControlClient.connect(stack.control_path)
        try:
            go = streamer.send(velocity(0.0, 0.2))
            assert isinstance(await streamer.reply(go, WAIT_S), protocol.Ack)
            halt = halter.send(protocol.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await halter.reply(halt, WAIT_S), protocol.Ack)
            again = streamer.send(velocity(0.0, 0.2))
            refused = await streamer.reply(again, WAIT_S)
            assert isinstance(refused, protocol.Error) and refused.code == "operator_halt"
            assert stack.core.mode == "halted" and stack.core.operator_halt
            # A racbotctl started after the Halt has seen it: it may release it.
            newer = await ControlClient.connect(stack.control_path)
            try:
                release = newer.send(velocity(0.0, 0.1))
                assert isinstance(await newer.reply(release, WAIT_S), protocol.Ack)
                assert not stack.core.operator_halt and stack.core.mode == "velocity"
            finally:
                await newer.close()
            # The sender of a Halt may release its own.
            halt = halter.send(protocol.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await halter.reply(halt, WAIT_S), protocol.Ack)
            release = halter.send(velocity(0.0, 0.1))
            assert isinstance(await halter.reply(release, WAIT_S), protocol.Ack)
            assert not stack.core.operator_halt
        finally:
            await streamer.close()
            await halter.close()


async def test_control_clients_receive_telemetry() -> None:
    async with running_stack({"telemetry": {"rate_hz": 50.0}}) as stack:
        client = await ControlClient.connect(stack.control_path)
        try:
            seen = 0
            async with asyncio.timeout(WAIT_S):
                while seen < 3:
                    message = await client.next()
                    seen += isinstance(message, protocol.Telemetry)
            assert message.links["control"] == "up" and message.estimator is not None
        finally:
            await client.close()


async def test_a_bad_frame_gets_an_error_and_the_connection_stays_usable() -> None:
    async with running_stack() as stack:
        client = await ControlClient.connect(stack.control_path)
        try:
            payload = b"\xc1"  # never valid msgpack
            client._writer.write(struct.pack(">I", len(payload)) + payload)
            async with asyncio.timeout(WAIT_S):
                while not isinstance(message := await client.next(), protocol.Error):
                    pass
            assert message.code == "malformed_payload"
            seq = client.send(protocol.StatusRequest(seq=0))
            assert isinstance(await client.reply(seq, WAIT_S), protocol.Status)
        finally:
            await client.close()


async def test_a_peer_that_is_not_a_control_client_is_refused() -> None:
    async with running_stack() as stack:
        reader, writer = await asyncio.open_unix_connection(stack.control_path)
        try:
            session = Session("brain", 0, accept_roles=("robot",))
            writer.write(protocol.encode_frame(session.hello()))
            messages = StreamMessages(reader)
            async with asyncio.timeout(WAIT_S):
                hello = await messages.next()
                assert isinstance(hello, protocol.Hello) and hello.role == "robot"
                refusal = await messages.next()
                assert isinstance(refusal, protocol.Error)
                assert refusal.code == "unexpected_role"
                assert await messages.next() is None  # then the daemon closes
        finally:
            writer.close()


async def test_connecting_to_a_missing_socket_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ControlSocketError, match="is racbotd running"):
        await ControlClient.connect(str(tmp_path / "nothing.sock"), timeout_s=2.0)
