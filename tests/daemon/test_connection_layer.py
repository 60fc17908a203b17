"""The asyncio shell of the Hello exchange (racbotd.connection) and racbotctl's typed
connection failures (racbotd.control_client), over real sockets: TCP on 127.0.0.1 and Unix
sockets in a temporary directory. Every wait is bounded."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import tempfile
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest

import protocol as p
from racbotd import control_client as cc
from racbotd.connection import StreamServer, connect, exchange_hello, read_events
from racbotd.daemon.streams import StreamMessages

WAIT_S = 10.0
ROBOT_ID = 3
KEY = bytes(range(100, 132))
OTHER_KEY = bytes(range(1, 33))

pytestmark = pytest.mark.asyncio


@contextlib.asynccontextmanager
async def server(
    make: Callable[[], p.Connection],
    *,
    path: str | None = None,
    timeout_s: float = WAIT_S,
    max_connections: int = 4,
    after: Callable[[p.Connection, StreamMessages, asyncio.StreamWriter], object] | None = None,
) -> AsyncIterator[tuple[StreamServer, list[object]]]:
    """A StreamServer whose connections run ``make()``'s exchange; the Handshakes seen."""
    seen: list[object] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = make()
        messages = StreamMessages(reader, session=conn.session)
        handshake = await exchange_hello(conn, messages, writer, timeout_s=timeout_s)
        seen.append(handshake)
        if handshake.up and after is not None:
            result = after(conn, messages, writer)
            if asyncio.iscoroutine(result):
                await result

    srv = StreamServer("test", handle, path=path, max_connections=max_connections)
    await srv.start()
    try:
        yield srv, seen
    finally:
        async with asyncio.timeout(WAIT_S):
            await srv.stop()


def daemon_side(key: bytes | None = None) -> p.Connection:
    """What racbotd's control socket runs for each connection."""
    return p.Connection(p.Session("robot", ROBOT_ID, accept_roles={"control"}, key=key))


async def until(predicate: Callable[[], bool]) -> None:
    async with asyncio.timeout(WAIT_S):
        while not predicate():
            await asyncio.sleep(0.01)


async def test_a_robot_and_an_echoing_brain_come_up_over_tcp_and_talk() -> None:
    got: list[p.StreamEvent] = []

    async def serve(conn: p.Connection, messages: StreamMessages, writer) -> None:
        writer.write(conn.send(p.Halt(seq=0, stamp_s=1.0)))
        async with asyncio.timeout(WAIT_S):
            got.extend(await read_events(conn, messages))

    def brain() -> p.Connection:
        return p.Connection(p.Session("brain", 0, accept_roles={"robot"}), echo_robot_id=True)

    async with server(brain, after=serve) as (srv, seen):
        robot = p.Connection(p.Session("robot", ROBOT_ID, accept_roles={"brain"}))
        opened = await connect(("127.0.0.1", srv.port), robot, connect_timeout_s=WAIT_S)
        try:
            assert opened.handshake.up and opened.handshake.frames_sent == 1
            assert robot.peer is not None and robot.peer.robot_id == ROBOT_ID  # echoed
            async with asyncio.timeout(WAIT_S):
                events = await read_events(robot, opened.messages)
            assert events == [p.MessageReceived(p.Halt(seq=1, stamp_s=1.0))]
            opened.writer.write(robot.send(p.Ack(seq=0, in_reply_to=1)))
            await until(lambda: bool(got))
        finally:
            opened.writer.close()
    assert [h.up for h in seen] == [True]  # type: ignore[attr-defined]
    assert got == [p.MessageReceived(p.Ack(seq=1, in_reply_to=1))]


async def test_a_silent_peer_gets_hello_expected_within_the_hello_timeout() -> None:
    async with server(daemon_side, timeout_s=0.2) as (srv, seen):
        reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
        try:
            messages = StreamMessages(reader)
            async with asyncio.timeout(WAIT_S):
                hello, refusal, end = [await messages.next() for _ in range(3)]
        finally:
            writer.close()
    assert isinstance(hello, p.Hello) and end is None
    assert isinstance(refusal, p.Error) and refusal.code == "hello_expected"
    [handshake] = seen
    assert not handshake.up and handshake.reason == "hello_expected: no Hello within 0.2 s"  # type: ignore[attr-defined]


@pytest.fixture
def tmp_path() -> Iterator[Path]:
    """A short directory for Unix sockets (their paths are limited to 108 bytes)."""
    with tempfile.TemporaryDirectory(prefix="rbc-", dir="/tmp") as directory:
        yield Path(directory)


async def test_a_unix_stream_server_refuses_beyond_its_connections_and_counts(tmp_path) -> None:
    path = str(tmp_path / "s.sock")
    async with server(daemon_side, path=path, max_connections=1) as (srv, _seen):
        _reader, first = await asyncio.open_unix_connection(path)  # held in its handshake
        try:
            await until(lambda: srv.connections == 1)
            with pytest.raises(cc.DaemonClosedConnection, match="did not accept") as closed:
                await cc.ControlClient.connect(path, 2.0)
            assert srv.refused == 1
            assert closed.value.__context__ is None or isinstance(
                closed.value.__context__, ConnectionResetError | BrokenPipeError
            )
        finally:
            first.close()


