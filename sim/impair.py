"""Radio conditions in user space: a link impairment proxy for UDP datagrams and TCP streams.

The robot's brain and vision links cross a wireless network; the kernel here has no netem,
so the impairment is done by a proxy between the daemon and a fake service, on loopback.

Functional core (no I/O, no clock: every time is an argument, randomness a seeded
``random.Random``):

- :class:`DatagramImpairment` / :class:`StreamImpairment`: the validated parameters of one
  direction of a UDP flow / a TCP stream; :data:`PROFILES` names them (``none``, ``wifi``,
  ``congested``) in :class:`NetworkProfile`.
- :class:`DatagramChannel`: for each datagram arriving at time t, its delivery time(s):
  lost with ``loss_probability``; else t + ``delay_s`` + a jitter drawn **uniformly** in
  [-``jitter_s``, +``jitter_s``] (bounded, so a delivery is never earlier than t + delay -
  jitter >= t; uniform rather than normal for that reason); with ``reorder_probability``
  held ``reorder_extra_s`` longer (later datagrams overtake it); with
  ``duplicate_probability`` a second copy with its own delay. Jitter wider than the sending
  period reorders by itself. Counts received, lost, duplicated, reordered (delivered before a
  datagram that arrived earlier).
- :class:`StreamChannel`: for each chunk of a byte stream arriving at t, one delivery time:
  t + delay + uniform jitter, then never earlier than the previous chunk's (bytes are never
  reordered, none is lost or duplicated); stalls start at random (Poisson, ``stall_rate_hz``)
  and hold every chunk arriving during ``stall_s`` until the stall ends, then flush in order.
- :class:`DelayLine`: a bounded queue of items by delivery time (ties in arrival order).

Imperative shells (asyncio, loopback only unless the caller passes ``allow_non_loopback``):
:class:`UdpImpairProxy` (one upstream socket per client source address, kept while the client
is heard from, so a subscription service keeps seeing one stable subscriber; bounded clients;
idle mappings expire) and :class:`TcpImpairProxy` (accept, connect upstream, pump both
directions through a :class:`StreamChannel`; bounded buffers; when either side closes, the
data in flight is delivered and both sides are closed). Both: ``async with`` or
``start()``/``stop()``, counters via ``counters()``; ``stop()`` leaves no task running.

``racbot-sim impair`` runs either or both from the command line (:func:`add_parser`);
``racbot-sim demo --network wifi`` puts the demo's links through them (sim/live_demo.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import heapq
import ipaddress
import itertools
import json
import logging
import math
import random
import signal
import socket
import sys
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

from racbotd.daemon.streams import first_completed

__all__ = [
    "PROFILES",
    "DatagramChannel",
    "DatagramImpairment",
    "DelayLine",
    "ImpairmentCounters",
    "ImpairmentError",
    "NetworkProfile",
    "StreamChannel",
    "StreamImpairment",
    "TcpImpairProxy",
    "UdpImpairProxy",
    "add_parser",
    "get_profile",
]

log = logging.getLogger("sim.impair")

MAX_DELAY_S = 10.0
"""Upper bound of every delay, jitter, hold and stall duration [s] (a typo, not a radio)."""
READ_CHUNK_BYTES = 64 * 1024
"""Largest chunk a TCP relay reads at once (one :meth:`StreamChannel.decide` each)."""
MAX_STALL_RATE_HZ = 10.0
"""Upper bound of the stall rate [1/s]: above it the stream would be stalled most of the time."""


class ImpairmentError(ValueError):
    """A bad impairment parameter, profile name or proxy argument (the message says which,
    where and why)."""


# --- parameters ---------------------------------------------------------------------------------


def _check_delay_and_jitter(where: str, delay_s: float, jitter_s: float, what: str) -> None:
    """A delay in [0, MAX_DELAY_S] and a jitter in [0, delay]: nothing arrives before it left."""
    delay = _number(where, "delay_s", delay_s, 0.0, MAX_DELAY_S, "a delay in seconds")
    _number(
        where,
        "jitter_s",
        jitter_s,
        0.0,
        delay,
        f"jitter is +- around delay_s = {delay:g} s and {what} cannot arrive before it was sent",
    )


def _number(where: str, name: str, value: object, low: float, high: float, why: str) -> float:
    """``value`` as a float in [low, high], else ImpairmentError naming ``where.name``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ImpairmentError(f"{where}: {name} = {value!r} is not a number ({why})")
    number = float(value)
    if not (math.isfinite(number) and low <= number <= high):
        raise ImpairmentError(f"{where}: {name} = {value!r} is not in [{low:g}, {high:g}] ({why})")
    return number


