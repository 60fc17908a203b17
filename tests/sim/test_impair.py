"""The link impairment proxy (sim/impair.py): its sans-IO core by property, its UDP and TCP
shells on loopback with real sockets, the demo's wiring for ``--network wifi``, the CLI.

The full ``racbot-sim demo --network wifi`` run (about 20 s) is not repeated here (the suite
is near its time budget): the test of the demo's wiring checks that the generated config
points racbotd at the proxies and that a UDP vision subscription through the proxy stays one
subscriber; ``racbot-sim demo --network wifi --repeat 5`` is the full check (SIMULATOR.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import time
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from protocol import Session
from racbotd.config_file import load_config
from sim import cli
from sim.impair import (
    PROFILES,
    DatagramChannel,
    DatagramImpairment,
    DelayLine,
    ImpairmentError,
    StreamChannel,
    StreamImpairment,
    TcpImpairProxy,
    UdpImpairProxy,
    get_profile,
    parse_target,
)
from sim.live_demo import demo_config, demo_network
from sim.truth import ScriptedTruth
from sim.vision_service import VisionService, VisionSettings

WAIT_S = 10.0
"""Bound on any single socket wait (a loaded, shared 2-core machine)."""
CLOCK_SLACK_S = 0.003
"""Slack on lower bounds measured with real clocks (the loop's and ours may differ by a tick)."""

seeds = st.integers(min_value=0, max_value=2**32 - 1)


# --- the core -----------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(seed=seeds, loss=st.floats(0.0, 0.5), duplicate=st.floats(0.0, 0.2))
def test_loss_and_duplicate_fractions_are_near_the_configured_ones(seed, loss, duplicate):
    n = 4000
    channel = DatagramChannel(
        DatagramImpairment(0.02, 0.01, loss_probability=loss, duplicate_probability=duplicate),
        random.Random(seed),
    )
    outcomes = [channel.decide(k * 0.001, 100) for k in range(n)]
    lost = sum(1 for o in outcomes if not o)
    doubled = sum(1 for o in outcomes if len(o) == 2)

    def bound(p: float, trials: int) -> float:  # 6 sigma + a little: never wall-clock luck
        return 6.0 * math.sqrt(p * (1.0 - p) / trials) + 0.005

    assert abs(lost / n - loss) <= bound(loss, n)
    kept = n - lost
    assert abs(doubled / max(kept, 1) - duplicate) <= bound(duplicate, max(kept, 1))
    c = channel.counters
    assert (c.received, c.lost, c.duplicated, c.bytes_in) == (n, lost, doubled, 100 * n)


@settings(max_examples=50, deadline=None)
@given(
    seed=seeds,
    delay=st.floats(0.0, 0.2),
    jitter_share=st.floats(0.0, 1.0),
    reorder=st.floats(0.0, 0.5),
    extra=st.floats(0.001, 0.1),
    gaps=st.lists(st.floats(0.0, 0.05), min_size=1, max_size=200),
)
def test_datagram_delays_stay_within_their_bounds(seed, delay, jitter_share, reorder, extra, gaps):
    imp = DatagramImpairment(
        delay,
        delay * jitter_share,
        duplicate_probability=0.3,
        reorder_probability=reorder,
        reorder_extra_s=extra,
    )
    channel = DatagramChannel(imp, random.Random(seed))
    t = 0.0
    for gap in gaps:
        t += gap
        dues = channel.decide(t, 10)
        assert 1 <= len(dues) <= 2 and list(dues) == sorted(dues)
        for due in dues:
            assert t + imp.delay_s - imp.jitter_s - 1e-12 <= due
            assert due <= t + imp.delay_s + imp.jitter_s + imp.reorder_extra_s + 1e-12
            assert due >= t


def _overtakers(deliveries: list[float]) -> int:
    """Datagrams delivered before one that arrived earlier (``reordered``'s definition)."""
    latest, count = -math.inf, 0
    for due in deliveries:
        count += due < latest
        latest = max(latest, due)
    return count


def test_reordering_is_counted_and_jitter_below_the_period_never_reorders():
    steady = DatagramChannel(DatagramImpairment(0.02, 0.004), random.Random(1))
    for k in range(1000):  # period 10 ms > 2 x jitter: order kept
        steady.decide(k * 0.010, 1)
    assert steady.counters.reordered == 0
    wide = DatagramChannel(DatagramImpairment(0.02, 0.01), random.Random(1))
    deliveries = [wide.decide(k * 0.001, 1)[0] for k in range(1000)]  # 1 ms << jitter
    assert wide.counters.reordered == _overtakers(deliveries) > 100
    held = DatagramChannel(
        DatagramImpairment(0.0, 0.0, reorder_probability=0.1, reorder_extra_s=0.05),
        random.Random(2),
    )
    deliveries = [held.decide(k * 0.010, 1)[0] for k in range(1000)]
    # About 100 held 50 ms at a 10 ms period: the next 4 or 5 overtake each.
    assert held.counters.reordered == _overtakers(deliveries)
    assert 150 < held.counters.reordered < 700


def test_same_seed_same_decisions():
    imp = PROFILES["congested"].datagram

    def run(seed: int) -> list[tuple[float, ...]]:
        channel = DatagramChannel(imp, random.Random(seed))
        return [channel.decide(k * 0.005, 50) for k in range(500)]

    assert run(7) == run(7) != run(8)


@settings(max_examples=50, deadline=None)
@given(
    seed=seeds,
    delay=st.floats(0.0, 0.1),
    jitter_share=st.floats(0.0, 1.0),
    stall_rate=st.sampled_from([0.0, 1.0, 10.0]),
    stall=st.floats(0.001, 0.2),
    chunks=st.lists(
        st.tuples(st.floats(0.0, 0.05), st.binary(min_size=0, max_size=64)),
        min_size=1,
        max_size=150,
    ),
    polls=st.lists(st.floats(0.0, 0.05), max_size=100),
)
def test_stream_keeps_every_byte_in_order_within_its_delay_bounds(
    seed, delay, jitter_share, stall_rate, stall, chunks, polls
):
    imp = StreamImpairment(delay, delay * jitter_share, stall_rate, stall)
    channel = StreamChannel(imp, random.Random(seed))
    line: DelayLine[bytes] = DelayLine()
    out: list[bytes] = []
    poll_times = iter(polls)
    t, last_due, poll_t = 0.0, -math.inf, 0.0
    for gap, data in chunks:
        t += gap
        due = channel.decide(t, len(data))
        assert due >= last_due  # never reordered
        assert due >= t + imp.delay_s - imp.jitter_s - 1e-12
        # held at most by the jitter, the previous chunk, or a stall begun before t
        assert due <= max(last_due, t + imp.delay_s + imp.jitter_s, t + imp.stall_s) + 1e-12
        last_due = due
        assert line.put(due, data, len(data))
        poll_t = max(poll_t, t - 0.05) + next(poll_times, 0.0)
        out.extend(line.pop_due(poll_t))
    out.extend(line.pop_due(math.inf))
    assert b"".join(out) == b"".join(data for _gap, data in chunks)
    assert len(line) == 0 and line.bytes == 0
    assert channel.counters.received == len(chunks)


def test_stalls_hold_the_stream_then_flush():
    imp = StreamImpairment(0.005, 0.0, stall_rate_hz=5.0, stall_s=0.1)
    channel = StreamChannel(imp, random.Random(3))
    dues = [(k * 0.001, channel.decide(k * 0.001, 1)) for k in range(5000)]  # 5 s, 1 kHz
    held = [(t, due) for t, due in dues if due - t > imp.delay_s + 1e-9]
    assert 10 <= channel.counters.stalls <= 45  # about 5 / s x 5 s, minus the stalled time
    assert held and all(due - t <= imp.stall_s + 1e-9 for t, due in held)
    flushes = {due for _t, due in held}  # the chunks of one stall leave together
    assert len(flushes) <= channel.counters.stalls + 1


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda: DatagramImpairment(loss_probability=1.5), ["loss_probability", "probability"]),
        (lambda: DatagramImpairment(delay_s=0.01, jitter_s=0.02), ["jitter_s", "before"]),
        (lambda: DatagramImpairment(delay_s=-1.0), ["delay_s", "[0, 10]"]),
        (lambda: DatagramImpairment(delay_s=math.nan), ["delay_s", "nan"]),
        (lambda: DatagramImpairment(delay_s="fast"), ["delay_s", "not a number"]),
        (lambda: DatagramImpairment(duplicate_probability=True), ["duplicate_probability"]),
        (lambda: DatagramImpairment(reorder_probability=0.1), ["reorder_extra_s > 0"]),
        (lambda: StreamImpairment(stall_rate_hz=1.0), ["stall_s > 0"]),
        (lambda: StreamImpairment(stall_rate_hz=100.0, stall_s=0.1), ["stall_rate_hz"]),
        (lambda: StreamImpairment(delay_s=0.0, jitter_s=0.001), ["stream impairment", "jitter"]),
        (lambda: get_profile("lte"), ["'lte'", "wifi", "none"]),
        (lambda: DatagramChannel(DatagramImpairment(), random.Random()).decide(0.0, -1), ["size"]),
        (lambda: DelayLine(max_items=0), ["max_items"]),
        (lambda: DelayLine().put(math.inf, b"", 0), ["due time"]),
        (lambda: UdpImpairProxy(("10.0.0.1", 7411), DatagramImpairment()), ["loopback"]),
        (lambda: UdpImpairProxy(("localhost", 7411), DatagramImpairment()), ["IP address"]),
        (lambda: UdpImpairProxy(("127.0.0.1", 0), DatagramImpairment()), ["port 0"]),
        (lambda: TcpImpairProxy(("127.0.0.1", 1), StreamImpairment(), host="0.0.0.0"), ["listen"]),
        (lambda: TcpImpairProxy(("127.0.0.1", 1), DatagramImpairment()), ["StreamImpairment"]),
        (lambda: parse_target("127.0.0.1"), ["HOST:PORT"]),
        (lambda: parse_target("::1:80"), ["brackets"]),
    ],
)
def test_bad_input_gets_a_clear_error(make, words):
    with pytest.raises(ImpairmentError) as info:
        make()
    for word in words:
        assert word in str(info.value), str(info.value)


