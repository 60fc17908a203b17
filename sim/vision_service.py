"""Fake vision service: photographs a truth source and serves noisy, late, lossy VisionFrames.

Two halves, as everywhere in this project:

- :class:`Camera` (sans-IO, time as an argument): the frame schedule (``rate_hz``), blackout
  windows, one latency (+ uniform jitter) per frame, and per robot a seeded
  :class:`~sim.vision_model.VisionModel` for what happens to that robot in a frame: Gaussian
  noise on x, y, heading, missed detection (``drop_probability``) and outliers (a pose jump
  of ``outlier_magnitude_m``). Latency lives at the frame level, not per robot, because one
  camera frame reaches the network as one message: robots seen together arrive together.
- :class:`VisionService` (asyncio): the clock, the truth source, and the two transports of
  PROTOCOL.md §1: TCP (each client: Hello exchange, the client must be role ``robot``, then a
  stream of frames) and UDP (§6: a client's Hello datagram subscribes its address, answered by
  our Hello; frames go to it until 3 s pass without a Hello; at most ``max_udp_subscribers``).

Clocks. *Service time* starts at 0 when the service starts; blackout windows and the camera's
schedule use it. ``capture_time_s`` on the wire is the vision *host's* clock:
``time.monotonic() + clock_offset_s``, so a robot on the same machine sees a constant offset to
estimate. ``capture_time_s`` is the instant the truth was sampled for the frame.

Bounds: each TCP client has a queue of ``tcp_queue_frames`` frames (newest wins, drops
counted), a small transport write buffer and SO_SNDBUF, so a client that stops reading costs
a few kilobytes and always gets recent frames when it resumes; UDP sends are skipped (and
counted) while the socket's buffer is over ``udp_buffer_limit_bytes``.
"""

from __future__ import annotations

import asyncio
import heapq
import logging
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Literal

import protocol
from protocol import (
    Hello,
    LinkUrl,
    Observation,
    ProtocolError,
    Session,
    SubscriptionTable,
    VisionFrame,
)
from protocol._codec import datagram_payload, frame_of
from protocol._messages import MAX_SEQ
from protocol._stream_auth import StreamPublisher
from racbotd.daemon.netopts import join_multicast_group, multicast_sender
from sim._link import (
    LatestQueue,
    StreamMessages,
    StreamServer,
    drain_input,
    first_completed,
    peer_name,
    server_handshake,
)
from sim.truth import TruthSource
from sim.vision_model import VisionModel

__all__ = [
    "DEFAULT_VISION_PORT",
    "Camera",
    "CameraFrame",
    "VisionService",
    "VisionSettings",
    "VisionStats",
]

log = logging.getLogger("sim.vision")

DEFAULT_VISION_PORT = 7411
"""Fixed default port of the vision service, TCP and UDP alike (brain 7410, truth 7412)."""
MAX_OBSERVATIONS = 64
"""Protocol bound on the observations of one VisionFrame."""
MAX_COORD_M = 100.0
"""Protocol bound on a position; a noisy or jumped pose is clamped into it."""
_ROBOT_SEED_STRIDE = 1009
"""Per-robot seed = seed * stride + robot_id + 1 (ids < 256 < stride: no two robots share)."""


