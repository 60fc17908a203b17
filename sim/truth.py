"""Ground-truth feed: the plant's true poses, for the fake vision service to observe.

In real time the simulated robot lives in the card's process (``racbot-sim card``); it
publishes its true pose here and the fake vision service, in its
own process, subscribes and adds the camera's noise, latency and losses on top.

Wire format: the protocol's own, no new message type. A truth feed is a TCP stream of
``VisionFrame`` messages whose observations are *exact* poses (no noise, no confidence),
``capture_time_s`` being the simulator's clock when the poses were sampled and ``frame`` a
counter of published frames. Handshake as on every link (PROTOCOL.md §6): both sides send
``Hello`` first; the publisher speaks for the plant with role ``robot``, the subscriber must
say role ``vision`` (else ``Error`` ``unexpected_role``, then close). ``robot_id`` is not
checked: one feed carries every simulated robot. Default port :data:`DEFAULT_TRUTH_PORT`.

- :class:`TruthPublisher`: asyncio server; samples ``poses_at(time_s)`` at ``rate_hz`` and
  offers each frame to every subscriber's bounded queue, where the newest frame wins: a slow
  subscriber loses old frames (counted), never blocks the publisher or the other subscribers.
- :class:`TruthSubscriber`: client keeping the newest frame (reconnects if the feed drops).
- :class:`ScriptedTruth` and :func:`scripted_poses`: a truth without a daemon, robots on
  circles, lines or standing still, for demos and tests.

Both truth sources answer ``latest(time_s)`` (see :class:`TruthSource`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import protocol
from protocol import Observation, ProtocolError, Session, VisionFrame, parse_link_url
from sim._link import (
    LatestQueue,
    StreamMessages,
    StreamServer,
    close_writer,
    drain_input,
    first_completed,
    peer_name,
    server_handshake,
)

__all__ = [
    "DEFAULT_TRUTH_PORT",
    "SCRIPTED_KINDS",
    "PosesAt",
    "ScriptedTruth",
    "TruthPublisher",
    "TruthSource",
    "TruthSubscriber",
    "parse_truth_url",
    "scripted_poses",
]

log = logging.getLogger("sim.truth")

DEFAULT_TRUTH_PORT = 7412
"""Fixed default port of the truth feed (brain 7410, vision 7411 TCP and UDP)."""
DEFAULT_TRUTH_RATE_HZ = 250.0
"""Publishing rate: a 60 Hz camera sampling it sees poses at most 4 ms old."""

PosesAt = Callable[[float], Sequence[Observation]]
"""poses_at(time_s) -> the true pose of every robot at that time (one Observation each)."""


class TruthSource(Protocol):
    """What the fake vision service observes."""

    def latest(self, time_s: float) -> Sequence[Observation] | None:
        """True poses to photograph at the service's ``time_s``; None when there are none."""
        ...


# --- scripted truth ---------------------------------------------------------------------------

SCRIPTED_KINDS = ("circle", "line", "static")


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def scripted_poses(kind: str, robot_ids: Sequence[int]) -> PosesAt:
    """A ``poses_at`` for robots moving by a script (no physics), one lane per robot.

    ``circle``: robot i on a circle of radius 0.5 + 0.25 i m around the origin at 0.4 m/s,
    counter-clockwise, heading tangent; ``line``: back and forth along x over 2 m at 0.4 m/s, lane
    y = 0.4 i; ``static``: standing at (0.5 i, 0), heading 0.1 i (wrapped).
    """
    if kind not in SCRIPTED_KINDS:
        raise ValueError(f"unknown scripted truth {kind!r}; one of {', '.join(SCRIPTED_KINDS)}")
    ids = tuple(robot_ids)
    speed_mps = 0.4

    def circle(time_s: float) -> list[Observation]:
        out = []
        for lane, robot_id in enumerate(ids):
            radius = 0.5 + 0.25 * lane
            phase = speed_mps / radius * time_s + lane * 0.7
            out.append(
                Observation(
                    robot_id=robot_id,
                    x_m=radius * math.cos(phase),
                    y_m=radius * math.sin(phase),
                    heading_rad=_wrap(phase + math.pi / 2.0),
                )
            )
        return out

    def line(time_s: float) -> list[Observation]:
        out = []
        length_m = 2.0
        for lane, robot_id in enumerate(ids):
            travelled = (speed_mps * time_s + 0.3 * lane) % (2.0 * length_m)
            forward = travelled < length_m
            x = travelled - 1.0 if forward else 2.0 * length_m - travelled - 1.0
            out.append(
                Observation(
                    robot_id=robot_id,
                    x_m=x,
                    y_m=0.4 * lane,
                    heading_rad=0.0 if forward else math.pi,
                )
            )
        return out

    def static(_time_s: float) -> list[Observation]:
        return [
            Observation(robot_id=robot_id, x_m=0.5 * lane, y_m=0.0, heading_rad=_wrap(0.1 * lane))
            for lane, robot_id in enumerate(ids)
        ]

    return {"circle": circle, "line": line, "static": static}[kind]