def test_time_must_not_go_backwards():
    for channel in (
        DatagramChannel(DatagramImpairment(), random.Random()),
        StreamChannel(StreamImpairment(), random.Random()),
    ):
        channel.decide(1.0, 1)
        with pytest.raises(ImpairmentError, match="backwards"):
            channel.decide(0.5, 1)


def test_profiles():
    wifi = get_profile("wifi")
    assert wifi.datagram.loss_probability == 0.05
    assert (wifi.datagram.delay_s, wifi.datagram.jitter_s) == (0.020, 0.010)
    assert 0.0 < wifi.datagram.duplicate_probability <= 0.01  # rare
    assert (wifi.stream.delay_s, wifi.stream.jitter_s, wifi.stream.stall_rate_hz) == (
        0.020,
        0.010,
        0.0,
    )
    none = get_profile("none")
    assert none.datagram == DatagramImpairment() and none.stream == StreamImpairment()
    assert PROFILES["congested"].stream.stall_rate_hz > 0.0


def test_explicit_non_loopback_addresses_are_the_callers_choice():
    # Allowed only when asked for; nothing is sent here.
    proxy = UdpImpairProxy(("192.0.2.1", 9), DatagramImpairment(), allow_non_loopback=True)
    assert proxy.target == ("192.0.2.1", 9) and proxy.host == "127.0.0.1"