@dataclass(frozen=True)
class DatagramImpairment:
    """What one direction of a datagram flow suffers (all times in seconds).

    ``delay_s`` +- ``jitter_s`` (uniform; ``jitter_s <= delay_s``, so nothing arrives before
    it was sent); ``loss_probability`` per datagram; ``duplicate_probability``: a second copy
    with its own delay; ``reorder_probability``: the datagram is held ``reorder_extra_s``
    longer, so later ones overtake it (jitter wider than the sending period reorders too).
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss_probability: float = 0.0
    duplicate_probability: float = 0.0
    reorder_probability: float = 0.0
    reorder_extra_s: float = 0.0

    def __post_init__(self) -> None:
        where = "datagram impairment"
        _check_delay_and_jitter(where, self.delay_s, self.jitter_s, "a datagram")
        for name in ("loss_probability", "duplicate_probability", "reorder_probability"):
            _number(where, name, getattr(self, name), 0.0, 1.0, "a probability")
        _number(
            where, "reorder_extra_s", self.reorder_extra_s, 0.0, MAX_DELAY_S, "a hold in seconds"
        )
        if self.reorder_probability > 0.0 and self.reorder_extra_s <= 0.0:
            raise ImpairmentError(
                f"{where}: reorder_probability = {self.reorder_probability:g} needs "
                "reorder_extra_s > 0 (how long a reordered datagram is held back)"
            )


@dataclass(frozen=True)
class StreamImpairment:
    """What one direction of a byte stream suffers (all times in seconds).

    Each chunk is delayed ``delay_s`` +- ``jitter_s`` (uniform, ``jitter_s <= delay_s``) but
    never delivered before the previous one: order is kept, nothing is lost. Stalls start at
    random instants (Poisson, ``stall_rate_hz`` per second of stream time, none during a
    stall) and last ``stall_s``: what arrives meanwhile is held, then flushed at once.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    stall_rate_hz: float = 0.0
    stall_s: float = 0.0

    def __post_init__(self) -> None:
        where = "stream impairment"
        _check_delay_and_jitter(where, self.delay_s, self.jitter_s, "a chunk of bytes")
        _number(
            where,
            "stall_rate_hz",
            self.stall_rate_hz,
            0.0,
            MAX_STALL_RATE_HZ,
            "mean stalls per second",
        )
        _number(where, "stall_s", self.stall_s, 0.0, MAX_DELAY_S, "a stall duration in seconds")
        if self.stall_rate_hz > 0.0 and self.stall_s <= 0.0:
            raise ImpairmentError(
                f"{where}: stall_rate_hz = {self.stall_rate_hz:g} needs stall_s > 0 (how long "
                "a stall holds the stream)"
            )


@dataclass(frozen=True)
class NetworkProfile:
    """A named radio condition: the datagram (UDP) and stream (TCP) impairment of each
    direction (both directions suffer the same, independently drawn)."""

    name: str
    description: str
    datagram: DatagramImpairment
    stream: StreamImpairment


PROFILES: dict[str, NetworkProfile] = {
    profile.name: profile
    for profile in (
        NetworkProfile(
            "none", "no impairment (no proxy in the demo)", DatagramImpairment(), StreamImpairment()
        ),
        NetworkProfile(
            "wifi",
            "UDP: 5 % loss, 20 +- 10 ms, 0.1 % duplicates; TCP: 20 +- 10 ms, in order",
            DatagramImpairment(
                delay_s=0.020, jitter_s=0.010, loss_probability=0.05, duplicate_probability=0.001
            ),
            StreamImpairment(delay_s=0.020, jitter_s=0.010),
        ),
        NetworkProfile(
            "congested",
            "UDP: 15 % loss, 40 +- 20 ms, 1 % duplicates, 2 % held 50 ms; TCP: 40 +- 20 ms, "
            "a 300 ms stall every 5 s on average",
            DatagramImpairment(
                delay_s=0.040,
                jitter_s=0.020,
                loss_probability=0.15,
                duplicate_probability=0.01,
                reorder_probability=0.02,
                reorder_extra_s=0.050,
            ),
            StreamImpairment(delay_s=0.040, jitter_s=0.020, stall_rate_hz=0.2, stall_s=0.3),
        ),
    )
}
"""The named profiles (``racbot-sim impair --profile``, ``racbot-sim demo --network``)."""


def get_profile(name: str) -> NetworkProfile:
    """The profile called ``name``; ImpairmentError listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ImpairmentError(
            f"network profile {name!r} is unknown: expected one of {', '.join(PROFILES)}"
        ) from None


# --- counters -----------------------------------------------------------------------------------


@dataclass
class ImpairmentCounters:
    """One direction's counters (datagrams or stream chunks), summed over its flows.

    The channels count what they decide (``received``, ``lost``, ``duplicated``,
    ``reordered``, ``stalls``, ``bytes_in``); the shells what they did (``forwarded``: copies
    handed to a socket, ``bytes_out``, ``overflow``: dropped at a full queue,
    ``send_errors``).
    """

    received: int = 0
    forwarded: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    overflow: int = 0
    stalls: int = 0
    send_errors: int = 0
    bytes_in: int = 0
    bytes_out: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (JSON summaries)."""
        return dataclasses.asdict(self)


# --- the sans-IO core ---------------------------------------------------------------------------


def _check_time(where: str, now_s: float, last_s: float) -> None:
    if not math.isfinite(now_s):
        raise ImpairmentError(f"{where}: time {now_s!r} is not a finite number of seconds")
    if now_s < last_s:
        raise ImpairmentError(
            f"{where}: time went backwards ({now_s!r} s after {last_s!r} s): pass a monotonic clock"
        )


def _check_size(where: str, size: int) -> None:
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        raise ImpairmentError(f"{where}: size {size!r} is not a byte count >= 0")


