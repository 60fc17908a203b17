"""The asyncio shell around :class:`~racbotd.daemon.core.RobotCore`: clock, sockets, systemd.

One event loop (uvloop where available) runs everything; the control tick is a synchronous
callback of the :class:`~racbotd.daemon.timer.PeriodicTimer` (timerfd, absolute deadlines),
so nothing else can start while a tick runs and a tick never waits for I/O. Messages are
handled synchronously in the reader task that decoded them: a Halt reaches the card in the
same callback (no queue hop, no tick boundary).

Start-up order (a bad step stops the start before anything moves):
  [auth] key file read -> backend opened -> control socket checked and bound -> links
  started -> ground-truth feed (sim) -> start-up objects frozen for the collector, PM QoS
  request -> card configured, counters latched -> timer started -> first tick ran ->
  READY=1 (sent from that tick).
Shutdown (SIGTERM/SIGINT or :meth:`Daemon.request_stop`): timer stopped -> PWM cleared and
outputs disabled -> STOPPING=1 -> links and control clients closed -> backend closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import gc
import logging
import math
import os
import random
import socket
import stat
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import protocol
from protocol import Error, Message, ProtocolError, Session, error_for
from racbotd import __version__
from racbotd.config import RacbotdConfig
from racbotd.daemon.backend import Backend, open_backend
from racbotd.daemon.core import (
    COMMAND_TYPES,
    RATE_LIMITED,
    UNEXPECTED_MESSAGE,
    CommandSource,
    RobotCore,
)
from racbotd.daemon.limits import ConnectionLimits
from racbotd.daemon.links import Backoff, ClientLink, LinkStats, parse_link_url
from racbotd.daemon.notify import Notifier
from racbotd.daemon.security import (
    check_control_directory,
    check_control_socket,
    exposure_warnings,
    load_auth_key,
)
from racbotd.daemon.streams import LatestQueue, StreamMessages, close_writer
from racbotd.daemon.timer import LoopSnapshot, PeriodicTimer, TickInfo
from racbotd.flight.recorder import FlightRecorder
from racbotd.flight.writer import RecordingWriter, default_directory
from racbotd.motion import Refused
from racbotd.paths import control_socket_path

__all__ = ["Daemon", "control_socket_path"]

log = logging.getLogger("racbotd")

CONTROL_QUEUE_FRAMES = 64
"""Frames queued towards one racbotctl client (newest wins beyond it)."""
STATUS_PERIOD_S = 1.0
LOOP_STATS_MAX_AGE_S = 0.5
"""Loop statistics are recomputed at most this often [s] (a snapshot sorts the window)."""
"""How often the systemd STATUS= line is refreshed [s]."""


@dataclass(eq=False)  # hashed by identity: kept in a set
class _ControlClient:
    """One racbotctl connection: its session and its bounded outgoing queue."""

    session: Session
    writer: asyncio.StreamWriter
    queue: LatestQueue[bytes] = field(default_factory=lambda: LatestQueue(CONTROL_QUEUE_FRAMES))
    limits: ConnectionLimits | None = None
    halt_generation: int = 0
    """The daemon's operator-halt generation this client has seen: when it connected, or
    of the Halt it sent. Only a client that has seen the latest Halt may release it."""


class Daemon:
    """racbotd: one robot's control service (see the module docstring for the order of things).

    Args:
        config: the validated configuration.
        notifier: systemd notification (default: from the environment).
        clock: the daemon's clock (CLOCK_MONOTONIC: the timer's and the links' clock).
    """

    def __init__(
        self,
        config: RacbotdConfig,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.clock = clock
        self.backend: Backend | None = None
        self.core: RobotCore | None = None
        self.timer: PeriodicTimer | None = None
        self.recording: RecordingWriter | None = None
        self.brain: ClientLink | None = None
        self.vision: ClientLink | None = None
        self.control_path = control_socket_path(config)
        self.ready = asyncio.Event()
        self.started_s = clock()
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._control_server: asyncio.AbstractServer | None = None
        self._control_clients: set[_ControlClient] = set()
        self._control_tasks: set[asyncio.Task[None]] = set()
        self.control_stats = LinkStats()
        """The control socket's counters over all its connections (bad frames, connects)."""
        self.control_refused = 0
        """Control connections refused: links.max_control_clients already connected."""
        self.rate_limited = 0
        """Messages refused with rate_limited, every connection (racbotd.daemon.limits)."""
        self._brain_limits: ConnectionLimits | None = None  # renewed on every brain connection
        self._watchdog_due_s = 0.0
        self._exceptions_at_watchdog = 0
        self._status_due_s = 0.0
        self._pm_qos_fd: int | None = None
        self._auth_key: bytes | None = None
        self.control_auth_failures = 0
        """Control-socket connections or frames that failed authentication (PROTOCOL.md §9)."""
        rate = config.telemetry.rate_hz
        self._telemetry_period_s = 1.0 / rate if rate > 0.0 else math.inf
        self._telemetry_due_s = math.inf if rate <= 0.0 else 0.0
        self._loop_stats_cache: tuple[float, protocol.LoopStats] | None = None
        self._loop_snapshot: LoopSnapshot | None = None  # the one behind the cache
        self._brain_scratch = Session("robot", config.robot.id, accept_roles=())
        self._halt_generation = 0  # operator Halts so far (see _ControlClient)
        self.halt_latency_us: int | None = None
        """Last Halt's stamp_s -> PWM cleared [us], when the stamp is on this host's clock."""
        truth_rate = config.recorder.truth_rate_hz
        self._truth_record_period_s = 1.0 / truth_rate if truth_rate > 0.0 else math.inf
        self._truth_record_due_s = 0.0

    # --- lifecycle ---------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask :meth:`run` to shut down (signal handlers call this)."""
        self._stop.set()

    async def run(self) -> int:
        """Start everything, serve until asked to stop, shut down safely; returns 0.

        Raises what prevents a start (an FpgaOpenError, a control socket in use) before
        the motors were ever enabled, after undoing what was already started.
        """
        try:
            await self._start()
            await self._stop.wait()
        finally:
            await self._shutdown()
        return 0

    async def _start(self) -> None:
        config = self.config
        # The key file first: a bad one (KeyFileError) stops the start before anything runs.
        self._auth_key = load_auth_key(config)
        for level, line in exposure_warnings(config):
            log.log(level, "%s", line)
        self.backend = backend = open_backend(config)
        log.info(
            "backend %s opened%s",
            backend.name,
            f" ({config.fpga.device_path})" if backend.name == "hostmot4" else "",
        )
        self.core = core = RobotCore(config, backend.driver)
        if config.recorder.enabled:
            self._start_recorder(core)
        await self._start_control_socket()
        links = config.links
        backoff = Backoff(
            initial_s=links.reconnect_initial_s,
            max_s=links.reconnect_max_s,
            jitter=links.reconnect_jitter,
        )
        common = {
            "robot_id": config.robot.id,
            "limits": config.protocol.codec_limits(),
            "hello_timeout_s": links.hello_timeout_s,
            "backoff": backoff,
            "send_queue_frames": links.send_queue_frames,
            "on_state": self._on_link_state,
            "frame_timeout_s": links.frame_timeout_s,
        }
        self.brain = ClientLink(
            "brain",
            parse_link_url(links.brain_url),
            accept_role="brain",
            on_message=self._on_brain_message,
            rng=random.Random(),
            auth_key=self._auth_key if config.auth.brain else None,
            **common,  # type: ignore[arg-type]
        )
        self.vision = ClientLink(
            "vision",
            parse_link_url(links.vision_url),
            accept_role="vision",
            on_message=self._on_vision_message,
            rng=random.Random(),
            **common,  # type: ignore[arg-type]
        )
        for link in (self.brain, self.vision):
            self._tasks.append(asyncio.create_task(link.run(), name=f"link-{link.name}"))
        await backend.start_truth()
        # Everything built so far (modules, models, configuration: ~90 000 objects) lives as
        # long as the process: a full collection scanning them takes 60-75 ms here, three
        # times the card's watchdog. Freezing moves them out of the collector's sight.
        gc.collect()
        gc.freeze()
        _release_free_heap()
        self._pm_qos_fd = _hold_cpu_dma_latency(config.scheduler.cpu_dma_latency_us)
        # The card is configured (watchdog armed) immediately before the first period starts.
        now = self.clock()
        backend.sync(now)
        core.start(now)
        self._drain_events()
        self.timer = PeriodicTimer(
            config.scheduler.rate_hz,
            self._on_tick,
            mechanism=config.scheduler.mechanism,
            on_error=self._on_timer_error,
            stats_capacity=config.scheduler.stats_window_ticks,
        )
        self.timer.start()
        log.info(
            "control loop at %.0f Hz (%s); brain %s, vision %s, control socket %s",
            self.timer.rate_hz,
            self.timer.mechanism,
            links.brain_url,
            links.vision_url,
            self.control_path,
        )
        async with asyncio.timeout(5.0):
            await self.ready.wait()
        log.info("ready")

    def _start_recorder(self, core: RobotCore) -> None:
        """The flight recorder: the core packs, a writer thread writes (raises OSError when
        the directory cannot be used: before anything else started)."""
        rec = self.config.recorder
        directory = rec.directory or default_directory()
        max_file = int(rec.max_file_mb * 2**20)
        recorder = FlightRecorder(
            self.config.model_dump(mode="json"),
            self.config.robot.id,
            max_file,
            created_unix_s=time.time(),
        )
        try:
            self.recording = RecordingWriter(
                directory,
                recorder.run_id,
                max_file_bytes=max_file,
                max_total_bytes=int(rec.max_total_mb * 2**20),
                max_pending_bytes=int(rec.max_pending_mb * 2**20),
            )
        except OSError as exc:
            raise OSError(
                exc.errno,
                f"recorder.directory {directory} cannot be used: {exc.strerror or exc} "
                "(set another, or recorder.enabled = false)",
            ) from None
        recorder.set_sink(self.recording.submit)
        core.recorder = recorder
        log.info("flight recorder: %s (run %s)", directory, recorder.run_id)

    async def _shutdown(self) -> None:
        if self.timer is not None:
            self.timer.stop()
        if self.core is not None:
            try:
                self.core.shutdown()
                log.info("PWM cleared, outputs disabled")
            except Exception:
                log.exception("fail-safe shutdown of the card failed")
        if self.recording is not None:
            if self.core is not None and self.core.recorder is not None:
                self.core.recorder.flush()
            self.recording.close()
            log.info(
                "flight recorder: %d bytes in %s",
                self.recording.stats.bytes_written,
                self.recording.current_path,
            )
        self.notifier.stopping()
        if self._pm_qos_fd is not None:
            os.close(self._pm_qos_fd)  # releases the PM QoS request
            self._pm_qos_fd = None
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self._stop_control_socket()
        if self.backend is not None:
            await self.backend.close()
        self.notifier.close()
        if self.core is not None:
            self._drain_events()
            c = self.core.counters
            log.info(
                "stopped: %d ticks, %d commands (%d refused), %d halts, %d faults",
                c.ticks,
                c.commands,
                c.refusals,
                c.halts,
                c.faults,
            )

    # --- the control tick ----------------------------------------------------------------------
    def _on_tick(self, info: TickInfo) -> None:
        core, backend = self.core, self.backend
        assert core is not None and backend is not None
        now = info.woke_s
        backend.sync(now)
        core.tick(now)
        if core.events:
            self._drain_events()
        if now >= self._truth_record_due_s and core.recorder is not None:
            self._record_truth(now)
        if not self.ready.is_set():
            # READY=1 from the first tick itself: the backend is open and the loop runs.
            self.ready.set()
            self.notifier.ready(self._status_line())
            self._status_due_s = now + STATUS_PERIOD_S
            return
        # After the actuation, at most one piece of periodic background work per tick: it
        # runs in the slack before the next deadline instead of at a random moment that
        # may collide with one (each costs tens to hundreds of microseconds).
        if now >= self._watchdog_due_s:
            self._watchdog(now)
        elif now >= self._telemetry_due_s:
            self._telemetry_due_s = max(self._telemetry_due_s + self._telemetry_period_s, now)
            self._send_telemetry(now)
        elif backend.truth_due(now):
            backend.publish_truth(now)

    def _record_truth(self, now: float) -> None:
        """The simulated robot's true pose into the recording (visualiser, scenario plots)."""
        self._truth_record_due_s = now + self._truth_record_period_s
        backend, core = self.backend, self.core
        if backend is None or backend.robot is None or core is None or core.recorder is None:
            self._truth_record_due_s = math.inf  # not a simulated robot: nothing to record
            return
        x, y, h = backend.robot.plant.pose()
        core.recorder.truth(now, x, y, h)

    def _watchdog(self, now: float) -> None:
        """WATCHDOG=1 only from a healthy loop: ticking, and no tick raised since the last."""
        core = self.core
        assert core is not None
        recording, recorder = self.recording, core.recorder
        if recording is not None and recorder is not None and recording.take_dropped():
            recorder.request_rotation()  # the file has a gap: the next one replays
        interval = self.notifier.watchdog_interval_s
        self._watchdog_due_s = now + (interval if interval is not None else STATUS_PERIOD_S)
        exceptions = core.counters.tick_exceptions
        healthy = exceptions == self._exceptions_at_watchdog and not core.card_dead
        self._exceptions_at_watchdog = exceptions
        if healthy and interval is not None:
            self.notifier.watchdog()
        if now >= self._status_due_s:
            self._status_due_s = now + STATUS_PERIOD_S
            self.notifier.status(self._status_line())

    def _on_timer_error(self, exc: BaseException) -> None:
        """The tick callback itself raised (the core never does): zero the motors, fault."""
        log.error("control loop stopped by %s: %s", type(exc).__name__, exc)
        if self.core is not None:
            self.core.external_fault(
                f"control loop stopped: {type(exc).__name__}: {exc}", self.clock()
            )
            self._drain_events()
        self.request_stop()

    def _drain_events(self) -> None:
        core = self.core
        assert core is not None
        while core.events:
            event = core.events.popleft()
            (log.error if event.startswith("FAULT") else log.info)("%s", event)

    # --- messages ------------------------------------------------------------------------------
    def _on_brain_message(self, message: Message, receive_s: float) -> None:
        assert self.brain is not None
        # ClientLink.send numbers every message with the connection's seq: the scratch
        # session only builds the replies.
        self._dispatch(
            message, "brain", receive_s, self._brain_scratch, self.brain.send, self._brain_limits
        )

    def _on_vision_message(self, message: Message, receive_s: float) -> None:
        core = self.core
        assert core is not None
        if isinstance(message, protocol.VisionFrame):
            core.vision_frame(message, receive_s)
        elif isinstance(message, protocol.Error):
            log.warning("vision says %s: %s", message.code, message.reason)

    def _dispatch(
        self,
        message: Message,
        source: CommandSource,
        receive_s: float,
        session: Session,
        send: Callable[[Message], object],
        limits: ConnectionLimits | None = None,
        client: _ControlClient | None = None,
    ) -> None:
        """Answer one message from a commander (the brain or a control client); ``limits``:
        that connection's rate limits (a message over them gets ``rate_limited``);
        ``client``: the control connection it came from."""
        core, backend = self.core, self.backend
        assert core is not None and backend is not None
        if limits is not None and (over := limits.refusal(message, receive_s)) is not None:
            self.rate_limited += 1
            if limits.limited == 1 or limits.limited % 1000 == 0:
                log.warning("%s: rate limited (%d so far): %s", source, limits.limited, over)
            send(session.error(RATE_LIMITED, over, in_reply_to=message.seq))
            return
        if isinstance(message, COMMAND_TYPES):
            now = self.clock()
            backend.sync(now)
            # An operator Halt is released only by the connection that sent it or by one
            # opened after it: not by the next repeat of another operator's stream.
            may_release = client is None or client.halt_generation == self._halt_generation
            result = core.command(message, source, now, may_release_halt=may_release)
            if client is not None and isinstance(message, protocol.Halt):
                self._halt_generation += 1
                client.halt_generation = self._halt_generation
            if core.events:
                self._drain_events()
            if isinstance(result, Refused):
                log.info(
                    "%s %s seq %d refused: %s: %s",
                    source,
                    message.type,
                    message.seq,
                    result.code,
                    result.reason,
                )
                send(session.error(result.code, result.reason, in_reply_to=message.seq))
            else:
                if isinstance(message, protocol.Halt):
                    # Sender's stamp to PWM cleared: meaningful when the sender shares this
                    # host's CLOCK_MONOTONIC (a bench, a local brain); kept when plausible.
                    latency_s = self.clock() - message.stamp_s
                    if 0.0 <= latency_s < 1.0:
                        self.halt_latency_us = round(latency_s * 1e6)
                    log.info("%s Halt seq %d: PWM cleared", source, message.seq)
                send(protocol.Ack(seq=session.next_seq(), in_reply_to=message.seq))
        elif isinstance(message, protocol.StatusRequest):
            send(self.status(session.next_seq(), message.seq))
        elif isinstance(message, protocol.Error):
            log.warning("%s says %s: %s", source, message.code, message.reason)
        elif isinstance(message, protocol.Ack):
            pass
        else:
            send(
                session.error(
                    UNEXPECTED_MESSAGE,
                    f"{message.type} is not taken on the {source} link",
                    in_reply_to=getattr(message, "seq", None),
                )
            )

    # --- reports -------------------------------------------------------------------------------
    def loop_stats(self, fresh: bool = False) -> protocol.LoopStats | None:
        """The control loop's statistics as the wire's LoopStats (None before the timer);
        at most LOOP_STATS_MAX_AGE_S old unless ``fresh`` (a Status always is)."""
        if self.timer is None:
            return None
        now = self.clock()
        cached = self._loop_stats_cache
        if not fresh and cached is not None and now - cached[0] < LOOP_STATS_MAX_AGE_S:
            return cached[1]
        snap = self.timer.stats.snapshot()  # percentiles over the window: ~0.6 ms
        self._loop_snapshot = snap

        def f(value: float) -> float:
            return value if value == value and value >= 0.0 else 0.0

        stats = protocol.LoopStats(
            rate_hz=f(snap.rate_hz),
            ticks=snap.ticks,
            overruns=snap.overruns,
            jitter_p50_us=f(snap.jitter_p50_us),
            jitter_p99_us=f(snap.jitter_p99_us),
            jitter_max_us=f(snap.jitter_max_us),
        )
        self._loop_stats_cache = (now, stats)
        return stats

    def link_states(self) -> dict[str, protocol.LinkState]:
        """State of every link, the control socket's as "up" while a client is connected."""
        states: dict[str, protocol.LinkState] = {}
        for link in (self.brain, self.vision):
            if link is not None:
                states[link.name] = link.state
        states["control"] = "up" if self._control_clients else "down"
        return states

    def status(self, seq: int, in_reply_to: int) -> protocol.Status:
        """The Status answering a StatusRequest."""
        core = self.core
        assert core is not None
        counters = {k: v for k, v in vars(core.counters).items() if isinstance(v, int)}
        loop = self.loop_stats(fresh=True)  # one snapshot (a sort of the window) per Status
        if self.timer is not None:
            counters["loop_overruns"] = self.timer.stats.overruns
            snap = self._loop_snapshot
            for name in ("tick_p50_us", "tick_p99_us", "tick_max_us"):
                value = getattr(snap, name)
                if math.isfinite(value):
                    counters[name] = round(value)
        est = core.estimator.status()
        if est.last_vision_age_s < 1e9:
            counters["vision_age_ms"] = round(est.last_vision_age_s * 1000.0)
        if self.halt_latency_us is not None:
            counters["halt_latency_us_last"] = self.halt_latency_us
        counters["vision_frames_accepted"] = est.frames_accepted
        counters["vision_frames_rejected"] = est.frames_rejected_outlier
        for link in (self.brain, self.vision):
            if link is not None:
                counters[f"{link.name}_connects"] = link.stats.connects
        counters.update(self._reliability_counters())
        brain_auth = self.brain.stats.auth_failures if self.brain is not None else 0
        counters["brain_auth_failures"] = brain_auth
        counters["control_auth_failures"] = self.control_auth_failures
        counters["auth_failures"] = brain_auth + self.control_auth_failures
        if self.recording is not None:
            for name, value in vars(self.recording.stats).items():
                counters[f"recorder_{name}"] = value
        return protocol.Status(
            seq=seq,
            in_reply_to=in_reply_to,
            daemon_version=__version__,
            uptime_s=max(self.clock() - self.started_s, 0.0),
            mode=core.mode,
            localised=est.localised,
            pose=core.pose_message(),
            links=self.link_states(),
            loop=loop,
            faults=core.faults + ([] if est.localised else [est.reason]),
            counters=counters,
            recording=self.recording.current_path if self.recording is not None else None,
        )

    def _reliability_counters(self) -> dict[str, int]:
        """Limits and rejected input, every link together (RELIABILITY.md)."""
        core = self.core
        assert core is not None
        streams = [self.control_stats] + [
            link.stats for link in (self.brain, self.vision) if link is not None
        ]
        est = core.estimator.status()
        return {
            "frames_rejected": sum(s.decode_errors for s in streams),
            "frames_too_large": sum(s.frames_too_large for s in streams),
            "frame_timeouts": sum(s.frame_timeouts for s in streams),
            "rate_limited": self.rate_limited,
            "control_connects": self.control_stats.connects,
            "control_refused": self.control_refused,
            "encoder_glitches": core.step.encoders.glitches,
            "vision_frames_dropped": est.frames_dropped_too_old
            + est.frames_dropped_future
            + est.frames_dropped_not_finite,
            "vision_clock_rejected": core.vision_clock.samples_rejected,
        }

    def _status_line(self) -> str:
        core = self.core
        if core is None:
            return "starting"
        links = " ".join(f"{k}={v}" for k, v in self.link_states().items())
        loop = self.loop_stats()
        timing = (
            f"loop {loop.rate_hz:.0f} Hz p99 {loop.jitter_p99_us:.0f} us, {loop.overruns} overruns"
            if loop is not None
            else "loop starting"
        )
        est = core.estimator.status().mode
        return f"{core.mode}; {timing}; {links}; estimator {est}"

    def _send_telemetry(self, now: float) -> None:
        """One Telemetry to the brain (if enabled) and to every control client."""
        core = self.core
        assert core is not None
        robot = self.backend.robot if self.backend is not None else None
        # The sim backend's true pose, for the visualiser (omitted off the field's bounds).
        truth = robot.plant.pose() if robot is not None else None
        telemetry = core.telemetry(0, now, self.loop_stats(), self.link_states(), truth)
        if telemetry is None:
            return
        brain = self.brain
        if self.config.telemetry.to_brain and brain is not None and brain.state == "up":
            brain.send(telemetry)
        for client in self._control_clients:
            message = telemetry.model_copy(update={"seq": client.session.next_seq()})
            client.queue.put(client.session.frame(message))

    def _on_link_state(self, name: str, state: protocol.LinkState) -> None:
        log.info("link %s %s", name, state)
        if name == "brain" and state == "up":  # rate limits are per connection
            self._brain_limits = ConnectionLimits(self.config.links, self.clock())

    # --- the control socket ------------------------------------------------------------------
    async def _start_control_socket(self) -> None:
        path = self.control_path
        with contextlib.suppress(FileNotFoundError):
            if stat.S_ISSOCK(os.lstat(path).st_mode):
                if _socket_in_use(path):
                    raise OSError(f"control socket {path} is in use: is racbotd already running?")
                os.unlink(path)
        directory = os.path.dirname(path) or "."
        os.makedirs(directory, exist_ok=True)
        for warning in check_control_directory(directory):  # InsecureControlSocket: refused
            log.warning("%s", warning)
        # Bound owner-only, then opened up to the configured mode: no moment when the
        # umask's mode lets others connect.
        umask = os.umask(0o177)
        try:
            self._control_server = await asyncio.start_unix_server(self._serve_control, path)
        finally:
            os.umask(umask)
        os.chmod(path, self.config.links.control_socket_mode)
        check_control_socket(path, self.config.links.control_socket_mode)

    async def _stop_control_socket(self) -> None:
        server = self._control_server
        if server is None:
            return
        server.close()
        for task in list(self._control_tasks):
            task.cancel()
        if self._control_tasks:
            await asyncio.wait(self._control_tasks, timeout=2.0)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(2.0):
                await server.wait_closed()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.control_path)
        self._control_server = None

    async def _serve_control(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None
        # Connections still in their handshake count too: otherwise any number of them could
        # sit there for hello_timeout_s each (tasks, file descriptors).
        if len(self._control_tasks) >= self.config.links.max_control_clients:
            self.control_refused += 1
            if self.control_refused == 1 or self.control_refused % 1000 == 0:
                log.warning(
                    "control socket: refusing a client: %d connections already (%d refused)",
                    len(self._control_tasks),
                    self.control_refused,
                )
            writer.transport.abort()
            return
        self._control_tasks.add(task)
        self.control_stats.connects += 1
        key = self._auth_key if self.config.auth.control else None
        session = Session("robot", self.config.robot.id, accept_roles=("control",), key=key)
        messages = StreamMessages(
            reader,
            self.config.protocol.codec_limits(),
            session,
            frame_timeout_s=self.config.links.frame_timeout_s,
        )
        limits = ConnectionLimits(self.config.links, self.clock())
        client = _ControlClient(
            session, writer, limits=limits, halt_generation=self._halt_generation
        )
        writer_task: asyncio.Task[None] | None = None
        try:
            writer.write(session.frame(session.hello()))
            if not await self._control_handshake(messages, writer, session):
                return
            self._control_clients.add(client)
            log.info("control client connected (%d)", len(self._control_clients))
            writer_task = asyncio.create_task(self._control_writer(client))

            def send(message: Message) -> None:
                client.queue.put(session.frame(message))

            while True:
                try:
                    message = await messages.next()
                except ProtocolError as exc:
                    self._count_control_auth(exc)
                    self.control_stats.bad_frame(exc)
                    send(error_for(session, exc))
                    if exc.fatal:
                        break
                    continue
                if message is None:
                    break
                self.control_stats.frames_in += 1
                self._dispatch(
                    message, "control", self.clock(), session, send, client.limits, client
                )
        except (asyncio.CancelledError, ConnectionError):
            pass
        except Exception:
            log.exception("control client failed")
        finally:
            if writer_task is not None:
                await _flush_then_cancel(writer_task, client)
            if client in self._control_clients:
                self._control_clients.discard(client)
                log.info("control client disconnected (%d)", len(self._control_clients))
            self._control_tasks.discard(task)
            await close_writer(writer)

    async def _control_handshake(
        self, messages: StreamMessages, writer: asyncio.StreamWriter, session: Session
    ) -> bool:
        timeout_s = self.config.links.hello_timeout_s
        error: Error | None
        try:
            async with asyncio.timeout(timeout_s):
                first = await messages.next()
        except TimeoutError:
            error = session.error("hello_expected", f"no Hello within {timeout_s:g} s")
        except ProtocolError as exc:
            self._count_control_auth(exc)
            self.control_stats.bad_frame(exc)
            error = error_for(session, exc)
        else:
            if first is None:
                return False
            error = session.check_hello(first)
        if error is None:
            return True
        log.info("control socket: refusing a client: %s: %s", error.code, error.reason)
        writer.write(session.frame(error))  # untagged: the client may not have the key
        with contextlib.suppress(TimeoutError, OSError):
            async with asyncio.timeout(1.0):
                await writer.drain()
        return False

    def _count_control_auth(self, exc: ProtocolError) -> None:
        if isinstance(exc, protocol.AuthError):
            self.control_auth_failures += 1
            log.warning("control socket: authentication failed: %s", exc)

    async def _control_writer(self, client: _ControlClient) -> None:
        writer = client.writer
        while True:
            frame = await client.queue.get()
            # Everything queued in one write: a burst of replies (a peer's burst of bad
            # frames, each answered) costs one system call, not one each.
            writer.write(b"".join((frame, *client.queue.take_all())))
            await writer.drain()


async def _flush_then_cancel(task: asyncio.Task[None], client: _ControlClient) -> None:
    """Give the writer a moment to send what is queued (the last Ack), then stop it."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(0.5):
            while len(client.queue) and not task.done():
                await asyncio.sleep(0.005)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


def _hold_cpu_dma_latency(latency_us: int, path: str = CPU_DMA_LATENCY_PATH) -> int | None:
    """Ask the kernel (PM QoS) to keep CPU wake-up latency under ``latency_us``; the request
    lives as long as the returned descriptor stays open. None: not requested or refused
    (logged once: the daemon runs on, with slower wake-ups)."""
    if latency_us < 0:
        return None
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        log.info(
            "no PM QoS request (%s: %s): CPU idle states add to the wake-up latency",
            path,
            exc.strerror or exc,
        )
        return None
    try:
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        os.close(fd)
        log.info("no PM QoS request (%s: %s)", path, exc.strerror or exc)
        return None
    log.info("holding %s at %d us (CPUs kept out of deep idle states)", path, latency_us)
    return fd


def _release_free_heap() -> None:
    """Give the heap pages freed by start-up (import-time garbage) back to the OS (glibc's
    malloc_trim; about 1 MiB of RSS here). A no-op where there is no glibc."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).malloc_trim(0)  # the process's own symbols: libc's on Linux


def _socket_in_use(path: str) -> bool:
    """True when something accepts connections on the Unix socket ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except OSError:
        return False
    finally:
        probe.close()
    return True
