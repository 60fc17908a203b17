"""The daemon's outgoing links over real loopback sockets: fake services and scripted peers."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import random
import socket
import struct

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocol
from protocol import Session
from racbotd.daemon import links
from racbotd.daemon.links import Backoff, ClientLink, parse_link_url
from racbotd.daemon.streams import StreamMessages
from sim.brain_service import BrainService
from sim.scenario import parse_scenario
from sim.truth import ScriptedTruth
from sim.vision_service import VisionService, VisionSettings

WAIT_S = 10.0
"""Bound on any single wait (a loaded 2-core machine)."""
FAST = Backoff(initial_s=0.02, max_s=0.2, factor=2.0, jitter=0.2)
"""Small delays so reconnection tests take tenths of a second."""

PLAN = """\
[[command]]
at_s = 0.0
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.3

[[command]]
at_s = 0.1
type = "Halt"
"""


def still_poses(_time_s: float) -> list[protocol.Observation]:
    return [protocol.Observation(robot_id=r, x_m=0.1 * r, y_m=0.0, heading_rad=0.0) for r in (1, 3)]


class Recorder:
    """on_message / on_state callbacks that remember everything."""

    def __init__(self) -> None:
        self.messages: list[tuple[protocol.Message, float]] = []
        self.states: list[str] = []

    def on_message(self, message: protocol.Message, received_s: float) -> None:
        self.messages.append((message, received_s))

    def on_state(self, _name: str, state: str) -> None:
        self.states.append(state)

    def of_type(self, cls):
        return [m for m, _ in self.messages if isinstance(m, cls)]


def make_link(url: str, recorder: Recorder, *, accept_role: str = "brain", **kwargs) -> ClientLink:
    kwargs.setdefault("backoff", FAST)
    kwargs.setdefault("on_message", recorder.on_message)
    return ClientLink(
        accept_role,
        parse_link_url(url),
        robot_id=3,
        accept_role=accept_role,
        on_state=recorder.on_state,
        rng=random.Random(1),
        **kwargs,
    )


async def wait_until(predicate, timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def running(link: ClientLink):
    """Run ``link.run()`` for the block; cancel it after and check it ended by the cancel."""
    task = asyncio.create_task(link.run(), name=f"test-link-{link.name}")
    try:
        yield task
    finally:
        task.cancel()
        async with asyncio.timeout(WAIT_S):
            with contextlib.suppress(asyncio.CancelledError):
                await task
        assert link.state == "down"


class RawServer:
    """A scripted TCP peer on 127.0.0.1: connection number i runs ``handler(reader, writer, i)``.

    Exceptions of a handler (failed assertions) are re-raised when the block exits.
    """

    def __init__(self, handler, port: int = 0) -> None:
        self.handler = handler
        self.port = port
        self.connections = 0
        self.failures: list[BaseException] = []
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task] = set()

    @property
    def url(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    async def __aenter__(self) -> RawServer:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, exc_type, *_exc) -> None:
        self._server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=WAIT_S)
        async with asyncio.timeout(WAIT_S):
            await self._server.wait_closed()
        if exc_type is None and self.failures:
            raise self.failures[0]

    async def _serve(self, reader, writer) -> None:
        index = self.connections
        self.connections += 1
        task = asyncio.current_task()
        self._tasks.add(task)
        try:
            await self.handler(reader, writer, index)
        except (asyncio.CancelledError, ConnectionError):
            pass
        except Exception as exc:
            self.failures.append(exc)
        finally:
            self._tasks.discard(task)
            writer.close()


async def accept_robot(reader, writer, role: str = "brain"):
    """The peer's half of the Hello exchange: send ours, read and check the robot's."""
    session = Session(role, 3, accept_roles={"robot"})  # the link's robot (§6)
    writer.write(protocol.encode_frame(session.hello()))
    messages = StreamMessages(reader)
    async with asyncio.timeout(WAIT_S):
        hello = await messages.next()
    assert isinstance(hello, protocol.Hello) and hello.role == "robot" and hello.robot_id == 3
    assert hello.seq == 0
    return session, messages


async def next_message(messages: StreamMessages):
    async with asyncio.timeout(WAIT_S):
        return await messages.next()


def raw_frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


def test_link_refuses_udp_for_the_brain_and_bad_arguments():
    recorder = Recorder()
    with pytest.raises(ValueError, match="only the vision link may use udp"):
        make_link("udp://127.0.0.1:7411", recorder, accept_role="brain")
    with pytest.raises(ValueError, match="accept_role"):
        make_link("tcp://127.0.0.1:7411", recorder, accept_role="control")
    with pytest.raises(ValueError, match="send_queue_frames"):
        make_link("tcp://127.0.0.1:7411", recorder, send_queue_frames=0)


# --- back-off (sans-IO, property tests) -------------------------------------------------------

backoffs = st.builds(
    lambda initial, ratio, factor, jitter: Backoff(
        initial_s=initial, max_s=initial * ratio, factor=factor, jitter=jitter
    ),
    st.floats(1e-3, 10.0),
    st.floats(1.0, 1e4),
    st.floats(1.0, 10.0),
    st.floats(0.0, 1.0),
)
attempts = st.integers(0, 100_000)


@given(backoffs, attempts, st.integers(0, 2**32))
def test_backoff_delay_lies_in_its_jitter_band_under_the_cap(backoff, attempt, seed):
    envelope = backoff.envelope_s(attempt)
    delay = backoff.delay_s(attempt, random.Random(seed))
    assert backoff.initial_s <= envelope <= backoff.max_s
    assert (1.0 - backoff.jitter) * envelope - 1e-12 <= delay <= envelope
    assert delay > 0.0 or backoff.jitter == 1.0


@given(backoffs, attempts)
def test_backoff_envelope_is_monotone_starts_at_initial_and_reaches_the_cap(backoff, attempt):
    assert backoff.envelope_s(attempt) <= backoff.envelope_s(attempt + 1)
    assert backoff.envelope_s(0) == pytest.approx(backoff.initial_s)
    if backoff.factor >= 1.01:  # a slow growth needs many attempts; this one caps well below 10^5
        assert backoff.envelope_s(100_000) == backoff.max_s


@given(st.floats(0.01, 1.0), st.integers(0, 2**32))
def test_backoff_jitter_spreads_delays_over_the_whole_band(jitter, seed):
    backoff = Backoff(jitter=jitter)
    rng = random.Random(seed)
    delays = [backoff.delay_s(3, rng) for _ in range(200)]  # envelope 0.8 s
    assert min(delays) >= 0.8 * (1 - jitter) - 1e-12 and max(delays) <= 0.8
    assert max(delays) - min(delays) >= 0.8 * jitter * 0.9  # 200 draws cover 90 % of the band


def test_default_backoff_doubles_from_a_tenth_of_a_second_to_five_seconds():
    envelopes = [Backoff().envelope_s(n) for n in range(9)]
    assert envelopes == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0, 5.0])
    assert Backoff(factor=1.0).envelope_s(10**9) == 0.1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"initial_s": 0.0},
        {"initial_s": 2.0, "max_s": 1.0},
        {"factor": 0.5},
        {"jitter": 1.5},
        {"jitter": -0.1},
        {"max_s": float("inf")},
        {"reset_after_s": -1.0},
    ],
)
def test_backoff_refuses_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        Backoff(**kwargs)
    with pytest.raises(ValueError):
        Backoff().envelope_s(-1)


# --- against the fake brain -------------------------------------------------------------------


@pytest.mark.asyncio
async def test_brain_link_comes_up_gets_the_commands_and_its_acks_reach_the_brain(monkeypatch):
    nodelay = []
    original = links.tune_tcp_socket

    def record_nodelay(sock, peer_timeout_s):
        original(sock, peer_timeout_s)
        nodelay.append(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))

    monkeypatch.setattr(links, "tune_tcp_socket", record_nodelay)
    recorder = Recorder()
    link: ClientLink | None = None

    def on_message(message, received_s):  # the daemon's shape: answer inside the callback
        recorder.on_message(message, received_s)
        assert link is not None
        assert link.send(protocol.Ack(seq=0, in_reply_to=message.seq))

    async with BrainService(parse_scenario(PLAN, "plan.toml"), port=0, robot_id=3) as brain:
        link = make_link(f"tcp://127.0.0.1:{brain.address[1]}", recorder, on_message=on_message)
        async with running(link):
            await wait_until(lambda: brain.summary().acked == 2)
            assert link.peer is not None and link.peer.role == "brain"
            summary = brain.summary()
            stats = link.stats

    assert recorder.states[:3] == ["connecting", "handshake", "up"]
    assert recorder.states[-1] == "down"
    assert [type(m).__name__ for m, _ in recorder.messages] == ["SetVelocity", "Halt"]
    stamps = [t for _, t in recorder.messages]
    assert stamps == sorted(stamps)
    assert summary.commands_sent == 2 and summary.acked == 2 and summary.peer_errors == 0
    assert summary.unmatched_replies == 0 and summary.protocol_errors == 0
    assert stats.connects == 1 and stats.ups == 1 and stats.frames_in == 3  # Hello + 2
    assert stats.frames_out == 3 and stats.dropped_out == 0 and stats.decode_errors == 0
    assert nodelay and nodelay[0] != 0


@pytest.mark.asyncio
async def test_brain_restart_on_the_same_port_brings_the_link_back_up(caplog):
    caplog.set_level(logging.INFO, logger="racbotd.links")
    recorder = Recorder()
    scenario = parse_scenario(PLAN, "plan.toml")
    brain = BrainService(scenario, port=0, robot_id=3)
    await brain.start()
    port = brain.address[1]
    link = make_link(f"tcp://127.0.0.1:{port}", recorder)
    try:
        async with running(link):
            await wait_until(lambda: len(recorder.of_type(protocol.Halt)) == 1)
            await brain.stop()
            await wait_until(lambda: not link.up)
            await wait_until(lambda: link.stats.attempts >= 3)  # refused while the brain is away
            assert not link.up
            brain = BrainService(scenario, port=port, robot_id=3)
            await brain.start()
            await wait_until(lambda: link.up and link.stats.ups == 2)
            await wait_until(lambda: len(recorder.of_type(protocol.Halt)) == 2)  # replayed
    finally:
        await brain.stop()

    stats = link.stats
    assert stats.disconnects == 1 and stats.connects == 2 and stats.attempts >= 4
    assert "connect failed" in caplog.text or "refused" in caplog.text.lower()
    assert "brain: down: closed by the peer" in caplog.text
    assert "retry in" in caplog.text
    assert recorder.states.count("up") == 2


@pytest.mark.asyncio
async def test_brain_refusing_our_robot_id_is_logged_and_retried_with_growing_back_off(caplog):
    caplog.set_level(logging.INFO, logger="racbotd.links")
    recorder = Recorder()
    async with BrainService(parse_scenario(PLAN), port=0, robot_id=3, accept_robot_id=5) as brain:
        link = make_link(f"tcp://127.0.0.1:{brain.address[1]}", recorder)
        async with running(link):
            await wait_until(lambda: link.stats.handshake_failures >= 3)
            await wait_until(lambda: link.stats.attempts >= 4)  # the third retry was logged
            stats = link.stats
    assert stats.connects >= 3 and stats.handshake_failures >= 3
    assert brain.summary().connections == 0  # never accepted, no command ever sent
    errors = recorder.of_type(protocol.Error)  # passed on to the daemon, which logs them
    assert errors and all(e.code == "out_of_range" and e.in_reply_to == 0 for e in errors)
    assert "refused by the peer: out_of_range: robot_id 3 does not match 5" in stats.last_error
    # Up for a moment each time (the brain says Hello first), too short to reset the back-off.
    retries = [r.getMessage() for r in caplog.records if "retry in" in r.getMessage()]
    assert len(retries) >= 3
    assert all(r.endswith(f"(attempt {n})") for n, r in enumerate(retries, start=1))


# --- against the fake vision ------------------------------------------------------------------


@pytest.mark.asyncio
async def test_vision_link_gets_frames_over_tcp():
    recorder = Recorder()
    settings = VisionSettings(rate_hz=100.0, latency_s=0.0)
    service = VisionService(ScriptedTruth(still_poses), settings, tcp_port=0, udp_port=None)
    async with service:
        url = f"tcp://{service.tcp_address[0]}:{service.tcp_address[1]}"
        link = make_link(url, recorder, accept_role="vision")
        async with running(link):
            await wait_until(lambda: len(recorder.of_type(protocol.VisionFrame)) >= 20)
    frames = recorder.of_type(protocol.VisionFrame)
    assert all({o.robot_id for o in f.observations} == {1, 3} for f in frames)
    assert [f.frame for f in frames] == sorted(f.frame for f in frames)
    assert recorder.states[:3] == ["connecting", "handshake", "up"]


@pytest.mark.asyncio
@pytest.mark.slow
async def test_vision_link_over_udp_subscribes_goes_connecting_on_silence_and_resubscribes():
    recorder = Recorder()
    settings = VisionSettings(rate_hz=100.0, latency_s=0.0)
    service = VisionService(ScriptedTruth(still_poses), settings, tcp_port=None, udp_port=0)
    await service.start()
    port = service.udp_address[1]
    link = make_link(f"udp://127.0.0.1:{port}", recorder, accept_role="vision")
    try:
        async with running(link):
            await wait_until(lambda: len(recorder.of_type(protocol.VisionFrame)) >= 20)
            assert link.up and link.peer is not None and link.peer.role == "vision"
            await service.stop()
            stopped = asyncio.get_running_loop().time()
            await wait_until(lambda: link.state == "connecting")
            silent_s = asyncio.get_running_loop().time() - stopped
            await wait_until(lambda: link.stats.transport_errors >= 1)  # ICMP port unreachable
            service = VisionService(
                ScriptedTruth(still_poses), settings, tcp_port=None, udp_port=port
            )
            await service.start()
            before = len(recorder.of_type(protocol.VisionFrame))
            await wait_until(lambda: link.up and link.stats.ups == 2)
            await wait_until(lambda: len(recorder.of_type(protocol.VisionFrame)) > before + 5)
            assert link.send(protocol.Ack(seq=0, in_reply_to=0))  # UDP: sent at once
    finally:
        await service.stop()
    assert 2.9 <= silent_s <= 4.5  # the service's 3 s subscription timeout
    assert recorder.states[:2] == ["connecting", "up"]
    assert recorder.states.count("up") == 2 and "handshake" not in recorder.states
    stats = link.stats
    assert stats.disconnects == 1 and stats.decode_errors == 0 and stats.connects == 1
    assert "nothing received" in stats.last_error or "udp" in stats.last_error


@pytest.mark.asyncio
async def test_udp_bad_datagrams_are_counted_and_dropped_without_an_answer():
    got_hello = asyncio.Event()
    peers: list = []

    class FakeVision(asyncio.DatagramProtocol):
        def connection_made(self, transport):
            self.transport = transport

        def datagram_received(self, data, addr):
            peers.append(protocol.decode_datagram(data))
            self.transport.sendto(b"\x00\x00\x00\x09\xc1", addr)  # truncated
            self.transport.sendto(raw_frame(b"\xc1"), addr)  # malformed
            hello = protocol.Hello(seq=0, version=1, role="brain", robot_id=3)
            self.transport.sendto(protocol.encode_frame(hello), addr)  # wrong role
            got_hello.set()

    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(FakeVision, local_addr=("127.0.0.1", 0))
    recorder = Recorder()
    port = transport.get_extra_info("sockname")[1]
    link = make_link(f"udp://127.0.0.1:{port}", recorder, accept_role="vision")
    try:
        async with running(link):
            async with asyncio.timeout(WAIT_S):
                await got_hello.wait()
            await wait_until(lambda: link.stats.handshake_failures == 1)
            assert link.state == "connecting"
    finally:
        transport.close()
    assert link.stats.decode_errors == 2 and link.stats.ups == 0
    assert "unexpected_role" in link.stats.last_error
    assert isinstance(peers[0], protocol.Hello) and peers[0].role == "robot"
    assert recorder.messages == []


# --- refusals and bad frames from scripted peers ----------------------------------------------


@pytest.mark.asyncio
async def test_peer_with_the_wrong_role_is_refused_and_retried_with_back_off():
    recorder = Recorder()
    service = VisionService(ScriptedTruth(still_poses), tcp_port=0, udp_port=None)
    async with service:
        link = make_link(f"tcp://127.0.0.1:{service.tcp_address[1]}", recorder)  # wants brain
        async with running(link):
            await wait_until(lambda: link.stats.connects >= 3)
            stats = link.stats
    assert stats.ups == 0 and stats.handshake_failures >= 3 and "up" not in recorder.states
    assert stats.last_error.startswith("refused the peer: unexpected_role: role 'vision'")
    assert recorder.messages == []  # the peer's Hello is the link's business, not the daemon's


@pytest.mark.asyncio
async def test_peer_answering_with_an_error_and_silent_peer_are_refused(caplog):
    caplog.set_level(logging.INFO, logger="racbotd.links")
    seen: list = []

    async def busy(reader, writer, index):
        error = protocol.Error(seq=0, code="busy", reason="another robot has this slot")
        writer.write(protocol.encode_frame(error))
        messages = StreamMessages(reader)
        seen.append(await next_message(messages))  # the robot's Hello
        await writer.drain()

    recorder = Recorder()
    async with RawServer(busy) as server:
        link = make_link(server.url, recorder)
        async with running(link):
            await wait_until(lambda: link.stats.handshake_failures >= 2)
    assert server.connections >= 2 and link.stats.ups == 0
    assert recorder.of_type(protocol.Error)[0].code == "busy"  # handed on, never answered
    assert "refused by the peer: busy: another robot has this slot" in caplog.text
    assert all(isinstance(m, protocol.Hello) for m in seen)

    replies: list = []

    async def silent(reader, writer, index):
        messages = StreamMessages(reader)
        replies.append(await next_message(messages))
        replies.append(await next_message(messages))
        replies.append(await next_message(messages))  # end of stream

    async with RawServer(silent) as server:
        link = make_link(server.url, Recorder(), hello_timeout_s=0.2)
        async with running(link):
            await wait_until(lambda: len(replies) == 3)
    hello, error, end = replies
    assert isinstance(hello, protocol.Hello) and end is None
    assert isinstance(error, protocol.Error) and error.code == "hello_expected"
    assert error.seq == 1 and error.in_reply_to is None


@pytest.mark.asyncio
async def test_bad_frames_get_an_error_nonfatal_stay_up_fatal_reconnect():
    replies: list = []
    reconnected = asyncio.Event()

    async def peer(reader, writer, index):
        session, messages = await accept_robot(reader, writer)
        if index > 0:
            reconnected.set()
            await asyncio.sleep(WAIT_S)
            return
        writer.write(raw_frame(b"\xc1"))  # not msgpack: non-fatal
        replies.append(await next_message(messages))
        kick = {"type": "Kick", "seq": 7, "stamp_s": 1.0, "power": 2.0}  # out of range
        writer.write(raw_frame(msgpack.packb(kick)))
        replies.append(await next_message(messages))
        writer.write(protocol.encode_frame(protocol.Halt(seq=session.next_seq(), stamp_s=1.0)))
        note = protocol.Error(seq=session.next_seq(), code="x", reason="a peer's own error")
        writer.write(protocol.encode_frame(note))
        writer.write(b"\xff\xff\xff\xff")  # frame_too_large: fatal
        replies.append(await next_message(messages))
        replies.append(await next_message(messages))  # then the robot closes

    recorder = Recorder()
    async with RawServer(peer) as server:
        link = make_link(server.url, recorder)
        async with running(link):
            async with asyncio.timeout(WAIT_S):
                await reconnected.wait()
            await wait_until(lambda: link.up)
            stats = link.stats

    malformed, out_of_range, too_large, end = replies
    assert malformed.code == "malformed_payload" and malformed.in_reply_to is None
    assert out_of_range.code == "out_of_range" and out_of_range.in_reply_to == 7
    assert too_large.code == "frame_too_large" and end is None
    assert [malformed.seq, out_of_range.seq, too_large.seq] == [1, 2, 3]
    assert [type(m).__name__ for m, _ in recorder.messages] == ["Halt", "Error"]
    assert stats.decode_errors == 3 and stats.connects == 2 and stats.ups == 2
    assert stats.disconnects == 1
    assert recorder.states.count("up") == 2


# --- the send queue ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_send_refuses_while_down_and_a_flood_drops_the_oldest_counted():
    received: list = []
    done = asyncio.Event()

    async def peer(reader, writer, index):
        _session, messages = await accept_robot(reader, writer)
        while len(received) < 64:
            received.append(await next_message(messages))
        done.set()
        await asyncio.sleep(WAIT_S)

    recorder = Recorder()
    async with RawServer(peer) as server:
        link = make_link(server.url, recorder, send_queue_frames=64)
        assert not link.send(protocol.Ack(seq=0, in_reply_to=1))
        assert link.stats.dropped_not_up == 1
        async with running(link):
            await wait_until(lambda: link.up)
            for n in range(100):  # one burst: the writer task cannot run in between
                assert link.send(protocol.Ack(seq=0, in_reply_to=n))
            assert link.stats.dropped_out == 100 - 64
            async with asyncio.timeout(WAIT_S):
                await done.wait()
    assert [m.in_reply_to for m in received] == list(range(36, 100))  # the newest survived
    assert [m.seq for m in received] == list(range(37, 101))  # Hello was 0, seqs are the link's
    assert link.stats.frames_out == 1 + 64


# --- cancellation -----------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_cancelling_run_closes_the_socket_and_leaves_no_task_behind():
    loop = asyncio.get_running_loop()
    problems: list = []
    loop.set_exception_handler(lambda _loop, context: problems.append(context))
    eof = asyncio.Event()

    async def peer(reader, writer, index):
        await accept_robot(reader, writer)
        async with asyncio.timeout(WAIT_S):
            while await reader.read(1024):
                pass
        eof.set()

    before = asyncio.all_tasks()
    try:
        async with RawServer(peer) as server:
            link = make_link(server.url, Recorder())
            task = asyncio.create_task(link.run())
            await wait_until(lambda: link.up)
            task.cancel()
            async with asyncio.timeout(WAIT_S):
                with pytest.raises(asyncio.CancelledError):
                    await task
                await eof.wait()
            assert link.state == "down"
        await asyncio.sleep(0)
        left = {t for t in asyncio.all_tasks() - before if not t.done()}
        assert left == set()
        gc.collect()
        await asyncio.sleep(0)
    finally:
        loop.set_exception_handler(None)
    assert problems == []


# --- uvloop (the daemon's loop) ---------------------------------------------------------------


def test_links_work_on_uvloop():
    uvloop = pytest.importorskip("uvloop")

    async def scenario() -> tuple[int, int]:
        acked = 0
        async with BrainService(parse_scenario(PLAN), port=0, robot_id=3) as brain:
            link: ClientLink | None = None

            def ack(message, _received_s):
                assert link is not None
                link.send(protocol.Ack(seq=0, in_reply_to=message.seq))

            link = ClientLink(
                "brain",
                parse_link_url(f"tcp://127.0.0.1:{brain.address[1]}"),
                robot_id=3,
                accept_role="brain",
                on_message=ack,
                backoff=FAST,
            )
            async with running(link):
                await wait_until(lambda: brain.summary().acked == 2)
                acked = brain.summary().acked
        settings = VisionSettings(rate_hz=100.0, latency_s=0.0)
        vision = VisionService(ScriptedTruth(still_poses), settings, tcp_port=None, udp_port=0)
        recorder = Recorder()
        async with vision:
            udp = make_link(
                f"udp://127.0.0.1:{vision.udp_address[1]}", recorder, accept_role="vision"
            )
            async with running(udp):
                await wait_until(lambda: len(recorder.of_type(protocol.VisionFrame)) >= 10)
        return acked, len(recorder.of_type(protocol.VisionFrame))

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        acked, frames = runner.run(scenario())
    assert acked == 2 and frames >= 10