class DatagramChannel:
    """One direction of one datagram flow: the delivery times of each arriving datagram.

    No I/O, no clock: ``decide(t, size)`` takes the arrival time (non-decreasing seconds on
    any monotonic clock) and returns the delivery times on that clock, sorted: () when the
    datagram is lost, two when it is duplicated. Same seed, same arrivals: same decisions.
    """

    def __init__(
        self,
        impairment: DatagramImpairment,
        rng: random.Random,
        counters: ImpairmentCounters | None = None,
    ) -> None:
        self.impairment = impairment
        self.counters = counters if counters is not None else ImpairmentCounters()
        self._rng = rng
        self._last_arrival_s = -math.inf
        self._latest_due_s = -math.inf

    def _one_delay(self) -> float:
        imp = self.impairment
        delay = imp.delay_s + self._rng.uniform(-imp.jitter_s, imp.jitter_s)
        if imp.reorder_probability > 0.0 and self._rng.random() < imp.reorder_probability:
            delay += imp.reorder_extra_s
        return max(0.0, delay)

    def decide(self, arrival_s: float, size: int) -> tuple[float, ...]:
        """Delivery times of a datagram of ``size`` bytes arriving at ``arrival_s``."""
        _check_time("datagram channel", arrival_s, self._last_arrival_s)
        _check_size("datagram channel", size)
        self._last_arrival_s = arrival_s
        imp, counters = self.impairment, self.counters
        counters.received += 1
        counters.bytes_in += size
        if imp.loss_probability > 0.0 and self._rng.random() < imp.loss_probability:
            counters.lost += 1
            return ()
        dues = [arrival_s + self._one_delay()]
        if imp.duplicate_probability > 0.0 and self._rng.random() < imp.duplicate_probability:
            counters.duplicated += 1
            dues.append(arrival_s + self._one_delay())
        dues.sort()
        if dues[0] < self._latest_due_s:  # overtakes a datagram that arrived before it
            counters.reordered += 1
        self._latest_due_s = max(self._latest_due_s, dues[-1])
        return tuple(dues)


class StreamChannel:
    """One direction of one byte stream: the delivery time of each arriving chunk.

    ``decide(t, size)`` returns t + delay + jitter, held to the end of a stall in progress,
    and never earlier than the previous chunk's delivery: the stream keeps its order and every
    byte (the caller delivers chunks in the order it got them, at these times).
    """

    def __init__(
        self,
        impairment: StreamImpairment,
        rng: random.Random,
        counters: ImpairmentCounters | None = None,
    ) -> None:
        self.impairment = impairment
        self.counters = counters if counters is not None else ImpairmentCounters()
        self._rng = rng
        self._last_arrival_s = -math.inf
        self._last_due_s = -math.inf
        self._next_stall_s: float | None = None  # start of the next (or current) stall
        self._stall_counted_s: float | None = None

    def _stall_end(self, now_s: float) -> float | None:
        """End of the stall in progress at ``now_s`` (None: not stalled)."""
        imp = self.impairment
        if imp.stall_rate_hz <= 0.0:
            return None
        if self._next_stall_s is None:
            self._next_stall_s = now_s + self._rng.expovariate(imp.stall_rate_hz)
        for _ in range(1000):  # stalls that began and ended while the stream was idle
            if self._next_stall_s + imp.stall_s > now_s:
                break
            self._next_stall_s += imp.stall_s + self._rng.expovariate(imp.stall_rate_hz)
        else:  # idle for ages: the process restarts (memoryless), as if it had run
            self._next_stall_s = now_s - imp.stall_s + self._rng.expovariate(imp.stall_rate_hz)
            if self._next_stall_s + imp.stall_s <= now_s:
                self._next_stall_s = now_s + self._rng.expovariate(imp.stall_rate_hz)
        if self._next_stall_s > now_s:
            return None
        if self._stall_counted_s != self._next_stall_s:
            self._stall_counted_s = self._next_stall_s
            self.counters.stalls += 1
        return self._next_stall_s + imp.stall_s

    def decide(self, arrival_s: float, size: int) -> float:
        """Delivery time of a chunk of ``size`` bytes arriving at ``arrival_s``."""
        _check_time("stream channel", arrival_s, self._last_arrival_s)
        _check_size("stream channel", size)
        self._last_arrival_s = arrival_s
        imp = self.impairment
        self.counters.received += 1
        self.counters.bytes_in += size
        due = arrival_s + imp.delay_s + self._rng.uniform(-imp.jitter_s, imp.jitter_s)
        stall_end = self._stall_end(arrival_s)
        if stall_end is not None:
            due = max(due, stall_end)
        due = max(due, arrival_s, self._last_due_s)
        self._last_due_s = due
        return due


T = TypeVar("T")


