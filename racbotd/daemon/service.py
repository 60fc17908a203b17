"""The asyncio shell of racbotd's soft side, and the supervisor of its control loop.

racbotd is two processes (DAEMON.md, "Shape"): this one (asyncio, uvloop)
runs the links, the codec, the control socket, Telemetry and Status, the flight recorder,
the planner and the EKF around a :class:`~racbotd.daemon.core.SoftCore`; the control loop
(:mod:`racbotd.realtime`) runs the 1 kHz tick in a process of its own, started and watched
by :class:`~racbotd.daemon.hard.ControlLoop`. They exchange bounded records over a socket
pair: tick records and events in, plans, corrections, kicks and Halts out.

Message handlers are synchronous: a Halt is sent to the control loop in the callback that
decoded it (the control loop clears the PWM when it reads it, between ticks). A
setTrajectory with many waypoints is compiled one segment at a time between other
callbacks (:class:`_Commands`), so a Halt behind it still acts at once.

Start-up order (a bad step stops the start before anything moves):
  [auth] key file read -> control socket checked and bound -> the card's window mapped (the
  robot's card, or the simulated card's file, which must be running) -> links started
  -> start-up objects frozen for the collector -> control loop started (it configures the
  card and ticks) -> first tick record -> READY=1.
Shutdown (SIGTERM/SIGINT or :meth:`Daemon.request_stop`): the control loop stops (PWM
cleared, outputs disabled, its process exits) -> STOPPING=1 -> links and control clients
closed -> window unmapped. If the control loop's process dies on its own, the soft side
clears the PWM through its own mapping of the card and exits with status 1 (systemd
restarts the service).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import ctypes
import gc
import logging
import math
import os
import random
import socket
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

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
    SoftCore,
)
from racbotd.daemon.hard import ControlLoop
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
from racbotd.daemon.timer import LoopSnapshot, LoopStatistics
from racbotd.flight.recorder import FlightRecorder
from racbotd.flight.writer import RecordingWriter, default_directory
from racbotd.motion import PlanJob, Refused
from racbotd.paths import control_socket_path
from racbotd.realtime.records import TickRecord

__all__ = ["Daemon", "control_socket_path"]

log = logging.getLogger("racbotd")

CONTROL_QUEUE_FRAMES = 64
"""Frames queued towards one racbotctl client (beyond it Telemetry goes first, then the
oldest answers: ClientLink.queue_frame)."""
STATUS_PERIOD_S = 1.0
"""How often the systemd STATUS= line is refreshed [s]."""
LOOP_STATS_MAX_AGE_S = 0.5
"""Loop statistics are recomputed at most this often [s] (a snapshot sorts the window)."""
START_TIMEOUT_S = 10.0
"""The control loop must report its first tick within this [s]."""
PLAN_SLICE_S = 0.0005
"""A setTrajectory is compiled in slices of about this much time (whole segments, ~0.5 ms
each) before other callbacks run [s]."""
MAX_QUEUED_COMMANDS = 64
"""Commands waiting behind one being compiled (more are refused rate_limited)."""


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


@dataclass
class _Pending:
    """A command waiting behind one being compiled, with what answering it needs."""

    message: protocol.Command
    source: CommandSource
    session: Session
    send: Callable[[Message], object]
    client: _ControlClient | None


class Daemon:
    """racbotd: one robot's control service (see the module docstring for the order of things).

    Args:
        config: the validated configuration.
        notifier: systemd notification (default: from the environment).
        clock: the daemon's clock (CLOCK_MONOTONIC: the control loop's and the links' clock).
    """

    def __init__(
        self,
        config: RacbotdConfig,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        control_loop: ControlLoop | None = None,
    ) -> None:
        self.config = config
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.clock = clock
        self.backend: Backend | None = None
        self.core = SoftCore(config)
        self.loop: ControlLoop | None = control_loop
        """The control loop's process (racbotd's command line starts it before this object
        exists, so that its start-up overlaps the heavy imports of this side)."""
        if control_loop is not None:
            control_loop.bind(self._on_tick, self._on_event, self._on_loop_exit, clock)
        self.stats = LoopStatistics(config.scheduler.stats_window_ticks)
        self.recording: RecordingWriter | None = None
        self.recorder: FlightRecorder | None = None
        self.brain: ClientLink | None = None
        self.vision: ClientLink | None = None
        self.control_path = control_socket_path(config)
        self.ready = asyncio.Event()
        self.started_s = clock()
        self.exit_status = 0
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
        self._commands = _Commands(self)
        self._watchdog_due_s = 0.0
        self._exceptions_at_watchdog = 0
        self._ticks_at_watchdog = 0
        self._status_due_s = 0.0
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
        self._halt_stamps: dict[int, float] = {}  # halt id -> the Halt message's stamp_s
        self.halt_latency_us: int | None = None
        """Last Halt's stamp_s -> the control loop clearing the PWM [us], when the stamp is
        on this host's clock."""
        truth_rate = config.recorder.truth_rate_hz
        self._truth_record_period_s = 1.0 / truth_rate if truth_rate > 0.0 else math.inf
        self._truth_record_due_s = 0.0
        self._scheduling: list[str] = []
        self._first_tick = asyncio.Event()

    # --- lifecycle ---------------------------------------------------------------------------
    def request_stop(self, status: int | None = None) -> None:
        """Ask :meth:`run` to shut down (signal handlers call this); ``status``: the exit
        status :meth:`run` returns (kept if an error already set one)."""
        if status is not None and self.exit_status == 0:
            self.exit_status = status
        self._stop.set()

    async def run(self) -> int:
        """Start everything, serve until asked to stop, shut down safely; returns the exit
        status (0, or 1 when the control loop died).

        Raises what prevents a start (an FpgaOpenError, a SimCardError, a control socket in
        use, a control loop that does not start) before the motors were ever enabled, after
        undoing what was already started.
        """
        try:
            await self._start()
            await self._stop.wait()
        finally:
            await self._shutdown()
        return self.exit_status

    async def _start(self) -> None:
        config = self.config
        # The key file first: a bad one (KeyFileError) stops the start before anything runs.
        self._auth_key = load_auth_key(config)
        for level, line in exposure_warnings(config):
            log.log(level, "%s", line)
        await self._start_control_socket()
        self.backend = backend = open_backend(config)
        log.info("card: %s (%s)", backend.name, backend.window[0])
        if config.recorder.enabled:
            self._start_recorder()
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
            "connect_timeout_s": links.connect_timeout_s,
            "peer_timeout_s": links.peer_timeout_s,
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
            auth_key=self._auth_key if config.auth.vision else None,
            multicast_interface=links.vision_multicast_interface,
            datagram_decoder=_foreign_vision_decoder(config),
            **common,  # type: ignore[arg-type]
        )
        for link in (self.brain, self.vision):
            self._tasks.append(asyncio.create_task(link.run(), name=f"link-{link.name}"))
        # Everything built so far (modules, models, configuration) lives as long as the
        # process: a full collection scanning it took 60-75 ms here. Frozen, the collector
        # never looks at it again.
        gc.collect()
        gc.freeze()
        _release_free_heap()
        if self.loop is None:
            self.loop = ControlLoop(config, backend.window)
            self.loop.bind(self._on_tick, self._on_event, self._on_loop_exit, self.clock)
        await self.loop.start()
        try:
            async with asyncio.timeout(START_TIMEOUT_S):
                await self._first_tick.wait()
        except TimeoutError:
            raise OSError(f"the control loop did not tick within {START_TIMEOUT_S:g} s") from None
        if self.exit_status:
            raise OSError("the control loop failed at start (see the log)")
        log.info(
            "control loop at %.0f Hz (pid %s); brain %s, vision %s, control socket %s",
            config.scheduler.rate_hz,
            self.loop.pid,
            links.brain_url,
            links.vision_url,
            self.control_path,
        )
        self.ready.set()
        self.notifier.ready(self._status_line())
        self._status_due_s = self.clock() + STATUS_PERIOD_S
        log.info("ready")

    def _start_recorder(self) -> None:
        """The flight recorder: the soft side packs, a writer thread writes (raises OSError
        when the directory cannot be used: before anything else started)."""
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
        self.recorder = recorder
        log.info("flight recorder: %s (run %s)", directory, recorder.run_id)

    async def _shutdown(self) -> None:
        self._commands.drop_all("the daemon is stopping")
        if self.loop is not None:
            status = await self.loop.stop()
            log.info("control loop stopped (status %s): PWM cleared, outputs disabled", status)
            if status != 0:
                self._fail_safe("the control loop did not stop cleanly")
        if self.recording is not None:
            if self.recorder is not None:
                self.recorder.flush()
            self.recording.close()
            log.info(
                "flight recorder: %d bytes in %s",
                self.recording.stats.bytes_written,
                self.recording.current_path,
            )
        self.notifier.stopping()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self._stop_control_socket()
        if self.backend is not None:
            self.backend.close()
        self.notifier.close()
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

    def _fail_safe(self, why: str) -> None:
        """Clear the PWM from this side (the control loop is gone or unreachable)."""
        if self.backend is None:
            return
        try:
            self.backend.clear_pwm()
            log.error("%s: PWM cleared from the soft side", why)
        except Exception:
            log.exception("%s, and clearing the PWM from the soft side failed", why)

    def _on_loop_exit(self, status: int) -> None:
        """The control loop's process ended on its own: motors off, exit non-zero (unless a
        stop was already asked for, and the signal reached both processes)."""
        if self._stop.is_set() and status == 0:
            log.info("the control loop stopped on the stop signal too")
            return
        log.error("the control loop's process exited (status %d) while running", status)
        self._fail_safe("the control loop died")
        self.request_stop(1)
        self._first_tick.set()  # a start waiting for it fails now

    # --- records from the control loop -------------------------------------------------------
    def _on_tick(self, record: TickRecord) -> None:
        core = self.core
        core.on_tick(record)
        timing, inputs = record.timing, record.inputs
        self.stats.record(
            inputs.time_s - timing.deadline_s, timing.tick_us * 1e-6, inputs.time_s, timing.missed
        )
        recorder = self.recorder
        if recorder is not None:
            recorder.tick(record)
        self._flush_outbox()
        if core.events:
            self._drain_events()
        now = inputs.time_s
        if not self._first_tick.is_set():
            self._first_tick.set()
            return
        if now >= self._truth_record_due_s and recorder is not None:
            self._record_truth(now)
        if now >= self._watchdog_due_s:
            self._watchdog(now)
        if now >= self._telemetry_due_s:
            self._telemetry_due_s = max(self._telemetry_due_s + self._telemetry_period_s, now)
            self._send_telemetry(now)

    def _on_event(self, event: list[Any]) -> None:
        name = event[0]
        if self.recorder is not None:
            self.recorder.event(event)
        if name == "started":
            self.core.start(event[1])
        elif name == "scheduling":
            self._scheduling = list(event[2])
            log.info("control loop: %s", "; ".join(self._scheduling))
        elif name == "fatal":
            log.error("control loop: %s", event[2])
            self.request_stop(1)
        elif name == "halt":
            stamp = self._halt_stamps.pop(event[2], None)
            if stamp is not None:
                latency_s = event[1] - stamp
                if 0.0 <= latency_s < 1.0:
                    self.halt_latency_us = round(latency_s * 1e6)
        elif name == "dropped":
            log.warning("control loop: %d tick records dropped (this side fell behind)", event[2])
            if self.recorder is not None:
                self.recorder.request_rotation()
        elif name == "snapshot":
            if self.recorder is not None:
                self.recorder.begin_file(event[1], self._snapshot_state(event[2]))
        elif name == "stopped":
            log.info("control loop: stopped (%d tick records dropped in all)", event[3])
        self.core.on_event(event)
        self._flush_outbox()
        if self.core.events:
            self._drain_events()

    def _snapshot_state(self, hard_state: dict[str, Any] | None) -> dict[str, Any]:
        """What a new recording file starts with (explicit state; replay starts there): the
        control loop's, taken when it handled the request, and this side's, now (after
        every record the control loop sent before it)."""
        return {"hard": hard_state, "soft": self.core.state()}

    def _flush_outbox(self) -> None:
        """The soft core's messages to the control loop; a Halt that cannot be delivered is
        done here, on this side's mapping of the card."""
        core, loop = self.core, self.loop
        if not core.outbox:
            return
        recorder = self.recorder
        for message in core.outbox:
            delivered = loop is not None and loop.send(message)
            if recorder is not None:
                recorder.sent(message, delivered)
            if not delivered and message[0] == "halt":
                self._fail_safe("a Halt could not reach the control loop")
        core.outbox.clear()

    def _record_truth(self, now: float) -> None:
        """The simulated robot's true pose into the recording (visualiser, scenario plots)."""
        self._truth_record_due_s = now + self._truth_record_period_s
        backend, recorder = self.backend, self.recorder
        pose = None if backend is None else backend.true_pose()
        if pose is None or recorder is None:
            self._truth_record_due_s = math.inf  # not a simulated robot: nothing to record
            return
        recorder.truth(now, *pose)

    def _watchdog(self, now: float) -> None:
        """WATCHDOG=1 only from a healthy loop: ticking, and no tick raised since the last."""
        core = self.core
        recording, recorder = self.recording, self.recorder
        if recording is not None and recorder is not None and recording.take_dropped():
            recorder.request_rotation()  # the file has a gap: the next one replays
        if recorder is not None and recorder.rotation_due and self.loop is not None:
            self.loop.send(["snapshot"])  # the new file starts at the snapshot's tick
            recorder.rotation_requested()
        interval = self.notifier.watchdog_interval_s
        self._watchdog_due_s = now + (interval if interval is not None else STATUS_PERIOD_S)
        card = self.backend.card if self.backend is not None else None
        if card is not None and not card.alive():
            # Our mapping is of a card that stopped (or was replaced by a new one, which
            # this process never mapped): nothing here drives a robot any more.
            log.error("the simulated card at %s is gone (its process ended): stopping", card.path)
            self.request_stop(1)
            return
        exceptions = core.counters.tick_exceptions
        ticking = core.counters.ticks > self._ticks_at_watchdog
        healthy = ticking and exceptions == self._exceptions_at_watchdog and not core.card_dead
        self._exceptions_at_watchdog = exceptions
        self._ticks_at_watchdog = core.counters.ticks
        if healthy and interval is not None:
            self.notifier.watchdog()
        if now >= self._status_due_s:
            self._status_due_s = now + STATUS_PERIOD_S
            self.notifier.status(self._status_line())

    def _drain_events(self) -> None:
        core = self.core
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
        """A message from the vision service: a VisionFrame is fused; anything else but an
        answer (Ack, Error: never answered) is not taken on this link and, over TCP, gets
        ``unexpected_message`` (a command here is never executed; over UDP nothing is
        answered, PROTOCOL.md §7)."""
        vision = self.vision
        if isinstance(message, protocol.VisionFrame):
            if self.recorder is not None:
                self.recorder.vision(receive_s, self.core.frame_record(message))
            self.core.vision_frame(message, receive_s)
            self._flush_outbox()
        elif isinstance(message, protocol.Error):
            log.warning("vision says %s: %s", message.code, message.reason)
        elif isinstance(message, protocol.Ack):
            pass
        elif vision is not None and vision.url.scheme == "tcp":
            vision.send(_unexpected(message, "vision"))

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
        if limits is not None and (over := limits.refusal(message, receive_s)) is not None:
            self.rate_limited += 1
            if limits.limited == 1 or limits.limited % 1000 == 0:
                log.warning("%s: rate limited (%d so far): %s", source, limits.limited, over)
            send(session.error(RATE_LIMITED, over, in_reply_to=message.seq))
            return
        if isinstance(message, COMMAND_TYPES):
            self._commands.take(_Pending(message, source, session, send, client))
        elif isinstance(message, protocol.StatusRequest):
            send(self.status(session.next_seq(), message.seq))
        elif isinstance(message, protocol.Error):
            log.warning("%s says %s: %s", source, message.code, message.reason)
        elif isinstance(message, protocol.Ack):
            pass
        else:  # a report (VisionFrame, Telemetry, Status) or a late Hello: not taken here
            send(_unexpected(message, source, session.next_seq()))

    def _execute(self, pending: _Pending) -> Any:
        """Run one command through the soft core now: a result, or a PlanJob to run."""
        message, client = pending.message, pending.client
        now = self.clock()
        # An operator Halt is released only by the connection that sent it or by one
        # opened after it: not by the next repeat of another operator's stream.
        may_release = client is None or client.halt_generation == self._halt_generation
        if self.recorder is not None:
            self.recorder.execute(now, pending.source, message, may_release)
        result = self.core.command(message, pending.source, now, may_release_halt=may_release)
        if isinstance(message, protocol.Halt):
            if client is not None:
                self._halt_generation += 1
                client.halt_generation = self._halt_generation
            halt_id = self.core.outbox[-1][1] if self.core.outbox else None
            if halt_id is not None:
                self._halt_stamps[halt_id] = message.stamp_s
                if len(self._halt_stamps) > 64:
                    self._halt_stamps.pop(next(iter(self._halt_stamps)))
        self._flush_outbox()
        if self.core.events:
            self._drain_events()
        return result

    def _answer(self, pending: _Pending, result: Any) -> None:
        """Send the Ack or Error of a finished command."""
        message, session, send = pending.message, pending.session, pending.send
        if self.recorder is not None:
            self.recorder.command(self.clock(), pending.source, message, result)
        if isinstance(result, Refused):
            log.info(
                "%s %s seq %d refused: %s: %s",
                pending.source,
                message.type,
                message.seq,
                result.code,
                result.reason,
            )
            send(session.error(result.code, result.reason, in_reply_to=message.seq))
            return
        if isinstance(message, protocol.Halt):
            log.info("%s Halt seq %d: sent to the control loop", pending.source, message.seq)
        send(protocol.Ack(seq=session.next_seq(), in_reply_to=message.seq))

    # --- reports -------------------------------------------------------------------------------
    def loop_stats(self, fresh: bool = False) -> protocol.LoopStats | None:
        """The control loop's statistics as the wire's LoopStats (None before its first
        tick); at most LOOP_STATS_MAX_AGE_S old unless ``fresh`` (a Status always is)."""
        if not len(self.stats):
            return None
        now = self.clock()
        cached = self._loop_stats_cache
        if not fresh and cached is not None and now - cached[0] < LOOP_STATS_MAX_AGE_S:
            return cached[1]
        snap = self.stats.snapshot()  # percentiles over the window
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
        counters = {k: v for k, v in vars(core.counters).items() if isinstance(v, int)}
        loop = self.loop_stats(fresh=True)  # one snapshot (a sort of the window) per Status
        counters["loop_overruns"] = self.stats.overruns
        snap = self._loop_snapshot
        if snap is not None:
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
        vision_auth = self.vision.stats.auth_failures if self.vision is not None else 0
        counters["brain_auth_failures"] = brain_auth
        counters["vision_auth_failures"] = vision_auth
        counters["control_auth_failures"] = self.control_auth_failures
        counters["auth_failures"] = brain_auth + vision_auth + self.control_auth_failures
        if self.loop is not None:
            counters["loop_records_in"] = self.loop.records_in
            counters["loop_sends_dropped"] = self.loop.sends_dropped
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
            "encoder_glitches": core.encoder_glitches,
            "vision_frames_dropped": est.frames_dropped_too_old
            + est.frames_dropped_future
            + est.frames_dropped_not_finite,
            "vision_clock_rejected": core.vision_clock.samples_rejected,
        }

    def _status_line(self) -> str:
        core = self.core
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
        truth = self.backend.true_pose() if self.backend is not None else None
        telemetry = self.core.telemetry(0, now, self.loop_stats(), self.link_states(), truth)
        if telemetry is None:
            return
        brain = self.brain
        if self.config.telemetry.to_brain and brain is not None and brain.state == "up":
            brain.send(telemetry)
        for client in self._control_clients:
            message = telemetry.model_copy(update={"seq": client.session.next_seq()})
            ClientLink.queue_frame(client.queue, client.session.frame(message), report=True)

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
                # An answer: a full queue drops Telemetry first (PROTOCOL.md §5).
                ClientLink.queue_frame(client.queue, session.frame(message), report=False)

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