@dataclass(frozen=True)
class VisionSettings:
    """How the fake camera sees. Times in seconds of service time; SI units."""

    rate_hz: float = 60.0
    """Frames per second."""
    position_std_m: float = 0.003
    """Std of the Gaussian noise on x and on y."""
    heading_std_rad: float = math.radians(1.5)
    """Std of the Gaussian noise on the heading."""
    latency_s: float = 0.08
    """Exposure to send, fixed part."""
    latency_jitter_s: float = 0.0
    """Plus a uniform draw in [0, jitter] per frame (frames may overtake each other)."""
    drop_probability: float = 0.0
    """Per robot and frame: the robot is not detected (absent from the frame)."""
    blackouts: tuple[tuple[float, float], ...] = ()
    """Windows [start, end) of service time in which the camera produces no frame at all."""
    outlier_probability: float = 0.0
    """Per detection: the pose jumps by ``outlier_magnitude_m`` in a random direction."""
    outlier_magnitude_m: float = 0.5
    clock_offset_s: float = 0.0
    """Vision host clock minus the monotonic clock (what the robot's estimator must find)."""
    seed: int = 1
    robot_ids: tuple[int, ...] | None = None
    """Robots reported (others in the truth are ignored); None: every robot of the truth."""

    def __post_init__(self) -> None:
        problems = []
        if not 1.0 <= self.rate_hz <= 1000.0:
            problems.append(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        for name in ("position_std_m", "heading_std_rad", "outlier_magnitude_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 10.0):
                problems.append(f"{name} must be in [0, 10], got {value}")
        latencies = (self.latency_s, self.latency_jitter_s)
        if min(latencies) < 0.0 or sum(latencies) > 2.0 or not math.isfinite(sum(latencies)):
            problems.append("latency_s and latency_jitter_s must be >= 0 with a sum <= 2 s")
        for name in ("drop_probability", "outlier_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"{name} must be in [0, 1], got {getattr(self, name)}")
        for start, end in self.blackouts:
            if not 0.0 <= start < end:
                problems.append(f"blackout [{start}, {end}) must have 0 <= start < end")
        if not math.isfinite(self.clock_offset_s):
            problems.append("clock_offset_s must be finite")
        if self.robot_ids is not None and not all(0 <= r <= 255 for r in self.robot_ids):
            problems.append("robot ids must be in [0, 255]")
        if problems:
            raise ValueError("; ".join(problems))


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One frame the camera took: number, capture and arrival (service time), what it saw."""

    frame: int
    capture_s: float
    arrival_s: float
    observations: tuple[Observation, ...]
    outliers: int = 0


@dataclass
class CameraCounters:
    """What the camera did so far (all counts)."""

    frames_scheduled: int = 0
    frames_taken: int = 0
    frames_blacked_out: int = 0
    frames_without_truth: int = 0
    frames_skipped_late: int = 0
    observations: int = 0
    detections_missed: int = 0
    outliers: int = 0


class Camera:
    """Sans-IO camera (see module docstring). Call :meth:`step` with the service time.

    Frame k is due at ``k / rate_hz``; a frame taken late is stamped with the time it was
    really taken (its truth was sampled then). When a caller falls more than one period
    behind, the missed frames are skipped (counted), not taken in a burst. Frame numbers
    count every scheduled frame, so blacked-out or skipped frames leave gaps, as a real
    camera's counter would.
    """

    def __init__(self, settings: VisionSettings) -> None:
        self.settings = settings
        self.period_s = 1.0 / settings.rate_hz
        self.counters = CameraCounters()
        self._rng = random.Random(settings.seed * _ROBOT_SEED_STRIDE)
        self._models: dict[int, VisionModel] = {}
        self._next_frame = 0
        self._pending: list[tuple[float, int, CameraFrame]] = []

    def next_event_s(self) -> float:
        """Service time of the next thing to do: a capture or an arrival."""
        next_capture = self._next_frame * self.period_s
        if self._pending:
            return min(next_capture, self._pending[0][0])
        return next_capture

    @property
    def pending(self) -> int:
        """Frames taken and not yet arrived (bounded by (latency + jitter) * rate + 1)."""
        return len(self._pending)

    def step(
        self, now_s: float, truth: Callable[[float], Sequence[Observation] | None]
    ) -> list[CameraFrame]:
        """Take the frame due by ``now_s`` (sampling ``truth(now_s)``); return arrived frames.

        Returned frames are in arrival order, each with ``arrival_s <= now_s``.
        """
        counters = self.counters
        due = self._next_frame * self.period_s
        if due <= now_s:
            behind = int((now_s - due) / self.period_s)  # whole periods missed
            counters.frames_scheduled += behind + 1
            counters.frames_skipped_late += behind
            number = self._next_frame + behind
            self._next_frame = number + 1
            self._take(number, now_s, truth)
        arrived = []
        while self._pending and self._pending[0][0] <= now_s:
            arrived.append(heapq.heappop(self._pending)[2])
        return arrived

    def _take(
        self, number: int, now_s: float, truth: Callable[[float], Sequence[Observation] | None]
    ) -> None:
        settings = self.settings
        counters = self.counters
        if any(start <= now_s < end for start, end in settings.blackouts):
            counters.frames_blacked_out += 1
            return
        poses = truth(now_s)
        if poses is None:
            counters.frames_without_truth += 1
            return
        observations = []
        outliers = 0
        for pose in poses:
            if settings.robot_ids is not None and pose.robot_id not in settings.robot_ids:
                continue
            if len(observations) == MAX_OBSERVATIONS:
                break
            seen = self._model(pose.robot_id).measure(now_s, pose.x_m, pose.y_m, pose.heading_rad)
            if seen is None:
                counters.detections_missed += 1
                continue
            outliers += seen.outlier
            observations.append(
                Observation(
                    robot_id=pose.robot_id,
                    x_m=min(MAX_COORD_M, max(-MAX_COORD_M, seen.x_m)),
                    y_m=min(MAX_COORD_M, max(-MAX_COORD_M, seen.y_m)),
                    heading_rad=seen.h_rad,
                )
            )
        latency = settings.latency_s
        if settings.latency_jitter_s > 0.0:
            latency += self._rng.uniform(0.0, settings.latency_jitter_s)
        frame = CameraFrame(number, now_s, now_s + latency, tuple(observations), outliers)
        heapq.heappush(self._pending, (frame.arrival_s, number, frame))
        counters.frames_taken += 1
        counters.observations += len(observations)
        counters.outliers += outliers

    def _model(self, robot_id: int) -> VisionModel:
        model = self._models.get(robot_id)
        if model is None:
            s = self.settings
            model = VisionModel(
                seed=s.seed * _ROBOT_SEED_STRIDE + robot_id + 1,
                position_std_m=s.position_std_m,
                heading_std_rad=s.heading_std_rad,
                latency_s=0.0,  # the camera owns latency and schedule (module docstring)
                frame_period_s=self.period_s,
                drop_probability=s.drop_probability,
                outlier_probability=s.outlier_probability,
                outlier_magnitude_m=s.outlier_magnitude_m,
            )
            self._models[robot_id] = model
        return model


# --- the service ------------------------------------------------------------------------------


@dataclass
class VisionStats:
    """A snapshot of the service's counters (``camera`` holds the camera's own)."""

    tcp_clients: int = 0
    tcp_frames_sent: int = 0
    tcp_frames_dropped: int = 0
    tcp_refused: int = 0
    udp_subscribers: int = 0
    udp_frames_sent: int = 0
    udp_frames_dropped: int = 0
    udp_subscribed: int = 0
    udp_expired: int = 0
    udp_refused_full: int = 0
    udp_bad_datagrams: int = 0
    udp_ignored: int = 0
    camera: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        """Plain dict (for ``--json``)."""
        return asdict(self)


class _TcpClient:
    """One TCP client past its handshake."""

    def __init__(self, session: Session, queue_frames: int, writer: asyncio.StreamWriter) -> None:
        self.session = session
        self.queue: LatestQueue[CameraFrame] = LatestQueue(queue_frames)
        self.writer = writer
        self.name = peer_name(writer)
        self.sent = 0

    def snapshot(self) -> dict[str, object]:
        """Name, frames sent, dropped, queued, bytes in the transport's write buffer."""
        return {
            "name": self.name,
            "sent": self.sent,
            "dropped": self.queue.dropped,
            "queued": len(self.queue),
            "write_buffer_bytes": self.writer.transport.get_write_buffer_size(),
        }


class _Datagrams(asyncio.DatagramProtocol):
    """Thin UDP transport: every datagram goes to the service's sans-IO handling."""

    def __init__(self, service: VisionService) -> None:
        self._service = service

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._service._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("udp error: %s", exc)


class VisionService:
    """Serve a :class:`Camera`'s frames over TCP and UDP (see module docstring).

    Args:
        truth: what the camera photographs (:class:`~sim.truth.ScriptedTruth` or
            :class:`~sim.truth.TruthSubscriber`); asked for poses at the service time.
        settings: the camera model.
        host: address to listen on, both sockets (default loopback; the network rule of the
            project's tests: loopback, or a network namespace the test made).
        tcp_port, udp_port: 0 picks a free port; None disables that transport.
        key: pre-shared key: TCP clients must authenticate (PROTOCOL.md §9), and UDP frames
            are tagged with the stream key (answers to Hellos bound to the robot's nonce).
        multicast_group: publish UDP frames to this group (at ``udp_port``) for the whole
            team, whoever subscribed; robots' Hellos sent to the group are still answered.
        multicast_interface: interface (name or IPv4 address) to join and send on.
        output_format: ``racbot`` (VisionFrame) or ``ssl_vision`` (SSL_WrapperPacket
            detection datagrams, as RoboCup's SSL-Vision publishes them: to a multicast group,
            no Hello, no key; every robot reported in ``ssl_team_color``).
        hello_robot_id: ``robot_id`` of our TCP Hello (vision serves every robot; the id is
            nominal). Our UDP Hello echoes the subscriber's id.
        tcp_queue_frames: per TCP client queue bound (newest wins).
        max_tcp_clients, max_udp_subscribers: connection and subscription bounds.
        udp_timeout_s: silence after which a UDP subscriber is forgotten (3 s by the spec).
        send_buffer_bytes, write_buffer_bytes: SO_SNDBUF and transport high-water mark of a
            TCP client socket (small: stale frames are worthless).
        udp_buffer_limit_bytes: UDP frames are skipped while the socket's buffer exceeds it.
    """

    def __init__(
        self,
        truth: TruthSource,
        settings: VisionSettings | None = None,
        *,
        host: str = "127.0.0.1",
        tcp_port: int | None = DEFAULT_VISION_PORT,
        udp_port: int | None = DEFAULT_VISION_PORT,
        hello_robot_id: int = 0,
        tcp_queue_frames: int = 8,
        max_tcp_clients: int = 16,
        max_udp_subscribers: int = 16,
        udp_timeout_s: float = 3.0,
        send_buffer_bytes: int | None = 32 * 1024,
        write_buffer_bytes: int = 16 * 1024,
        udp_buffer_limit_bytes: int = 64 * 1024,
        key: bytes | None = None,
        multicast_group: str | None = None,
        multicast_interface: str = "",
        output_format: Literal["racbot", "ssl_vision"] = "racbot",
        ssl_team_color: Literal["yellow", "blue"] = "yellow",
    ) -> None:
        if output_format == "ssl_vision" and (multicast_group is None or key is not None):
            raise ValueError("ssl_vision output needs a multicast group and no key")
        self.settings = settings if settings is not None else VisionSettings()
        self.camera = Camera(self.settings)
        if multicast_group is not None:
            multicast_group = protocol.multicast_group(multicast_group, field="multicast_group")
        if multicast_group is not None and udp_port in (None, 0):
            raise ValueError("a multicast group needs a fixed udp_port (the robots join it)")
        self.host = host
        self.key = key
        self.multicast_group = multicast_group
        self.multicast_interface = multicast_interface
        self._publisher = StreamPublisher(key) if key is not None else None
        self._udp_seq = 0
        self.output_format = output_format
        self.ssl_team_color = ssl_team_color
        self._truth = truth
        self._tcp_port = tcp_port
        self._udp_port = udp_port
        self.hello_robot_id = hello_robot_id
        self.tcp_queue_frames = tcp_queue_frames
        self.udp_buffer_limit_bytes = udp_buffer_limit_bytes
        self._tcp = StreamServer(
            "vision",
            self._handle_tcp,
            host,
            tcp_port or 0,
            max_connections=max_tcp_clients,
            send_buffer_bytes=send_buffer_bytes,
            write_buffer_bytes=write_buffer_bytes,
        )
        self._tcp_clients: set[_TcpClient] = set()
        self._udp_table = SubscriptionTable(udp_timeout_s, max_udp_subscribers)
        self._udp: asyncio.DatagramTransport | None = None
        self._udp_group: asyncio.DatagramTransport | None = None  # multicast: robots' Hellos
        self._task: asyncio.Task[None] | None = None
        self._stats = VisionStats()
        self._dropped_by_gone_clients = 0
        self._hello_refusals = 0
        self.start_monotonic_s = time.monotonic()
        self.tcp_address: tuple[str, int] | None = None
        self.udp_address: tuple[str, int] | None = None

    # clocks

    def service_time(self) -> float:
        """Seconds since the service started (the camera's and the blackouts' time)."""
        return time.monotonic() - self.start_monotonic_s

    def host_clock(self, service_time_s: float) -> float:
        """The vision host's clock at a service time (what ``capture_time_s`` carries)."""
        return self.start_monotonic_s + service_time_s + self.settings.clock_offset_s

    # lifecycle

    async def start(self) -> None:
        """Bind the enabled sockets and start the camera; sets ``tcp_address``/``udp_address``."""
        self.start_monotonic_s = time.monotonic()
        if self.start_monotonic_s + self.settings.clock_offset_s < 0.0:
            raise ValueError("clock_offset_s would make capture times negative")
        if self._tcp_port is not None:
            self.tcp_address = await self._tcp.start()
        if self._udp_port is not None:
            await self._start_udp(self._udp_port)
        self._task = asyncio.create_task(self._camera_loop(), name="vision-camera")

    async def _start_udp(self, port: int) -> None:
        loop = asyncio.get_running_loop()
        group = self.multicast_group
        if group is None:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Datagrams(self), local_addr=(self.host, port)
            )
            self._udp = transport
            port = transport.get_extra_info("sockname")[1]
            self.udp_address = (self.host, port)
            log.info("vision listening on %s", LinkUrl("udp", self.host, port))
            return
        joined = join_multicast_group(group, port, self.multicast_interface)
        self._udp_group, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self), sock=joined
        )
        sender = multicast_sender(group, self.multicast_interface)
        self._udp, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), sock=sender)
        self.udp_address = (group, port)
        log.info("vision publishing to the group %s", LinkUrl("udp", group, port))

    async def stop(self) -> None:
        """Stop the camera, close every connection and both sockets."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        if self._tcp_port is not None:
            await self._tcp.stop()
        for transport in (self._udp, self._udp_group):
            if transport is not None:
                transport.close()
        self._udp = self._udp_group = None

    async def __aenter__(self) -> VisionService:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.stop()

    # introspection

    def stats(self) -> VisionStats:
        """Current counters."""
        s = self._stats
        s.tcp_clients = len(self._tcp_clients)
        s.tcp_refused = self._tcp.refused + self._hello_refusals
        s.tcp_frames_dropped = self._dropped_by_gone_clients + sum(
            c.queue.dropped for c in self._tcp_clients
        )
        s.udp_subscribers = len(self._udp_table)
        s.camera = asdict(self.camera.counters)
        return VisionStats(**asdict(s))

    def tcp_clients(self) -> list[dict[str, object]]:
        """Per connected TCP client: name, sent, dropped, queued, write buffer bytes."""
        return [client.snapshot() for client in self._tcp_clients]

    # camera

    async def _camera_loop(self) -> None:
        camera = self.camera
        while True:
            now = self.service_time()
            for frame in camera.step(now, self._truth.latest):
                self._broadcast(frame, now)
            delay = camera.next_event_s() - self.service_time()
            await asyncio.sleep(max(0.0, delay))

    def _broadcast(self, frame: CameraFrame, now_s: float) -> None:
        for client in self._tcp_clients:
            client.queue.put(frame)
        if self._udp is None:
            return
        for address in self._udp_table.expire(now_s):
            self._stats.udp_expired += 1
            log.info(
                "udp subscriber %s:%d expired (no Hello for %g s)",
                *address[:2],
                self._udp_table.timeout_s,
            )
        group = self.multicast_group
        destinations = self._udp_table.active() if group is None else [self.udp_address]
        if not destinations:
            return
        if self._udp.get_write_buffer_size() > self.udp_buffer_limit_bytes:
            self._stats.udp_frames_dropped += len(destinations)
            return
        if self.output_format == "ssl_vision":
            datagram = self._ssl_datagram(frame)
        else:
            datagram = self._udp_datagram(self._wire_frame(frame, self._next_udp_seq()))
        for address in destinations:
            self._udp.sendto(datagram, address)
            self._stats.udp_frames_sent += 1

    def _next_udp_seq(self) -> int:
        """The stream's seq: one count for every UDP subscriber (and the group) together."""
        seq = self._udp_seq
        self._udp_seq = (seq + 1) % (MAX_SEQ + 1)
        return seq

    def _ssl_datagram(self, frame: CameraFrame) -> bytes:
        """The frame as an SSL-Vision detection packet (one camera, mm and rad)."""
        from protocol.ssl_vision import encode_detection

        return encode_detection(
            frame.observations,
            team_color=self.ssl_team_color,
            camera_id=0,
            frame_number=frame.frame,
            t_capture=self.host_clock(frame.capture_s),
        )

    def _udp_datagram(self, message: VisionFrame) -> bytes:
        """A frame of the stream, tagged with the stream key when authenticated."""
        if self._publisher is None:
            return protocol.encode_frame(message)
        return frame_of(self._publisher.seal(protocol.encode_payload(message)))

    def _wire_frame(self, frame: CameraFrame, seq: int) -> VisionFrame:
        return VisionFrame(
            seq=seq,
            frame=frame.frame,
            capture_time_s=self.host_clock(frame.capture_s),
            observations=list(frame.observations),
        )

    # TCP

    async def _handle_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = Session("vision", self.hello_robot_id, accept_roles={"robot"}, key=self.key)
        messages = StreamMessages(reader, session=session)
        if not await server_handshake(messages, writer, session):
            self._hello_refusals += 1
            return
        client = _TcpClient(session, self.tcp_queue_frames, writer)
        robot_id = session.peer.robot_id if session.peer is not None else -1
        log.info("vision tcp client %s up (robot %d)", client.name, robot_id)
        self._tcp_clients.add(client)
        try:
            await first_completed(
                self._tcp_write_loop(client), drain_input(messages, writer, session)
            )
        finally:
            self._tcp_clients.discard(client)
            self._dropped_by_gone_clients += client.queue.dropped
            log.info(
                "vision tcp client %s gone (%d frames sent, %d dropped)",
                client.name,
                client.sent,
                client.queue.dropped,
            )

    async def _tcp_write_loop(self, client: _TcpClient) -> None:
        while True:
            frame = await client.queue.get()
            message = self._wire_frame(frame, client.session.next_seq())
            client.writer.write(client.session.frame(message))
            client.sent += 1
            self._stats.tcp_frames_sent += 1
            await client.writer.drain()

    # UDP (sans-IO decisions in SubscriptionTable; this only decodes and answers)

    def _on_datagram(self, data: bytes, address: tuple[str, int]) -> None:
        publisher = self._publisher
        try:
            payload = datagram_payload(data)
            if publisher is not None:
                payload = memoryview(publisher.open_hello(payload))
            message = protocol.decode_payload(payload)
        except ProtocolError as exc:  # PROTOCOL.md §7: on UDP nothing is answered
            self._stats.udp_bad_datagrams += 1
            log.debug("bad datagram from %s: %s", address, exc)
            return
        if not isinstance(message, Hello) or message.role != "robot":
            self._stats.udp_ignored += 1
            return
        verdict = self._udp_table.hello(address, self.service_time())
        if verdict == "refused":
            self._stats.udp_refused_full += 1
            return
        if verdict == "new":
            self._stats.udp_subscribed += 1
            log.info("udp subscriber %s:%d (robot %d)", address[0], address[1], message.robot_id)
        answer = Hello(
            seq=self._next_udp_seq(),
            version=protocol.PROTOCOL_VERSION,
            role="vision",
            robot_id=message.robot_id,
            auth=publisher.nonce if publisher is not None else None,
        )
        assert self._udp is not None
        if publisher is None:
            datagram = protocol.encode_frame(answer)
        elif message.auth is None:
            self._stats.udp_bad_datagrams += 1
            return
        else:
            try:
                datagram = frame_of(
                    publisher.seal_answer(protocol.encode_payload(answer), message.auth)
                )
            except ProtocolError as exc:  # a nonce of the wrong size
                self._stats.udp_bad_datagrams += 1
                log.debug("bad Hello from %s: %s", address, exc)
                return
        self._udp.sendto(datagram, address)