class DelayLine(Generic[T]):
    """Items waiting for their delivery time; bounded in items and bytes; no clock.

    ``put`` refuses (returns False) what would exceed a bound; ``pop_due(now)`` returns
    every item due at ``now``, earliest first, ties in the order they were put.
    """

    def __init__(self, max_items: int = 4096, max_bytes: int = 16 * 1024 * 1024) -> None:
        if isinstance(max_items, bool) or not isinstance(max_items, int) or max_items < 1:
            raise ImpairmentError(f"delay line: max_items = {max_items!r} is not an integer >= 1")
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
            raise ImpairmentError(f"delay line: max_bytes = {max_bytes!r} is not an integer >= 1")
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.bytes = 0
        self._heap: list[tuple[float, int, int, T]] = []
        self._order = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def has_room(self, size: int) -> bool:
        """Whether an item of ``size`` bytes fits now (an empty line takes any size)."""
        if not self._heap:
            return True
        return len(self._heap) < self.max_items and self.bytes + size <= self.max_bytes

    def put(self, due_s: float, item: T, size: int) -> bool:
        """Queue ``item`` for ``due_s``; False (nothing queued) when it does not fit."""
        if not math.isfinite(due_s):
            raise ImpairmentError(f"delay line: due time {due_s!r} is not finite")
        _check_size("delay line", size)
        if not self.has_room(size):
            return False
        heapq.heappush(self._heap, (due_s, next(self._order), size, item))
        self.bytes += size
        return True

    def next_due_s(self) -> float | None:
        """When the earliest item is due (None: empty)."""
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now_s: float) -> list[T]:
        """Remove and return every item due at or before ``now_s``, in delivery order."""
        out: list[T] = []
        while self._heap and self._heap[0][0] <= now_s:
            _due, _order, size, item = heapq.heappop(self._heap)
            self.bytes -= size
            out.append(item)
        return out

    def clear(self) -> None:
        """Drop everything queued."""
        self._heap.clear()
        self.bytes = 0


# --- addresses ----------------------------------------------------------------------------------


def _check_endpoints(
    what: str, target: tuple[str, int], host: str, port: int, allow_non_loopback: bool
) -> tuple[tuple[str, int], str, int]:
    """A proxy's checked (target, listen host, listen port; 0 = any free one)."""
    checked_target = (
        _check_host(f"{what} target", target[0], allow_non_loopback),
        _check_port(f"{what} target", target[1], allow_zero=False),
    )
    listen_host = _check_host(f"{what} listen", host, allow_non_loopback)
    return checked_target, listen_host, _check_port(f"{what} listen", port, allow_zero=True)