# --- racbotctl's typed failures -----------------------------------------------------------------


async def test_no_socket_or_nobody_listening_is_daemon_not_running(tmp_path) -> None:
    stale = str(tmp_path / "stale.sock")
    bound = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    bound.bind(stale)
    try:
        for path, cause in (
            (str(tmp_path / "none.sock"), FileNotFoundError),
            (stale, ConnectionRefusedError),
        ):
            with pytest.raises(cc.DaemonNotRunning) as caught:
                await cc.ControlClient.connect(path, 2.0)
            assert isinstance(caught.value, cc.DaemonUnreachable | cc.ControlSocketError)
            assert isinstance(caught.value.__context__, cause)
    finally:
        bound.close()


async def test_a_mute_daemon_is_a_hello_timeout_caused_by_a_timeout(tmp_path) -> None:
    path = str(tmp_path / "mute.sock")
    held: list[asyncio.StreamWriter] = []

    async def accept(_reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        held.append(writer)

    mute = await asyncio.start_unix_server(accept, path)
    try:
        with pytest.raises(cc.HelloTimeout) as caught:
            await cc.ControlClient.connect(path, 0.3)
        assert isinstance(caught.value.__context__, TimeoutError)
        assert isinstance(caught.value, cc.HandshakeFailed)
    finally:
        for writer in held:
            writer.close()
        mute.close()


async def test_a_refusal_before_the_daemons_hello_is_daemon_refused_with_its_code(
    tmp_path,
) -> None:
    path = str(tmp_path / "busy.sock")

    async def refuse(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(p.encode_frame(p.Error(seq=0, code="busy", reason="try later")))
        await writer.drain()
        with contextlib.suppress(ConnectionError):
            async with asyncio.timeout(WAIT_S):
                await reader.read()

    busy = await asyncio.start_unix_server(refuse, path)
    try:
        with pytest.raises(cc.DaemonRefused) as caught:
            await cc.ControlClient.connect(path, WAIT_S)
        assert caught.value.code == "busy" and caught.value.error.reason == "try later"
    finally:
        busy.close()


@pytest.mark.parametrize("robot_id", [None, ROBOT_ID], ids=["learnt", "given"])
@pytest.mark.parametrize(
    ("daemon_key", "client_key", "code"),
    [(KEY, None, "auth_required"), (None, KEY, "auth_required"), (KEY, OTHER_KEY, "auth_failed")],
    ids=["daemon-keyed", "client-keyed", "other-key"],
)
async def test_key_problems_are_authentication_failed_with_the_code(
    tmp_path, robot_id, daemon_key, client_key, code
) -> None:
    path = str(tmp_path / "ctl.sock")
    async with server(lambda: daemon_side(daemon_key), path=path) as (_srv, seen):
        with pytest.raises(cc.AuthenticationFailed) as caught:
            await cc.ControlClient.connect(path, WAIT_S, robot_id, key=client_key)
        await until(lambda: bool(seen))
    assert caught.value.code == code and code in str(caught.value)
    [handshake] = seen
    assert not handshake.up and handshake.failure is not None and handshake.failure.auth  # type: ignore[attr-defined]


async def test_a_peer_that_is_no_racbotd_is_not_a_daemon(tmp_path) -> None:
    path = str(tmp_path / "brain.sock")

    def brain() -> p.Connection:
        return p.Connection(p.Session("brain", ROBOT_ID, accept_roles={"control"}))

    async with server(brain, path=path):
        with pytest.raises(cc.NotADaemon) as caught:
            await cc.ControlClient.connect(path, WAIT_S)
    assert caught.value.error.code == "unexpected_role"


async def test_a_good_daemon_is_connected_and_its_late_refusal_is_the_reply(tmp_path) -> None:
    path = str(tmp_path / "ctl.sock")

    async def answer(conn: p.Connection, messages: StreamMessages, writer) -> None:
        async with asyncio.timeout(WAIT_S):
            [event] = await read_events(conn, messages)
        assert isinstance(event, p.MessageReceived)
        writer.write(conn.send(p.Ack(seq=0, in_reply_to=event.message.seq)))
        refusal = p.Error(seq=0, in_reply_to=0, code="operator_halt", reason="late")
        writer.write(conn.send(refusal))  # as if our Hello were refused after all
        await writer.drain()

    async with server(daemon_side, path=path, after=answer):
        client = await cc.ControlClient.connect(path, WAIT_S)
        try:
            assert client.robot_id == ROBOT_ID  # learnt from the daemon's Hello
            seq = client.send(p.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await client.reply(seq, WAIT_S), p.Ack)
            late = await client.reply(seq + 1, WAIT_S)
            assert isinstance(late, p.Error) and late.code == "operator_halt"
        finally:
            await client.close()


async def test_a_bad_key_file_is_a_key_file_problem(tmp_path) -> None:
    with pytest.raises(cc.KeyFileProblem, match="cannot read key file"):
        await cc.ControlClient.connect(str(tmp_path / "x.sock"), 1.0, key_file=tmp_path / "k")