class ScriptedTruth:
    """A :class:`TruthSource` computing the poses at the asked time (no socket, no lag)."""

    def __init__(self, poses_at: PosesAt) -> None:
        self._poses_at = poses_at

    def latest(self, time_s: float) -> Sequence[Observation]:
        """The scripted poses at ``time_s``."""
        return self._poses_at(time_s)


def parse_truth_url(url: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (host, port), read by the project's one link-URL parser."""
    if "://" not in url:
        raise ValueError(f"truth {url!r}: expected one of {', '.join(SCRIPTED_KINDS)} or tcp://")
    parsed = parse_link_url(url, schemes=("tcp",), field="truth")
    return parsed.host, parsed.port


# --- publisher --------------------------------------------------------------------------------


class _Subscriber:
    """One connected subscriber: its session (seq) and its newest-wins queue."""

    def __init__(self, session: Session, queue_frames: int, name: str) -> None:
        self.session = session
        self.queue: LatestQueue[tuple[int, float, tuple[Observation, ...]]] = LatestQueue(
            queue_frames
        )
        self.name = name
        self.sent = 0


class TruthPublisher:
    """Serve the true poses from ``poses_at(clock())`` to every subscriber at ``rate_hz``.

    Args:
        poses_at: the plant's true poses at a time of ``clock`` (called once per frame).
        host, port: where to listen (loopback only; port 0 picks a free one).
        rate_hz: frames per second (1 .. 2000).
        queue_frames: per-subscriber queue bound; beyond it the oldest frame is dropped.
        clock: the simulator's clock [s], stamped into ``capture_time_s`` (must be >= 0).
        max_subscribers: connections served at once.
        send_buffer_bytes, write_buffer_bytes: SO_SNDBUF and transport high-water mark per
            subscriber (small: a backlog of old truth is worthless).
        self_clocked: publish from an own task at ``rate_hz``; False: the owner calls
            :meth:`publish` (the daemon does it right after a control tick, in the slack
            before the next deadline, so the feed never delays a tick).
    """

    def __init__(
        self,
        poses_at: PosesAt,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_TRUTH_PORT,
        rate_hz: float = DEFAULT_TRUTH_RATE_HZ,
        queue_frames: int = 4,
        clock: Callable[[], float] = time.monotonic,
        max_subscribers: int = 8,
        send_buffer_bytes: int | None = 32 * 1024,
        write_buffer_bytes: int = 16 * 1024,
        self_clocked: bool = True,
    ) -> None:
        if not 1.0 <= rate_hz <= 2000.0:
            raise ValueError(f"rate_hz must be in [1, 2000], got {rate_hz}")
        self._poses_at = poses_at
        self.rate_hz = rate_hz
        self.queue_frames = queue_frames
        self._clock = clock
        self._server = StreamServer(
            "truth publisher",
            self._handle,
            host,
            port,
            max_connections=max_subscribers,
            send_buffer_bytes=send_buffer_bytes,
            write_buffer_bytes=write_buffer_bytes,
        )
        self._subscribers: set[_Subscriber] = set()
        self._task: asyncio.Task[None] | None = None
        self.self_clocked = self_clocked
        self.frames_published = 0
        self.poses_errors = 0

    @property
    def subscribers(self) -> int:
        """Subscribers past their handshake."""
        return len(self._subscribers)

    @property
    def frames_dropped(self) -> int:
        """Frames dropped from the queues of the subscribers connected now."""
        return sum(s.queue.dropped for s in self._subscribers)

    async def start(self) -> tuple[str, int]:
        """Listen and start publishing; returns the bound (host, port)."""
        address = await self._server.start()
        if self.self_clocked:
            self._task = asyncio.create_task(self._publish_loop(), name="truth-publisher")
        return address

    async def stop(self) -> None:
        """Stop publishing and close every subscriber."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        await self._server.stop()

    async def __aenter__(self) -> TruthPublisher:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.stop()

    def publish(self) -> None:
        """Sample the poses now and offer the frame to every subscriber (never blocks)."""
        now = self._clock()
        poses = self.sample(now)
        if poses is not None:
            self.publish_sampled(now, poses)

    def sample(self, time_s: float) -> tuple[Observation, ...] | None:
        """The poses at ``time_s`` for a frame (None: no subscriber, or ``poses_at`` failed).
        Safe in another thread than the event loop's (the card samples in its step)."""
        if not self._subscribers:
            return None
        try:
            return tuple(self._poses_at(time_s))
        except Exception:
            self.poses_errors += 1
            if self.poses_errors == 1:  # once with the traceback, then only counted
                log.exception("poses_at(%.3f) failed; such frames are skipped", time_s)
            return None

    def publish_sampled(self, time_s: float, poses: tuple[Observation, ...] | None) -> None:
        """Offer a frame of ``poses`` sampled at ``time_s`` to every subscriber (in the event
        loop's thread; never blocks)."""
        if poses is None:
            return
        frame = (self.frames_published, time_s, poses)
        self.frames_published += 1
        for subscriber in self._subscribers:
            subscriber.queue.put(frame)

    async def _publish_loop(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while True:
            self.publish()
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:  # fell behind (a stalled loop): do not burst to catch up
                deadline = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = Session("robot", 0, accept_roles={"vision"})
        messages = StreamMessages(reader)
        if not await server_handshake(messages, writer, session):
            return
        subscriber = _Subscriber(session, self.queue_frames, peer_name(writer))
        log.info("truth subscriber %s up", subscriber.name)
        self._subscribers.add(subscriber)
        try:
            await first_completed(
                self._write_loop(subscriber, writer), drain_input(messages, writer, session)
            )
        finally:
            self._subscribers.discard(subscriber)
            log.info(
                "truth subscriber %s gone (%d frames sent, %d dropped)",
                subscriber.name,
                subscriber.sent,
                subscriber.queue.dropped,
            )

    @staticmethod
    async def _write_loop(subscriber: _Subscriber, writer: asyncio.StreamWriter) -> None:
        while True:
            number, time_s, poses = await subscriber.queue.get()
            frame = VisionFrame(
                seq=subscriber.session.next_seq(),
                frame=number,
                capture_time_s=time_s,
                observations=list(poses),
            )
            writer.write(protocol.encode_frame(frame))
            subscriber.sent += 1
            await writer.drain()


# --- subscriber -------------------------------------------------------------------------------


class TruthSubscriber:
    """Client of a :class:`TruthPublisher`, keeping the newest frame (a :class:`TruthSource`).

    Connects, says Hello (role ``vision``), expects the publisher's Hello (role ``robot``),
    then reads frames. If the feed fails or closes it reconnects every ``reconnect_s`` until
    stopped. ``latest()`` returns the newest poses, or None when none arrived within
    ``stale_after_s`` (a stopped plant must not look like robots standing still).
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        stale_after_s: float = 0.5,
        reconnect_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.host = host
        self.port = port
        self.stale_after_s = stale_after_s
        self.reconnect_s = reconnect_s
        self._clock = clock
        self._task: asyncio.Task[None] | None = None
        self._poses: tuple[Observation, ...] | None = None
        self._received_at = -math.inf
        self.frames_received = 0
        self.connected = asyncio.Event()

    def latest(self, time_s: float = 0.0) -> Sequence[Observation] | None:
        """Newest true poses, or None when none arrived within ``stale_after_s``."""
        del time_s  # the feed's own freshness decides, not the caller's time base
        if self._clock() - self._received_at > self.stale_after_s:
            return None
        return self._poses

    async def start(self) -> None:
        """Start the connect-and-read task (returns at once; see ``connected``)."""
        self._task = asyncio.create_task(self._run(), name="truth-subscriber")

    async def stop(self) -> None:
        """Disconnect and stop reconnecting."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None

    async def _run(self) -> None:
        while True:
            try:
                await self._session()
            except (OSError, ProtocolError, TimeoutError, ConnectionError) as exc:
                log.warning("truth feed tcp://%s:%d: %s", self.host, self.port, exc)
            self.connected.clear()
            await asyncio.sleep(self.reconnect_s)

    async def _session(self) -> None:
        reader, writer = await asyncio.open_connection(self.host, self.port)
        try:
            session = Session("vision", 0, accept_roles={"robot"})
            messages = StreamMessages(reader)
            writer.write(protocol.encode_frame(session.hello()))
            async with asyncio.timeout(5.0):
                first = await messages.next()
            if first is None:
                raise ConnectionError("truth feed closed before its Hello")
            refusal = session.check_hello(first)
            if refusal is not None:
                raise ConnectionError(f"truth feed refused: {refusal.code}: {refusal.reason}")
            self.connected.set()
            log.info("truth feed tcp://%s:%d up", self.host, self.port)
            while True:
                message = await messages.next()
                if message is None:
                    raise ConnectionError("truth feed closed")
                if isinstance(message, VisionFrame):
                    self._poses = tuple(message.observations)
                    self._received_at = self._clock()
                    self.frames_received += 1
        finally:
            await close_writer(writer)