class _Commands:
    """Commands in arrival order, with a Halt that never waits.

    Most commands are executed in the callback that decoded them. A setTrajectory that does
    not compile in one step (many waypoints: ~0.5 ms a segment) runs as a task, one
    :data:`PLAN_SLICE_S` slice of segments at a time, and the commands that arrive meanwhile
    (from any connection) wait behind it, in order, so that a later command never takes
    effect before an earlier one. A Halt does not wait: it acts at once, the job being
    compiled and everything waiting are dropped and answered ``superseded``, then the
    Halt's own Ack.
    """

    def __init__(self, daemon: Daemon) -> None:
        self._daemon = daemon
        self._waiting: collections.deque[_Pending] = collections.deque()
        self._job: tuple[PlanJob, _Pending] | None = None
        self._task: asyncio.Task[None] | None = None

    def take(self, pending: _Pending) -> None:
        """A command arrived (see the class docstring)."""
        daemon = self._daemon
        if isinstance(pending.message, protocol.Halt):
            # The Halt acts first (it reaches the control loop in _execute), then what it
            # supersedes is dropped and answered, then the Halt itself: answers stay in order.
            halted = daemon._execute(pending)
            self.drop_all("a Halt arrived while this command was being planned")
            daemon._answer(pending, halted)
            return
        if self._job is not None or self._waiting:
            if len(self._waiting) >= MAX_QUEUED_COMMANDS:
                daemon.rate_limited += 1
                pending.send(
                    pending.session.error(
                        RATE_LIMITED,
                        f"{MAX_QUEUED_COMMANDS} commands already wait behind a setTrajectory "
                        "being planned",
                        in_reply_to=pending.message.seq,
                    )
                )
                return
            self._waiting.append(pending)
            return
        self._run(pending)

    def _run(self, pending: _Pending) -> None:
        daemon = self._daemon
        result = daemon._execute(pending)
        if not isinstance(result, PlanJob):
            daemon._answer(pending, result)
            return
        if not isinstance(pending.message, protocol.SetTrajectory) and result.advance():
            daemon._answer(pending, daemon.core.finish(result))  # compiled in one step
            daemon._flush_outbox()
            return
        self._job = (result, pending)
        self._task = asyncio.create_task(self._compile(), name="plan")

    async def _compile(self) -> None:
        daemon = self._daemon
        clock = time.perf_counter
        while self._job is not None:
            # Yield first: what is already waiting (the rest of a burst of frames: a Halt
            # behind the trajectory) runs before the next slice.
            await asyncio.sleep(0)
            if self._job is None:
                return
            job, pending = self._job
            end = clock() + PLAN_SLICE_S
            finished = False
            while True:
                if job.advance():
                    finished = True
                    break
                if clock() >= end:
                    break
            if finished:
                self._job = None
                self._task = None
                daemon._answer(pending, daemon.core.finish(job))
                daemon._flush_outbox()
                # The commands that waited, in order; a new job gets a task of its own.
                while self._waiting and self._job is None:
                    self._run(self._waiting.popleft())
                return

    def drop_all(self, why: str) -> None:
        """Drop the job being compiled and every waiting command; each answered
        ``superseded``."""
        daemon = self._daemon
        if self._job is not None:
            job, pending = self._job
            self._job = None
            job.drop()
            daemon._answer(pending, daemon.core.finish(job))
        if self._task is not None:
            self._task.cancel()
            self._task = None
        while self._waiting:
            pending = self._waiting.popleft()
            daemon._answer(pending, daemon.core.superseded(why))


def _foreign_vision_decoder(config: RacbotdConfig) -> Callable[[bytes], Message | None] | None:
    """The SSL-Vision datagram decoder when the vision link carries it (None: our format).

    Imported only then: protobuf costs start-up time a robot on our own format never needs.
    """
    if config.links.vision_format != "ssl_vision":
        return None
    from protocol.ssl_vision import SslVisionDecoder

    return SslVisionDecoder(config.robot.team_color).decode


def _unexpected(message: Message, link: str, seq: int = 0) -> Error:
    """The ``unexpected_message`` Error answering a well-formed message ``link`` does not take
    (PROTOCOL.md §5, §7); ``seq`` is replaced by a ClientLink's send."""
    return Error(
        seq=seq,
        in_reply_to=message.seq,
        code=UNEXPECTED_MESSAGE,
        reason=f"{message.type} is not taken on the {link} link; nothing happened",
    )


async def _flush_then_cancel(task: asyncio.Task[None], client: _ControlClient) -> None:
    """Give the writer a moment to send what is queued (the last Ack), then stop it."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(0.5):
            while len(client.queue) and not task.done():
                await asyncio.sleep(0.005)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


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