def _check_host(what: str, host: str, allow_non_loopback: bool) -> str:
    """``host`` if it is an IP literal and loopback (or any IP with ``allow_non_loopback``)."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ImpairmentError(
            f"{what}: host {host!r} is not an IP address; use a loopback address such as 127.0.0.1"
        ) from None
    if not address.is_loopback and not allow_non_loopback:
        raise ImpairmentError(
            f"{what}: host {host} is not a loopback address (127.0.0.0/8 or ::1); the proxy "
            "only relays traffic on this machine unless the caller allows another address"
        )
    return host


def _check_port(what: str, port: int, allow_zero: bool) -> int:
    low = 0 if allow_zero else 1
    if isinstance(port, bool) or not isinstance(port, int) or not low <= port <= 65535:
        raise ImpairmentError(f"{what}: port {port!r} is not an integer in {low}..65535")
    return port


def _check_count(what: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ImpairmentError(f"{what} = {value!r} is not an integer in {low}..{high}")
    return value


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


# --- UDP shell ----------------------------------------------------------------------------------

Direction = Literal["up", "down"]


@dataclass
class _UdpClient:
    address: tuple[Any, ...]
    sock: socket.socket
    up: DatagramChannel
    down: DatagramChannel
    last_heard_s: float
    closed: bool = False


class UdpImpairProxy:
    """Relay datagrams between clients and ``target`` through :class:`DatagramChannel`\\ s.

    Listens on ``host:port`` (default 127.0.0.1, a free port). Each client source address gets
    its own upstream socket, connected to ``target``, kept while the client is heard from: the
    target sees one stable peer per client (a subscription service keeps one subscriber).
    Replies from the target go back to the client from the listening address. At most
    ``max_clients`` mappings (a new client beyond is dropped and counted); a mapping whose
    client was silent ``idle_timeout_s`` is closed. Both directions are impaired by
    ``impairment`` with independent random streams (``seed``: reproducible decisions).
    """

    def __init__(
        self,
        target: tuple[str, int],
        impairment: DatagramImpairment,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        seed: int | None = None,
        max_clients: int = 16,
        idle_timeout_s: float = 30.0,
        max_queued: int = 4096,
        allow_non_loopback: bool = False,
    ) -> None:
        if not isinstance(impairment, DatagramImpairment):
            raise ImpairmentError(
                f"udp proxy: impairment must be a DatagramImpairment, got {impairment!r}"
            )
        self.target, self.host, self._port = _check_endpoints(
            "udp proxy", target, host, port, allow_non_loopback
        )
        self.impairment = impairment
        self.max_clients = _check_count("udp proxy: max_clients", max_clients, 1, 1024)
        self.idle_timeout_s = _number(
            "udp proxy", "idle_timeout_s", idle_timeout_s, 0.01, 86400.0, "seconds"
        )
        self._rng = random.Random(seed)
        self._line: DelayLine[tuple[_UdpClient, Direction, bytes]] = DelayLine(
            _check_count("udp proxy: max_queued", max_queued, 1, 1_000_000)
        )
        self.up = ImpairmentCounters()
        self.down = ImpairmentCounters()
        self.clients_total = 0
        self.clients_expired = 0
        self.clients_refused = 0
        self._clients: dict[tuple[Any, ...], _UdpClient] = {}
        self._listen: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pump: asyncio.Task[None] | None = None
        self._wake: asyncio.Event | None = None
        self._wake_at_s = math.inf
        self.address: tuple[str, int] | None = None

    async def __aenter__(self) -> UdpImpairProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop()

    async def start(self) -> tuple[str, int]:
        """Bind the listening socket and start relaying; returns the bound (host, port)."""
        if self._listen is not None:
            raise ImpairmentError("udp proxy: already started")
        loop = asyncio.get_running_loop()
        sock = socket.socket(_family(self.host), socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((self.host, self._port))
        except OSError:
            sock.close()
            raise
        self._loop = loop
        self._listen = sock
        self.address = (self.host, int(sock.getsockname()[1]))
        self._wake = asyncio.Event()
        loop.add_reader(sock.fileno(), self._on_listen_readable)
        self._pump = asyncio.create_task(self._run_pump(), name="udp-impair-pump")
        log.info(
            "udp impairment proxy %s:%d -> %s:%d", *self.address, self.target[0], self.target[1]
        )
        return self.address

    async def stop(self) -> None:
        """Stop relaying: the pump task ended, every socket closed, the queue dropped."""
        if self._pump is not None:
            self._pump.cancel()
            await asyncio.gather(self._pump, return_exceptions=True)
            self._pump = None
        for client in list(self._clients.values()):
            self._close_client(client)
        if self._listen is not None and self._loop is not None:
            self._loop.remove_reader(self._listen.fileno())
            self._listen.close()
        self._listen = None
        self._line.clear()

    def counters(self) -> dict[str, Any]:
        """``up`` (client -> target), ``down`` (target -> client) and the client mappings."""
        return {
            "up": self.up.as_dict(),
            "down": self.down.as_dict(),
            "clients": len(self._clients),
            "clients_total": self.clients_total,
            "clients_expired": self.clients_expired,
            "clients_refused": self.clients_refused,
            "queued": len(self._line),
        }

    # callbacks (synchronous; the loop calls them when a socket is readable)

    def _now(self) -> float:
        assert self._loop is not None
        return self._loop.time()

    def _on_listen_readable(self) -> None:
        sock = self._listen
        if sock is None:
            return
        for _ in range(64):  # bounded per wake-up: the other sockets get their turn
            try:
                data, address = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.down.send_errors += 1  # an ICMP error for an earlier send to a client
                return
            client = self._clients.get(address)
            now_s = self._now()
            if client is None:
                client = self._new_client(address, now_s)
                if client is None:
                    continue
            client.last_heard_s = now_s
            for due_s in client.up.decide(now_s, len(data)):
                self._queue(due_s, client, "up", data)

    def _new_client(self, address: tuple[Any, ...], now_s: float) -> _UdpClient | None:
        if len(self._clients) >= self.max_clients:
            self.clients_refused += 1
            if self.clients_refused == 1 or self.clients_refused % 1000 == 0:
                log.warning("udp proxy: %d clients already, dropped %s", self.max_clients, address)
            return None
        sock = socket.socket(_family(self.target[0]), socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.connect(self.target)
        except OSError as exc:
            sock.close()
            self.up.send_errors += 1
            log.warning("udp proxy: cannot open an upstream socket: %s", exc)
            return None
        client = _UdpClient(
            address,
            sock,
            DatagramChannel(self.impairment, random.Random(self._rng.getrandbits(64)), self.up),
            DatagramChannel(self.impairment, random.Random(self._rng.getrandbits(64)), self.down),
            now_s,
        )
        assert self._loop is not None
        self._loop.add_reader(sock.fileno(), self._on_upstream_readable, client)
        self._clients[address] = client
        self.clients_total += 1
        log.info("udp proxy: client %s via upstream %s", address, sock.getsockname())
        return client

    def _on_upstream_readable(self, client: _UdpClient) -> None:
        for _ in range(64):
            try:
                data = client.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ECONNREFUSED: the target is not listening (ICMP)
                self.up.send_errors += 1
                return
            for due_s in client.down.decide(self._now(), len(data)):
                self._queue(due_s, client, "down", data)

    def _queue(self, due_s: float, client: _UdpClient, direction: Direction, data: bytes) -> None:
        if not self._line.put(due_s, (client, direction, data), len(data)):
            (self.up if direction == "up" else self.down).overflow += 1
            return
        if due_s < self._wake_at_s and self._wake is not None:
            self._wake.set()

    def _send(self, client: _UdpClient, direction: Direction, data: bytes) -> None:
        counters = self.up if direction == "up" else self.down
        if client.closed or self._listen is None:
            counters.send_errors += 1
            return
        try:
            if direction == "up":
                client.sock.send(data)
            else:
                self._listen.sendto(data, client.address)
        except OSError:  # a full buffer, or ECONNREFUSED reported by an earlier ICMP
            counters.send_errors += 1
            return
        counters.forwarded += 1
        counters.bytes_out += len(data)

    def _close_client(self, client: _UdpClient) -> None:
        if client.closed:
            return
        client.closed = True
        self._clients.pop(client.address, None)
        if self._loop is not None:
            self._loop.remove_reader(client.sock.fileno())
        client.sock.close()

    def _expire(self, now_s: float) -> float:
        """Close the mappings silent for ``idle_timeout_s``; when the next one may expire."""
        next_s = math.inf
        for client in list(self._clients.values()):
            expires_s = client.last_heard_s + self.idle_timeout_s
            if expires_s <= now_s:
                self.clients_expired += 1
                log.info(
                    "udp proxy: client %s expired (silent %g s)",
                    client.address,
                    self.idle_timeout_s,
                )
                self._close_client(client)
            else:
                next_s = min(next_s, expires_s)
        return next_s

    async def _run_pump(self) -> None:
        """Send what is due, expire idle mappings, sleep until the next due time."""
        assert self._loop is not None and self._wake is not None
        loop, wake = self._loop, self._wake
        while True:
            now_s = loop.time()
            for client, direction, data in self._line.pop_due(now_s):
                self._send(client, direction, data)
            expiry_s = self._expire(now_s)
            due_s = self._line.next_due_s()
            self._wake_at_s = min(expiry_s, due_s if due_s is not None else math.inf)
            wake.clear()
            handle = (
                loop.call_at(self._wake_at_s, wake.set) if math.isfinite(self._wake_at_s) else None
            )
            try:
                await wake.wait()
            finally:
                if handle is not None:
                    handle.cancel()


# --- TCP shell ----------------------------------------------------------------------------------


class TcpImpairProxy:
    """Relay TCP connections to ``target`` through :class:`StreamChannel`\\ s.

    Listens on ``host:port`` (default 127.0.0.1, a free port); each accepted connection opens
    one upstream connection (within ``connect_timeout_s``, else the client is closed) and
    pumps both directions: each chunk read is delivered at its channel's time, in order. At
    most ``max_buffered_bytes`` wait per direction (then reading pauses: back-pressure, never
    loss). When either side closes or fails, what is in flight towards the other is delivered
    (bounded by ``linger_s``) and both sides are closed. At most ``max_connections`` at once
    (more are closed at accept, counted).
    """

    def __init__(
        self,
        target: tuple[str, int],
        impairment: StreamImpairment,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        seed: int | None = None,
        max_connections: int = 16,
        max_buffered_bytes: int = 256 * 1024,
        connect_timeout_s: float = 5.0,
        linger_s: float = 2.0,
        allow_non_loopback: bool = False,
    ) -> None:
        if not isinstance(impairment, StreamImpairment):
            raise ImpairmentError(
                f"tcp proxy: impairment must be a StreamImpairment, got {impairment!r}"
            )
        self.target, self.host, self._port = _check_endpoints(
            "tcp proxy", target, host, port, allow_non_loopback
        )
        self.impairment = impairment
        self.max_connections = _check_count("tcp proxy: max_connections", max_connections, 1, 1024)
        self.max_buffered_bytes = _check_count(
            "tcp proxy: max_buffered_bytes", max_buffered_bytes, 1024, 64 * 1024 * 1024
        )
        self.connect_timeout_s = _number(
            "tcp proxy", "connect_timeout_s", connect_timeout_s, 0.01, 60.0, "seconds"
        )
        self.linger_s = _number("tcp proxy", "linger_s", linger_s, 0.0, 60.0, "seconds")
        self._rng = random.Random(seed)
        self.up = ImpairmentCounters()
        self.down = ImpairmentCounters()
        self.connections_total = 0
        self.connections_refused = 0
        self.connect_failures = 0
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self.address: tuple[str, int] | None = None

    async def __aenter__(self) -> TcpImpairProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop()

    async def start(self) -> tuple[str, int]:
        """Listen; returns the bound (host, port)."""
        if self._server is not None:
            raise ImpairmentError("tcp proxy: already started")
        self._server = await asyncio.start_server(self._accept, self.host, self._port)
        sockname = self._server.sockets[0].getsockname()
        self.address = (self.host, int(sockname[1]))
        log.info(
            "tcp impairment proxy %s:%d -> %s:%d", *self.address, self.target[0], self.target[1]
        )
        return self.address

    async def stop(self) -> None:
        """Stop listening, close every connection (both sides), end every task."""
        server, self._server = self._server, None
        if server is not None:
            server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        if server is not None:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await server.wait_closed()

    def counters(self) -> dict[str, Any]:
        """``up`` (client -> target), ``down`` (target -> client) and the connections."""
        return {
            "up": self.up.as_dict(),
            "down": self.down.as_dict(),
            "connections": len(self._tasks),
            "connections_total": self.connections_total,
            "connections_refused": self.connections_refused,
            "connect_failures": self.connect_failures,
        }

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        if len(self._tasks) >= self.max_connections or self._server is None:
            self.connections_refused += 1
            writer.transport.abort()
            return
        self._tasks.add(task)
        try:
            await self._serve(reader, writer)
        finally:
            self._tasks.discard(task)

    async def _serve(
        self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter
    ) -> None:
        peer = client_writer.get_extra_info("peername")
        upstream_writer: asyncio.StreamWriter | None = None
        try:
            try:
                async with asyncio.timeout(self.connect_timeout_s):
                    upstream_reader, upstream_writer = await asyncio.open_connection(*self.target)
            except (OSError, TimeoutError) as exc:
                self.connect_failures += 1
                log.info("tcp proxy: %s: cannot reach %s:%d: %s", peer, *self.target, exc)
                return
            self.connections_total += 1
            log.info("tcp proxy: %s connected through to %s:%d", peer, *self.target)
            up = StreamChannel(self.impairment, random.Random(self._rng.getrandbits(64)), self.up)
            down = StreamChannel(
                self.impairment, random.Random(self._rng.getrandbits(64)), self.down
            )
            try:
                await first_completed(
                    self._pipe(client_reader, upstream_writer, up),
                    self._pipe(upstream_reader, client_writer, down),
                )
            except Exception as exc:  # a bug of the relay, not the peers: log, close both
                log.error("tcp proxy: %s: relay failed: %r", peer, exc)
            log.info("tcp proxy: %s closed", peer)
        finally:
            for writer in (client_writer, upstream_writer):
                if writer is not None:
                    await _close(writer)

    async def _pipe(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, channel: StreamChannel
    ) -> None:
        """One direction: read chunks, deliver each at its channel's time, in order. Ends at
        the end of the stream, once what is in flight is delivered (at most ``linger_s``
        later), or on a connection error."""
        loop = asyncio.get_running_loop()
        line: DelayLine[bytes] = DelayLine(
            max_items=1 << 20, max_bytes=self.max_buffered_bytes + READ_CHUNK_BYTES
        )
        queued = asyncio.Event()  # a chunk queued, or the end of the stream
        room = asyncio.Event()  # a chunk delivered
        ended_at_s: float | None = None
        counters = channel.counters

        async def feed() -> None:
            nonlocal ended_at_s
            try:
                while True:
                    while line.bytes >= self.max_buffered_bytes:  # back-pressure, never loss
                        room.clear()
                        await room.wait()
                    data = await reader.read(READ_CHUNK_BYTES)
                    if not data:
                        return
                    line.put(channel.decide(loop.time(), len(data)), data, len(data))
                    queued.set()
            except OSError:
                return
            finally:
                ended_at_s = loop.time()
                queued.set()

        feeder = asyncio.create_task(feed())
        try:
            while True:
                due_s = line.next_due_s()
                if due_s is None:
                    if ended_at_s is not None:
                        return
                    queued.clear()
                    await queued.wait()
                    continue
                now_s = loop.time()
                if ended_at_s is not None and now_s >= ended_at_s + self.linger_s:
                    return  # the peer is gone; what is still held is dropped
                if due_s > now_s:  # nothing queued later is due earlier (in-order stream)
                    limit_s = math.inf if ended_at_s is None else ended_at_s + self.linger_s
                    await asyncio.sleep(min(due_s, limit_s) - now_s)
                    continue
                for data in line.pop_due(now_s):
                    writer.write(data)
                    counters.forwarded += 1
                    counters.bytes_out += len(data)
                room.set()
                await writer.drain()
        finally:
            feeder.cancel()
            await asyncio.gather(feeder, return_exceptions=True)


async def _close(writer: asyncio.StreamWriter) -> None:
    """Close a stream, waiting a bounded time (a peer that never reads cannot hang us)."""
    writer.close()
    try:
        async with asyncio.timeout(1.0):
            await writer.wait_closed()
    except (TimeoutError, OSError):
        writer.transport.abort()


# --- racbot-sim impair --------------------------------------------------------------------------


def parse_target(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[V6]:PORT`` with a loopback IP literal host; ImpairmentError."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ImpairmentError(f"target {text!r}: expected HOST:PORT, e.g. 127.0.0.1:7411")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise ImpairmentError(f"target {text!r}: an IPv6 address goes in brackets, [::1]:PORT")
    if not port_text.isdigit():
        raise ImpairmentError(f"target {text!r}: port {port_text!r} is not a number in 1..65535")
    return _check_host(f"target {text!r}", host, False), _check_port(
        f"target {text!r}", int(port_text), allow_zero=False
    )


def _arg(parse: Any) -> Any:
    """An argparse ``type=`` that reports ImpairmentError/ValueError as a usage error."""

    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"not a finite number: {text!r}")
    return value


def _listen_port(text: str) -> int:
    if not text.isdigit():
        raise ValueError(f"port must be an integer in 0..65535, got {text!r}")
    return _check_port("listen", int(text), allow_zero=True)


def profile_with_overrides(args: argparse.Namespace) -> NetworkProfile:
    """The ``--profile`` with the command line's overrides applied (validated again)."""
    base = get_profile(args.profile)
    udp: dict[str, float] = {}
    tcp: dict[str, float] = {}
    for option, key, scale, target in (
        ("delay_ms", "delay_s", 1e-3, udp),
        ("jitter_ms", "jitter_s", 1e-3, udp),
        ("loss", "loss_probability", 1.0, udp),
        ("duplicate", "duplicate_probability", 1.0, udp),
        ("reorder", "reorder_probability", 1.0, udp),
        ("reorder_ms", "reorder_extra_s", 1e-3, udp),
        ("tcp_delay_ms", "delay_s", 1e-3, tcp),
        ("tcp_jitter_ms", "jitter_s", 1e-3, tcp),
        ("stall_rate", "stall_rate_hz", 1.0, tcp),
        ("stall_ms", "stall_s", 1e-3, tcp),
    ):
        value = getattr(args, option)
        if value is not None:
            target[key] = value * scale
    changed = ", ".join(f"{k}={v:g}" for k, v in {**udp, **tcp}.items())
    return NetworkProfile(
        base.name if not changed else f"{base.name}+",
        base.description if not changed else f"{base.description}; overridden: {changed}",
        dataclasses.replace(base.datagram, **udp),
        dataclasses.replace(base.stream, **tcp),
    )


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Register ``impair`` on racbot-sim's subcommands (sim/cli.py calls this)."""
    parser = commands.add_parser(
        "impair",
        help="relay UDP and/or TCP on loopback through a radio-condition profile",
        description="User-space link impairment proxy (no netem needed): listens on a "
        "loopback port and relays to a loopback target, delaying, jittering, losing, "
        "duplicating and reordering datagrams (UDP) or delaying and stalling a byte stream in "
        "order (TCP). Profiles: "
        + "; ".join(f"{p.name}: {p.description}" for p in PROFILES.values())
        + ". Options override the profile's values. Stop with Ctrl-C or SIGTERM (prints the "
        "counters).",
    )

    def error(message: str) -> Any:
        parser.exit(2, f"{parser.prog}: error: {message}\n")

    parser.error = error  # type: ignore[method-assign]
    parser.add_argument("--profile", choices=tuple(PROFILES), default="wifi", help="default wifi")
    parser.add_argument(
        "--host",
        type=_arg(lambda text: _check_host("--host", text, False)),
        default="127.0.0.1",
        help="loopback IP to listen on (default 127.0.0.1)",
    )
    parser.add_argument(
        "--udp-target",
        type=_arg(parse_target),
        metavar="HOST:PORT",
        help="relay UDP to this loopback address (e.g. the vision's 127.0.0.1:7411)",
    )
    parser.add_argument("--udp-port", type=_arg(_listen_port), default=0, help="0: a free port")
    parser.add_argument(
        "--tcp-target",
        type=_arg(parse_target),
        metavar="HOST:PORT",
        help="relay TCP to this loopback address (e.g. the brain's 127.0.0.1:7410)",
    )
    parser.add_argument("--tcp-port", type=_arg(_listen_port), default=0, help="0: a free port")
    number = _arg(_float)
    parser.add_argument("--delay-ms", type=number, help="UDP delay")
    parser.add_argument("--jitter-ms", type=number, help="UDP jitter (uniform +-, <= delay)")
    parser.add_argument("--loss", type=number, metavar="P", help="UDP loss probability")
    parser.add_argument("--duplicate", type=number, metavar="P", help="UDP duplicate probability")
    parser.add_argument("--reorder", type=number, metavar="P", help="UDP hold-back probability")
    parser.add_argument("--reorder-ms", type=number, help="how long a held datagram waits")
    parser.add_argument("--tcp-delay-ms", type=number, help="TCP delay")
    parser.add_argument("--tcp-jitter-ms", type=number, help="TCP jitter (order kept)")
    parser.add_argument("--stall-rate", type=number, metavar="HZ", help="TCP stalls per second")
    parser.add_argument("--stall-ms", type=number, help="TCP stall duration")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: random)")
    parser.add_argument(
        "--max-clients", type=int, default=16, help="UDP client mappings / TCP connections"
    )
    parser.add_argument(
        "--idle-timeout", type=number, default=30.0, metavar="S", help="UDP mapping expiry"
    )
    parser.add_argument(
        "--duration", type=number, default=None, metavar="S", help="stop after S seconds"
    )
    parser.add_argument("--json", action="store_true", help="stdout: JSON lines")
    parser.set_defaults(handler=impair_command)