# --- the shells on loopback ---------------------------------------------------------------------


class _Echo(asyncio.DatagramProtocol):
    """A UDP echo server that records the source address of every datagram."""

    def __init__(self) -> None:
        self.sources: list[Any] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.sources.append(addr)
        assert self.transport is not None
        self.transport.sendto(data, addr)


class _Client(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.received: list[tuple[float, bytes]] = []
        self.got = asyncio.Event()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received.append((time.monotonic(), data))
        self.got.set()


@contextlib.asynccontextmanager
async def _udp_echo():
    loop = asyncio.get_running_loop()
    transport, echo = await loop.create_datagram_endpoint(_Echo, local_addr=("127.0.0.1", 0))
    try:
        yield echo, transport.get_extra_info("sockname")[1]
    finally:
        transport.close()


@contextlib.asynccontextmanager
async def _udp_client(address: tuple[str, int]):
    loop = asyncio.get_running_loop()
    transport, client = await loop.create_datagram_endpoint(_Client, remote_addr=address)
    try:
        yield client
    finally:
        transport.close()


async def _until(predicate: Any, what: str) -> None:
    try:
        async with asyncio.timeout(WAIT_S):
            while not predicate():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


def _other_tasks() -> set[asyncio.Task[Any]]:
    return {t for t in asyncio.all_tasks() if t is not asyncio.current_task()}


@pytest.mark.asyncio
async def test_udp_proxy_relays_both_ways_with_delay_and_loss_and_counts():
    imp = DatagramImpairment(0.02, 0.01, loss_probability=0.2)
    n = 200
    async with _udp_echo() as (echo, port):
        async with UdpImpairProxy(("127.0.0.1", port), imp, seed=5) as proxy:
            assert proxy.address is not None and proxy.address[0] == "127.0.0.1"
            async with _udp_client(proxy.address) as client:
                sent: dict[int, float] = {}
                for k in range(n):
                    sent[k] = time.monotonic()
                    client.transport.sendto(str(k).encode())
                    await asyncio.sleep(0.002)
                await _until(
                    lambda: (
                        proxy.counters()["queued"] == 0
                        and proxy.down.forwarded == len(client.received)
                    ),
                    "the delayed datagrams",
                )
                counters = proxy.counters()
        assert proxy._pump is None and not _other_tasks()  # stopped: nothing left running
    up, down = counters["up"], counters["down"]
    assert up["received"] == n and up["forwarded"] == n - up["lost"]
    assert down["received"] == len(echo.sources) == up["forwarded"]
    assert down["forwarded"] == down["received"] - down["lost"] == len(client.received)
    assert 0.05 < (up["lost"] + down["lost"]) / (2 * n) < 0.4  # about 0.2 each way
    assert counters["clients"] == counters["clients_total"] == 1
    assert len(set(echo.sources)) == 1  # one stable upstream socket for the client
    for arrival, data in client.received:  # two one-way delays of at least 10 ms
        assert arrival - sent[int(data)] >= 2 * (imp.delay_s - imp.jitter_s) - CLOCK_SLACK_S
    assert up["bytes_in"] == sum(len(str(k)) for k in range(n)) >= up["bytes_out"]


@pytest.mark.asyncio
async def test_udp_proxy_maps_each_client_bounds_them_and_expires_idle_ones():
    async with _udp_echo() as (echo, port):
        proxy = UdpImpairProxy(
            ("127.0.0.1", port), DatagramImpairment(), max_clients=2, idle_timeout_s=0.3
        )
        await proxy.start()
        try:
            assert proxy.address is not None
            async with (
                _udp_client(proxy.address) as a,
                _udp_client(proxy.address) as b,
                _udp_client(proxy.address) as c,
            ):
                for _ in range(5):
                    a.transport.sendto(b"a")
                    b.transport.sendto(b"b")
                    await asyncio.sleep(0.02)
                await _until(lambda: len(a.received) == 5 and len(b.received) == 5, "echoes")
                c.transport.sendto(b"c")  # a third client: refused, nothing relayed
                await _until(lambda: proxy.clients_refused == 1, "the refusal")
                assert c.received == [] and proxy.counters()["clients"] == 2
                assert len(echo.sources) == 10 and len(set(echo.sources)) == 2
                await _until(lambda: proxy.clients_expired == 2, "idle mappings to expire")
                a.transport.sendto(b"a")  # a new mapping, a new upstream socket
                await _until(lambda: len(a.received) == 6, "the echo after expiry")
            counters = proxy.counters()
        finally:
            await proxy.stop()
    assert counters["clients_total"] == 3 and counters["clients"] == 1
    assert len(set(echo.sources)) == 3  # a, b, then a again from a fresh upstream socket


@pytest.mark.asyncio
async def test_udp_proxy_keeps_one_vision_subscriber_per_robot():
    """PROTOCOL.md §6 through the proxy: the robot's Hellos (from one connected socket, as
    racbotd sends them) reach the vision from one stable upstream address, so the vision keeps
    one subscription and streams frames back through the proxy."""
    still = [protocol.Observation(robot_id=0, x_m=0.1, y_m=0.2, heading_rad=0.0)]
    service = VisionService(
        ScriptedTruth(lambda _t: still),
        VisionSettings(rate_hz=100.0, latency_s=0.0),
        tcp_port=None,
        udp_port=0,
    )
    await service.start()
    try:
        assert service.udp_address is not None
        async with (
            UdpImpairProxy(service.udp_address, PROFILES["wifi"].datagram, seed=1) as proxy,
            _udp_client(proxy.address) as robot,
        ):
            session = Session("robot", 0, accept_roles={"vision"})
            for _ in range(4):  # racbotd renews every 1 s; here every 0.25 s
                robot.transport.sendto(protocol.encode_frame(session.hello()))
                await asyncio.sleep(0.25)
            await _until(lambda: len(robot.received) >= 30, "frames through the proxy")
            stats = service.stats()
            counters = proxy.counters()
    finally:
        await service.stop()
    assert stats.udp_subscribers == 1 and stats.udp_subscribed == 1
    messages = [protocol.decode_datagram(data) for _t, data in robot.received]
    frames = [m for m in messages if isinstance(m, protocol.VisionFrame)]
    assert frames and all(f.observations[0].x_m == pytest.approx(0.1, abs=0.05) for f in frames)
    assert counters["clients_total"] == 1 and counters["down"]["forwarded"] == len(messages)


async def _tcp_echo_server(closed: list[bool]) -> asyncio.Server:
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while data := await reader.read(4096):
                writer.write(data)
                await writer.drain()
        finally:
            closed.append(True)
            writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0)


