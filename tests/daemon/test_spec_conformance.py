"""The daemon against PROTOCOL.md as a brain or vision service written from it reads it:
robot_id checked on the brain and control links (§6), the Hello timeout (§6), what gets
``unexpected_message`` and what is never answered (§5, §7), and which frames a slow reader
loses (§5). Real links and the daemon's real handlers on 127.0.0.1 (no card, no control
loop: the Daemon object serves its control socket and link callbacks only)."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import re
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

import protocol
from protocol import Session
from racbotd.config import LinksConfig
from racbotd.config_file import parse_config
from racbotd.control_client import ControlClient
from racbotd.daemon.links import Backoff, ClientLink, parse_link_url
from racbotd.daemon.notify import Notifier
from racbotd.daemon.service import Daemon
from racbotd.daemon.streams import LatestQueue, StreamMessages

WAIT_S = 10.0
FAST = Backoff(initial_s=0.02, max_s=0.2)
ROBOT_ID = 3
SPEC = Path(protocol.__file__).with_name("PROTOCOL.md").read_text(encoding="utf-8")
TELEMETRY = protocol.Telemetry(
    seq=0,
    stamp_s=1.0,
    mode="idle",
    localised=False,
    pose=protocol.Pose(x_m=0.0, y_m=0.0, heading_rad=0.0),
    covariance=[0.0] * 6,
    v_mps=0.0,
    w_radps=0.0,
    mass_kg=1.5,
    inertia_kgm2=0.004,
    pwm=[0, 0],
    faults=[],
)


class FakePeer:
    """A brain or vision server for one connection: says Hello as ``role`` with
    ``robot_id``, then records what the robot sends (the robot's Hello first)."""

    def __init__(self, role: str, robot_id: int = ROBOT_ID) -> None:
        self.session = Session(role, robot_id, accept_roles=("robot",))  # type: ignore[arg-type]
        self.received: asyncio.Queue[protocol.Message | None] = asyncio.Queue()
        self.writer: asyncio.StreamWriter | None = None
        self.server: asyncio.Server | None = None

    async def __aenter__(self) -> FakePeer:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        return self

    async def __aexit__(self, *_exc: object) -> None:
        assert self.server is not None
        if self.writer is not None:
            self.writer.close()
        self.server.close()

    @property
    def url(self) -> str:
        assert self.server is not None
        return f"tcp://127.0.0.1:{self.server.sockets[0].getsockname()[1]}"

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.writer is not None:  # one connection only (a reconnect is not wanted here)
            writer.close()
            return
        self.writer = writer
        writer.write(protocol.encode_frame(self.session.hello()))
        messages = StreamMessages(reader)
        with contextlib.suppress(ConnectionError, protocol.ProtocolError):
            while (message := await messages.next()) is not None:
                await self.received.put(message)
        await self.received.put(None)

    def send(self, message: protocol.Message) -> None:
        assert self.writer is not None
        self.writer.write(protocol.encode_frame(message))

    async def next(self) -> protocol.Message | None:
        async with asyncio.timeout(WAIT_S):
            return await self.received.get()

    async def next_not_telemetry(self) -> protocol.Message | None:
        while isinstance(message := await self.next(), protocol.Telemetry):
            pass
        return message


@contextlib.asynccontextmanager
async def running(link: ClientLink) -> AsyncIterator[ClientLink]:
    task = asyncio.create_task(link.run())
    try:
        yield link
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def wait_until(predicate, timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


def link_to(peer: FakePeer, role: str, **kwargs) -> ClientLink:
    return ClientLink(
        role, parse_link_url(peer.url), robot_id=ROBOT_ID, accept_role=role, backoff=FAST, **kwargs
    )


def daemon(control_path: str = "") -> Daemon:
    data = {"robot": {"id": ROBOT_ID}, "links": {"control_socket_path": control_path}}
    return Daemon(parse_config(data, "test"), notifier=Notifier.from_env({}))


# --- §6: robot_id on the brain link and the control socket ----------------------------------


@pytest.mark.asyncio
async def test_the_brain_link_refuses_a_brain_for_another_robot() -> None:
    async with FakePeer("brain", robot_id=ROBOT_ID + 1) as brain:
        link = link_to(brain, "brain", on_message=lambda *_: None)
        async with running(link):
            hello = await brain.next()
            assert isinstance(hello, protocol.Hello) and hello.robot_id == ROBOT_ID
            refusal = await brain.next()
            assert isinstance(refusal, protocol.Error) and refusal.code == "out_of_range"
            assert refusal.in_reply_to == 0 and f"robot_id {ROBOT_ID + 1}" in refusal.reason
            await wait_until(lambda: link.stats.handshake_failures >= 1)
            assert link.stats.ups == 0


@pytest.mark.asyncio
async def test_the_control_socket_checks_robot_id_and_racbotctl_may_learn_it() -> None:
    with tempfile.TemporaryDirectory(prefix="racbotd-") as tmp:
        robot = daemon(f"{tmp}/ctl.sock")
        await robot.control.start(None)
        try:
            wrong = await ControlClient.connect(robot.control_path, WAIT_S, ROBOT_ID + 1)
            try:
                answer = await wrong.reply(wrong.send(protocol.StatusRequest(seq=0)), WAIT_S)
                assert isinstance(answer, protocol.Error) and answer.code == "out_of_range"
                try:  # and the daemon closed the connection
                    closed = await wrong.next(WAIT_S) is None
                except OSError:  # it did before our StatusRequest reached it
                    closed = True
                assert closed
            finally:
                await wrong.close()
            for robot_id in (ROBOT_ID, None):  # the right one, or learnt from the daemon
                client = await ControlClient.connect(robot.control_path, WAIT_S, robot_id)
                try:
                    assert client.robot_id == ROBOT_ID
                    answer = await client.reply(client.send(protocol.StatusRequest(seq=0)))
                    assert isinstance(answer, protocol.Status), answer
                finally:
                    await client.close()
        finally:
            await robot.control.stop()


# --- §6: the Hello timeout --------------------------------------------------------------------


def test_every_hello_timeout_is_the_specs() -> None:
    handshake = " ".join(SPEC[SPEC.index("## 6. ") : SPEC.index("## 7. ")].split())
    quoted = re.search(r"no `Hello` within \*\*(\d+(?:\.\d+)?) s\*\*", handshake)
    assert quoted is not None
    spec_s = float(quoted.group(1))
    link_default = inspect.signature(ClientLink).parameters["hello_timeout_s"].default
    config_default = LinksConfig().hello_timeout_s  # the control socket's too
    assert spec_s == protocol.HELLO_TIMEOUT_S == link_default == config_default == 5.0


# --- §5 / §7: unexpected_message, and what is never answered ---------------------------------


@pytest.mark.asyncio
async def test_reports_on_the_brain_link_get_unexpected_message_answers_get_nothing() -> None:
    robot = daemon()
    async with FakePeer("brain") as brain:
        robot.brain = link_to(brain, "brain", on_message=robot._on_brain_message)
        async with running(robot.brain):
            assert isinstance(await brain.next(), protocol.Hello)
            await wait_until(lambda: robot.brain is not None and robot.brain.up)
            frame = protocol.VisionFrame(seq=21, frame=1, capture_time_s=0.0, observations=[])
            for report in (TELEMETRY.model_copy(update={"seq": 20}), frame):
                brain.send(report)
                error = await brain.next_not_telemetry()
                assert isinstance(error, protocol.Error), error
                assert (error.code, error.in_reply_to) == ("unexpected_message", report.seq)
            brain.send(protocol.Ack(seq=22, in_reply_to=0))
            brain.send(protocol.Error(seq=23, code="out_of_range", reason="test"))
            brain.send(protocol.StatusRequest(seq=24))
            status = await brain.next_not_telemetry()  # nothing answered 22 and 23
            assert isinstance(status, protocol.Status) and status.in_reply_to == 24


@pytest.mark.asyncio
async def test_a_command_on_the_vision_link_gets_unexpected_message_and_is_not_executed() -> None:
    robot = daemon()
    async with FakePeer("vision", robot_id=0) as vision:
        robot.vision = link_to(vision, "vision", on_message=robot._on_vision_message)
        async with running(robot.vision):
            assert isinstance(await vision.next(), protocol.Hello)
            await wait_until(lambda: robot.vision is not None and robot.vision.up)
            vision.send(protocol.Halt(seq=11, stamp_s=0.0))
            vision.send(protocol.Ack(seq=12, in_reply_to=0))  # never answered
            vision.send(protocol.StatusRequest(seq=13))
            for seq in (11, 13):
                error = await vision.next()
                assert isinstance(error, protocol.Error), error
                assert (error.code, error.in_reply_to) == ("unexpected_message", seq)
            assert robot.core.mode == "idle" and robot.core.counters.halts == 0


def test_nothing_is_answered_on_a_udp_vision_link() -> None:
    robot = daemon()
    robot.vision = ClientLink(
        "vision",
        parse_link_url("udp://127.0.0.1:9"),
        robot_id=ROBOT_ID,
        accept_role="vision",
        on_message=robot._on_vision_message,
    )
    robot._on_vision_message(protocol.Halt(seq=1, stamp_s=0.0), 0.0)
    assert robot.vision.stats.dropped_not_up == 0  # send() was not even tried


# --- §5: a slow reader loses Telemetry first --------------------------------------------------


def test_a_full_queue_drops_the_oldest_telemetry_then_the_oldest_answer() -> None:
    queue: LatestQueue[bytes] = LatestQueue(3)
    put = ClientLink.queue_frame
    assert put(queue, b"T1", report=True) and put(queue, b"A1", report=False)
    assert put(queue, b"T2", report=True)
    assert not put(queue, b"A2", report=False)  # full: T1 goes
    assert queue.take_all() == [b"A1", b"T2", b"A2"]
    for frame in (b"A1", b"A2", b"A3"):
        put(queue, frame, report=False)
    assert not put(queue, b"T3", report=True)  # only answers queued: the report goes
    assert not put(queue, b"A4", report=False)  # an answer pushes out the oldest answer
    assert queue.take_all() == [b"A2", b"A3", b"A4"]


@pytest.mark.asyncio
async def test_a_burst_towards_a_slow_brain_keeps_every_answer() -> None:
    async with FakePeer("brain") as brain:
        link = link_to(brain, "brain", on_message=lambda *_: None, send_queue_frames=8)
        async with running(link):
            assert isinstance(await brain.next(), protocol.Hello)
            await wait_until(lambda: link.up)
            # No await in between: the writer cannot run, the queue must make room itself.
            for i in range(40):
                link.send(TELEMETRY)
                if i % 10 == 9:
                    link.send(protocol.Ack(seq=0, in_reply_to=i))
            assert link.stats.dropped_out == 40 + 4 - 8
            received = [await brain.next() for _ in range(8)]
        acks = [m.in_reply_to for m in received if isinstance(m, protocol.Ack)]
        assert acks == [9, 19, 29, 39]
        seqs = [m.seq for m in received if m is not None]
        assert seqs == sorted(seqs) and len(set(seqs)) == 8  # gaps, never a reordering