def impair_command(args: argparse.Namespace) -> int:
    """``racbot-sim impair``: run the proxies until SIGINT/SIGTERM or ``--duration``."""
    from racbotd.eventloop import loop_factory

    prog = "racbot-sim impair"
    if args.udp_target is None and args.tcp_target is None:
        print(f"{prog}: error: give --udp-target and/or --tcp-target", file=sys.stderr)
        return 2
    if args.duration is not None and not 0.0 < args.duration <= 86400.0:
        print(f"{prog}: error: --duration must be in (0, 86400] s", file=sys.stderr)
        return 2
    try:
        profile = profile_with_overrides(args)
        udp = (
            UdpImpairProxy(
                args.udp_target,
                profile.datagram,
                host=args.host,
                port=args.udp_port,
                seed=args.seed,
                max_clients=args.max_clients,
                idle_timeout_s=args.idle_timeout,
            )
            if args.udp_target is not None
            else None
        )
        tcp = (
            TcpImpairProxy(
                args.tcp_target,
                profile.stream,
                host=args.host,
                port=args.tcp_port,
                seed=None if args.seed is None else args.seed + 1,
                max_connections=args.max_clients,
            )
            if args.tcp_target is not None
            else None
        )
    except ImpairmentError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )

    def emit(event: str, fields: dict[str, Any], text: str) -> None:
        print(json.dumps({"event": event, **fields}) if args.json else text, flush=True)

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        if args.duration is not None:
            loop.call_later(args.duration, stop.set)
        try:
            async with contextlib.AsyncExitStack() as stack:
                fields: dict[str, Any] = {"profile": profile.name}
                parts = []
                for name, proxy in (("udp", udp), ("tcp", tcp)):
                    if proxy is None:
                        continue
                    await stack.enter_async_context(proxy)
                    assert proxy.address is not None
                    host, port = proxy.address
                    fields[name] = [host, port]
                    fields[f"{name}_target"] = list(proxy.target)
                    parts.append(
                        f"{name}://{host}:{port} -> {name}://{proxy.target[0]}:{proxy.target[1]}"
                    )
                emit(
                    "listening",
                    fields,
                    f"{prog}: {'; '.join(parts)} ({profile.name}: {profile.description})",
                )
                await stop.wait()
            summary = {
                name: proxy.counters()
                for name, proxy in (("udp", udp), ("tcp", tcp))
                if proxy is not None
            }
            emit("summary", summary, "impair summary: " + json.dumps(summary))
            return 0
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)

    factory, _name = loop_factory()
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(main())
    except OSError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