@pytest.mark.asyncio
async def test_tcp_proxy_delivers_every_byte_in_order_with_delay_and_stalls():
    closed: list[bool] = []
    server = await _tcp_echo_server(closed)
    port = server.sockets[0].getsockname()[1]
    imp = StreamImpairment(0.02, 0.01, stall_rate_hz=5.0, stall_s=0.05)
    rng = random.Random(4)
    payload = rng.randbytes(300_000)
    try:
        async with TcpImpairProxy(("127.0.0.1", port), imp, seed=2) as proxy:
            assert proxy.address is not None
            reader, writer = await asyncio.open_connection(*proxy.address)
            start = time.monotonic()
            writer.write(b"x")
            async with asyncio.timeout(WAIT_S):
                assert await reader.readexactly(1) == b"x"
            first_rtt = time.monotonic() - start

            async def send() -> None:
                offset = 0
                while offset < len(payload):
                    size = rng.randint(1, 20_000)
                    writer.write(payload[offset : offset + size])
                    offset += size
                    await writer.drain()
                    await asyncio.sleep(0.002)

            async with asyncio.timeout(WAIT_S * 3):
                sender = asyncio.create_task(send())
                echoed = await reader.readexactly(len(payload))
                await sender
            writer.close()  # the client closes: the proxy closes the upstream side too
            await _until(lambda: closed == [True], "the upstream side to be closed")
            await _until(lambda: proxy.counters()["connections"] == 0, "the relay to end")
            counters = proxy.counters()
            await writer.wait_closed()
        assert not proxy._tasks  # every relay task ended
    finally:
        server.close()
        await server.wait_closed()
    assert echoed == payload
    assert first_rtt >= 2 * (imp.delay_s - imp.jitter_s) - CLOCK_SLACK_S
    up, down = counters["up"], counters["down"]
    assert up["bytes_in"] == up["bytes_out"] == down["bytes_in"] == down["bytes_out"] == 300_001
    assert up["lost"] == down["lost"] == up["reordered"] == 0
    assert counters["connections_total"] == 1


@pytest.mark.asyncio
async def test_tcp_proxy_closes_the_client_when_upstream_closes_or_is_absent():
    async def close_at_once(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"bye")
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(close_at_once, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        async with TcpImpairProxy(
            ("127.0.0.1", port), StreamImpairment(0.01, 0.0), max_connections=1
        ) as proxy:
            assert proxy.address is not None
            reader, writer = await asyncio.open_connection(*proxy.address)
            async with asyncio.timeout(WAIT_S):
                assert await reader.read() == b"bye"  # the bytes in flight, then EOF
            writer.close()
            await writer.wait_closed()
    finally:
        server.close()
        await server.wait_closed()
    # Nothing listens there any more: the client is closed without data, the failure counted.
    async with TcpImpairProxy(("127.0.0.1", port), StreamImpairment()) as proxy:
        assert proxy.address is not None
        reader, writer = await asyncio.open_connection(*proxy.address)
        async with asyncio.timeout(WAIT_S):
            assert await reader.read() == b""
        writer.close()
        assert proxy.connect_failures == 1 and proxy.connections_total == 0


@pytest.mark.asyncio
async def test_tcp_proxy_bounds_connections_and_stops_with_connections_open():
    closed: list[bool] = []
    server = await _tcp_echo_server(closed)
    port = server.sockets[0].getsockname()[1]
    try:
        proxy = TcpImpairProxy(("127.0.0.1", port), StreamImpairment(), max_connections=1)
        address = await proxy.start()
        r1, w1 = await asyncio.open_connection(*address)
        w1.write(b"1")
        async with asyncio.timeout(WAIT_S):
            assert await r1.readexactly(1) == b"1"
        r2, w2 = await asyncio.open_connection(*address)
        async with asyncio.timeout(WAIT_S):
            assert await r2.read() == b""  # refused at accept
        assert proxy.connections_refused == 1
        await proxy.stop()  # with the first connection still open
        async with asyncio.timeout(WAIT_S):
            assert await r1.read() == b""  # closed by the stop
        await _until(lambda: closed == [True], "the upstream side to be closed")
        assert proxy.counters()["connections"] == 0
        for w in (w1, w2):
            w.close()
    finally:
        server.close()
        await server.wait_closed()


# --- the demo's wiring and the command line -----------------------------------------------------


@pytest.mark.asyncio
async def test_demo_over_wifi_points_racbotd_at_the_proxies(tmp_path: Path):
    async with demo_network("wifi", brain_port=41000, vision_port=41001) as net:
        assert net.udp is not None and net.tcp is not None
        assert net.udp.target == ("127.0.0.1", 41001) and net.tcp.target == ("127.0.0.1", 41000)
        assert net.vision_url == f"udp://127.0.0.1:{net.udp.address[1]}"
        assert net.brain_url == f"tcp://127.0.0.1:{net.tcp.address[1]}"
        assert net.vision_args == ["--udp-port", "41001", "--no-tcp"]
        assert net.udp.impairment == PROFILES["wifi"].datagram
        assert net.tcp.impairment == PROFILES["wifi"].stream
        path = tmp_path / "racbotd.toml"
        path.write_text(tomli_w.dumps(demo_config(tmp_path, net, truth_port=41002)))
        config = load_config(path)  # the daemon's own validation accepts it
        assert config.links.vision_url == net.vision_url
        assert config.links.brain_url == net.brain_url
        assert set(net.counters()) == {"vision_udp", "brain_tcp"}
    assert net.udp._pump is None and not _other_tasks()
    async with demo_network("none", brain_port=41000, vision_port=41001) as plain:
        assert plain.udp is None and plain.tcp is None and plain.counters() == {}
        assert plain.brain_url == "tcp://127.0.0.1:41000"
        assert plain.vision_url == "tcp://127.0.0.1:41001"
        assert plain.vision_args == ["--tcp-port", "41001", "--no-udp"]
    with pytest.raises(ImpairmentError, match="unknown"):
        async with demo_network("lte", 41000, 41001):
            pass


def test_cli_impair_runs_and_prints_its_counters(capsys: pytest.CaptureFixture[str]):
    code = cli.main(
        ["impair", "--udp-target", "127.0.0.1:9", "--tcp-target", "127.0.0.1:9", "--loss",
         "0.5", "--duration", "0.3", "--json"]
    )  # fmt: skip
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 0
    assert lines[0]["event"] == "listening" and lines[0]["profile"] == "wifi+"
    assert lines[0]["udp"][0] == "127.0.0.1" and lines[0]["udp_target"] == ["127.0.0.1", 9]
    assert lines[1]["event"] == "summary" and lines[1]["udp"]["up"]["received"] == 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["impair"], "--udp-target and/or --tcp-target"),
        (["impair", "--udp-target", "10.1.2.3:7411"], "not a loopback address"),
        (["impair", "--udp-target", "127.0.0.1:7411", "--loss", "2"], "loss_probability"),
        (["impair", "--udp-target", "127.0.0.1:7411", "--jitter-ms", "30"], "jitter_s"),
        (["demo", "--lockstep", "--network", "wifi"], "--network needs the live demo"),
    ],
)
def test_cli_bad_arguments_get_one_line_and_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
):
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_demo_parser_takes_network_with_none_by_default():
    parser = cli.build_parser()
    assert parser.parse_args(["demo"]).network == "none"
    assert parser.parse_args(["demo", "--network", "wifi"]).network == "wifi"
    with pytest.raises(SystemExit):
        parser.parse_args(["demo", "--network", "lte"])
